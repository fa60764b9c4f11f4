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

from dataclasses import dataclass

from stages.api import JobContext
from stages.episodes import validate  # noqa: F401 - the shard rule, read by the pipeline loader


@dataclass
class Params:
    shard: int = 0  # which shard this job generates (0 <= shard < n_shards)
    n_shards: int = 10  # shards the split's episodes are cut into
    n_episodes: int = 1000  # episodes of the split (DINO-WM: 18,500 demonstrations; scripted here)
    steps: int = 100  # control steps per episode (T); T+1 frames
    resolution: int = 64  # rendered image side in pixels (DINO-WM: 224 for DINOv2)
    noise: float = 0.05  # std of the noise added to the scripted actions


def run(p: Params, ctx: JobContext) -> dict:
    from hwm.pusht.data import coverage, scripted_episode
    from hwm.pusht.env import EPISODE_FIELDS, EPISODE_FORMAT, PushTEnv
    from stages.episodes import write_shard
    from storage.mcap_codec import EpisodeSchema

    env = PushTEnv(resolution=p.resolution)
    schema = EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS, frame_id="pusht")
    data, seconds = write_shard(p, ctx, schema, lambda rng: scripted_episode(env, rng, p.steps, noise=p.noise))
    E = len(data["obs"])
    return {"episodes": E, "frames": E * (p.steps + 1), "seconds": round(seconds, 2),
            "render": {"resolution": p.resolution}, "coverage": coverage(data["qpos"])}
