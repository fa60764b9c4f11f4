"""The paper's offline action-alignment test (appendix, Table "action alignment", Franka): from each
pick-and-place trial's start, toward its goal, a planner's first plan; its primitive actions summed
(Σ a*_{1:h}, the end effector's planned displacement in metres) against the expert's delta pose to
the grasp point (the first manual subgoal, ã_1): cosine similarity (↑) and ℓ1 distance (↓, metres).
A plan that heads for the cube before the goal aligns; one that heads straight for the goal does not.
"""
from __future__ import annotations

import json

import numpy as np
import torch

ALIGNMENT_FORMAT = "hwm-franka-alignment/1"


def first_plan_displacement(planner, z: torch.Tensor, z_goal: torch.Tensor, seed: int, max_step_m: float) -> np.ndarray:
    """One planner (hwm.planners' interface), one trial: its first plan's summed motion (3,) in metres."""
    planner.reset([seed])
    with torch.no_grad():
        out = planner.plan(z, z_goal, 0, torch.tensor([0]))
    return out.actions[0, :, :3].sum(0).double().numpy() * max_step_m


def alignment(planned: np.ndarray, expert: np.ndarray) -> tuple[float, float]:
    """(cosine, ℓ1) of a planned and the expert's displacement (3,)."""
    cos = float(planned @ expert / max(1e-12, np.linalg.norm(planned) * np.linalg.norm(expert)))
    return cos, float(np.abs(planned - expert).sum())


def summarise(rows: dict[str, list[dict]]) -> dict[str, dict]:
    """row -> mean ± standard error of cosine and ℓ1 over its (trial, seed) plans."""
    out = {}
    for name, recs in rows.items():
        cos, l1 = np.array([r["cos"] for r in recs]), np.array([r["l1"] for r in recs])
        se = lambda x: float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0  # noqa: E731
        out[name] = {"n": len(recs), "cos": float(cos.mean()), "cos_se": se(cos), "l1": float(l1.mean()), "l1_se": se(l1)}
    return out


def alignment_json(rows: dict[str, list[dict]], params: dict, trials_key: str) -> str:
    return json.dumps({"format": ALIGNMENT_FORMAT, "params": params, "trials_key": trials_key,
                       "summary": summarise(rows), "plans": rows})
