"""The Franka learned low level (hwm.franka.wm) on a little real play: the hand's projection, a
short training that must lower its losses, and CEM through it that must move the real arm."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from hwm.franka.env import EnvParams, FrankaEnv, default_qpos  # noqa: E402
from hwm.franka.wm import Proprioception  # noqa: E402


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    """Six 30-step play episodes to train on, two held out (hwm.franka.train_lowlevel.load_play dicts)."""
    from hwm.franka.data import play_episode
    from hwm.franka.train_lowlevel import load_play

    root = tmp_path_factory.mktemp("franka_play")
    env, rng = FrankaEnv(EnvParams()), np.random.default_rng(0)
    paths = []
    for name, n in (("train", 6), ("val", 2)):
        eps = [play_episode(env, rng, steps=30) for _ in range(n)]
        paths.append(root / f"{name}.npz")
        np.savez(paths[-1], **{k: np.stack([e[k] for e in eps]) for k in ("obs", "qpos", "qvel", "action")})
    env.close()
    return load_play([paths[0]]), load_play([paths[1]])


@pytest.fixture(scope="module")
def trained(play, tmp_path_factory):
    """A short training of both phases of the low level."""
    from hwm.franka.recipes import LowLevelTraining
    from hwm.franka.train_lowlevel import train_lowlevel

    torch.set_num_threads(2)
    p = LowLevelTraining(ae_steps=150, ae_batch=16, pred_steps=400, pred_batch=64, horizon=2, hidden=64, depth=2)
    return train_lowlevel(p, *play, 7, tmp_path_factory.mktemp("franka_wm"), log=lambda m: None)


def test_the_camera_projection_lands_on_the_cubes_pixels():
    env, prop = FrankaEnv(EnvParams()), Proprioception()
    for xy in ((0.35, -0.2), (0.5, 0.0), (0.6, 0.15)):
        img = env.reset_to(default_qpos(EnvParams(), cube_xy=xy))
        red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
        ys, xs = np.nonzero(red)
        px = (prop.project(env.qpos[None, 9:12])[0] + 1) / 2 * img.shape[0]
        assert np.hypot(px[0] - (xs.mean() + 0.5), px[1] - (ys.mean() + 0.5)) < 1.0  # pixels
    env.close()


def test_a_short_training_lowers_its_losses_and_predicts_better_than_nothing_moves(trained):
    model, metrics, report = trained
    recon = metrics["recon"]
    assert recon[-20:].mean() < 0.8 * recon[:10].mean()
    pred = metrics["predictor/loss"]
    assert pred[-20:].mean() < pred[:10].mean()
    # the keypoints' rollout error on its windows: below "nothing moves" (six episodes are too few to
    # ask it of held-out ones; the stage's diagnostics report that at the real data's size)
    assert metrics["predictor/keypoints"][-20:].mean() < metrics["predictor/copy_keypoints"][-20:].mean()
    box = np.asarray(report["action_box"])  # the motion inside the data's quantiles, the gripper's whole range
    assert np.all(box[0, :3] < 0) and np.all(box[1, :3] > 0) and box[:, 3].tolist() == [-1.0, 1.0]


def _hand_error_after(model, actions_of, steps: int = 12) -> float:
    """From home to a goal where only the arm moved (10 cm in x and y): the hand's final distance (m)."""
    env, prop = FrankaEnv(EnvParams()), Proprioception()
    goal = default_qpos(EnvParams())
    target = env.ee + np.array([0.1, 0.1, 0.0])
    for _ in range(10):  # the goal state: the arm driven there by the env itself
        env.step(np.r_[np.clip((target - env.ee) / env.p.max_step_m, -1, 1), 0.0])
    goal, goal_ee, goal_obs = env.qpos, env.ee, env.render()
    enc = lambda obs, q: model.encode(torch.from_numpy(obs[None]), torch.from_numpy(prop(q[None])[0]))  # noqa: E731
    z_goal = enc(goal_obs, goal)
    obs = env.reset_to(default_qpos(EnvParams()))
    for _ in range(steps):
        a = actions_of(enc(obs, env.qpos), z_goal)
        obs, _ = env.step(a)
    err = float(np.linalg.norm(env.ee - goal_ee))
    env.close()
    return err


def test_cem_through_the_learned_model_moves_the_real_arm_to_the_goal_and_chance_does_not(trained):
    from hwm.planners.spec import SamplerSpec, build_sampler

    model = trained[0]
    box = model.action_box.tolist()
    cem = build_sampler(SamplerSpec(planner="cem", samples=64, horizon=2, iterations=4, std=0.5, elites=8),
                        model.rollout, model.cost, 4, lower=box[0], upper=box[1])
    cem.reset([0])
    rows = torch.tensor([0])

    def plan(z, z_goal):
        with torch.no_grad():
            a = cem.plan(z, z_goal, rows)[0, 0].numpy()
        cem.advance(1, rows)
        return a

    rng = np.random.default_rng(1)
    planned = _hand_error_after(model, plan)
    chance = _hand_error_after(model, lambda z, g: rng.uniform(-1, 1, 4))
    assert planned < 0.03, f"the hand ended {100 * planned:.1f} cm from the goal's"
    assert chance > 0.05


@pytest.fixture(scope="module")
def high(trained, play, tmp_path_factory):
    """A short training of the HWM high level over the trained low level's latents."""
    from hwm.franka.recipes import HighLevelTraining
    from hwm.franka.train_highlevel import train_highlevel

    p = HighLevelTraining(min_gap=3, max_gap=8, steps=300, batch_size=64, hidden=64, depth=2)
    return train_highlevel(p, trained[0], *play, 3, tmp_path_factory.mktemp("hwm"), log=lambda m: None)


