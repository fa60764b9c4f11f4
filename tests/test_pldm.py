"""PLDM low-level world model: parameter counts, shapes, objective, training, resume, diagnostics."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hwm.maze import diagnostics as diag
from hwm.models.common import count_params
from hwm.maze.pldm import PLDM, cpu_config, load_pldm, paper_config, save_pldm
from hwm.maze.pldm_objective import FixedInverseDynamicsHead, PLDMLossConfig, pldm_loss, vicreg_cov
from hwm.training import OptimConfig, WindowStream, lr_at, train_loop
from tests.conftest_models import make_ctx, make_shards, write_stats

torch.set_num_threads(1)


def conv(c_in, c_out, k):  # weights + bias
    return c_in * c_out * k * k + c_out


def gn(c):  # GroupNorm affine: weight + bias
    return 2 * c


def test_paper_param_counts_match_the_notes():
    m = PLDM(paper_config())
    # encoder: 5x5 3->16, 5x5 16->32 (s2), 3x3 32->32, 3x3 32->32 (pad 1), 1x1 32->16; GN after the first four
    enc = conv(3, 16, 5) + gn(16) + conv(16, 32, 5) + gn(32) + 2 * (conv(32, 32, 3) + gn(32)) + conv(32, 16, 1)
    # predictor: 18 state + 2 action planes -> 3x3 32 -> 3x3 32 -> 3x3 18; GN after the first two
    pred = conv(20, 32, 3) + gn(32) + conv(32, 32, 3) + gn(32) + conv(32, 18, 3)
    assert (enc, pred) == (33_296, 20_370)
    assert count_params(m.encoder) == enc
    assert count_params(m.predictor) == pred


def test_cpu_param_counts():
    m = PLDM(cpu_config())
    enc = conv(3, 16, 5) + gn(16) + conv(16, 32, 3) + gn(32) + conv(32, 32, 3) + gn(32) + conv(32, 8, 1)
    pred = conv(12, 32, 3) + gn(32) + conv(32, 32, 3) + gn(32) + conv(32, 10, 3)
    assert (count_params(m.encoder), count_params(m.predictor)) == (enc, pred) == (15_528, 15_754)


@pytest.mark.parametrize("make, latent", [(paper_config, (18, 43, 43)), (cpu_config, (10, 16, 16))])
def test_shapes_windows_to_latents_to_rollouts(make, latent):
    cfg = make()
    m = PLDM(cfg)
    B, T, S = 2, 4, cfg.image_size
    obs = torch.randn(B, T, 3, S, S)
    vel = torch.randn(B, T, 2)
    z = m.encode(obs.flatten(0, 1), vel.flatten(0, 1)).unflatten(0, (B, T))
    assert z.shape == (B, T, *latent)
    # the velocity planes are the (broadcast) proprio input
    assert torch.equal(z[:, :, -2], vel[:, :, 0, None, None].expand(B, T, *latent[1:]))
    roll = m.rollout(z[:, 0], torch.randn(B, T - 1, 2))
    assert roll.shape == (B, T - 1, *latent)
    assert m.predict(z[:, 0], torch.randn(B, 2)).shape == (B, *latent)


def test_vicreg_cov_gram_identity_equals_explicit_covariance():
    z = torch.randn(9, 40) @ torch.randn(40, 40)
    zc = z - z.mean(0)
    cov = zc.T @ zc / 8
    explicit = ((cov**2).sum() - (cov.diagonal() ** 2).sum()) / 40
    assert torch.allclose(vicreg_cov(z), explicit, rtol=1e-4)


def test_loss_terms_present_and_idm_head_frozen():
    cfg = cpu_config()
    m, head = PLDM(cfg), FixedInverseDynamicsHead(cfg.latent_channels, 2, seed=3)
    total, terms = pldm_loss(m, torch.randn(3, 5, 3, 64, 64), torch.randn(3, 5, 2), torch.randn(3, 4, 2),
                             PLDMLossConfig(gamma_tf=0.5), head)
    assert set(terms) >= {"roll", "tf", "proprio", "std", "cov", "std_time", "idm"}
    total.backward()
    assert all(p.grad is None for p in head.parameters())
    assert m.encoder.net[0].weight.grad.abs().sum() > 0
    # same seed -> same fixed head
    head2 = FixedInverseDynamicsHead(cfg.latent_channels, 2, seed=3)
    assert all(torch.equal(a, b) for a, b in zip(head.parameters(), head2.parameters()))


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    m = PLDM(cpu_config(), stats={"obs_mean": [1, 2, 3], "obs_std": [4, 5, 6], "action_mean": [0, 0],
                                  "action_std": [0.4, 0.4], "vel_mean": [0.1, 0.2], "vel_std": [1.3, 1.4]})
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    save_pldm(tmp_path / "m.npz", m, meta={"note": "x"})
    m2, meta = load_pldm(tmp_path / "m.npz")
    assert meta == {"note": "x"} and m2.cfg == m.cfg and m2.stats == m.stats
    for (k, a), (_, b) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert torch.equal(a, b), k
    x = torch.randn(2, 3, 64, 64)
    v = torch.randn(2, 2)
    assert torch.equal(m.eval().encode(x, v), m2.encode(x, v))


def test_lr_schedule_warmup_then_cosine():
    cfg = OptimConfig(lr=1.0, steps=100, warmup_frac=0.1, final_lr_frac=0.001)
    lrs = [lr_at(s, cfg) for s in range(100)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:]))
    assert lrs[-1] == pytest.approx(0.001, abs=1e-3)


def test_window_stream_is_deterministic_and_windows_are_contiguous(tmp_path):
    shards = make_shards(tmp_path, n_shards=3, episodes=3, steps=20)
    paths = [d / "episodes.npz" for d in shards]
    s1 = WindowStream(paths, 15, 4, seed=5, shards_in_memory=2)
    s2 = WindowStream(paths, 15, 4, seed=5, shards_in_memory=2)
    for step in (0, 3, 11, 7):
        a, b = s1.batch(step), s2.batch(step)
        assert all(np.array_equal(a[k], b[k]) for k in a)
    b = s1.batch(2)
    assert b["obs"].shape == (4, 15, 64, 64, 3) and b["action"].shape == (4, 14, 2)
    # positions follow qpos within each window: consecutive frames move < 1 cell
    assert np.abs(np.diff(b["qpos"], axis=1)).max() < 1.0
    assert not np.array_equal(s1.batch(0)["qpos"], s1.batch(1)["qpos"])


def _toy_problem(seed=0):
    torch.manual_seed(seed)
    lin = torch.nn.Linear(4, 1)  # init depends on seed, data does not
    xs = torch.randn(64, 4, generator=torch.Generator().manual_seed(0))
    ys = xs @ torch.tensor([1.0, -2.0, 0.5, 3.0])[:, None]

    def step_loss(step):
        i = torch.arange(8) + (step * 8) % 64
        loss = ((lin(xs[i % 64]) - ys[i % 64]) ** 2).mean()
        return loss, {"mse": loss.detach()}

    return lin, step_loss


def test_resume_after_kill_finishes_with_same_steps_and_same_result(tmp_path):
    cfg = OptimConfig(lr=0.05, steps=30)
    lin_ref, loss_ref = _toy_problem()
    ref = train_loop(loss_ref, {"m": lin_ref}, list(lin_ref.parameters()), cfg)

    lin, step_loss = _toy_problem()
    ckpt = tmp_path / "ckpt.npz"

    def killed(step):
        if step == 17:
            raise KeyboardInterrupt("killed")
        return step_loss(step)

    with pytest.raises(KeyboardInterrupt):
        train_loop(killed, {"m": lin}, list(lin.parameters()), cfg, ckpt_path=ckpt, ckpt_every=5)
    assert ckpt.exists()
    lin2, step_loss2 = _toy_problem(seed=99)  # a fresh process: different init, restored from the checkpoint
    out = train_loop(step_loss2, {"m": lin2}, list(lin2.parameters()), cfg, ckpt_path=ckpt, ckpt_every=5)
    assert len(out["step"]) == cfg.steps and out["step"].tolist() == list(range(cfg.steps))
    np.testing.assert_array_equal(out["mse"], ref["mse"])
    assert torch.equal(lin2.weight, lin_ref.weight)


def test_short_training_stage_lowers_loss_no_collapse_and_writes_artifacts(tmp_path):
    from stages.maze import train_pldm

    train = make_shards(tmp_path / "train", n_shards=2, episodes=6, steps=20, seed=0)
    probe = make_shards(tmp_path / "probe", n_shards=1, episodes=6, steps=20, seed=1)
    stats = write_stats(tmp_path, train)
    ctx = make_ctx(tmp_path, "train_pldm", {"datagen": train, "probegen": probe, "stats": [stats]})
    p = train_pldm.Params(arch="cpu", steps=40, batch_size=8, ckpt_every=10, probe_episodes=6, prober_steps=50,
                          d_max=3, pred_horizon=8, predictor_steps=10, closed_loop_trials=0)
    summary = train_pldm.run(p, ctx)
    m = np.load(ctx.out / "metrics.npz")
    assert len(m["loss"]) == 40
    assert m["roll"][-5:].mean() < 0.5 * m["roll"][:3].mean()
    assert m["latent_std"][-5:].mean() > 0.03  # sqrt(1e-4) = 0.01 would be total collapse
    assert len(m["predictor/roll_vs_copy"]) == 10 and np.isfinite(m["predictor/loss"]).all()
    d = json.loads((ctx.out / "diagnostics.json").read_text())
    assert {"prober", "cost_vs_distance", "plannable", "one_step", "prediction", "action_discrimination", "sees_actions"} <= set(d)
    assert len(d["prediction"]["model_err"]) == 8 and isinstance(summary["plannable"], bool)
    model, meta = load_pldm(ctx.out / "model.npz")
    assert meta["key"] == ctx.key and model.cfg == train_pldm_cfg(p)


def train_pldm_cfg(p):
    from hwm.maze.pldm import CONFIGS

    return CONFIGS[p.arch]()


def _position_latent(xy: np.ndarray, sigma: float) -> torch.Tensor:
    """A hand-made 'good' latent: a Gaussian bump at the agent's position on a 16x16 map."""
    g = (np.arange(16) + 0.5) * 10 / 16
    r, c = 5 - xy[:, 1], xy[:, 0] + 5
    bump = np.exp(-((g[None, :, None] - r[:, None, None]) ** 2 + (g[None, None, :] - c[:, None, None]) ** 2) / (2 * sigma**2))
    return torch.as_tensor(bump[:, None], dtype=torch.float32)  # (N, 1, 16, 16)


