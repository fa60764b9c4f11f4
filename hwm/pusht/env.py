"""Push-T (the paper's §4.2 setting): a round agent pushes a T-shaped block on a table, seen from
above. The physics is the standard Push-T of Implicit BC / Diffusion Policy / DINO-WM, rebuilt on
pymunk without pygame (``gym-pusht`` pins ``opencv-python<5``, which clashes with this project's
``opencv-python-headless``; drawing here is OpenCV):

- a 512 × 512 table inside four static walls (segments at 5 and 506, radius 2), no gravity,
  ``space.damping = 0``: a dynamic body keeps no velocity from one step to the next, so the block
  moves only while it is pushed (quasi-static pushing);
- the agent: a kinematic circle of radius 15, driven toward a target position by a PD law on its
  velocity (k_p = 100, k_v = 20), 100 Hz physics, 10 Hz control (10 substeps per action);
- the block: a T of two boxes, a 120 × 30 bar and a 30 × 90 stem (scale 30), mass 1, its centre
  of gravity halfway between the two boxes' (the reference code's formula; its `body.friction = 1`
  sets nothing in pymunk, so contacts are frictionless there and here);
- actions are relative (DINO-WM: ``relative=True, action_scale=100``): target = agent position +
  100 · action, neither the action nor the target clipped, as in the reference: the agent is a
  kinematic body, so a target past a wall takes it through the wall (the block, a dynamic body,
  stays inside). An earlier clip to the table made replayed reference episodes diverge near walls
  (9 of 20); tests/test_pusht.py replays such actions against the reference's PD law.

State (``qpos``): agent x, y, block x, y, block angle (mod 2π); ``qvel``: the agent's velocity.
Success (DINO-WM, ``env/pusht/pusht_wrapper.py``, ``eval_state``): the agent and block positions
within 20 units of the goal's (one Euclidean norm over the 4 numbers) and the block angle within
π/9 of the goal's.
"""
from __future__ import annotations

import math

import numpy as np

from hwm.envbase import EnvBase

WINDOW = 512  # table size in simulation units (= pixels of the reference renderer)
SIM_HZ, CONTROL_HZ = 100, 10
K_P, K_V = 100.0, 20.0
ACTION_SCALE = 100.0
AGENT_RADIUS = 15.0
T_SCALE, T_LENGTH = 30.0, 4
SUCCESS_POS, SUCCESS_ANGLE = 20.0, math.pi / 9
WALLS = (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506)))  # radius 2
GOAL_REGION = (256.0, 256.0, math.pi / 4)  # the green target the reference env draws (x, y, angle)

# One episode of the dataset (stages/pusht/datagen.py; storage/mcap_codec.py stores it): obs
# (T+1, S, S, 3) uint8, qpos (T+1, 5) agent xy, block xy, angle; qvel (T+1, 2); action (T, 2).
EPISODE_FORMAT = "hwm-pusht-episodes/1"
EPISODE_FIELDS = {"frame": {"qpos": 5, "qvel": 2}, "step": {"action": 2}, "step_ns": 100_000_000}

# RGB colours of the reference renderer (pygame colour names; fills drawn 1.2x lighter, clipped)
_BLOCK, _AGENT, _WALL, _GOAL = (119, 136, 153), (65, 105, 225), (211, 211, 211), (144, 238, 144)


def _lighter(c: tuple[int, int, int]) -> tuple[int, int, int]:
    return tuple(min(255, int(1.2 * v)) for v in c)


def t_shapes() -> list[list[tuple[float, float]]]:
    """The T's two boxes in the block's frame: the bar, then the stem."""
    s, n = T_SCALE, T_LENGTH
    bar = [(-n * s / 2, s), (n * s / 2, s), (n * s / 2, 0), (-n * s / 2, 0)]
    stem = [(-s / 2, s), (-s / 2, n * s), (s / 2, n * s), (s / 2, s)]
    return [bar, stem]


