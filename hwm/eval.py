"""Closed-loop goal-reaching evaluation, batched across trials.

Every trial has its own environment; all trials still running are planned together in one
batched tensor computation (the released code loops over environments one at a time):

    z_goal = encode(render_at(goal))                 # once per trial, zero velocity
    loop t = 0, k, 2k, ... while a trial runs and t < planner.max_steps:
        z = encode(observation of each running trial)
        plan = planner.plan(z, z_goal, t, rows)       # timed: planning only
        each running trial executes the first k actions (a chunk)
        success_at="step":  a trial ends at the first env step that passes the success test
        success_at="chunk": only where its chunk ends (DINO-WM's MPC tests there); a pass
                            inside a chunk is kept as the lenient `success_any_step`
        planner.advance(k, rows)                      # warm starts shift

Each trial's randomness comes from its own seed, so a trial gives the same result alone or in
a batch (tests/test_planners.py checks this). Planning time per trial is its share of each
batched replan (replan wall time / trials planned in it); the batch times are kept too.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np
import torch

from hwm.planners.hierarchical import PlanOutput

# encode_fn(obs uint8 (b, H, W, 3) or None, qpos (b, Q), qvel (b, V), rows (b,) trial indices) -> z (b, *S)
EncodeFn = Callable[[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray], torch.Tensor]
# action_fn(planned normalised actions (b, k, A)) -> env actions (b, k, 2) in [-1, 1]
ActionFn = Callable[[torch.Tensor], np.ndarray]
# prober(z (b, *S)) -> world xy (b, 2)
ProberFn = Callable[[torch.Tensor], torch.Tensor]


class Env(Protocol):
    """An env's `step` info has `xy` (the point whose path is recorded: the maze's agent, Push-T's
    block), `vel`, `success`, and `qpos` where the state is more than `xy`; an env may report
    `distance` to the goal (else ‖xy − goal[:2]‖) and `xy_of(qpos)` (else qpos[:2])."""

    def reset_to(self, qpos, qvel=(0.0, 0.0)) -> np.ndarray | None: ...

    def set_goal(self, goal) -> None: ...

    def render_at(self, qpos, qvel=(0.0, 0.0)) -> np.ndarray: ...

    def step(self, action, render: bool = True) -> tuple[np.ndarray | None, dict]: ...


class Planner(Protocol):
    max_steps: int

    def reset(self, seeds: Sequence[int]) -> None: ...

    def plan(self, z: torch.Tensor, z_goal: torch.Tensor, t: int, rows: torch.Tensor) -> PlanOutput: ...

    def advance(self, steps: int, rows: torch.Tensor) -> None: ...


def trial_seeds(seed: int, n: int) -> list[int]:
    """Each trial's planner seed, drawn from the job's: a trial keeps its seed whatever else is planned
    beside it, as long as it keeps its place in the list."""
    return [int(s) for s in np.random.SeedSequence(seed % (2**63)).generate_state(n, dtype=np.uint64) % (2**62)]


@dataclass
class EvalTrial:
    start_qpos: np.ndarray  # (Q,) the env's state (maze: world xy)
    start_qvel: np.ndarray  # (V,)
    goal: np.ndarray  # (Q,) goal state; the goal observation is rendered there at zero velocity
    seed: int  # planner randomness of this trial
    env_key: object = None  # what make_env needs (e.g. the layout rows)


@dataclass
class EvalResult:
    records: list[dict]  # one JSON-able dict per trial
    xy: np.ndarray  # (B, max_steps + 1, 2) executed positions, NaN after the trial ended
    subgoal_xy: np.ndarray  # (B, R, 2) decoded first high-level prediction per replan (NaN: none)
    hl_plan_xy: np.ndarray  # (B, R, H, 2) decoded high-level plan per replan (NaN: none)
    batch_replan_s: list[float] = field(default_factory=list)  # wall time of each batched replan
    batch_sizes: list[int] = field(default_factory=list)  # trials planned in each replan


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class _Running:
    """What a batched evaluation tracks per trial (B trials, paths of up to max_steps + 1 points)."""

    obs: list  # the latest observation per trial (None without rendering)
    qpos: np.ndarray  # (B, Q)
    qvel: np.ndarray  # (B, V)
    xy: np.ndarray  # (B, max_steps + 1, 2) executed positions, NaN after the trial ended
    distance: np.ndarray  # (B,) to the goal, at the last step
    success: np.ndarray  # (B,) bool, by the success_at rule
    steps_to_success: np.ndarray  # (B,) -1: not (yet)
    steps_to_any: np.ndarray  # (B,) the first env step that passed the test, chunk end or not
    steps_done: np.ndarray  # (B,)
    replan_times: list[list[float]]  # this trial's share of each replan


def evaluate(
    trials: Sequence[EvalTrial],
    make_env: Callable[[EvalTrial], Env],
    encode_fn: EncodeFn,
    action_fn: ActionFn,
    planner: Planner,
    k: int = 4,
    prober: ProberFn | None = None,
    render: bool = True,
    device: str | torch.device = "cpu",
    progress: Callable[[float, str], None] | None = None,
    success_at: str = "step",
) -> EvalResult:
    """Run all trials to success or ``planner.max_steps`` env steps, replanning every k steps;
    success is tested at every env step or only where a chunk of k ends (``success_at``)."""
    if success_at not in ("step", "chunk"):
        raise ValueError(f"success_at must be 'step' or 'chunk', got {success_at!r}")
    device = torch.device(device)
    B, max_steps = len(trials), planner.max_steps
    envs = [make_env(tr) for tr in trials]
    goal_qpos = np.stack([np.asarray(tr.goal, dtype=np.float64) for tr in trials])  # (B, Q)
    xy_of = getattr(envs[0], "xy_of", lambda q: np.asarray(q)[..., :2])
    stack = (lambda imgs: np.stack(imgs)) if render else (lambda imgs: None)
    st, goal_obs = _start(trials, envs, goal_qpos, xy_of, max_steps, render)
    z_goal = encode_fn(stack(goal_obs), goal_qpos, np.zeros_like(goal_qpos), np.arange(B))  # (B, *S)

    planner.reset([tr.seed for tr in trials])
    n_replans = -(-max_steps // k)
    subgoal_xy = np.full((B, n_replans, 2), np.nan)
    hl_plan_xy = np.full((B, n_replans, 0, 2), np.nan)
    batch_replan_s, batch_sizes = [], []
    t, r = 0, 0
    while t < max_steps and not st.success.all():
        active = np.flatnonzero(~st.success)
        rows = torch.as_tensor(active, device=device)
        z = encode_fn(stack([st.obs[i] for i in active]), st.qpos[active], st.qvel[active], active)
        if hasattr(planner, "observe"):  # oracle planners (hwm.maze.oracles) read the true state
            planner.observe(active, st.qpos[active], st.qvel[active])
        _sync(device)
        t0 = time.perf_counter()
        out = planner.plan(z, z_goal[rows], t, rows)
        _sync(device)
        dt = time.perf_counter() - t0
        batch_replan_s.append(dt)
        batch_sizes.append(len(active))
        for i in active:
            st.replan_times[i].append(dt / len(active))
        if prober is not None:
            hl_plan_xy = _decode_plans(prober, out, active, r, subgoal_xy, hl_plan_xy)
        n_exec = min(k, max_steps - t)
        _execute(st, envs, active, action_fn(out.actions[:, :n_exec]), render, success_at, goal_qpos, xy_of)
        planner.advance(k, rows)
        t += k
        r += 1
        if progress is not None:
            progress(t / max_steps, f"step {t}/{max_steps}, {int(st.success.sum())}/{B} reached")
    for env in envs:
        close = getattr(env, "close", None)
        if close is not None:
            close()
    return EvalResult(_records(st, trials), st.xy, subgoal_xy, hl_plan_xy, batch_replan_s, batch_sizes)


def _start(trials, envs, goal_qpos, xy_of, max_steps: int, render: bool) -> tuple[_Running, list]:
    """Set each env's goal and start; -> the running state and the goal observations."""
    goal_obs, obs = [], []
    for env, tr in zip(envs, trials):
        env.set_goal(tr.goal)
        goal_obs.append(env.render_at(tr.goal) if render else None)
        obs.append(env.reset_to(tr.start_qpos, tr.start_qvel))
    B = len(trials)
    qpos = np.stack([np.asarray(tr.start_qpos, dtype=np.float64) for tr in trials])  # (B, Q)
    xy = np.full((B, max_steps + 1, 2), np.nan)
    xy[:, 0] = xy_of(qpos)
    st = _Running(obs=obs, qpos=qpos, qvel=np.stack([np.asarray(tr.start_qvel, dtype=np.float64) for tr in trials]),
                  xy=xy, distance=np.linalg.norm(xy[:, 0] - xy_of(goal_qpos), axis=1), success=np.zeros(B, dtype=bool),
                  steps_to_success=np.full(B, -1), steps_to_any=np.full(B, -1), steps_done=np.zeros(B, dtype=int),
                  replan_times=[[] for _ in range(B)])
    return st, goal_obs


