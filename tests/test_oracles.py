"""The ladder's reference planners (hwm.maze.oracles) do what their rows claim."""
from __future__ import annotations

import numpy as np
import torch

from hwm.planners.costs import RandomCost
from hwm.maze.oracles import BFSSubgoalPlanner, TrueDynamics

OPEN_LAYOUT = ["##########"] + ["#OOOOOOOO#"] * 8 + ["##########"]
# a wall across the room with one gap at the right: the shortest path bends around it
WALL_LAYOUT = ["##########", "#OOOOOOOO#", "#OOOOOOOO#", "#OOOOOOOO#", "#######OO#",
               "#OOOOOOOO#", "#OOOOOOOO#", "#OOOOOOOO#", "#OOOOOOOO#", "##########"]


def test_true_dynamics_rollout_matches_the_env_step_by_step():
    from hwm.maze.env import MazeEnv

    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (2, 12, 2))  # env actions (the identity "normalisation" below)
    sim = TrueDynamics([OPEN_LAYOUT, WALL_LAYOUT], to_env_action=lambda a: a.numpy().astype(np.float64))
    starts = np.array([[0.3, -0.2], [-2.5, 1.6]])
    z0 = sim.state(starts, np.array([[4.0, -1.0], [0.0, 3.0]]), np.array([0, 1]))
    z = sim.rollout(z0, torch.as_tensor(acts))
    for i, rows in enumerate([OPEN_LAYOUT, WALL_LAYOUT]):
        with MazeEnv(rows, render=None) as env:
            env.reset_to(starts[i], z0[i, 2:4].numpy())
            for t in range(12):
                _, info = env.step(acts[i, t], render=None)
                np.testing.assert_allclose(z[i, t, :2].numpy(), info["xy"], atol=1e-5)
                np.testing.assert_allclose(z[i, t, 2:4].numpy(), info["vel"], atol=1e-4)
    sim.close()


def test_bfs_subgoals_lead_around_the_wall():
    from hwm.maze.layouts import to_walls
    from hwm.maze.env import cell_to_world

    goal = (6, 1)  # below the wall, far left; the gap is at columns 7-8
    planner = BFSSubgoalPlanner(low=None, walls=[to_walls(WALL_LAYOUT)], goal_cells=[goal], cell_latents=[{}],
                                spacing=2)
    at = lambda r, c: cell_to_world(np.array([r + 0.5, c + 0.5]))  # noqa: E731
    path, cell = [], (2, 1)
    for _ in range(20):  # follow the subgoals from above the wall, far left
        nxt = planner.subgoal_cell(0, at(*cell))
        if nxt is None:
            break
        path.append(nxt)
        cell = nxt
    assert any(c >= 7 for _, c in path), f"the path {path} must pass the gap"
    assert all(WALL_LAYOUT[r][c] == "O" for r, c in path)
    assert planner.subgoal_cell(0, at(6, 2)) is None  # within 2 cells: the goal itself is the target


def test_random_cost_ignores_the_goal():
    """Two goals from the same generator state give the same costs (the goal is never read);
    only the generator moving on changes them."""
    lat = torch.zeros(64, 5, 2)
    a = RandomCost(seed=3)(lat, torch.zeros(64, 2))
    b = RandomCost(seed=3)(lat, torch.full((64, 2), 7.0))
    assert a.shape == (64,) and torch.equal(a, b) and 0 <= a.min() and a.max() <= 1
    cost = RandomCost(seed=3)
    assert not torch.equal(cost(lat, torch.zeros(64, 2)), cost(lat, torch.zeros(64, 2)))  # noise, not a constant
