"""Diverse Maze environment: gymnasium-robotics PointMaze on a custom layout, rendered top-down.

Physics is gymnasium-robotics' PointMaze unchanged (dt 0.01, Euler, damping 1, gear 100, ctrl
±1, sphere radius 0.1, velocity clipped to ±5 before each physics step). One environment step
repeats the 2-D action for `action_repeat` = 4 physics steps.

Coordinates (ARCHITECTURE.md): world x = col − W/2, y = H/2 − row for a continuous (row, col)
in cell units (cell (i, j) spans [i, i+1) × [j, j+1)); the maze is centred on the origin with
`maze_size_scaling = 1`. Velocity converts the same way without the offset.

Rendering: an orthographic free camera looking straight down covers exactly the maze, so pixel
(r, c) of an (S, S) image has its centre at cell coordinates ((r + 0.5)·H/S, (c + 0.5)·W/S).
The goal marker (site "target") is made fully transparent. The agent is drawn by the visual site
"particle_site" (radius `agent_radius`, 0.2 in gymnasium-robotics); the collision sphere keeps
radius 0.1, so a bigger drawn agent changes the picture only, never the dynamics. Anti-aliasing
is MuJoCo's default (4× MSAA, `render_samples`), which shades the agent's sub-pixel position
into its edge pixels. Pixels are reproducible on one GL implementation (EGL/llvmpipe here);
another driver may differ in the last bits, states and actions never do.

`MUJOCO_GL` is read by the first `import mujoco` in the process: import this module first or
export MUJOCO_GL=egl (osmesa also works where Debian's libosmesa6 is installed).
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields

# Headless rendering: EGL unless the user chose a backend (read by mujoco at import time).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from hwm.envbase import EnvBase
from hwm.maze.layouts import to_maze_map, to_walls

ACTION_REPEAT = 4
SUCCESS_RADIUS = 0.5
PHYSICS_RADIUS = 0.1  # gymnasium-robotics' collision sphere (not changed here)
DEFAULT_AGENT_RADIUS = 0.2  # gymnasium-robotics' drawn site radius


@dataclass(frozen=True)
class RenderSpec:
    """Everything that changes a frame's pixels. datagen declares it, its artifacts and stats.json
    record it, and wherever frames of two sources meet (training data, probe data, the goals and
    starts evaluation renders) they must agree: a mismatch is an error, never a silent default."""

    resolution: int = 98  # image side in pixels (paper: 98)
    agent_radius: float = DEFAULT_AGENT_RADIUS  # drawn agent disc radius in cells
    render_samples: int = 4  # MSAA samples per pixel (MuJoCo default 4; 0 renders ~1.8x faster on CPU)

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "RenderSpec":
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in (d or {})]
        if missing:
            raise ValueError(f"{where} records no render spec {missing}: it was made by older code; regenerate it")
        return cls(**{n: type(getattr(cls(), n))(d[n]) for n in names})

    def require_same(self, other: "RenderSpec", mine: str, theirs: str) -> None:
        if self != other:
            raise ValueError(f"{mine} was rendered with {self} but {theirs} with {other}; give both the same "
                             "resolution, agent_radius and render_samples in pipeline.yaml")


# One episode of the dataset, as stages/maze/datagen.py writes it (npz and MCAP, storage/mcap_codec.py):
# obs (T+1, S, S, 3) uint8, qpos and qvel (T+1, 2) world units, action (T, 2), the layout's index.
EPISODE_FORMAT = "hwm-maze-episodes/1"
EPISODE_FIELDS = {"frame": {"qpos": 2, "qvel": 2}, "step": {"action": 2}, "episode": ("layout",)}


# ---- conversions (numpy, any leading shape) ------------------------------------------------


def cell_to_world(rowcol: np.ndarray, shape: tuple[int, int] = (10, 10)) -> np.ndarray:
    """Continuous (row, col) cell units -> world (x, y)."""
    rc = np.asarray(rowcol, dtype=np.float64)
    h, w = shape
    return np.stack([rc[..., 1] - w / 2, h / 2 - rc[..., 0]], axis=-1)


def world_to_cell(xy: np.ndarray, shape: tuple[int, int] = (10, 10)) -> np.ndarray:
    """World (x, y) -> continuous (row, col) cell units."""
    p = np.asarray(xy, dtype=np.float64)
    h, w = shape
    return np.stack([h / 2 - p[..., 1], p[..., 0] + w / 2], axis=-1)


def world_to_cell_index(xy: np.ndarray, shape: tuple[int, int] = (10, 10)) -> np.ndarray:
    """World (x, y) -> integer cell (row, col) containing it."""
    return np.floor(world_to_cell(xy, shape)).astype(np.int64)


def vel_cell_to_world(drowcol: np.ndarray) -> np.ndarray:
    d = np.asarray(drowcol, dtype=np.float64)
    return np.stack([d[..., 1], -d[..., 0]], axis=-1)


def world_to_pixel(xy: np.ndarray, resolution: int, shape: tuple[int, int] = (10, 10)) -> np.ndarray:
    """World (x, y) -> continuous pixel (row, col) in a render; pixel k spans [k, k+1)."""
    rc = world_to_cell(xy, shape)
    h, w = shape
    return np.stack([rc[..., 0] * resolution / h, rc[..., 1] * resolution / w], axis=-1)


# ---- environment ---------------------------------------------------------------------------


class MazeEnv(EnvBase):
    """PointMaze on one layout. `step` returns (obs or None, info); info has `xy`, `vel`, `success`."""

    def __init__(
        self,
        rows: list[str],
        render: RenderSpec | None = RenderSpec(),  # None: physics only, no renderer
        action_repeat: int = ACTION_REPEAT,
    ):
        import mujoco
        from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv

        self.rows = list(rows)
        self.walls = to_walls(self.rows)  # (H, W) bool
        self.shape = self.walls.shape
        self.render_spec = render
        self.resolution = render.resolution if render is not None else 0
        self.action_repeat = action_repeat

        maze = PointMazeEnv(maze_map=to_maze_map(self.rows), continuing_task=True)
        # gymnasium-robotics writes the maze XML to a uniquely named file in /tmp and never
        # removes it; the model is compiled already, so drop the file.
        try:
            os.remove(maze.tmp_xml_file_path)
        except OSError:
            pass
        self._point = maze.point_env  # gymnasium-robotics PointEnv: clips action and velocity
        self.model, self.data = self._point.model, self._point.data
        self._target_site = self.model.site("target").id
        self._agent_site = self.model.site("particle_site").id
        self.model.site_rgba[self._target_site, 3] = 0.0  # goal marker never drawn
        assert abs(self.model.geom("particle_geom").size[0] - PHYSICS_RADIUS) < 1e-9

        self.goal = np.zeros(2)  # world xy
        self._renderer = None
        if render is not None:
            self.model.site_size[self._agent_site, 0] = render.agent_radius
            h, w = self.shape
            assert h == w, "the square orthographic render assumes a square maze"
            self.model.vis.global_.orthographic = 1
            self.model.vis.global_.fovy = float(h)  # orthographic: vertical extent in world units
            # An offscreen buffer of exactly the image size: with the default 640x480 buffer the
            # multisample resolve in mjr_readPixels cost ~30% of a 64 px frame on a CPU renderer.
            self.model.vis.global_.offwidth = self.model.vis.global_.offheight = render.resolution
            self.model.vis.quality.offsamples = render.render_samples  # 0 = no MSAA (no sub-pixel shading)
            self._renderer = mujoco.Renderer(self.model, render.resolution, render.resolution)
            self._camera = mujoco.MjvCamera()
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            self._camera.lookat[:] = (0.0, 0.0, 0.0)
            self._camera.distance = 10.0
            self._camera.elevation = -90.0  # straight down
            self._camera.azimuth = 90.0  # image up = +y (row 0 at the top)
            self._scene_option = mujoco.MjvOption()

    # -- state --

    def reset_to(self, qpos, qvel=(0.0, 0.0)) -> np.ndarray | None:
        """Set the exact world position and velocity; returns the observation (if rendering)."""
        self._point.set_state(np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64))
        return self.render() if self._renderer is not None else None

    def set_goal(self, goal_xy) -> None:
        self.goal = np.asarray(goal_xy, dtype=np.float64).copy()
        self.model.site_pos[self._target_site, :2] = self.goal  # moved, but transparent

    @property
    def qpos(self) -> np.ndarray:
        return self.data.qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        return self.data.qvel.copy()

    def step(self, action, render: bool = True) -> tuple[np.ndarray | None, dict]:
        a = np.asarray(action, dtype=np.float64)
        for _ in range(self.action_repeat):
            self._point.step(a)
        xy = self.data.qpos.copy()
        info = {"xy": xy, "vel": self.data.qvel.copy(), "success": bool(np.linalg.norm(xy - self.goal) < SUCCESS_RADIUS)}
        obs = self.render() if (render and self._renderer is not None) else None
        return obs, info

    # -- rendering --

    def render(self) -> np.ndarray:
        """Top-down RGB (S, S, 3) uint8 of the current state."""
        self._renderer.update_scene(self.data, self._camera, self._scene_option)
        return self._renderer.render()

    def render_at(self, qpos, qvel=(0.0, 0.0)) -> np.ndarray:
        """Render a given state (e.g. the goal observation) and restore the current one."""
        qpos0, qvel0 = self.qpos, self.qvel
        self._point.set_state(np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64))
        img = self.render()
        self._point.set_state(qpos0, qvel0)
        return img

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._point.close()


# ---- random-action episodes (the Diverse Maze dataset) -------------------------------------


def sample_start(rng: np.random.Generator, rows: list[str], max_speed: float = 5.0, noise: float = 0.1):
    """Random free cell centre ± `noise` per axis; velocity magnitude U[0, max_speed], uniform angle."""
    cells = np.argwhere(~to_walls(rows))
    i, j = cells[rng.integers(len(cells))]
    rc = np.array([i + 0.5, j + 0.5]) + rng.uniform(-noise, noise, size=2)
    qpos = cell_to_world(rc, to_walls(rows).shape)
    speed, angle = rng.uniform(0.0, max_speed), rng.uniform(0.0, 2 * np.pi)
    qvel = speed * np.array([np.cos(angle), np.sin(angle)])
    return qpos, qvel


def sample_action(rng: np.random.Generator) -> np.ndarray:
    """Magnitude U[0, 1] times a unit vector of uniform angle."""
    mag, angle = rng.uniform(0.0, 1.0), rng.uniform(0.0, 2 * np.pi)
    return mag * np.array([np.cos(angle), np.sin(angle)])


def random_episode(env: MazeEnv, rng: np.random.Generator, steps: int = 100) -> dict[str, np.ndarray]:
    """One episode: obs (T+1, S, S, 3) uint8, qpos/qvel (T+1, 2), action (T, 2) float32."""
    qpos0, qvel0 = sample_start(rng, env.rows)
    s = env.resolution
    obs = np.empty((steps + 1, s, s, 3), dtype=np.uint8)
    qpos = np.empty((steps + 1, 2), dtype=np.float32)
    qvel = np.empty((steps + 1, 2), dtype=np.float32)
    action = np.empty((steps, 2), dtype=np.float32)
    obs[0] = env.reset_to(qpos0, qvel0)
    qpos[0], qvel[0] = env.qpos, env.qvel
    for t in range(steps):
        a = sample_action(rng).astype(np.float32)
        action[t] = a
        obs[t + 1], info = env.step(a)
        qpos[t + 1], qvel[t + 1] = info["xy"], info["vel"]
    return {"obs": obs, "qpos": qpos, "qvel": qvel, "action": action}
