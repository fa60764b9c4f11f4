"""`toy_trials`: start-goal pairs `distance` apart, one split."""
from __future__ import annotations

import json
from dataclasses import dataclass

from stages.api import JobContext


@dataclass
class Params:
    n: int = 8  # trials
    distance: float = 1.0  # start-goal distance
    split: str = "test"  # "validation" or "test"


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    rng = np.random.default_rng(ctx.seed)
    starts = rng.uniform(-1, 1, (p.n, 2))
    angles = rng.uniform(0, 2 * np.pi, p.n)
    goals = starts + p.distance * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    (ctx.out / "trials.json").write_text(json.dumps({"split": p.split, "trials": [
        {"start": s.tolist(), "goal": g.tolist()} for s, g in zip(starts, goals)]}))
    return {"n": p.n}
