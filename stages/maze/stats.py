"""Stage `stats`: normalisation statistics over every datagen shard -> stats.json.

`{"obs_mean": [3], "obs_std": [3]}` per RGB channel on the 0-255 scale, over all frames;
`action_mean`, `action_std` over all actions; `vel_mean`, `vel_std` over all recorded velocities
(each [2]); plus counts, the shards' `steps` and their render spec `render`
(hwm.maze.env.RenderSpec; the shards must agree on it).
Population std (ddof 0). Pixel statistics come from exact per-channel histograms of the uint8
values (no float copy of the frames), accumulated shard by shard.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

from stages.api import JobContext


@dataclass
class Params:
    source: str = "datagen"  # upstream stage whose shards are summarised
    chunk_episodes: int = 64  # episodes per histogram chunk (bounds memory)


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    shards = ctx.inputs.get(p.source)
    if not shards:
        raise KeyError(f"stage {ctx.stage!r} has no input from {p.source!r}; add it to deps in pipeline.yaml")
    hist = np.zeros((3, 256), dtype=np.int64)  # per-channel counts of each pixel value
    act, vel = [], []
    resolution = None
    for i, art in enumerate(sorted(shards, key=lambda a: a.params.get("shard", 0))):
        with np.load(art.file("episodes.npz"), allow_pickle=False) as z:
            obs = z["obs"]  # (E, T+1, H, W, 3) uint8
            resolution = obs.shape[2]
            for s in range(0, len(obs), p.chunk_episodes):
                chunk = obs[s : s + p.chunk_episodes]
                for c in range(3):
                    hist[c] += np.bincount(chunk[..., c].ravel(), minlength=256)
            act.append(z["action"].reshape(-1, 2).astype(np.float64))
            vel.append(z["qvel"].reshape(-1, 2).astype(np.float64))
        ctx.progress((i + 1) / len(shards), f"{i + 1}/{len(shards)} shards")
    values = np.arange(256, dtype=np.float64)
    n_pix = int(hist[0].sum())
    obs_mean = hist @ values / n_pix
    obs_std = np.sqrt(np.maximum(hist @ values**2 / n_pix - obs_mean**2, 0.0))
    act, vel = np.concatenate(act), np.concatenate(vel)
    stats = {
        "obs_mean": obs_mean.tolist(), "obs_std": obs_std.tolist(),
        "action_mean": act.mean(0).tolist(), "action_std": act.std(0).tolist(),
        "vel_mean": vel.mean(0).tolist(), "vel_std": vel.std(0).tolist(),
        "n_frames": int(n_pix // (resolution * resolution)), "n_actions": len(act), "n_shards": len(shards),
        "shard_keys": [a.key for a in sorted(shards, key=lambda a: a.params.get("shard", 0))],
    }
    # the render spec of the data, so every later frame (probe data, evaluation's goals and starts)
    # can be checked against it
    from hwm.maze.env import RenderSpec

    specs = {RenderSpec.from_dict(a.summary.get("render"), f"{p.source} {a.key[:12]}") for a in shards}
    if len(specs) > 1:
        raise ValueError(f"{p.source} shards disagree on the render spec: {sorted(map(str, specs))}")
    render = specs.pop()
    if render.resolution != resolution:
        raise ValueError(f"{p.source} frames are {resolution}px but their render spec says {render.resolution}px")
    stats["render"] = render.as_dict()
    steps = {a.params["steps"] for a in shards if "steps" in a.params}
    if len(steps) == 1:
        stats["steps"] = steps.pop()
    (ctx.out / "stats.json").write_text(json.dumps(stats, indent=1) + "\n")
    return {k: stats[k] for k in ("obs_mean", "obs_std", "n_frames")}
