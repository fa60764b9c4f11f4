"""Stage `franka_datagen`: scripted Franka play episodes (hwm.franka.data), one job per shard.

The split's `n_episodes` are cut into `n_shards` contiguous shards; this job generates shard
`shard`, seeded from its key. Each episode chains random primitives (reach, grasp, lift, move,
release, pull, push) with correlated noise from a random layout; the summary reports the coverage
of cube and drawer states (hwm.franka.data.coverage).

Outputs:
  episodes.mcap  Foxglove-viewable frames (/camera), /state (qpos, qvel), /action (measured, commanded), /episode
  episodes.npz   obs uint8 (E, T+1, S, S, 3); qpos float32 (E, T+1, 18); qvel (E, T+1, 16);
                 action (E, T, 4) the measured end-effector change (the paper's a_k = p_{k+1} − p_k);
                 command (E, T, 4) what was sent
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

from stages.api import JobContext

EPISODE_FORMAT = "hwm-franka-episodes/1"
EPISODE_FIELDS = {"frame": {"qpos": 18, "qvel": 16}, "step": {"action": 4, "command": 4}, "step_ns": 200_000_000}


@dataclass
class Params:
    shard: int = 0  # which shard this job generates (0 <= shard < n_shards)
    n_shards: int = 4  # shards the split's episodes are cut into
    n_episodes: int = 400  # episodes of the split (the paper: DROID + RoboSet clips; scripted play here)
    steps: int = 60  # control steps (0.2 s) per episode (T); T+1 frames
    resolution: int = 64  # rendered image side in pixels (the cube is ~17 px wide at 64)


def validate(params: dict, matrix: list[dict]) -> str | None:
    from stages.maze.datagen import validate as same_rule

    return same_rule(params, matrix)


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    from hwm.franka.data import coverage, play_episode
    from hwm.franka.env import NQ, NV, EnvParams, FrankaEnv
    from stages.maze.datagen import shard_range
    from storage.mcap_codec import EpisodeSchema, EpisodeWriter

    if not 0 <= p.shard < p.n_shards:
        raise ValueError(f"shard {p.shard} not in [0, {p.n_shards})")
    episodes = shard_range(p.n_episodes, p.shard, p.n_shards)
    E, T, S = len(episodes), p.steps, p.resolution
    rng = np.random.default_rng(ctx.seed)
    meta = {"params": asdict(p), "job_key": ctx.key, "seed": str(ctx.seed), "first_episode": str(episodes.start)}
    writer = EpisodeWriter(ctx.out / "episodes.mcap", EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS, frame_id="franka"),
                           E, T, (S, S), meta)
    data = {"obs": np.empty((E, T + 1, S, S, 3), np.uint8), "qpos": np.empty((E, T + 1, NQ), np.float32),
            "qvel": np.empty((E, T + 1, NV), np.float32), "action": np.empty((E, T, 4), np.float32),
            "command": np.empty((E, T, 4), np.float32)}
    t0 = time.perf_counter()
    with FrankaEnv(EnvParams(resolution=S)) as env:
        for e in range(E):
            ep = play_episode(env, rng, T)
            for k, v in ep.items():
                data[k][e] = v
            writer.add_episode(ep)
            if e % 5 == 4 or e == E - 1:
                ctx.progress((e + 1) / E, f"{e + 1}/{E} episodes")
    seconds = time.perf_counter() - t0
    writer.close()
    data["meta"] = np.array(json.dumps(meta, sort_keys=True))
    with open(ctx.out / "episodes.npz", "wb") as f:  # a handle: np.savez would append ".npz" to a name
        np.savez_compressed(f, **data)
    return {"episodes": E, "frames": E * (T + 1), "seconds": round(seconds, 2), "render": {"resolution": S},
            "coverage": coverage(data["qpos"])}
