"""What every family's data stage shares: the shard rule and the shard writer (MCAP + npz).

A split's `n_episodes` are cut into `n_shards` contiguous shards (`shard_range`); one job writes
one shard, seeded from its key. `write_shard` runs a family's episode function for each episode
of the shard, streams them into `episodes.mcap` (storage.mcap_codec) and writes the same arrays
to `episodes.npz`: obs uint8 (E, T+1, S, S, 3), each frame field float32 (E, T+1, n), each step
field float32 (E, T, n), and `meta` (params, job key, seed, first episode).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from typing import Any, Callable

from stages.api import JobContext


def validate(params: dict, matrix: list[dict]) -> str | None:
    """Called by the pipeline loader: the shard matrix must cover 0..n_shards-1 exactly."""
    shards = sorted({s for block in matrix for s in block.get("shard", [params["shard"]])})
    if shards != list(range(params["n_shards"])) and len(shards) > 1:
        return (f"the shard matrix has {len(shards)} values but n_shards is {params['n_shards']}; "
                f"list shard: [0, ..., {params['n_shards'] - 1}] or set n_shards: {len(shards)}")
    return None


def shard_range(n_total: int, shard: int, n_shards: int) -> range:
    """Global episode indices of one shard: contiguous, sizes differ by at most one."""
    return range(shard * n_total // n_shards, (shard + 1) * n_total // n_shards)


def write_shard(p: Any, ctx: JobContext, schema, episode: Callable[[Any], dict], every: int = 10) -> tuple[dict, float]:
    """p: the stage's Params (shard, n_shards, n_episodes, steps, resolution); schema: the family's
    storage.mcap_codec.EpisodeSchema; episode(rng) -> one episode's arrays (obs and the schema's
    fields). -> (the shard's arrays, seconds spent making episodes)."""
    import numpy as np

    from storage.mcap_codec import EpisodeWriter

    if not 0 <= p.shard < p.n_shards:
        raise ValueError(f"shard {p.shard} not in [0, {p.n_shards})")
    episodes = shard_range(p.n_episodes, p.shard, p.n_shards)
    E, T, S = len(episodes), p.steps, p.resolution
    rng = np.random.default_rng(ctx.seed)
    meta = {"params": asdict(p), "job_key": ctx.key, "seed": str(ctx.seed), "first_episode": str(episodes.start)}
    writer = EpisodeWriter(ctx.out / "episodes.mcap", schema, E, T, (S, S), meta)
    data = {"obs": np.empty((E, T + 1, S, S, 3), np.uint8),
            **{k: np.empty((E, T + 1, n), np.float32) for k, n in schema.frame.items()},
            **{k: np.empty((E, T, n), np.float32) for k, n in schema.step.items()}}
    t0 = time.perf_counter()
    for e in range(E):
        ep = episode(rng)
        for k in data:
            data[k][e] = ep[k]
        writer.add_episode(ep)
        if e % every == every - 1 or e == E - 1:
            ctx.progress((e + 1) / E, f"{e + 1}/{E} episodes")
    seconds = time.perf_counter() - t0
    writer.close()
    data["meta"] = np.array(json.dumps(meta, sort_keys=True))
    with open(ctx.out / "episodes.npz", "wb") as f:  # a handle: np.savez would append ".npz" to a name
        np.savez_compressed(f, **data)
    return data, seconds
