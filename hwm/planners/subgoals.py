"""A ladder row between flat and hierarchical planning: the low level planned toward given
subgoals one after another, e.g. a demonstration's own states (hwm.pusht.trials' via_qpos).

It asks what a perfect high level would give the low level: if the learned low level reaches the
goal through perfect subgoals, success lost by the hierarchical planner is lost in its subgoals.
Subgoal k of trial i stays the target until the true state reaches it (`reached`, e.g. Push-T's
success test) or `steps_per` env steps per subgoal have passed; after the last one, the goal. It
reads the true state (`observe`, as hwm.maze.oracles' BFS planner does): an oracle row.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from hwm.planners.hierarchical import PlanOutput, SequencePlanner


class ScheduledSubgoalPlanner:
    def __init__(self, low: SequencePlanner, subgoals: Sequence[torch.Tensor], subgoal_states: Sequence[np.ndarray],
                 reached: Callable[[np.ndarray, np.ndarray], bool], steps_per: int, max_steps: int):
        """subgoals[i] (n_i, *S): trial i's subgoal latents in order (the goal excluded);
        subgoal_states[i] (n_i, Q): the same subgoals as true states, for `reached(state, qpos)`."""
        if len(subgoals) != len(subgoal_states):
            raise ValueError(f"{len(subgoals)} subgoal latent lists but {len(subgoal_states)} state lists")
        self.low, self.reached, self.steps_per, self.max_steps = low, reached, steps_per, max_steps
        self.subgoals, self.states = list(subgoals), [np.asarray(s, dtype=np.float64) for s in subgoal_states]
        self.index = np.zeros(len(self.subgoals), dtype=int)  # trial -> its current subgoal
        self.qpos: np.ndarray | None = None

    def reset(self, seeds: Sequence[int]) -> None:
        self.low.reset(seeds)
        self.index[:] = 0

    def observe(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self.qpos = np.asarray(qpos, dtype=np.float64)

    def plan(self, z: torch.Tensor, z_goal: torch.Tensor, t: int, rows: torch.Tensor) -> PlanOutput:
        if self.qpos is None or len(self.qpos) != len(rows):
            raise RuntimeError("ScheduledSubgoalPlanner needs observe(rows, qpos, qvel) before plan")
        targets = []
        for b, i in enumerate(rows.tolist()):
            n = len(self.subgoals[i])
            while self.index[i] < n and (t >= (self.index[i] + 1) * self.steps_per
                                         or self.reached(self.states[i][self.index[i]], self.qpos[b])):
                self.index[i] += 1
            k = self.index[i]
            targets.append(self.subgoals[i][k].to(z_goal) if k < n else z_goal[b])
        subgoal = torch.stack(targets)
        return PlanOutput(self.low.plan(z, subgoal, rows), subgoal, subgoal[:, None])

    def advance(self, steps: int, rows: torch.Tensor) -> None:
        self.low.advance(steps, rows)
