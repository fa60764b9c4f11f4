"""Stage `pusht_datagen`: scripted Push-T episodes (hwm.pusht.data), one job per shard.

The split's `n_episodes` are cut into `n_shards` contiguous shards; this job generates shard
`shard`, seeded from its key, so the train and val splits (two stages in pipeline.yaml) never
share an episode. The summary reports the coverage of block position and angle.

Outputs:
  episodes.mcap  Foxglove-viewable frames (/camera), /state (qpos, qvel), /action, /episode
  episodes.npz   obs uint8 (E, T+1, S, S, 3); qpos float32 (E, T+1, 5) agent xy, block xy, angle;
                 qvel (E, T+1, 2); action (E, T, 2) relative targets (×100 units, hwm.pusht.env)
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

from stages.api import JobContext


@dataclass
class Params:
    shard: int = 0  # which shard this job generates (0 <= shard < n_shards)
    n_shards: int = 10  # shards the split's episodes are cut into
    n_episodes: int = 1000  # episodes of the split (DINO-WM: 18,500 demonstrations; scripted here)
    steps: int = 100  # control steps per episode (T); T+1 frames
    resolution: int = 64  # rendered image side in pixels (DINO-WM: 224 for DINOv2)
    noise: float = 0.05  # std of the noise added to the scripted actions


def validate(params: dict, matrix: list[dict]) -> str | None:
    from stages.maze.datagen import validate as same_rule

    return same_rule(params, matrix)


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    from hwm.pusht.env import EPISODE_FIELDS, EPISODE_FORMAT, PushTEnv
    from hwm.pusht.data import coverage, scripted_episode
    from stages.maze.datagen import shard_range
    from storage.mcap_codec import EpisodeSchema, EpisodeWriter

    if not 0 <= p.shard < p.n_shards:
        raise ValueError(f"shard {p.shard} not in [0, {p.n_shards})")
    episodes = shard_range(p.n_episodes, p.shard, p.n_shards)
    E, T, S = len(episodes), p.steps, p.resolution
    rng = np.random.default_rng(ctx.seed)
    meta = {"params": asdict(p), "job_key": ctx.key, "seed": str(ctx.seed), "first_episode": str(episodes.start)}
    writer = EpisodeWriter(ctx.out / "episodes.mcap", EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS, frame_id="pusht"),
                           E, T, (S, S), meta)
    data = {"obs": np.empty((E, T + 1, S, S, 3), np.uint8), "qpos": np.empty((E, T + 1, 5), np.float32),
            "qvel": np.empty((E, T + 1, 2), np.float32), "action": np.empty((E, T, 2), np.float32)}
    env = PushTEnv(resolution=S)
    t0 = time.perf_counter()
    for e in range(E):
        ep = scripted_episode(env, rng, T, noise=p.noise)
        for k, v in ep.items():
            data[k][e] = v
        writer.add_episode(ep)
        if e % 10 == 9 or e == E - 1:
            ctx.progress((e + 1) / E, f"{e + 1}/{E} episodes")
    seconds = time.perf_counter() - t0
    writer.close()
    data["meta"] = np.array(json.dumps(meta, sort_keys=True))
    with open(ctx.out / "episodes.npz", "wb") as f:  # a handle: np.savez would append ".npz" to a name
        np.savez_compressed(f, **data)
    return {"episodes": E, "frames": E * (T + 1), "seconds": round(seconds, 2),
            "render": {"resolution": S}, "coverage": coverage(data["qpos"])}
