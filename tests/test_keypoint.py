"""The keypoint low level (hwm.maze.keypoint): the mechanism planning relies on.

- geometry: soft-argmax and the map glimpse use the world's axes (x right, y up);
- self-supervised from real MuJoCo frames and velocities: the keypoint lands on the agent;
- the push test: from rest, the same action for H steps in each of four directions; the
  predicted motion must follow the simulator's (the paper's conv predictor trained on 2 cores
  moves its velocity planes but not the agent, which made every planner act at chance).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hwm.models.common import soft_argmax
from hwm.maze.keypoint import KeypointConfig, KeypointWM, glimpse, keypoint_loss, spread_schedule
from hwm.training import OptimConfig, train_loop

# the trained-model fixture takes ~3.5 min on an idle 2-core VM and timed out at the suite's 300 s
# beside a pipeline run (CI on a clean clone, 2026-12-17): its tests get twice the limit
pytestmark = pytest.mark.timeout(600)

SPREAD, STEPS = 0.05, 800  # the pipeline default; the open room locks onto the agent at ~370 steps (measured)
OPEN_LAYOUT = ["##########"] + ["#OOOOOOOO#"] * 8 + ["##########"]


def test_soft_argmax_and_glimpse_use_world_axes():
    logits = torch.full((1, 1, 10, 10), -50.0)
    logits[0, 0, 2, 7] = 50.0  # row 2 from the top, column 7: world x = 7.5 - 5, y = 5 - 2.5
    p, spread = soft_argmax(logits, scale=5.0)
    assert torch.allclose(p[0, 0], torch.tensor([2.5, 2.5]), atol=1e-4)
    assert spread.item() < 1e-3
    m = torch.zeros(1, 1, 10, 10)
    m[0, 0, 2, 7] = 1.0  # the map is bright in that cell only
    g = glimpse(m, torch.tensor([[2.5, 2.5]]), side=3, span=1.0, scale=5.0).view(3, 3)
    assert g[1, 1] == pytest.approx(1.0, abs=1e-4) and g.sum() == pytest.approx(1.0, abs=1e-4)
    g = glimpse(m, torch.tensor([[1.5, 2.5]]), side=3, span=1.0, scale=5.0).view(3, 3)  # one cell to the left
    assert g[1, 2] == pytest.approx(1.0, abs=1e-4)  # the bright cell is to the right of the centre


class _StopAtWall(torch.nn.Module):
    """A stand-in predictor MLP: move +1 in x unless the map is bright at the glimpse's centre."""

    def __init__(self, side: int):
        super().__init__()
        self.centre = 2 + 2 + 1 + side * side // 2  # after p (2), v (2), cond (1): the centre sample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        free = (x[:, self.centre] < 0.5).float()
        return torch.stack([free, torch.zeros_like(free), torch.zeros_like(free), torch.zeros_like(free)], dim=1)


def test_substeps_let_a_long_move_stop_at_the_wall_it_meets():
    """The high level's move is integrated in map-aware pieces: a 3-cell move toward a wall one
    cell away ends in front of it; in one piece it jumps over the wall."""
    from hwm.maze.keypoint import KeypointPredictor

    cfg = KeypointConfig(map_channels=1, map_size=10, glimpse=3, glimpse_span=0.5)
    m = torch.zeros(1, 1, 10, 10)
    m[0, 0, :, 6] = 1.0  # a wall column at world x in [1, 2)
    z = torch.cat([torch.tensor([[0.5, 0.5]]), torch.zeros(1, 2), m.flatten(1)], dim=1)
    moved = {}
    for substeps in (1, 12):
        pred = KeypointPredictor(cfg, cond_dim=1, dp_scale=3.0, substeps=substeps)
        pred.net = _StopAtWall(side=3)
        moved[substeps] = float(pred(z, torch.zeros(1, 1))[0, 0])
    assert moved[1] == pytest.approx(3.5)  # through the wall
    assert 0.9 <= moved[12] <= 1.25  # stops where the glimpse centre enters the wall column


def test_the_rollout_loss_trains_the_map_but_not_the_keypoints():
    """The map is the predictor's only view of the walls: the rollout loss must reach it (it did
    not: detached with the keypoints, weight decay left it constant, and both levels planned
    through walls), while the keypoints stay out of it (else "nothing moves" is the optimum)."""
    torch.manual_seed(0)
    model = KeypointWM(KeypointConfig())
    torch.nn.init.normal_(model.predictor.net[-1].weight, std=0.1)  # as after a step (it starts at zero)
    obs, vel, act = torch.randn(2, 4, 3, 64, 64), torch.randn(2, 4, 2), torch.randn(2, 3, 2)
    loss, _ = keypoint_loss(model, obs, vel, act, roll_coeff=1.0, proprio_coeff=1.0, idm_coeff=0.0, spread_coeff=0.0)
    loss.backward()
    enc = model.encoder
    assert enc.map.weight.grad is not None and enc.map.weight.grad.abs().sum() > 0
    # the trunk and heatmap learn only from the keypoint terms: the rollout gradient in the trunk
    # kept the keypoint from finding the agent (measured)
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in enc.trunk.parameters())
    assert enc.heat.weight.grad is None or enc.heat.weight.grad.abs().sum() == 0
    assert enc.heat_gain.grad is None or enc.heat_gain.grad.abs().sum() == 0