def test_the_high_level_learns_its_waypoints_and_bounds_its_macro_actions(high):
    hwm, metrics, report = high
    assert metrics["roll"][-20:].mean() < 0.7 * metrics["roll"][:10].mean()
    assert metrics["roll"][-20:].mean() < metrics["copy"][-20:].mean()  # better than "nothing moves"
    assert np.all(hwm.code_low.numpy() < hwm.code_high.numpy())


def test_the_receding_hierarchy_moves_the_real_arm_toward_the_goal(trained, high):
    from hwm.franka.learned import receding_hierarchy
    from hwm.planners.macro import macro_cem
    from hwm.planners.spec import SamplerSpec, build_sampler

    model, hwm = trained[0], high[0]
    box = model.action_box.tolist()
    low = build_sampler(SamplerSpec(planner="cem", samples=64, horizon=2, iterations=4, std=0.5, elites=8),
                        model.rollout, model.cost, 4, lower=box[0], upper=box[1])
    top = macro_cem(SamplerSpec(planner="cem", samples=64, horizon=2, iterations=4, std=0.0, elites=8), hwm, model.cost)
    planner = receding_hierarchy(top, low, hwm.rollout, horizon=2, max_steps=12, hl_every=2)
    planner.reset([0])
    rows, t = torch.tensor([0]), [0]
    seen = []

    def plan(z, z_goal):
        with torch.no_grad():
            out = planner.plan(z, z_goal, t[0], rows)
        seen.append(out.subgoal is not None)
        planner.advance(1, rows)
        t[0] += 1
        return out.actions[0, 0].numpy()

    err = _hand_error_after(model, plan)
    rng = np.random.default_rng(1)
    chance = _hand_error_after(model, lambda z, g: rng.uniform(-1, 1, 4))
    assert all(seen)  # every step planned toward a high-level subgoal: no flat phase
    # the goal starts 14 cm away; a high level trained for seconds on six episodes gets the hand a
    # third of the way or more (8.5 cm measured), chance nowhere
    assert err < 0.10 and err < chance, f"the hand ended {100 * err:.1f} cm from the goal's, chance {100 * chance:.1f}"


def test_the_delta_pose_high_level_reads_the_chunks_summed_motion_and_refuses_another_size():
    from hwm.franka.highlevel import FrankaHighConfig, FrankaHWM
    from hwm.franka.wm import FrankaWMConfig

    cfg = FrankaHighConfig(low_json=FrankaWMConfig().to_json(), max_gap=4, action_mode="delta")
    chunks = torch.tensor([[[[0.5, 0.0, -1.0, 1.0], [0.5, 0.2, 0.0, 0.0], [0.0] * 4, [0.0] * 4]]])  # (1, 1, 4, 4)
    mask = torch.tensor([[[1.0, 1.0, 0.0, 0.0]]])
    assert FrankaHWM(cfg).macro_actions(chunks, mask)[0, 0].tolist() == pytest.approx([0.25, 0.05, -0.25, 0.25])
    with pytest.raises(ValueError, match="4 dimensions"):
        FrankaHWM(FrankaHighConfig(low_json=FrankaWMConfig().to_json(), macro_dim=8, action_mode="delta"))


class _Keypoints(torch.nn.Module):
    """A stand-in encoder: K keypoints at the red cube's pixel centroid (`sees`) or at random."""
    def __init__(self, sees: bool, k: int = 4):
        super().__init__()
        self.sees, self.cfg, self.rng = sees, type("Cfg", (), {"keypoints": k})(), np.random.default_rng(0)

    def encode(self, obs, prop):
        x = obs.numpy().astype(np.int32)
        red = (x[..., 0] > 150) & (x[..., 1] < 80) & (x[..., 2] < 80)
        out = []
        for m in red:
            ys, xs = np.nonzero(m)
            c = np.array([xs.mean(), ys.mean()]) / m.shape[0] if self.sees and len(xs) else self.rng.uniform(0, 1, 2)
            out.append(np.tile(c, self.cfg.keypoints))
        return torch.from_numpy(np.asarray(out, dtype=np.float32))


def test_the_restarts_score_tells_an_encoder_that_sees_the_cube_from_one_that_does_not(play):
    from hwm.franka.train_lowlevel import cube_readout

    train = {k: np.concatenate([v, v]) for k, v in play[0].items()}  # 12 episodes: fit on 6, score on 6 others
    seeing, blind = cube_readout(_Keypoints(True), train), cube_readout(_Keypoints(False), train)
    assert blind > 2 * seeing  # metres (measured 0.07 vs 0.21: a centroid reads the 3-D cube through perspective)


def test_encoder_restarts_go_on_with_the_best_scored_candidate(play, tmp_path):
    from hwm.franka.recipes import LowLevelTraining
    from hwm.franka.train_lowlevel import train_lowlevel

    p = LowLevelTraining(ae_steps=30, ae_restarts=2, restart_steps=10, ae_batch=8, pred_steps=5, pred_batch=16,
                         horizon=2, hidden=32, depth=1)
    _, metrics, report = train_lowlevel(p, *play, 7, tmp_path, log=lambda m: None)
    r = report["encoder_restarts"]
    assert len(r["scores_cube_m"]) == 2 and r["chosen"] == int(np.argmin(r["scores_cube_m"]))
    assert len(metrics["recon"]) == 30  # the chosen candidate's 10 trial steps, then the rest of its schedule
    assert {f.name for f in tmp_path.glob("autoencoder_*.npz")} == {"autoencoder_0.npz", "autoencoder_1.npz"}
