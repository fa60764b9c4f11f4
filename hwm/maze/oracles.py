"""Reference rows of the planning ladder: what chance, perfect dynamics and perfect subgoals give.

Every learned result is read against them (issue: "every success figure stands next to its
chance row and its oracle ceiling"):
- `RandomCost`: MPPI with a cost that ignores the goal (seeded noise): the chance row.
- `TrueDynamics`: the simulator as the world model. The state is z = [x, y, vx, vy, env] (world
  units; `env` indexes the trial's layout), rolled out with MuJoCo exactly as the env steps
  (action repeat, velocity clip before each physics step); the cost is Euclidean on xy.
- `BFSSubgoalPlanner`: subgoals on the grid's shortest path (the paper's "manual subgoals",
  §5.1), `spacing` cells ahead of the agent's true cell, driving any low-level planner; the
  subgoal latents are the low level's encodings of renders at the cell centres.
These are oracles: they read the true state (through `observe`), which no learned row does.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from hwm.planners.hierarchical import PlanOutput, SequencePlanner


class TrueDynamics:
    """MuJoCo point-mass rollouts batched over rows; one physics-only env per layout."""

    def __init__(self, layouts: Sequence[list[str]], to_env_action: Callable[[torch.Tensor], np.ndarray]):
        from hwm.maze.env import MazeEnv

        self.envs = [MazeEnv(rows, render=None) for rows in layouts]
        self.to_env_action = to_env_action  # planned normalised actions -> env actions in [-1, 1]

    def close(self) -> None:
        for env in self.envs:
            env.close()

    @staticmethod
    def state(qpos: np.ndarray, qvel: np.ndarray, env_index: np.ndarray) -> torch.Tensor:
        """-> z (b, 5) = [x, y, vx, vy, env]."""
        return torch.as_tensor(np.c_[qpos, qvel, env_index], dtype=torch.float64).float()

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z0 (M, 5), actions (M, T, A) normalised -> states after each step (M, T, 5)."""
        import mujoco

        acts = self.to_env_action(actions)  # (M, T, 2)
        z = z0.detach().cpu().double().numpy()
        out = np.empty((len(z), acts.shape[1], 5))
        for i in range(len(z)):
            env = self.envs[int(round(z[i, 4]))]
            m, d = env.model, env.data
            d.qpos[:], d.qvel[:] = z[i, :2], z[i, 2:4]
            for t in range(acts.shape[1]):
                d.ctrl[:] = acts[i, t]
                for _ in range(env.action_repeat):
                    np.clip(d.qvel, -5.0, 5.0, out=d.qvel)  # as gymnasium-robotics' PointEnv.step
                    mujoco.mj_step(m, d)
                out[i, t, :2], out[i, t, 2:4], out[i, t, 4] = d.qpos, d.qvel, z[i, 4]
        return torch.as_tensor(out, dtype=torch.float32, device=z0.device)


class BFSSubgoalPlanner:
    """Low-level planner toward the cell `spacing` BFS steps ahead on the shortest path to the goal.

    `cell_latents[i]`: {(row, col): latent (*S)} of trial i's free cells (renders at the centres);
    `goal_cells[i]`, `walls[i]`: trial i's goal cell and wall grid. Within `spacing` cells of the
    goal the target is the goal latent itself.
    """

    def __init__(self, low: SequencePlanner, walls: Sequence[np.ndarray], goal_cells: Sequence[tuple[int, int]],
                 cell_latents: Sequence[dict], spacing: int = 2, max_steps: int = 500):
        from hwm.maze.layouts import bfs_distances

        self.low, self.spacing, self.max_steps = low, spacing, max_steps
        self.walls, self.goal_cells, self.cell_latents = list(walls), list(goal_cells), list(cell_latents)
        self.to_goal = [bfs_distances(w, tuple(g)) for w, g in zip(self.walls, self.goal_cells)]  # (H, W) each
        self.xy: np.ndarray | None = None

    def reset(self, seeds: Sequence[int]) -> None:
        self.low.reset(seeds)

    def observe(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self.xy = np.asarray(qpos, dtype=np.float64)

    def subgoal_cell(self, i: int, xy: np.ndarray) -> tuple[int, int] | None:
        """The cell `spacing` steps down the distance-to-goal field from xy's cell (None: near the goal)."""
        from hwm.maze.env import world_to_cell_index

        dist, (H, W) = self.to_goal[i], self.walls[i].shape

        def free_neighbours(r: int, c: int) -> list[tuple[int, int]]:
            return [(r + dr, c + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                    if 0 <= r + dr < H and 0 <= c + dc < W and dist[r + dr, c + dc] >= 0]

        r, c = (int(v) for v in world_to_cell_index(xy[None])[0])
        if dist[r, c] < 0:  # inside a wall cell (the disc overlaps it): step to the nearest free neighbour
            r, c = min(free_neighbours(r, c), key=lambda rc: dist[rc])
        if dist[r, c] <= self.spacing:
            return None
        for _ in range(self.spacing):  # one step down the distance field each
            r, c = next(rc for rc in free_neighbours(r, c) if dist[rc] == dist[r, c] - 1)
        return r, c

    def plan(self, z: torch.Tensor, z_goal: torch.Tensor, t: int, rows: torch.Tensor) -> PlanOutput:
        if self.xy is None or len(self.xy) != len(rows):
            raise RuntimeError("BFSSubgoalPlanner needs observe(rows, qpos, qvel) before plan")
        targets = []
        for b, i in enumerate(rows.tolist()):
            cell = self.subgoal_cell(i, self.xy[b])
            targets.append(z_goal[b] if cell is None else self.cell_latents[i][cell].to(z_goal.device))
        subgoal = torch.stack(targets)
        return PlanOutput(self.low.plan(z, subgoal, rows), subgoal, subgoal[:, None])

    def advance(self, steps: int, rows: torch.Tensor) -> None:
        self.low.advance(steps, rows)


def cell_latents(layouts: Sequence[list[str]], encode_fn, render) -> list[dict]:
    """{(row, col): latent} of every free cell centre of each layout, rendered at zero velocity with
    `render` (the hwm.maze.env.RenderSpec of the training frames)."""
    from hwm.maze.layouts import free_cells
    from hwm.maze.env import MazeEnv, cell_to_world

    tables, cache = [], {}
    for rows in layouts:
        key = tuple(rows)
        if key not in cache:
            cells = [tuple(int(v) for v in rc) for rc in free_cells(rows)]
            xy = np.stack([cell_to_world(np.array(rc, dtype=np.float64) + 0.5) for rc in cells])
            with MazeEnv(rows, render=render) as env:
                frames = np.stack([env.render_at(p) for p in xy])
            z = encode_fn(frames, xy, np.zeros_like(xy), None)
            cache[key] = {rc: z[j] for j, rc in enumerate(cells)}
        tables.append(cache[key])
    return tables