def test_the_spread_term_waits_until_the_keypoint_follows_the_body(monkeypatch):
    """A heatmap concentrated before the idm term found the body locks onto a static spot for good
    (2 of 4 seeds of the small profile: idm stayed 0.9, closed loop 10%): its weight is scaled by
    (1 - idm / idm_found)+ of the batch."""
    import hwm.maze.keypoint as kp

    torch.manual_seed(0)
    model = KeypointWM(KeypointConfig())
    obs, vel, act = torch.randn(2, 4, 3, 64, 64), torch.randn(2, 4, 2), torch.randn(2, 3, 2)

    def total(idm: float, spread_coeff: float, idm_found: float) -> tuple[float, float]:
        monkeypatch.setattr(kp, "least_squares_residual", lambda x, y: torch.tensor(idm) + 0 * x.sum())
        loss, terms = keypoint_loss(model, obs, vel, act, spread_coeff=spread_coeff, idm_found=idm_found)
        return float(loss.detach()), float(terms["spread"])

    lost = total(0.9, 0.0, 0.5)[0]
    assert total(0.9, 1.0, 0.5)[0] == pytest.approx(lost)  # not found yet: no spread term
    found, spread = total(0.1, 1.0, 0.5)
    assert found == pytest.approx(total(0.1, 0.0, 0.5)[0] + 0.8 * spread, rel=1e-5)  # (1 - 0.1 / 0.5) of it
    assert total(0.9, 1.0, 0.0)[0] == pytest.approx(lost + spread, rel=1e-5)  # idm_found = 0: no gate


def _episodes(n: int, steps: int):
    from hwm.maze.env import MazeEnv, RenderSpec, random_episode

    rng = np.random.default_rng(0)
    eps = []
    with MazeEnv(OPEN_LAYOUT, render=RenderSpec(64, 0.4)) as env:
        for _ in range(n):
            eps.append(random_episode(env, rng, steps))
    return {k: np.stack([e[k] for e in eps]) for k in ("obs", "qpos", "qvel", "action")}


@pytest.fixture(scope="module")
def trained():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # the suite's longest setup; tests run one at a time, so the second core is free
    try:
        yield _train()
    finally:
        torch.set_num_threads(threads)


def _train():
    torch.manual_seed(0)
    data = _episodes(40, 30)
    stats = {"obs_mean": data["obs"].reshape(-1, 3).mean(0).tolist(), "obs_std": data["obs"].reshape(-1, 3).std(0).tolist(),
             "action_mean": data["action"].reshape(-1, 2).mean(0).tolist(), "action_std": data["action"].reshape(-1, 2).std(0).tolist(),
             "vel_mean": data["qvel"].reshape(-1, 2).mean(0).tolist(), "vel_std": data["qvel"].reshape(-1, 2).std(0).tolist()}
    model = KeypointWM(KeypointConfig(), stats=stats)
    rng = np.random.default_rng(1)
    E, T1 = data["qpos"].shape[:2]
    window, batch = 10, 16

    def step_loss(step: int):
        ep, t0 = rng.integers(0, E, batch), rng.integers(0, T1 - window + 1, batch)
        idx = t0[:, None] + np.arange(window)
        obs = model.normalize_obs(torch.from_numpy(data["obs"][ep[:, None], idx]))
        vel = model.normalize_vel(torch.from_numpy(data["qvel"][ep[:, None], idx]))
        act = model.normalize_action(torch.from_numpy(data["action"][ep[:, None], idx[:, :-1]]))
        return keypoint_loss(model, obs, vel, act, spread_coeff=spread_schedule(step, 100, 100, SPREAD))

    metrics = train_loop(step_loss, {"model": model}, list(model.parameters()), OptimConfig(lr=3e-3, steps=STEPS))
    return model.eval(), data, metrics


def test_keypoint_lands_on_the_agent(trained):
    model, data, metrics = trained
    assert np.mean(metrics["idm"][-50:]) < 0.1 < np.mean(metrics["idm"][:20])  # displacement explains the velocity
    obs, xy = data["obs"][:10].reshape(-1, 64, 64, 3), data["qpos"][:10].reshape(-1, 2)
    with torch.no_grad():
        p, _ = model.encoder(model.normalize_obs(torch.from_numpy(obs)))
    err = np.linalg.norm(p.numpy() - xy, axis=1).mean()  # raw coordinates, no fitted prober
    assert err < 0.35, f"keypoint {err:.2f} cells from the agent (room mean baseline ~2.5)"


def test_predicted_motion_follows_pushes_in_four_directions(trained):
    from hwm.maze.env import MazeEnv, RenderSpec

    model, _, _ = trained
    H, directions = 8, np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    with MazeEnv(OPEN_LAYOUT, render=RenderSpec(64, 0.4)) as env:
        frame = env.reset_to(np.zeros(2))
        true_disp = []
        for d in directions:
            env.reset_to(np.zeros(2))
            for _ in range(H):
                _, info = env.step(d, render=None)
            true_disp.append(info["xy"])
    with torch.no_grad():
        z0 = model.encode(model.normalize_obs(torch.from_numpy(frame[None])), model.normalize_vel(torch.zeros(1, 2)))
        acts = model.normalize_action(torch.from_numpy(np.repeat(directions[:, None], H, 1)).float())
        z = model.rollout(z0.expand(4, -1), acts)
    pred_disp = (z[:, -1, :2] - z0[:, :2]).numpy()
    true_disp = np.array(true_disp)
    cos = (pred_disp * true_disp).sum(1) / (np.linalg.norm(pred_disp, axis=1) * np.linalg.norm(true_disp, axis=1))
    ratio = np.linalg.norm(pred_disp, axis=1) / np.linalg.norm(true_disp, axis=1)
    assert (cos > 0.8).all(), f"direction cosines {cos}"
    assert ((ratio > 0.5) & (ratio < 2.0)).all(), f"predicted / true travel {ratio}"