def test_cost_curve_separates_smooth_from_hash_latents():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-3.9, 3.9, (3000, 2))
    from hwm.maze.env import world_to_cell_index

    cells = world_to_cell_index(xy)
    walls = np.ones((10, 10), bool)
    walls[1:9, 1:9] = False
    layout = np.zeros(len(xy), int)
    smooth = diag.cost_vs_distance(_position_latent(xy, 3.0), cells, layout, 1, d_max=6, walls_by_layout={0: walls})
    assert diag.is_plannable(smooth["cost"])
    sharp = diag.cost_vs_distance(_position_latent(xy, 0.3), cells, layout, 1, d_max=6, walls_by_layout={0: walls})
    assert not diag.is_plannable(sharp["cost"])  # saturates after ~1 cell
    assert not diag.is_plannable([1.0, 1.2, 1.2, 1.2]) and diag.is_plannable([1.0, 1.3, 1.6, 2.0])


def test_prober_finds_position_in_a_position_latent():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-3.9, 3.9, (1200, 2)).astype(np.float32)
    z = _position_latent(xy, 1.0)
    res = diag.position_prober(z[:1000], xy[:1000], z[1000:], xy[1000:], steps=300)
    assert res["test_err_cells"] < 0.5 < res["mean_baseline_err_cells"]


