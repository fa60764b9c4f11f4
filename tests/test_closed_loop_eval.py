"""Closed-loop evaluation with the planners (hwm.eval): batched equals single trials, subgoals recorded, planners through briefly trained models reach goals, the sweep stage's results, MPPI's nominal, the high level's replan period, scheduled subgoals."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hwm.planners.costs import FinalL1Cost, StepMSECost
from hwm.planners.hierarchical import FlatPlanner, HierarchicalConfig, HierarchicalPlanner
from hwm.planners.mppi import MPPI, MPPIConfig

from tests.test_planners import LinearPointMass

OPEN_LAYOUT = ["##########"] + ["#OOOOOOOO#"] * 8 + ["##########"]


@pytest.fixture(scope="module")
def fitted_point_mass():
    """Fit the linear point mass to the real PointMaze env by least squares (open maze centre)."""
    from hwm.maze.env import MazeEnv

    rng = np.random.default_rng(0)
    X, Y = [], []
    with MazeEnv(OPEN_LAYOUT, render=None) as env:
        for _ in range(40):
            env.reset_to(rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2))
            p, v = env.qpos, env.qvel
            a = rng.uniform(-1, 1, 2)
            _, info = env.step(a)
            X += [[v[d], a[d]] for d in range(2)]
            Y += [[info["xy"][d] - p[d], info["vel"][d]] for d in range(2)]
    coef, *_ = np.linalg.lstsq(np.array(X), np.array(Y), rcond=None)  # columns: dp, v'
    (gamma, alpha), (delta, beta) = coef
    model = LinearPointMass(alpha, beta, gamma, delta)
    assert 0.9 < beta < 1.0 and 0.98 < alpha <= 1.0  # notes: a unit action gives dv ~ 0.95
    return model


def _eval_trials(n):
    from hwm.maze.env import cell_to_world
    from hwm.eval import EvalTrial

    starts = [(2.5, 2.5), (7.5, 2.5), (4.5, 6.5), (7.5, 7.5)]
    goals = [(2.5, 5.5), (4.5, 2.5), (1.5, 6.5), (5.5, 6.5)]  # 3, 3, 3, 3 cells away
    return [EvalTrial(cell_to_world(np.array(s)), np.zeros(2), cell_to_world(np.array(g)), seed=100 + i,
                      env_key=OPEN_LAYOUT) for i, (s, g) in enumerate(zip(starts[:n], goals[:n]))]


def _state_eval(model, trials, planner):
    from hwm.maze.env import MazeEnv
    from hwm.eval import evaluate

    def encode(obs, qpos, qvel, rows=None):
        return torch.as_tensor(np.concatenate([qpos, qvel], axis=1), dtype=torch.float32)

    return evaluate(trials, lambda tr: MazeEnv(tr.env_key, render=None), encode,
                    lambda a: a.clamp(-1, 1).numpy(), planner, k=4, render=None)


def _flat(model, max_steps=120):
    cfg = MPPIConfig(samples=64, horizon=40, noise_var=5.0, lam=0.0025, max_norm=1.0)
    return FlatPlanner(MPPI(model.rollout, StepMSECost(obs_channels=2), cfg), max_steps=max_steps)


def test_batched_eval_equals_single_trial_runs(fitted_point_mass):
    model = fitted_point_mass
    trials = _eval_trials(4)
    batched = _state_eval(model, trials, _flat(model))
    singles = [_state_eval(model, [tr], _flat(model)) for tr in trials]
    assert sum(r["success"] for r in batched.records) >= 3  # the fitted model plans well in open space
    for i, single in enumerate(singles):
        b, s = batched.records[i], single.records[0]
        assert (b["success"], b["steps_to_success"], b["steps"]) == (s["success"], s["steps_to_success"], s["steps"])
        assert b["final_distance"] == pytest.approx(s["final_distance"], abs=1e-5)
        n = b["steps"] + 1
        np.testing.assert_allclose(batched.xy[i, :n], single.xy[0, :n], atol=1e-5)
        assert np.isnan(batched.xy[i, n:]).all()
    assert batched.batch_sizes[0] == 4 and len(batched.batch_replan_s) == len(batched.batch_sizes)
    for b, single in zip(batched.records, singles):
        assert len(b["replan_times_s"]) == len(single.records[0]["replan_times_s"]) == -(-b["steps"] // 4)
        assert b["planning_time_s"] == pytest.approx(sum(b["replan_times_s"])) and b["planning_time_s"] > 0


def test_hierarchical_eval_records_subgoals(fitted_point_mass):
    """Hierarchical planning with an analytic high level (a macro-action = 10 steps of one action)."""
    model = fitted_point_mass
    stride = 10

    def hl_rollout(z0, macro_actions):  # macro-action (M, H, 2): one primitive action held for a stride
        M, H, _ = macro_actions.shape
        held = macro_actions.repeat_interleave(stride, dim=1)  # (M, H * stride, 2)
        return model.rollout(z0, held)[:, stride - 1 :: stride]  # (M, H, 4)

    high = MPPI(hl_rollout, StepMSECost(obs_channels=2), MPPIConfig(samples=64, horizon=6, noise_var=1.0,
                                                                      max_norm=None, lower=[-1, -1], upper=[1, 1]))
    low = MPPI(model.rollout, StepMSECost(obs_channels=2), MPPIConfig(samples=64, horizon=10))
    planner = HierarchicalPlanner(high, low, hl_rollout, HierarchicalConfig(stride, hl_horizon_max=6, final_flat_steps=20))
    from hwm.maze.env import MazeEnv
    from hwm.eval import evaluate

    trials = _eval_trials(2)
    res = evaluate(trials, lambda tr: MazeEnv(tr.env_key, render=None),
                   lambda o, p, v, rows=None: torch.as_tensor(np.concatenate([p, v], 1), dtype=torch.float32),
                   lambda a: a.clamp(-1, 1).numpy(), planner, k=4, prober=lambda z: z[:, :2], render=None)
    assert all(r["success"] for r in res.records), res.records
    assert res.hl_plan_xy.shape[2] == 6
    first = res.subgoal_xy[:, 0]
    assert np.isfinite(first).all()
    np.testing.assert_allclose(res.hl_plan_xy[:, 0, 0], first)
    # the first subgoal lies between the start and the goal (closer to the goal than the start is)
    for i, tr in enumerate(trials):
        assert np.linalg.norm(first[i] - tr.goal) < np.linalg.norm(tr.start_qpos - tr.goal)


# A tiny *trained* world model in the open room (both planners, closed loop). The pixel PLDM trained
# within test time is blind to its actions (ARCHITECTURE.md, "what was measured"), so these tests learn
# the dynamics from the env's state instead: a residual MLP for the low level and an HWM-style
# macro-action encoder + MLP predictor for the high level, trained by hwm.training.train_loop on
# random-action episodes of the real PointMaze. What they check is that both planners close the
# loop through a *learned*, nonlinear model, not a fitted line.
STRIDE, CHUNKS = 10, 6  # the high level: macro-actions of 10 steps, rollouts over 6 chunks
TRAIN_STEPS = 800  # Adam steps per level (~3 s each); with 30 the flat planner misses (measured)


class TinyStateModel(torch.nn.Module):
    """z = (x, y, vx, vy) in world units; z' = z + scale * MLP(z / scale, a)."""

    obs_channels = 2  # the planning cost's part of the latent: the position

    def __init__(self, action_dim: int = 2, hidden: int = 64):
        super().__init__()
        self.register_buffer("scale", torch.tensor([4.0, 4.0, 5.0, 5.0]))
        self.net = torch.nn.Sequential(torch.nn.Linear(4 + action_dim, hidden), torch.nn.Tanh(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, 4))

    def predict(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:  # (M, 4), (M, A) -> (M, 4)
        return z + self.scale * self.net(torch.cat([z / self.scale, a], dim=1))

    rollout = LinearPointMass.rollout  # the same step-by-step loop over self.predict


class TinyHighLevel(torch.nn.Module):
    """HWM's structure on the state: macro-action encoder (STRIDE x 2 actions -> 8) + a predictor."""

    def __init__(self, macro_dim: int = 8):
        super().__init__()
        self.encoder = torch.nn.Sequential(torch.nn.Linear(2 * STRIDE, 32), torch.nn.ReLU(), torch.nn.Linear(32, macro_dim),
                                           torch.nn.LayerNorm(macro_dim))
        self.predictor = TinyStateModel(action_dim=macro_dim)

    def encode_actions(self, actions: torch.Tensor) -> torch.Tensor:  # (M, H * STRIDE, 2) -> (M, H, 8)
        return self.encoder(actions.flatten(1).unflatten(1, (-1, 2 * STRIDE)))

    def rollout(self, z0: torch.Tensor, macro_actions: torch.Tensor) -> torch.Tensor:
        return self.predictor.rollout(z0, macro_actions)


@pytest.fixture(scope="module")
def trained_open_room_models():
    from hwm.maze.env import MazeEnv, sample_action, sample_start
    from hwm.training import OptimConfig, train_loop

    rng = np.random.default_rng(0)
    n_episodes, steps = 200, CHUNKS * STRIDE
    states = np.empty((n_episodes, steps + 1, 4), np.float32)
    actions = np.empty((n_episodes, steps, 2), np.float32)
    with MazeEnv(OPEN_LAYOUT, render=None) as env:
        for e in range(n_episodes):
            env.reset_to(*sample_start(rng, OPEN_LAYOUT))  # the dataset's start distribution
            states[e, 0] = np.concatenate([env.qpos, env.qvel])
            for t in range(steps):
                actions[e, t] = sample_action(rng)
                _, info = env.step(actions[e, t], render=None)
                states[e, t + 1] = np.concatenate([info["xy"], info["vel"]])
    S, A = torch.from_numpy(states), torch.from_numpy(actions)
    torch.manual_seed(0)

    low, window = TinyStateModel(), 8
    def low_loss(step):
        g = torch.Generator().manual_seed(step)
        e, t = torch.randint(n_episodes, (128,), generator=g), torch.randint(steps - window + 1, (128,), generator=g)
        idx = t[:, None] + torch.arange(window + 1)
        z, a = S[e[:, None], idx], A[e[:, None], idx[:, :-1]]
        err = (low.rollout(z[:, 0], a) - z[:, 1:]) / low.scale
        return (err**2).mean(), {}
    low_metrics = train_loop(low_loss, {"low": low}, list(low.parameters()), OptimConfig(lr=3e-3, steps=TRAIN_STEPS))

    high = TinyHighLevel()
    def high_loss(step):
        e = torch.randint(n_episodes, (128,), generator=torch.Generator().manual_seed(step))
        z = S[e, ::STRIDE]  # (128, CHUNKS + 1, 4): waypoints every STRIDE steps
        err = (high.rollout(z[:, 0], high.encode_actions(A[e])) - z[:, 1:]) / high.predictor.scale
        return (err**2).mean(), {}
    high_metrics = train_loop(high_loss, {"high": high}, list(high.parameters()), OptimConfig(lr=3e-3, steps=TRAIN_STEPS))
    for metrics in (low_metrics, high_metrics):
        assert metrics["loss"][-50:].mean() < 0.1 * metrics["loss"][:10].mean()  # training learned the dynamics
    with torch.no_grad():  # the high-level planner's bounds: 2nd-98th percentile of training macro-actions
        macro = high.encode_actions(A).flatten(0, 1)
        lower, upper = torch.quantile(macro, 0.02, dim=0) + 0.1, torch.quantile(macro, 0.98, dim=0) - 0.1
    return low.eval().requires_grad_(False), high.eval().requires_grad_(False), lower.tolist(), upper.tolist()


def test_planners_reach_a_goal_three_cells_away_with_a_trained_model(trained_open_room_models):
    low, high, lower, upper = trained_open_room_models
    trials = _eval_trials(4)
    with torch.no_grad():
        flat = _state_eval(low, trials, _flat(low))
        hl_mppi = MPPI(high.rollout, StepMSECost(obs_channels=2),
                       MPPIConfig(samples=128, horizon=CHUNKS, action_dim=8, noise_var=10.0, max_norm=None,
                                  lower=lower, upper=upper))
        low_mppi = MPPI(low.rollout, StepMSECost(obs_channels=2), MPPIConfig(samples=64, horizon=10))
        planner = HierarchicalPlanner(hl_mppi, low_mppi, high.rollout,
                                      HierarchicalConfig(STRIDE, hl_horizon_max=CHUNKS, final_flat_steps=20))
        hier = _state_eval(low, trials, planner)
    assert all(r["success"] for r in flat.records), flat.records
    assert all(r["success"] for r in hier.records), hier.records


def test_sweep_stage_writes_results_the_report_reads(tmp_path):
    import json
    import logging

    from hwm.maze.aggregate import evaluate_points
    from hwm.maze.artifacts import load_sweep_dir
    from hwm.maze.trials import Trial, Trials
    from hwm.maze.highlevel import HWM, save_hwm
    from hwm.maze.highlevel import cpu_config as hl_cpu_config
    from hwm.maze.pldm import PLDM, cpu_config, save_pldm
    from stages.maze import sweep
    from stages.api import InputArtifact, JobContext

    torch.manual_seed(0)
    dirs = {n: tmp_path / n for n in ("train_pldm", "train_hwm", "trials", "stats")}
    for d in dirs.values():
        d.mkdir()
    low = PLDM(cpu_config())
    save_pldm(dirs["train_pldm"] / "model.npz", low)
    high = HWM(hl_cpu_config(low.cfg))
    high.code_low.fill_(-1.0)
    high.code_high.fill_(1.0)
    save_hwm(dirs["train_hwm"] / "model.npz", high)
    Trials(layouts={"L0": OPEN_LAYOUT}, trials=[Trial("L0", (3, 3), (2.5, 2.5), (2.5, 5.5), 3, id=7),
                                                Trial("L0", (3, 3), (5.5, 5.5), (2.5, 5.5), 3, id=8),
                                                Trial("L0", (5, 8), (5.5, 5.5), (1.5, 1.5), 8, id=9)]
           ).save(dirs["trials"] / "trials.json")
    (dirs["stats"] / "stats.json").write_text(json.dumps({"render": {"resolution": 64, "agent_radius": 0.2, "render_samples": 4}}))
    inputs = {n: [InputArtifact(n, "k" + n, d, {})] for n, d in dirs.items()}
    records = []
    for method, planner in (("flat", "mppi"), ("hierarchical", "mppi"), ("flat", "cem"), ("random", "mppi"),
                            ("oracle", "mppi"), ("bfs", "mppi")):
        out = tmp_path / f"{method}-{planner}"
        out.mkdir()
        ctx = JobContext(key=f"job{method}{planner}", stage="sweep", seed=3, out=out, scratch=tmp_path / "scratch",
                         inputs=inputs, log=logging.getLogger("test"))
        p = sweep.Params(method=method, planner=planner, band=[3, 3],
                         budget={"samples": 8, "horizon": 8, "hl_samples": 8, "hl_horizon_max": 1},
                         flat_steps=8, final_flat_steps=4, prober_frames=20, cem_elites=3, cem_iterations=2)
        summary = sweep.run(p, ctx)
        assert summary["n"] == 2 and summary["method"] == method
        res = json.loads((out / "results.json").read_text())
        assert res["host"]["threads"] == torch.get_num_threads() and res["host"]["cpu"]
        assert [t["trial"] for t in res["trials"]] == [7, 8]  # only the band's trials
        for t in res["trials"]:
            assert len(t["xy"]) == t["steps"] + 1 and t["xy"][0] == pytest.approx(list(t["start"]), abs=1e-3)
            assert t["steps"] == (14 if method == "hierarchical" else 8) or t["success"]
            assert (t["subgoals_xy"] is not None) == (method == "hierarchical")
        with np.load(out / "trajectories.npz", allow_pickle=False) as z:
            assert z["xy"].shape[0] == 2 and z["trial_id"].tolist() == [7, 8]
        assert res["planner"] == planner
        records.append(load_sweep_dir(out, ctx.key, {"method": method}))
    points, problems = evaluate_points(records)
    assert not problems and {p.method for p in points} == {"flat", "hierarchical", "flat/cem", "random", "oracle", "bfs"}
    assert all(p.n == 2 and p.planning_time_s_mean > 0 for p in points)
    assert {p.method: p.budget for p in points}["flat"]["samples"] == 8


def test_action_discrimination_separates_a_model_that_sees_actions_from_a_blind_one():
    from hwm.maze.diagnostics import action_discrimination

    model = LinearPointMass()
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(6, 40, 2, generator=g).clamp(-1, 1)
    z0 = torch.cat([torch.rand(6, 2, generator=g) * 8, torch.zeros(6, 2)], dim=1)
    z_episodes = torch.cat([z0[:, None], model.rollout(z0, actions)], dim=1)  # (E, T+1, 4): the model's own world
    seeing = action_discrimination(model, z_episodes, actions, horizons=(8, 24), n_starts=16, n_random=31)
    assert seeing["horizons"] == [8, 24]
    assert all(v < 0.05 for v in seeing["random_better_fraction"].values()), seeing

    class Blind(LinearPointMass):  # ignores its actions: every sequence predicts the same future
        def predict(self, z, a):
            return super().predict(z, torch.zeros_like(a))

    blind = action_discrimination(Blind(), z_episodes, actions, horizons=(8,), n_starts=16, n_random=31)
    assert blind["random_better_fraction"]["8"] == pytest.approx(0.5)


def test_mppi_keep_nominal_never_returns_a_worse_plan():
    """keep_nominal: the warm start is one of the samples, so replanning from the same state can
    only lower the plan's cost; without it a greedy MPPI (small lambda) forgets a good plan."""
    model = LinearPointMass()
    z0, goal = torch.zeros(1, 4), torch.tensor([[0.6, -0.4, 0.0, 0.0]])
    cost = FinalL1Cost(obs_channels=2)

    def plan_costs(keep: bool) -> list[float]:
        mppi = MPPI(model.rollout, cost, MPPIConfig(samples=8, horizon=20, noise_var=4.0, max_norm=1.0,
                                                    keep_nominal=keep))
        mppi.reset([5])
        out = []
        for _ in range(30):
            plan = mppi.plan(z0, goal)
            out.append(float(cost(model.rollout(z0, plan), goal)))
        return out

    kept, plain = plan_costs(True), plan_costs(False)
    assert all(b <= a + 1e-4 for a, b in zip(kept, kept[1:]))  # (the weighted mean blends near-ties)
    assert any(b > a + 1e-3 for a, b in zip(plain, plain[1:]))
    assert kept[-1] < plain[0]


def test_hierarchical_hl_every_replans_the_high_level_only_every_n_steps():
    calls = []

    def hl_rollout(z0, macro_actions):  # (M, H, 8) -> (M, H, 4): the first prediction moves with z0
        calls.append(macro_actions.shape[0])
        M, H, _ = macro_actions.shape
        return z0[:, None].expand(M, H, 4) + 1.0

    model = LinearPointMass()
    high = MPPI(hl_rollout, StepMSECost(obs_channels=2), MPPIConfig(samples=4, horizon=5, action_dim=8,
                                                                      max_norm=None))
    low = MPPI(model.rollout, StepMSECost(obs_channels=2), MPPIConfig(samples=4, horizon=3))
    planner = HierarchicalPlanner(high, low, hl_rollout, HierarchicalConfig(stride=10, hl_horizon_max=5, hl_every=10))
    planner.reset([0])
    z, goal, rows = torch.zeros(1, 4), torch.ones(1, 4) * 9, torch.arange(1)
    subgoals = []
    for t in range(0, 24, 4):  # replans at t = 0, 4, 8 | 12, 16, 20 | ...
        z = z + 0.1
        out = planner.plan(z, goal, t, rows)
        subgoals.append(out.subgoal)
        assert (out.hl_latents is None) == (t % 12 != 0)
    assert torch.equal(subgoals[0], subgoals[1]) and torch.equal(subgoals[1], subgoals[2])
    assert not torch.equal(subgoals[2], subgoals[3])  # t = 12: 10 steps passed, the high level planned again


def test_scheduled_subgoals_advance_when_reached_or_when_their_time_is_up():
    """The demonstration-subgoal ladder row: each trial aims at its own next subgoal, moves on once the
    true state reaches it (or after steps_per env steps), and ends at the goal."""
    from hwm.planners.subgoals import ScheduledSubgoalPlanner

    class Recorder:  # a low level that returns no actions and records its targets
        def __init__(self):
            self.targets = []

        def reset(self, seeds):
            pass

        def plan(self, z, z_goal, rows=None, horizon=None):
            self.targets.append(z_goal.clone())
            return torch.zeros(len(z), 1, 2)

        def advance(self, steps, rows=None):
            pass

    low = Recorder()
    latents = [torch.tensor([[1.0], [2.0]]), torch.zeros(0)]  # trial 0: two subgoals; trial 1: none
    states = [np.array([[10.0], [20.0]]), np.zeros((0, 1))]
    planner = ScheduledSubgoalPlanner(low, latents, states, lambda s, q: abs(s[0] - q[0]) < 1, steps_per=50, max_steps=150)
    planner.reset([0, 1])
    goal = torch.tensor([[9.0], [8.0]])
    rows, z = torch.arange(2), torch.zeros(2, 1)
    with pytest.raises(RuntimeError, match="observe"):
        planner.plan(z, goal, 0, rows)
    schedule = []
    for t, q0 in ((0, 0.0), (5, 5.0), (10, 10.2), (15, 14.0), (50, 15.0), (100, 15.0)):
        planner.observe(np.arange(2), np.array([[q0], [0.0]]), np.zeros((2, 1)))
        out = planner.plan(z, goal, t, rows)
        schedule.append(out.subgoal[:, 0].tolist())
    # trial 0: subgoal 1 until reached at t = 10, subgoal 2 until its time is up (t >= 100), then the goal
    assert schedule == [[1, 8], [1, 8], [2, 8], [2, 8], [2, 8], [9, 8]]
    assert torch.equal(low.targets[-1], torch.tensor([[9.0], [8.0]]))

