"""HWM high-level model: parameter counts, shapes, macro-action encoder, training stage, variants."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import torch

from hwm.maze import highlevel as hl
from hwm.models.common import count_params
from hwm.maze.pldm import PLDM, cpu_config as pldm_cpu_config, save_pldm
from tests.conftest_models import make_ctx, make_shards, write_stats

torch.set_num_threads(1)


def test_paper_live_param_count_is_115770():
    m = hl.HWM(hl.paper_config())
    # A_psi: 20 -> 32 -> 32 -> 16 (first 8 kept) + LayerNorm(8)
    enc = (20 * 32 + 32) + (32 * 32 + 32) + (32 * 16 + 16) + 2 * 8
    # F^(2) macro-action MLP 8 -> 64 -> 8
    mlp = (8 * 64 + 64) + (64 * 8 + 8)
    # five 5x5 convs 26 -> 32 -> 32 -> 32 -> 32 -> 18, GroupNorm(8, 32) after the first four
    convs = (26 * 32 * 25 + 32) + 3 * (32 * 32 * 25 + 32) + (32 * 18 * 25 + 18) + 4 * 2 * 32
    assert (enc, mlp, convs) == (2_272, 1_096, 112_402)
    assert count_params(m.action_encoder) == enc
    assert count_params(m.predictor) == mlp + convs
    assert count_params(m) == 115_770
    # the paper's 182,334 adds a never-called LayerNorm over (18, 43, 43)
    assert count_params(m) + 2 * 18 * 43 * 43 == 182_334


def test_cpu_config_counts_and_shapes():
    low = pldm_cpu_config()
    cfg = hl.cpu_config(low)
    m = hl.HWM(cfg)
    enc = 2_272
    mlp = 1_096
    convs = (18 * 32 * 9 + 32) + 3 * (32 * 32 * 9 + 32) + (32 * 10 * 9 + 10) + 4 * 2 * 32
    assert count_params(m) == enc + mlp + convs == 39_474
    z0 = torch.randn(3, low.state_channels, low.latent_size, low.latent_size)
    codes = m.macro_actions(torch.randn(3, 6, 10, 2))
    assert codes.shape == (3, 6, 8)
    assert m.rollout(z0, codes).shape == (3, 6, 10, 16, 16)


def test_paper_shapes():
    m = hl.HWM(hl.paper_config())
    z = m.rollout(torch.randn(2, 18, 43, 43), m.macro_actions(torch.randn(2, 6, 10, 2)))
    assert z.shape == (2, 6, 18, 43, 43)


def test_macro_action_encoder_is_deterministic_and_layernormed():
    m = hl.HWM(hl.paper_config())
    chunks = torch.randn(4, 6, 10, 2)
    a = m.macro_actions(chunks)
    m.eval()
    b = m.macro_actions(chunks.clone())
    assert torch.equal(a, b)
    assert torch.allclose(a.mean(-1), torch.zeros(4, 6), atol=1e-5)  # LayerNorm output (unit affine at init)
    assert not torch.allclose(a[0, 0], a[0, 1])


def test_concat_variant_has_no_action_encoder_and_uses_raw_chunks():
    m = hl.HWM(hl.paper_config(action_mode="concat"))
    assert m.action_encoder is None and m.cfg.code_dim == 20
    chunks = torch.randn(2, 3, 10, 2)
    assert torch.equal(m.macro_actions(chunks), chunks.reshape(2, 3, 20))


def _lowlevel_artifact(tmp_path, stats_dir):
    stats = {k: v for k, v in json.loads((stats_dir / "stats.json").read_text()).items() if k != "render"}
    torch.manual_seed(0)
    low = PLDM(pldm_cpu_config(), stats=stats)
    d = tmp_path / "pldm"
    d.mkdir()
    save_pldm(d / "model.npz", low, meta={"key": "x"})
    return d


def _run_hwm(tmp_path, name, **params):
    from stages.maze import train_hwm

    train = make_shards(tmp_path / "train", n_shards=2, episodes=6, steps=20, seed=0)
    probe = make_shards(tmp_path / "probe", n_shards=1, episodes=6, steps=20, seed=1)
    stats = write_stats(tmp_path, train)
    low_dir = tmp_path / "pldm" if (tmp_path / "pldm").exists() else _lowlevel_artifact(tmp_path, stats)
    before = hashlib.sha256((low_dir / "model.npz").read_bytes()).hexdigest()
    ctx = make_ctx(tmp_path, "train_hwm", {"train_pldm": [low_dir], "datagen": train, "stats": [stats],
                                           "probegen": probe}, name=name)
    p = train_hwm.Params(stride=4, n_waypoints=4, batch_size=8, ckpt_every=10, bounds_batches=10,
                         diag_starts=16, **params)
    summary = train_hwm.run(p, ctx)
    assert hashlib.sha256((low_dir / "model.npz").read_bytes()).hexdigest() == before
    return ctx, p, summary


def test_training_lowers_loss_keeps_lowlevel_and_bounds_bracket(tmp_path):
    ctx, p, summary = _run_hwm(tmp_path, "macro", steps=40)
    m = np.load(ctx.out / "metrics.npz")
    assert len(m["loss"]) == 40
    assert m["loss"][-5:].mean() < 0.7 * m["loss"][:3].mean()
    d = json.loads((ctx.out / "diagnostics.json").read_text())
    assert d["lowlevel_unchanged"] is True
    model, meta = hl.load_hwm(ctx.out / "model.npz")
    with np.load(ctx.out / "model.npz") as z:
        lo, hi = z["macro_low"], z["macro_high"]
    assert lo.shape == (8,) and np.all(lo < hi)
    assert np.array_equal(model.code_low.numpy(), lo)
    # bounds bracket >= 96% of training codes per dimension (codes recomputed from the training data)
    from hwm.maze.pldm import load_pldm
    from hwm.training import WindowStream

    low, _ = load_pldm(tmp_path / "pldm" / "model.npz")
    stream = WindowStream([a.file("episodes.npz") for a in ctx.inputs["datagen"]], 17, 64, seed=3)
    act = low.normalize_action(torch.from_numpy(stream.batch(0)["action"]))  # (64, 16, 2)
    with torch.no_grad():
        codes = model.macro_actions(act.reshape(64, 4, 4, 2)).flatten(0, 1).numpy()
    inside = ((codes >= lo) & (codes <= hi)).mean(axis=0)
    assert inside.min() >= 0.9  # fresh windows: close to the 96% of the training codes
    assert min(d["macro_bounds"]["fraction_inside_per_dim"]) >= 0.96
    assert set(d["highlevel_vs_lowlevel"]) >= {"highlevel_err", "lowlevel_err", "crossover_horizon"}


def test_concat_and_variable_spacing_variants_train_through_same_interface(tmp_path):
    ctx, p, _ = _run_hwm(tmp_path, "concat", steps=15, action_mode="concat")
    model, _ = hl.load_hwm(ctx.out / "model.npz")
    assert model.action_encoder is None and model.code_low.shape == (8,)  # stride 4 x 2 actions
    m = np.load(ctx.out / "metrics.npz")
    assert m["loss"][-3:].mean() < m["loss"][:3].mean()
    ctx, p, _ = _run_hwm(tmp_path, "variable", steps=15, variable_spacing=True, min_stride=2)
    model, _ = hl.load_hwm(ctx.out / "model.npz")
    assert model.cfg.variable_spacing and model.cfg.chunk_input_dim == 4 * 2 + 4
    z = model.rollout(torch.randn(2, 10, 16, 16), model.macro_actions(torch.randn(2, 3, 4, 2), torch.ones(2, 3, 4)))
    assert z.shape == (2, 3, 10, 16, 16)