def test_stage_killed_mid_run_resumes_from_scratch_checkpoint(tmp_path):
    from stages.maze import train_pldm

    train = make_shards(tmp_path / "train", n_shards=2, episodes=4, steps=20, seed=0)
    probe = make_shards(tmp_path / "probe", n_shards=1, episodes=4, steps=20, seed=1)
    stats = write_stats(tmp_path, train)
    inputs = {"datagen": train, "probegen": probe, "stats": [stats]}
    p = train_pldm.Params(arch="cpu", steps=20, batch_size=4, ckpt_every=5, probe_episodes=4, prober_steps=5, d_max=2,
                          pred_horizon=4, predictor_steps=10, closed_loop_trials=0)

    ctx = make_ctx(tmp_path, "train_pldm", inputs, name="killed")

    def kill(fraction, message=""):
        if fraction >= 0.3 - 1e-9:  # progress every 10 steps, 0.9 * 10/30 at step 10: dies right after it
            raise KeyboardInterrupt("killed")

    ctx.progress = kill
    with pytest.raises(KeyboardInterrupt):
        train_pldm.run(p, ctx)
    assert (ctx.scratch / "checkpoint.npz").exists() and not (ctx.out / "model.npz").exists()
    ctx = make_ctx(tmp_path, "train_pldm", inputs, name="killed")  # the same job key and scratch, re-run
    reported = []
    ctx.progress = lambda fraction, message="": reported.append(message)
    train_pldm.run(p, ctx)
    assert "step 10/20" not in " ".join(reported) and "step 20/20" in " ".join(reported)  # resumed, not restarted
    resumed = np.load(ctx.out / "metrics.npz")
    assert resumed["step"].tolist() == list(range(20)) and resumed["predictor/step"].tolist() == list(range(10))

    ref_ctx = make_ctx(tmp_path, "train_pldm", inputs, name="killed_ref")
    ref_ctx.key = ctx.key  # same key and seed as the killed job, its own scratch
    train_pldm.run(p, ref_ctx)
    ref = np.load(ref_ctx.out / "metrics.npz")
    np.testing.assert_allclose(resumed["loss"], ref["loss"], rtol=1e-5)
    a, _ = load_pldm(ctx.out / "model.npz")
    b, _ = load_pldm(ref_ctx.out / "model.npz")
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=k)
