"""The Franka evaluation tasks (the paper's §4.1 and its appendix "Robot Task Definitions"): 10
pick-and-place start–goal configurations and 7 drawer tasks, and the trials drawn from them.

Pick-and-place: the cube starts at `cube_xy` and must rest within `place_radius` of the pad at
`goal_xy`. Each pair is chosen so the cube is off the end effector's way from home to the goal:
a planner that only lowers the distance to the goal state (end effector + cube) moves the gripper
straight toward the goal and leaves the cube behind (non-greedy). Drawer: open past 12 cm /
close under 2 cm (the env's thresholds) from several openings; three start with the gripper
closed on the handle (a straight pull or push reaches the goal: greedy), four from the home pose
(the gripper must first go down to the handle, away from where the goal state has it: non-greedy).

A trial is a task with injected start noise (cube ±3 mm, arm joints N(0, 0.01 rad)) and, as its
goal, the full state the scripted expert reaches from that start, so the goal observation can be
rendered (`FrankaEnv.render_at`), and as manual subgoals the states where the expert's subgoal
phases began (`via_qpos`: at the cube, grasped, carried above the goal, lowered; at the handle,
gripped; none for a start already on the handle). Trial seeds of the validation split are even,
of the test split odd: the two never share a start.

The file format `hwm-franka-trials/1` (`save_trials` / `load_trials`):

    {"format": "hwm-franka-trials/1", "meta": {"split": "test", ...},
     "trials": [{"id": 0, "task": "pick_place_0", "split": "test", "seed": 7, "start_qpos": [18],
                 "start_qvel": [16], "goal_qpos": [18], "goal_qvel": [16], "expert_steps": 41,
                 "expert_success": true, "via_qpos": [[18], ...], "via_qvel": [[16], ...]}]}
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hwm.franka import expert
from hwm.franka.env import HOME_Q, EnvParams, FrankaEnv, default_qpos, is_success

SPLITS = ("validation", "test")
OUT_OF_THE_WAY = (0.45, -0.3)  # the cube's place in the drawer tasks: clear of the handle's path
SETTLE_STEPS = 2  # zero actions after the expert's last phase: the released cube comes to rest


@dataclass(frozen=True)
class Task:
    name: str
    kind: str  # the env's task: pick_place, drawer_open, drawer_close
    cube_xy: tuple[float, float] = OUT_OF_THE_WAY
    goal_xy: tuple[float, float] = OUT_OF_THE_WAY  # pick-and-place: the pad's centre
    drawer_start: float = 0.0  # opening (m)
    drawer_goal: float = 0.0  # where the expert slides it
    at_handle: bool = False  # drawer: the start has the gripper closed on the handle

    @property
    def params(self) -> EnvParams:
        return EnvParams(task=self.kind)

    def nominal_goal(self) -> np.ndarray:
        """The task's goal state as designed (cube on the pad, drawer at `drawer_goal`)."""
        return default_qpos(self.params, cube_xy=self.goal_xy if self.kind == "pick_place" else self.cube_xy,
                            drawer=self.drawer_goal)

    def success(self, goal_qpos, qpos, qvel) -> bool:
        """The env's success test for this task's kind."""
        return is_success(self.params, goal_qpos, qpos, qvel)


PICK_PLACE = tuple(Task(f"pick_place_{i}", "pick_place", c, g) for i, (c, g) in enumerate((
    ((0.5, 0.15), (0.5, -0.15)),  # the default layout
    ((0.6, 0.2), (0.35, -0.2)),
    ((0.35, -0.25), (0.6, 0.1)),
    ((0.45, -0.2), (0.45, 0.15)),
    ((0.6, -0.05), (0.35, 0.12)),
    ((0.35, 0.15), (0.6, -0.2)),
    ((0.55, -0.25), (0.4, 0.05)),
    ((0.4, 0.0), (0.6, 0.0)),  # the cube under home: the way down and back up is the detour
    ((0.3, -0.1), (0.55, 0.2)),
    ((0.62, 0.1), (0.4, -0.28)),
)))
DRAWER = (
    Task("drawer_0", "drawer_open", drawer_start=0.0, drawer_goal=0.16, at_handle=True),
    Task("drawer_1", "drawer_close", drawer_start=0.16, drawer_goal=0.0, at_handle=True),
    Task("drawer_2", "drawer_open", drawer_start=0.04, drawer_goal=0.18, at_handle=True),
    Task("drawer_3", "drawer_open", drawer_start=0.0, drawer_goal=0.16),
    Task("drawer_4", "drawer_close", drawer_start=0.18, drawer_goal=0.0),
    Task("drawer_5", "drawer_open", drawer_start=0.06, drawer_goal=0.17),
    Task("drawer_6", "drawer_close", drawer_start=0.1, drawer_goal=0.0),
)
TASKS = {t.name: t for t in PICK_PLACE + DRAWER}


@dataclass(frozen=True)
class FrankaTrial:
    task: str
    split: str
    seed: int
    start_qpos: tuple[float, ...]  # (18,)
    start_qvel: tuple[float, ...]  # (16,)
    goal_qpos: tuple[float, ...]  # the expert's end state
    goal_qvel: tuple[float, ...]
    expert_steps: int  # the expert's steps to the goal (settling included)
    expert_success: bool  # its end state passes the test against the task's nominal goal
    id: int = 0
    via_qpos: tuple[tuple[float, ...], ...] = ()  # manual subgoals: the expert's states where its subgoal phases began
    via_qvel: tuple[tuple[float, ...], ...] = ()

    @property
    def kind(self) -> str:
        return TASKS[self.task].kind


