"""Stage `pusht_trials`: Push-T evaluation trials from held-out trajectories -> trials.json.

Format `hwm-pusht-trials/1` (hwm/pusht/trials.py): per d, start = the state at step t of a
validation episode, goal = the state at step t + d of the same episode (the paper's §4.2 after
DINO-WM), so every goal is reachable in d steps; with the demonstration's states every
`via_every` steps in between (the ladder's perfect subgoals). `split` draws from one half of the
held-out episodes: `validation` (choices: budgets, cost weights, planner variants) or `test` (the
tables); the halves share no episode (hwm.pusht.trials.split_episodes).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from stages.api import JobContext


@dataclass
class Params:
    per_distance: int = 50  # trials per d (DINO-WM evaluates 50)
    distances: list[int] = field(default_factory=lambda: [25, 50, 75])  # env steps between start and goal
    source: str = "pusht_valgen"  # upstream stage with the validation episodes
    min_block_motion: float = 10.0  # re-draw pairs whose block barely moved (units; 1 rad counts 100)
    via_every: int = 25  # record the trajectory's states this many steps apart between start and goal (0: none)
    split: str = "test"  # which half of the held-out episodes: "validation" or "test"


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    from hwm.pusht.trials import sample_trials, save_trials, split_episodes

    shards = sorted(ctx.inputs.get(p.source) or [], key=lambda a: a.params.get("shard", 0))
    if not shards:
        raise KeyError(f"stage {ctx.stage!r} has no input from {p.source!r}; add it to deps in pipeline.yaml")
    qpos, qvel = [], []
    for a in shards:
        with np.load(a.file("episodes.npz"), allow_pickle=False) as z:
            qpos.append(z["qpos"])
            qvel.append(z["qvel"])
    qpos, qvel = np.concatenate(qpos).astype(np.float64), np.concatenate(qvel).astype(np.float64)
    episodes = split_episodes(len(qpos), p.split)
    trials = sample_trials(qpos[episodes], qvel[episodes], p.per_distance, ctx.seed % (2**63), tuple(p.distances),
                           p.min_block_motion, p.via_every)
    save_trials(ctx.out / "trials.json", trials, meta={"source_keys": [a.key for a in shards], "split": p.split,
                                                       "episodes": [int(e) for e in episodes]})
    return {"trials": len(trials), "distances": list(p.distances), "split": p.split, "episodes": len(episodes)}
