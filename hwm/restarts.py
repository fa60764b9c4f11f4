"""The best of several initialisations: an encoder's keypoints miss a small moving object for some
initialisations (Push-T's block, the Franka's cube; docs/experiments.md), and a short trial says
which. Shared by the families' low-level trainings; imports no family.

    model, metrics, chosen, scores = best_of_restarts(make_model, train, restarts, trial_steps, score)
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


def loss_score(terms: Sequence[str]) -> Callable:
    """score(model, metrics): the sum of `terms`' means over the last fifth of the trial steps."""
    def score(model, metrics) -> float:
        tail = max(1, len(metrics[terms[0]]) // 5)
        return float(sum(np.mean(metrics[k][-tail:]) for k in terms))
    return score


def best_of_restarts(make_model: Callable, train: Callable, restarts: int, trial_steps: int, score: Callable):
    """Trains `restarts` models, each from its own initialisation, for the first `trial_steps` steps
    of the schedule and goes on with the one of lowest `score(model, its trial metrics)`.
    make_model(r) -> the r-th model; train(model, r, stop) -> metrics of steps [resumed, stop)
    (None: to the end). With one restart nothing is scored. -> (model, its metrics, the index chosen,
    every candidate's score)."""
    models, scores = [], []
    for r in range(max(1, restarts)):
        model = make_model(r)
        if restarts > 1:
            scores.append(float(score(model, train(model, r, trial_steps))))
        models.append(model)
    best = int(np.argmin(scores)) if scores else 0
    return models[best], train(models[best], best, None), best, scores