def noisy_start(env: FrankaEnv, task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The task's start with noise (cube ±3 mm uniform, arm joints N(0, 0.01 rad)) as (qpos, qvel);
    an `at_handle` start runs the expert's approach to the handle from the noisy home pose."""
    q = default_qpos(env.p, cube_xy=np.asarray(task.cube_xy) + rng.uniform(-0.003, 0.003, 2), drawer=task.drawer_start)
    q[:7] = HOME_Q + rng.normal(0.0, 0.01, 7)
    env.reset_to(q)
    if task.at_handle:
        expert.rollout(env, expert.WaypointExpert(expert.handle_approach(env)), 60)
    return env.qpos, env.qvel


def expert_for(env: FrankaEnv, task: Task) -> expert.WaypointExpert:
    """The scripted expert from the env's current state (a start of `task`)."""
    if task.kind == "pick_place":
        return expert.pick_place(env.qpos, task.goal_xy)
    if task.at_handle:  # hold on: the goal has the gripper on the handle, so the motion is one straight slide
        return expert.WaypointExpert(expert.handle_slide(env, task.drawer_goal, release=False))
    return expert.drawer(env, task.drawer_goal)


def make_trial(env: FrankaEnv, task: Task, seed: int, split: str, max_steps: int = 80, id: int = 0) -> FrankaTrial:
    """One trial: the noisy start from `seed`, and the expert's end state from it as the goal."""
    start_qpos, start_qvel = noisy_start(env, task, np.random.default_rng(seed))
    out = expert.rollout(env, expert_for(env, task), max_steps)
    for _ in range(SETTLE_STEPS):
        env.step(np.zeros(4), render=False)
    goal_qpos, goal_qvel = env.qpos, env.qvel
    ok = task.success(task.nominal_goal(), goal_qpos, goal_qvel)
    floats = lambda v: tuple(map(float, v))  # noqa: E731
    return FrankaTrial(task.name, split, int(seed), floats(start_qpos), floats(start_qvel), floats(goal_qpos),
                       floats(goal_qvel), len(out["action"]) + SETTLE_STEPS, bool(ok), id,
                       via_qpos=tuple(floats(q) for q, _ in out["subgoals"]),
                       via_qvel=tuple(floats(v) for _, v in out["subgoals"]))


def split_seed(rng: np.random.Generator, split: str) -> int:
    """A seed of the split's own half of the integers: validation even, test odd."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    return int(rng.integers(0, 2**30)) * 2 + SPLITS.index(split)


def trials(task: Task | str, n: int, rng: np.random.Generator, split: str = "validation",
           env: FrankaEnv | None = None, max_steps: int = 80, first_id: int = 0) -> list[FrankaTrial]:
    """`n` trials of one task configuration, seeds from `rng` in the split's half (distinct), ids
    from `first_id`; the expert makes each goal in at most `max_steps` steps."""
    task = TASKS[task] if isinstance(task, str) else task
    seeds: list[int] = []
    while len(seeds) < n:
        s = split_seed(rng, split)
        if s not in seeds:
            seeds.append(s)
    own = env is None
    env = FrankaEnv(task.params, render=False) if own else env
    try:
        return [make_trial(env, task, s, split, max_steps, id=first_id + i) for i, s in enumerate(seeds)]
    finally:
        if own:
            env.close()


FORMAT = "hwm-franka-trials/1"


class FrankaTrialsError(ValueError):
    """A trials file that cannot be used; the message is one line naming the problem."""


def save_trials(path: Path, trials: list[FrankaTrial], meta: dict) -> None:
    rows = [{**asdict(t), "via_qpos": [list(q) for q in t.via_qpos], "via_qvel": [list(v) for v in t.via_qvel]}
            for t in trials]
    Path(path).write_text(json.dumps({"format": FORMAT, "meta": meta, "trials": rows}))


def load_trials(path: Path) -> tuple[list[FrankaTrial], dict]:
    """-> (trials, meta); a file of another format, an unknown task or a state of the wrong size
    is a one-line FrankaTrialsError."""
    from hwm.franka.env import NQ, NV

    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise FrankaTrialsError(f"{path}: not a readable JSON trials file ({e}); rebuild it with the franka_trials stage") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise FrankaTrialsError(f"{path}: format is {doc.get('format') if isinstance(doc, dict) else None!r}, "
                                f"expected {FORMAT!r}; rebuild it with the franka_trials stage")
    out = []
    for i, t in enumerate(doc.get("trials", [])):
        if t.get("task") not in TASKS:
            raise FrankaTrialsError(f"{path}: trial {i} names task {t.get('task')!r}; known: {sorted(TASKS)}")
        sizes = {"start_qpos": NQ, "goal_qpos": NQ, "start_qvel": NV, "goal_qvel": NV}
        for key, n in sizes.items():
            if len(t.get(key) or ()) != n or not np.isfinite(t[key]).all():
                raise FrankaTrialsError(f"{path}: trial {i} {key} must be {n} finite numbers")
        if any(len(q) != NQ for q in t.get("via_qpos", [])) or any(len(v) != NV for v in t.get("via_qvel", [])):
            raise FrankaTrialsError(f"{path}: trial {i} via states must be {NQ} / {NV} numbers each")
        out.append(FrankaTrial(**{**t, **{k: tuple(map(float, t[k])) for k in sizes},
                                  "via_qpos": tuple(tuple(map(float, q)) for q in t.get("via_qpos", [])),
                                  "via_qvel": tuple(tuple(map(float, v)) for v in t.get("via_qvel", []))}))
    return out, doc.get("meta", {})
