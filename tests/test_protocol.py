"""The evaluation protocol: when success is tested, and choices made on validation trials only."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hwm.analysis.selection import Reading, SelectionError, choose
from hwm.analysis.stats import paired
from hwm.eval import EvalTrial, evaluate
from hwm.planners.hierarchical import PlanOutput


class Line:
    """x on a line; an action adds to x; success within 0.5 of the goal."""

    def reset_to(self, qpos, qvel=(0.0, 0.0)):
        self.x = float(np.asarray(qpos)[0])

    def set_goal(self, goal):
        self.goal = float(np.asarray(goal)[0])

    def render_at(self, qpos, qvel=(0.0, 0.0)):
        return None

    def step(self, action, render=True):
        self.x += float(action[0])
        xy = np.array([self.x, 0.0])
        return None, {"xy": xy, "qpos": xy, "vel": np.zeros(2), "success": abs(self.x - self.goal) < 0.5}


class Forward:
    """Always +1 per env step."""

    max_steps = 10

    def reset(self, seeds):
        pass

    def plan(self, z, z_goal, t, rows):
        return PlanOutput(torch.ones(len(z), 5, 1), None, None)

    def advance(self, steps, rows):
        pass


def _run(goal: float, success_at: str) -> dict:
    trials = [EvalTrial(np.zeros(2), np.zeros(2), np.array([goal, 0.0]), seed=0)]
    res = evaluate(trials, lambda t: Line(), lambda o, q, v, r: torch.as_tensor(q, dtype=torch.float32),
                   lambda a: a.numpy(), Forward(), k=5, render=False, success_at=success_at)
    return res.records[0]


def test_a_success_that_passes_only_inside_a_chunk_is_not_counted_where_chunks_end():
    """Goal 3: the agent passes it at env step 3 of a 5-step chunk and is past it at the chunk's end."""
    strict, lenient = _run(3.0, "chunk"), _run(3.0, "step")
    assert not strict["success"] and strict["success_any_step"] and strict["steps"] == 10  # it went on
    assert lenient["success"] and lenient["steps_to_success"] == 3
    at_end = _run(5.0, "chunk")  # reached exactly where the first chunk ends
    assert at_end["success"] and at_end["steps_to_success"] == 5
    with pytest.raises(ValueError, match="success_at"):
        _run(3.0, "sometimes")


READ = Reading(split=lambda p: p["split"], config=lambda p: p["cfg"], rate=lambda p: p["rate"], time=lambda p: p["time"])


def _pt(split, cfg, rate, time=1.0):
    return {"split": split, "cfg": cfg, "rate": rate, "time": time}


def test_the_choice_is_read_from_validation_and_scored_on_test():
    test = [_pt("test", "small", 0.2), _pt("test", "large", 0.9)]
    val = [_pt("validation", "small", 0.6), _pt("validation", "large", 0.4)]
    assert choose(test, val, READ) is test[0]  # the validation winner, though test favours the other
    tie = [_pt("validation", "small", 0.5, time=2.0), _pt("validation", "large", 0.5, time=1.0)]
    assert choose(test, tie, READ) is test[1]  # a tie goes to the faster configuration
    assert choose(test[:1], [], READ) is test[0]  # one configuration: no choice, no validation needed


def test_a_choice_made_on_test_trials_is_refused():
    test = [_pt("test", "small", 0.2), _pt("test", "large", 0.9)]
    with pytest.raises(SelectionError, match="no validation result"):
        choose(test, [], READ)
    with pytest.raises(SelectionError, match="choices are made on validation"):
        choose(test, [_pt("test", "small", 0.2), _pt("validation", "large", 0.9)], READ)
    with pytest.raises(SelectionError, match="tables report test trials"):
        choose([_pt("validation", "small", 0.2)], [], READ)


def test_paired_counts_the_trials_each_row_solves_alone():
    a = {0: True, 1: True, 2: False, 3: True, 4: False}
    b = {0: True, 1: False, 2: False, 3: False, 9: True}  # trial 9 is not shared
    r = paired(a, b)
    assert (r.n, r.only_a, r.only_b, r.both) == (4, 2, 0, 1) and r.p_value == pytest.approx(0.5)
    assert paired({i: True for i in range(12)}, {i: False for i in range(12)}).p_value < 0.001
