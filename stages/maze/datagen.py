"""Stage `datagen` (and `probegen`): random-action Diverse Maze episodes, one job per shard.

The split's layouts × `episodes_per_layout` episodes are numbered layout-major and cut into
`n_shards` contiguous shards; this job generates shard `shard`. Each episode (notes/diverse-maze.md):
agent at a random free cell centre ± 0.1, initial speed U[0, 5] at a uniform angle, `steps`
environment steps (action repeat 4) of actions with magnitude U[0, 1] and uniform angle.

Outputs (ARCHITECTURE.md):
  episodes.mcap  Foxglove-viewable frames (/camera), /state, /action, /episode, layout metadata
  episodes.npz   obs uint8 (E, T+1, H, W, 3); qpos, qvel float32 (E, T+1, 2); action float32
                 (E, T, 2); layout int32 (E,) into layout_names (L,) (all layouts of the split,
                 sorted); layout_rows (L, size) the layouts themselves
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from typing import Literal

from stages.api import JobContext
from stages.episodes import validate  # noqa: F401 - the shard rule, read by the pipeline loader


@dataclass
class Params:
    split: Literal["train", "probe"] = "train"  # train: the training layouts; probe: the test layouts
    shard: int = 0  # which shard this job generates (0 <= shard < n_shards)
    n_shards: int = 100  # shards the split's episodes are cut into (paper: 50k episodes -> 500 per shard)
    episodes_per_layout: int = 2000  # paper: 2000 per training layout (probe set: 50 per test layout)
    steps: int = 100  # environment steps per episode (T); T+1 frames
    # the render spec (hwm.maze.env.RenderSpec), recorded in the artifact for every later frame to match
    resolution: int = 98  # rendered image side in pixels (paper: 98)
    agent_radius: float = 0.2  # drawn agent disc radius in cells (physics radius stays 0.1)
    render_samples: int = 4  # MSAA samples per pixel (MuJoCo default 4; 0 renders ~1.8x faster on CPU)
    compress_npz: bool = True  # deflate episodes.npz: ~60x smaller, loads about as fast at 64 px


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    from hwm.maze.layouts import load_layouts
    from hwm.maze.env import EPISODE_FIELDS, EPISODE_FORMAT, MazeEnv, RenderSpec, random_episode
    from stages.episodes import shard_range
    from storage.mcap_codec import EpisodeSchema, EpisodeWriter

    if not 0 <= p.shard < p.n_shards:
        raise ValueError(f"shard {p.shard} not in [0, {p.n_shards})")
    train, test = load_layouts(ctx.one("layouts").file("layouts.json"))
    layouts = train if p.split == "train" else test
    names = sorted(layouts)
    episodes = shard_range(len(names) * p.episodes_per_layout, p.shard, p.n_shards)
    E, T, S = len(episodes), p.steps, p.resolution
    render = RenderSpec(p.resolution, p.agent_radius, p.render_samples)
    rng = np.random.default_rng(ctx.seed)

    data = {
        "obs": np.empty((E, T + 1, S, S, 3), dtype=np.uint8),
        "qpos": np.empty((E, T + 1, 2), dtype=np.float32),
        "qvel": np.empty((E, T + 1, 2), dtype=np.float32),
        "action": np.empty((E, T, 2), dtype=np.float32),
        "layout": np.empty((E,), dtype=np.int32),
    }
    meta = {"params": asdict(p), "job_key": ctx.key, "seed": str(ctx.seed), "first_episode": str(episodes.start),
            "render": render.as_dict()}
    writer = EpisodeWriter(ctx.out / "episodes.mcap", EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS, frame_id="maze"),
                           E, T, (S, S), {**meta, "layout_names": names, "layouts": {n: layouts[n] for n in names}})
    env, env_layout = None, None
    t_start = time.perf_counter()
    try:
        for e, g in enumerate(episodes):
            li = g // p.episodes_per_layout
            if li != env_layout:  # episodes are layout-major: one env per layout in this shard
                if env is not None:
                    env.close()
                env, env_layout = MazeEnv(layouts[names[li]], render=render), li
            ep = random_episode(env, rng, T)
            for k, v in ep.items():
                data[k][e] = v
            data["layout"][e] = li
            writer.add_episode({**ep, "layout": li}, {"layout_name": names[li], "rows": layouts[names[li]]})
            if e % 10 == 9 or e == E - 1:
                ctx.progress((e + 1) / E, f"{e + 1}/{E} episodes")
    finally:
        if env is not None:
            env.close()  # release the GL context now, not at interpreter exit
    seconds = time.perf_counter() - t_start
    writer.close()

    data["layout_names"] = np.array(names, dtype=np.str_)
    data["layout_rows"] = np.array([layouts[n] for n in names], dtype=np.str_)  # (L, size)
    data["meta"] = np.array(json.dumps(meta, sort_keys=True))
    save = np.savez_compressed if p.compress_npz else np.savez
    with open(ctx.out / "episodes.npz", "wb") as f:  # a handle: np.savez would append ".npz" to a name
        save(f, **data)
    frames = E * (T + 1)
    return {"episodes": E, "frames": frames, "render": render.as_dict(), "seconds": round(seconds, 2),
            "frames_per_s": round(frames / max(seconds, 1e-9), 1),
            "mcap_bytes": (ctx.out / "episodes.mcap").stat().st_size,
            "npz_bytes": (ctx.out / "episodes.npz").stat().st_size}