def angle_difference(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    d = np.abs(np.asarray(a) - np.asarray(b)) % (2 * np.pi)
    return np.minimum(d, 2 * np.pi - d)


def xy_of(qpos) -> np.ndarray:
    """The point whose path evaluation records: the block's centre."""
    return np.asarray(qpos)[..., 2:4]


def goal_distance(goal_qpos, qpos) -> float:
    """The position term of the success test: one norm over agent and block positions."""
    return float(np.linalg.norm(np.asarray(goal_qpos, float)[:4] - np.asarray(qpos, float)[:4]))


def is_success(goal_qpos, qpos) -> bool:
    """DINO-WM's test: agent and block positions within 20 (jointly), block angle within π/9."""
    goal_qpos, qpos = np.asarray(goal_qpos, float), np.asarray(qpos, float)
    pos = np.linalg.norm(goal_qpos[:4] - qpos[:4])
    return bool(pos < SUCCESS_POS and angle_difference(goal_qpos[4], qpos[4]) < SUCCESS_ANGLE)


class PushTEnv(EnvBase):
    """Push-T with the project's env interface: `reset_to`, `set_goal`, `step`, `render`, `render_at`.
    `step` returns (obs or None, info); info has `qpos`, `vel`, `xy` (the block's), `distance`
    (`goal_distance`), `success`."""

    xy_of = staticmethod(xy_of)

    def __init__(self, resolution: int = 96, render: bool = True, draw_goal_region: bool = False):
        import pymunk

        self.resolution = resolution
        self.draw_goal_region = draw_goal_region  # the reference's green T (constant; off for goal images)
        self.space = space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0
        for a, b in WALLS:
            space.add(pymunk.Segment(space.static_body, a, b, 2))
        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.agent.position = (256, 400)
        space.add(self.agent, pymunk.Circle(self.agent, AGENT_RADIUS))
        self.block = self._new_block()
        self.goal = np.array([*GOAL_REGION[:2], *GOAL_REGION[:2], GOAL_REGION[2]], dtype=np.float64)
        self._render = render

    def _new_block(self):
        import pymunk

        bar, stem = t_shapes()
        block = pymunk.Body(1.0, 2 * pymunk.moment_for_poly(1.0, bar))  # the reference's inertia
        shapes = [pymunk.Poly(block, v) for v in (bar, stem)]
        block.center_of_gravity = tuple((shapes[0].center_of_gravity + shapes[1].center_of_gravity) / 2)
        self.space.add(block, *shapes)
        return block

    # -- state --

    @property
    def qpos(self) -> np.ndarray:
        return np.array([*self.agent.position, *self.block.position, self.block.angle % (2 * np.pi)])

    @property
    def qvel(self) -> np.ndarray:
        return np.array(self.agent.velocity)

    def reset_to(self, qpos, qvel=(0.0, 0.0)) -> np.ndarray | None:
        """Set agent position and velocity, block position and angle; returns the observation."""
        q = [float(v) for v in qpos]
        self.agent.position, self.agent.velocity = (q[0], q[1]), tuple(float(v) for v in qvel)
        # a new block body: pymunk keeps a contact's position-correction velocity (v_bias) in the body
        # until its next step, out of reach of its API, so a block reset after a push moved 0.02-0.05
        # units on its own (measured) and a planner's rollouts depended on the sample before them
        self.space.remove(self.block, *self.block.shapes)
        self.block = self._new_block()
        self.block.angle = q[4]  # the angle first: it turns the block about its centre of gravity
        self.block.position = (q[2], q[3])
        self.space.reindex_shapes_for_body(self.block)
        return self.render() if self._render else None

    def set_goal(self, goal_qpos) -> None:
        self.goal = np.asarray(goal_qpos, dtype=np.float64).copy()

    def advance(self, actions) -> None:
        """The physics alone (no state read-out, no success test): per action, the agent tracks
        position + 100·action (unclipped, as the reference) for 10 substeps. actions: (k, 2) floats.
        The simulator rows spend their time here: the substeps call chipmunk through pymunk's cffi
        handles, whose Python wrappers cost more than the physics (1.5× faster, the same numbers:
        tests/test_pusht.py); pymunk's own `Space.step` runs where it has a check pending (a new block)."""
        from pymunk._chipmunk import lib

        agent, space, dt = self.agent, self.space, 1.0 / SIM_HZ
        body, cspace, set_velocity, get_position = agent._body, space._space, lib.cpBodySetVelocity, lib.cpBodyGetPosition
        (x, y), (vx, vy) = agent.position, agent.velocity
        for ax, ay in actions:  # plain floats: numpy per substep cost more than the physics
            tx, ty = x + ACTION_SCALE * float(ax), y + ACTION_SCALE * float(ay)
            for _ in range(SIM_HZ // CONTROL_HZ):
                vx += (K_P * (tx - x) - K_V * vx) * dt
                vy += (K_P * (ty - y) - K_V * vy) * dt
                set_velocity(body, (vx, vy))
                if space._bodies_to_check:  # after reset_to: pymunk's mass check of the new block, once
                    space.step(dt)
                else:
                    lib.cpSpaceStep(cspace, dt)
                p = get_position(body)
                x, y = p.x, p.y

    def step(self, action, render: bool = True) -> tuple[np.ndarray | None, dict]:
        """One control step: the agent tracks position + 100·action for 10 physics substeps."""
        self.advance([action])
        qpos = self.qpos
        info = {"qpos": qpos, "vel": self.qvel, "xy": qpos[2:4], "distance": goal_distance(self.goal, qpos),
                "success": is_success(self.goal, qpos)}
        obs = self.render() if (render and self._render) else None
        return obs, info

    # -- rendering --

    def render(self) -> np.ndarray:
        """Top-down RGB (S, S, 3) uint8, drawn at 512 px as the reference does, then resized."""
        import cv2

        img = np.full((WINDOW, WINDOW, 3), 255, np.uint8)
        if self.draw_goal_region:
            for poly in _world_polys(*GOAL_REGION):
                cv2.fillPoly(img, [np.round(poly).astype(np.int32)], _GOAL)
        for a, b in WALLS:
            cv2.line(img, a, b, _WALL, 4)
        centre = tuple(int(round(v)) for v in self.agent.position)
        cv2.circle(img, centre, int(AGENT_RADIUS), _AGENT, -1)
        cv2.circle(img, centre, int(AGENT_RADIUS) - 4, _lighter(_AGENT), -1)
        for poly in t_shapes():
            pts = np.round([tuple(self.block.local_to_world(v)) for v in poly]).astype(np.int32)
            cv2.fillPoly(img, [pts], _lighter(_BLOCK))
            cv2.polylines(img, [pts], True, _BLOCK, 4)
        if self.resolution != WINDOW:
            img = cv2.resize(img, (self.resolution, self.resolution), interpolation=cv2.INTER_AREA)
        return img


def _world_polys(x: float, y: float, angle: float) -> list[np.ndarray]:
    """The T's boxes in table coordinates for a pose (x, y, angle) of the T's own frame."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return [np.asarray(v) @ rot.T + (x, y) for v in t_shapes()]
