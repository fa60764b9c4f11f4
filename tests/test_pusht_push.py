"""A learned Push-T world model that pushes: a residual MLP trained on the scripted data's states
(the pixels' part is tests/test_pusht_models.py's), planned with the production CEM, frameskip and
closed loop (hwm.pusht.planning), must move the block 40 units to its goal, judged where a chunk
ends; the same planner through the untrained model must not."""
from __future__ import annotations

import numpy as np
import pytest
import torch

FS, H = 5, 3  # env actions per planned step (DINO-WM's frameskip), planned steps per training window
VEL = 100.0  # agent velocity scale in the latent


def to_z(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """qpos (.., 5), agent velocity (.., 2) -> z (.., 8): positions / 256 - 1, the angle as cos, sin."""
    return torch.cat([q[..., :4] / 256 - 1, torch.cos(q[..., 4:5]), torch.sin(q[..., 4:5]), v / VEL], -1).float()


def to_state(z: torch.Tensor) -> torch.Tensor:
    """z (.., 8) -> the simulator's state (.., 7) (hwm.pusht.oracles.PushTDynamics.state), for its cost."""
    angle = torch.atan2(z[..., 5], z[..., 4])[..., None] % (2 * np.pi)
    return torch.cat([(z[..., :4] + 1) * 256, angle, z[..., 6:8] * VEL], -1)


class StateModel(torch.nn.Module):
    """z' = z + 0.1 MLP(z, the planned step's FS actions)."""

    def __init__(self, hidden: int = 256):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(8 + 2 * FS, hidden), torch.nn.GELU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.GELU(), torch.nn.Linear(hidden, 8))

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:  # (M, 8), (M, T, 2 FS) -> (M, T, 8)
        out, z = [], z0
        for t in range(actions.shape[1]):
            z = z + 0.1 * self.net(torch.cat([z, actions[:, t]], -1))
            out.append(z)
        return torch.stack(out, 1)


@pytest.fixture(scope="module")
def models():
    """(trained, untrained, losses): 600 Adam steps on 60 scripted episodes of 100 steps."""
    from hwm.pusht.data import scripted_episode
    from hwm.pusht.env import PushTEnv
    from hwm.training import OptimConfig, train_loop

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    env = PushTEnv(resolution=16)
    eps = [scripted_episode(env, rng, 100) for _ in range(60)]
    z = to_z(torch.tensor(np.stack([e["qpos"] for e in eps]), dtype=torch.float64),
             torch.tensor(np.stack([e["qvel"] for e in eps]), dtype=torch.float64))  # (E, 101, 8)
    act = torch.tensor(np.stack([e["action"] for e in eps]))  # (E, 100, 2)
    E, T = act.shape[:2]
    model, untrained = StateModel(), StateModel()
    untrained.load_state_dict(model.state_dict())

    def loss(step):
        g = np.random.default_rng([1, step])
        e, t = torch.as_tensor(g.integers(0, E, 256)), torch.as_tensor(g.integers(0, T - FS * H, 256))
        frames = t[:, None] + FS * torch.arange(H + 1)  # (B, H + 1) the planned steps' frames
        steps = t[:, None] + torch.arange(FS * H)  # (B, FS H) their env actions
        a = act[e[:, None], steps].reshape(len(e), H, 2 * FS)
        l = (model.rollout(z[e, t], a) - z[e[:, None], frames[:, 1:]]).pow(2).mean()
        return l, {"loss": l.detach()}

    metrics = train_loop(loss, {"model": model}, list(model.parameters()), OptimConfig(lr=1e-3, steps=600))
    return model.eval(), untrained.eval(), metrics["loss"]


def _plan(model, seed: int):
    from hwm.planners.frameskip import Frameskip
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.spec import SamplerSpec
    from hwm.pusht.oracles import state_cost
    from hwm.pusht.planning import low_level_cem, run_trials
    from hwm.pusht.trials import PushTTrial

    @torch.no_grad()
    def rollout(z0, a):  # the simulator's state in and out, so the cost is the simulator rows' own
        return to_state(model.rollout(to_z(z0[:, :5].double(), z0[:, 5:7].double()), a))

    spec = SamplerSpec(planner="cem", samples=48, horizon=H, iterations=3, std=0.3, elites=8)
    planner = Frameskip(FlatPlanner(low_level_cem(spec, rollout, state_cost, 2 * FS), max_steps=60), FS)
    start = (150.0, 315.0, 256.0, 300.0, 0.0)  # the agent level with the T's bar, left of it
    goal = (210.0, 315.0, 296.0, 300.0, 0.0)  # the block 40 units right (twice the success radius)
    encode = lambda obs, q, v, rows: torch.as_tensor(np.c_[q, v[:, :2]], dtype=torch.float32)  # noqa: E731
    records, _ = run_trials([PushTTrial(20, start, (0.0, 0.0), goal, id=0)], planner, encode, seed, FS, None)
    return records[0]


@pytest.mark.timeout(600)
def test_a_learned_state_model_pushes_the_block_to_its_goal_and_the_untrained_one_does_not(models):
    trained, untrained, losses = models
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:20])  # the short training lowers the loss
    for seed in (0, 1):
        r = _plan(trained, seed)
        assert r.success, (seed, r.final_qpos)  # where a chunk ended
        assert r.final_qpos[2] - 256.0 > 20  # the block was pushed, not only the agent walked
    assert not _plan(untrained, 0).success  # the same planner, the model before training: the success is learned
