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

from dataclasses import dataclass

from stages.api import JobContext
from stages.episodes import validate  # noqa: F401 - the shard rule, read by the pipeline loader

EPISODE_FORMAT = "hwm-franka-episodes/1"
EPISODE_FIELDS = {"frame": {"qpos": 18, "qvel": 16}, "step": {"action": 4, "command": 4}, "step_ns": 200_000_000}


@dataclass
class Params:
    shard: int = 0  # which shard this job generates (0 <= shard < n_shards)
    n_shards: int = 4  # shards the split's episodes are cut into
    n_episodes: int = 400  # episodes of the split (the paper: DROID + RoboSet clips; scripted play here)
    steps: int = 60  # control steps (0.2 s) per episode (T); T+1 frames
    resolution: int = 64  # rendered image side in pixels (the cube is ~17 px wide at 64)


def run(p: Params, ctx: JobContext) -> dict:
    from hwm.franka.data import coverage, play_episode
    from hwm.franka.env import EnvParams, FrankaEnv
    from stages.episodes import write_shard
    from storage.mcap_codec import EpisodeSchema

    schema = EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS, frame_id="franka")
    with FrankaEnv(EnvParams(resolution=p.resolution)) as env:
        data, seconds = write_shard(p, ctx, schema, lambda rng: play_episode(env, rng, p.steps), every=5)
    E = len(data["obs"])
    return {"episodes": E, "frames": E * (p.steps + 1), "seconds": round(seconds, 2),
            "render": {"resolution": p.resolution}, "coverage": coverage(data["qpos"])}