def _execute(st: _Running, envs, active, env_actions: np.ndarray, render: bool, success_at: str, goal_qpos, xy_of):
    """Each active trial steps its chunk (env_actions (b, n_exec, 2)); success is tested at every
    step or where the chunk ends (success_at); a trial that succeeds stops there."""
    n_exec = env_actions.shape[1]
    for b, i in enumerate(active):
        for j in range(n_exec):
            o, info = envs[i].step(env_actions[b, j], render=render and j == n_exec - 1)
            st.steps_done[i] += 1
            st.xy[i, st.steps_done[i]] = info["xy"]
            st.qpos[i], st.qvel[i] = info.get("qpos", info["xy"]), info["vel"]
            st.distance[i] = info.get("distance", np.linalg.norm(info["xy"] - xy_of(goal_qpos[i])))
            if info["success"] and st.steps_to_any[i] < 0:
                st.steps_to_any[i] = st.steps_done[i]
            if info["success"] and (success_at == "step" or j == n_exec - 1):
                st.success[i] = True
                st.steps_to_success[i] = st.steps_done[i]
                break
        st.obs[i] = o if render else None


def _decode_plans(prober, out: PlanOutput, active, r: int, subgoal_xy: np.ndarray, hl_plan_xy: np.ndarray) -> np.ndarray:
    """Decoded first high-level prediction and whole high-level plan of this replan (r), in place;
    returns the plan array, grown to the plan's horizon at its first use."""
    if out.subgoal is not None:
        subgoal_xy[active, r] = prober(out.subgoal).detach().cpu().numpy()
    if out.hl_latents is not None:
        H = out.hl_latents.shape[1]
        if hl_plan_xy.shape[2] == 0:
            hl_plan_xy = np.full((*hl_plan_xy.shape[:2], H, 2), np.nan)
        hl = prober(out.hl_latents.flatten(0, 1)).detach().cpu().numpy().reshape(len(active), H, 2)
        hl_plan_xy[active, r, : min(H, hl_plan_xy.shape[2])] = hl[:, : hl_plan_xy.shape[2]]
    return hl_plan_xy


def _records(st: _Running, trials) -> list[dict]:
    return [{"success": bool(st.success[i]),
             "steps_to_success": int(st.steps_to_success[i]) if st.success[i] else None,
             "success_any_step": bool(st.steps_to_any[i] >= 0),
             "steps": int(st.steps_done[i]),
             "final_distance": float(st.distance[i]),
             "planning_time_s": float(sum(st.replan_times[i])),
             "replan_times_s": [float(x) for x in st.replan_times[i]],
             "seed": int(trials[i].seed)} for i in range(len(trials))]
