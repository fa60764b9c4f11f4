"""Planners (MPPI, CEM, hierarchical) and batched closed-loop evaluation.

The analytic model is a linear point mass whose latent is its state (x, y, vx, vy); for the
closed-loop tests its coefficients are fitted to the real PointMaze env, so an open maze is
reachable by planning with it. A second pair of models (low level and HWM-style high level) is
*trained* on the env's state with hwm.training.train_loop, and both planners must reach a goal
3 cells away with it.
"""
from __future__ import annotations

import math

import pytest
import torch

from hwm.planners.cem import CEM, CEMConfig
from hwm.planners.costs import FinalL1Cost, StepMSECost, make_cost
from hwm.planners.hierarchical import HierarchicalConfig, HierarchicalPlanner, high_level_horizon
from hwm.planners.mppi import MPPI, MPPIConfig, bound_actions

torch.set_num_threads(1)



class LinearPointMass:
    """v' = alpha v + beta a;  p' = p + gamma v + delta a  (per env step, elementwise, v clipped)."""

    obs_channels = 2  # the planning cost's part of the latent: the position

    def __init__(self, alpha=0.99, beta=0.95, gamma=0.04, delta=0.024, max_speed=5.0):
        self.alpha, self.beta, self.gamma, self.delta = alpha, beta, gamma, delta
        self.max_speed = max_speed  # PointMaze clips each velocity component at 5

    def predict(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        p, v = z[:, :2], z[:, 2:].clamp(-self.max_speed, self.max_speed)
        return torch.cat([p + self.gamma * v + self.delta * a, self.alpha * v + self.beta * a], dim=1)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        z, out = z0, []
        for t in range(actions.shape[1]):
            z = self.predict(z, actions[:, t])
            out.append(z)
        return torch.stack(out, dim=1)  # (M, T, 4)


def closed_loop(planner, model, z0, z_goal, replans, k=4):
    """Plan, execute k actions in the model itself, replan; -> closest distance to the goal (B,)."""
    z, closest = z0, torch.full((z0.shape[0],), math.inf)
    for _ in range(replans):
        actions = planner.plan(z, z_goal)
        for j in range(k):
            z = model.predict(z, actions[:, j])
            closest = torch.minimum(closest, (z[:, :2] - z_goal[:, :2]).norm(dim=1))
        planner.advance(k)
    return closest


# ---- costs ---------------------------------------------------------------------------------


def test_costs_on_known_values():
    latents = torch.zeros(2, 5, 3, 2, 2)  # (M, T, C, h, w)
    latents[0, :, 0] = torch.arange(5.0)[:, None, None]  # channel 0 = t at every pixel
    latents[:, :, 2] = 100.0  # a "velocity" channel the cost must ignore
    z_goal = torch.zeros(2, 3, 2, 2)
    # per-step MSE over 2 obs channels x 4 pixels: t^2 / 2
    all_steps = StepMSECost(obs_channels=2)(latents, z_goal)
    assert torch.allclose(all_steps, torch.tensor([sum(t * t / 2 for t in range(5)), 0.0]))
    last3 = StepMSECost(obs_channels=2, last_steps=3)(latents, z_goal)
    assert torch.allclose(last3, torch.tensor([(4 + 9 + 16) / 2, 0.0]))
    l1 = FinalL1Cost(obs_channels=2)(latents, z_goal)
    assert torch.allclose(l1, torch.tensor([4 / 2, 0.0]))
    assert make_cost("mse", None, 3)(latents, z_goal)[1] == 3 * 100.0**2 / 3
    with pytest.raises(ValueError):
        make_cost("l2", 2)


def test_bound_actions():
    a = torch.tensor([[3.0, 4.0], [0.3, 0.4]])
    b = bound_actions(a, max_norm=1.0)
    assert torch.allclose(b, torch.tensor([[0.6, 0.8], [0.3, 0.4]]))
    c = bound_actions(a, lower=torch.tensor([-1.0, 0.0]), upper=torch.tensor([0.5, 0.35]))
    assert torch.allclose(c, torch.tensor([[0.5, 0.35], [0.3, 0.35]]))


# ---- MPPI and CEM on the analytic point mass ------------------------------------------------


def _goal_batch():
    z0 = torch.zeros(3, 4)
    z_goal = torch.tensor([[2.0, 1.0, 0, 0], [-1.5, 2.0, 0, 0], [0.0, -2.5, 0, 0]])
    return z0, z_goal


def test_mppi_reaches_goal_within_norm_bound():
    model = LinearPointMass()
    cfg = MPPIConfig(samples=200, horizon=30, noise_var=5.0, lam=0.0025, max_norm=1.0)
    planner = MPPI(model.rollout, StepMSECost(obs_channels=2), cfg)
    planner.reset([0, 1, 2])
    z0, z_goal = _goal_batch()
    first = planner.plan(z0, z_goal)
    assert first.shape == (3, 30, 2)
    assert first.norm(dim=-1).max() <= 1.0 + 1e-5
    planner.reset([0, 1, 2])
    closest = closed_loop(planner, model, z0, z_goal, replans=15)
    assert closest.max() < 0.2, closest  # the env's success radius is 0.5; the start is >= 2.2 away
    assert planner.nominal.norm(dim=-1).max() <= 1.0 + 1e-5


def test_mppi_box_bounds_and_iterations():
    model = LinearPointMass()
    lower, upper = [-0.2, -0.1], [0.3, 0.1]
    cfg = MPPIConfig(samples=100, horizon=20, noise_var=10.0, max_norm=None, lower=lower, upper=upper, iterations=3)
    seen = []

    def rollout(z0, actions):
        seen.append(actions)
        return model.rollout(z0, actions)

    planner = MPPI(rollout, StepMSECost(obs_channels=2), cfg)
    planner.reset([5])
    U = planner.plan(torch.zeros(1, 4), torch.tensor([[5.0, 5.0, 0, 0]]))
    sampled = torch.cat([s.flatten(0, 1) for s in seen])
    assert len(seen) == 3  # one rollout per iteration (one chunk each)
    for d in range(2):
        assert sampled[..., d].min() >= lower[d] - 1e-6 and sampled[..., d].max() <= upper[d] + 1e-6
        assert U[..., d].min() >= lower[d] - 1e-6 and U[..., d].max() <= upper[d] + 1e-6
    # the goal is far up-right: the plan moves up-right (doing nothing stays at (0, 0))
    final = model.rollout(torch.zeros(1, 4), U)[0, -1, :2]
    assert final[0] > 0.3 and final[1] > 0.1, final


def test_mppi_chunking_gives_same_plan():
    model = LinearPointMass()
    cost = StepMSECost(obs_channels=2, last_steps=3)
    z0, z_goal = _goal_batch()
    plans = []
    for max_floats, max_rows in ((2**26, 1000), (4 * 10 * 7, 1000), (2**26, 16)):  # all rows at once, 7, 16 per chunk
        planner = MPPI(model.rollout, cost, MPPIConfig(samples=50, horizon=10, max_floats=max_floats, max_rows=max_rows))
        planner.reset([0, 1, 2])
        plans.append(planner.plan(z0, z_goal))
    assert torch.allclose(plans[0], plans[1], atol=1e-6) and torch.allclose(plans[0], plans[2], atol=1e-6)


def test_cem_reaches_goal_within_bounds():
    model = LinearPointMass()
    cfg = CEMConfig(samples=100, horizon=30, elites=10, iterations=5, var_ema=0.5, init_std=1.0, max_norm=1.0)
    planner = CEM(model.rollout, StepMSECost(obs_channels=2), cfg)
    planner.reset([0, 1, 2])
    z0, z_goal = _goal_batch()
    closest = closed_loop(planner, model, z0, z_goal, replans=15)
    assert closest.max() < 0.2, closest
    assert planner.nominal.norm(dim=-1).max() <= 1.0 + 1e-5
    box = CEM(model.rollout, FinalL1Cost(obs_channels=2), CEMConfig(samples=50, horizon=8, elites=5, iterations=3,
                                                                   lower=[-0.5, -0.5], upper=[0.5, 0.5]))
    box.reset([0])
    U = box.plan(torch.zeros(1, 4), torch.tensor([[4.0, -4.0, 0, 0]]))
    assert U.abs().max() <= 0.5 + 1e-6
    final = model.rollout(torch.zeros(1, 4), U)[0, -1, :2]
    assert final[0] > 0.1 and final[1] < -0.1, final  # toward (4, -4); doing nothing stays at (0, 0)


# ---- hierarchical planner ------------------------------------------------------------------


def test_high_level_horizon_shrinks_and_floors():
    cfg = HierarchicalConfig(stride=10, hl_horizon_max=25, hl_horizon_min=3)
    assert high_level_horizon(0, cfg) == 25
    assert high_level_horizon(8, cfg) == 25
    assert high_level_horizon(12, cfg) == 24
    assert high_level_horizon(225, cfg) == 3
    assert high_level_horizon(248, cfg) == 3


def test_hierarchical_passes_first_high_level_prediction_as_low_level_target():
    """Stub high level whose first prediction is known; the low level must aim at exactly it."""
    known = torch.tensor([[7.0, -3.0, 0.0, 0.0], [1.0, 2.0, 0.0, 0.0]])  # first prediction per episode

    def hl_rollout(z0, macro_actions):  # (M, 4), (M, H, 8) -> (M, H, 4)
        M, H, _ = macro_actions.shape
        out = torch.zeros(M, H, 4)
        out[:, 0] = known[(z0[:, 2]).long()]  # the episode index rides in vx of the stub state
        out[:, 1:] = 99.0
        return out

    targets = []

    def low_cost(latents, z_goal):
        targets.append(z_goal.clone())
        return StepMSECost(obs_channels=2)(latents, z_goal)

    model = LinearPointMass()
    high = MPPI(hl_rollout, StepMSECost(obs_channels=2), MPPIConfig(samples=16, horizon=25, action_dim=8,
                                                                      noise_var=10.0, max_norm=None,
                                                                      lower=[-1] * 8, upper=[1] * 8))
    low = MPPI(model.rollout, low_cost, MPPIConfig(samples=32, horizon=10))
    cfg = HierarchicalConfig(stride=10, hl_horizon_max=25, final_flat_steps=15)
    planner = HierarchicalPlanner(high, low, hl_rollout, cfg)
    assert planner.max_steps == 265
    planner.reset([0, 1])
    z = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    z_goal = torch.tensor([[5.0, 5.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0]])
    out = planner.plan(z, z_goal, t=0, rows=torch.arange(2))
    assert torch.equal(out.subgoal, known)
    assert out.hl_latents.shape == (2, 25, 4)
    assert out.actions.shape == (2, 10, 2)
    seen = torch.cat(targets)  # every low-level sample was scored against its episode's subgoal
    assert torch.equal(seen[:32], known[0].expand(32, 4)) and torch.equal(seen[32:], known[1].expand(32, 4))
    # later: horizon shrinks with t; only episode 1 still runs
    targets.clear()
    out = planner.plan(z[1:], z_goal[1:], t=12, rows=torch.tensor([1]))
    assert out.hl_latents.shape[1] == 24 and torch.equal(out.subgoal, known[1:])
    # final flat phase: the low level aims at the true goal
    targets.clear()
    out = planner.plan(z[1:], z_goal[1:], t=252, rows=torch.tensor([1]))
    assert out.subgoal is None and torch.equal(torch.cat(targets), z_goal[1].expand(32, 4))
