"""Train the HWM high-level model (macro-action encoder A_psi + predictor F^(2)) over the frozen
PLDM latent.

deps: `train_pldm` (frozen encoder, shared state space), `datagen` (training shards), `stats`;
optional `probegen` (held-out episodes for the diagnostics; else a training shard is used).
outs: `model.npz` (hwm.maze.highlevel.load_hwm; includes `macro_low` / `macro_high`, the
per-dimension 2nd-98th percentile of training macro-actions), `metrics.npz`, `diagnostics.json`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from stages.api import JobContext


@dataclass
class Params:
    stride: int = 10  # primitive steps between waypoints (the paper's 10; the stride ablation sweeps it)
    n_waypoints: int = 6  # high-level steps per training window (window = stride * n + 1 frames)
    action_mode: str = "macro"  # "macro" (learned A_psi) or "concat" (primitive chunk, ablation)
    variable_spacing: bool = False  # random waypoint spacing in [min_stride, stride] (Push-T/Franka style)
    min_stride: int = 4  # smallest spacing when variable_spacing
    macro_dim: int = 8  # macro-action dimension
    substeps: int = 1  # keypoint high level: map-aware pieces per macro-step (hwm.maze.keypoint)
    glimpse: int = 11  # keypoint high level: glimpse grid side
    glimpse_span: float = 2.5  # keypoint high level: glimpse half-width in cells
    kernel: int = 0  # F^(2) conv kernel (0 = 5 over the paper latent, 3 over the CPU latent)
    steps: int = 600  # optimiser steps (~3-5 min at batch 32 on one core over the cpu latent)
    batch_size: int = 32  # windows per step (paper: 128)
    lr: float = 0.0088  # peak learning rate
    weight_decay: float = 1e-6
    warmup_frac: float = 0.1
    final_lr_frac: float = 0.001
    obs_coeff: float = 2.42  # observation-channel MSE weight
    proprio_coeff: float = 2.42  # velocity-plane MSE weight
    bounds_batches: int = 20  # batches of training codes for the percentile bounds
    bounds_percentiles: tuple = (2.0, 98.0)  # per-dimension macro-action range kept for planning
    shards_in_memory: int = 4
    ckpt_every: int = 100
    diag_starts: int = 128  # windows for the high- vs low-level prediction comparison


def run(p: Params, ctx: JobContext) -> dict:
    import hashlib
    import json
    import time

    import numpy as np
    import torch
    import torch.nn.functional as F

    from hwm.maze import diagnostics as diag
    from hwm.maze import highlevel as hl
    from hwm.models.common import count_params
    from hwm.maze.pldm import load_pldm
    from hwm.training import OptimConfig, WindowStream, resolve_device, seed_everything, train_loop

    torch.set_num_threads(max(1, ctx.threads))
    device = resolve_device(ctx.device)  # the job's device (hwm run --device / a worker's own), never a param
    seed_everything(ctx.seed)

    low, low_meta = load_pldm(ctx.one("train_pldm").file("model.npz"), map_location=device)
    low.requires_grad_(False)

    def low_digest() -> str:
        h = hashlib.sha256()
        for k, v in sorted(low.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().numpy().tobytes())
        return h.hexdigest()

    digest_before = low_digest()
    common = dict(chunk_len=p.stride, macro_dim=p.macro_dim, action_mode=p.action_mode,
                  variable_spacing=p.variable_spacing)
    if getattr(low.cfg, "kind", "") == "keypoint":
        cfg = hl.keypoint_config(low.cfg, substeps=p.substeps, glimpse=p.glimpse, glimpse_span=p.glimpse_span,
                                 **common)
    else:
        paper_latent = low.cfg.latent_size >= 32
        make_cfg = hl.config_for if paper_latent else hl.cpu_config
        cfg = make_cfg(low.cfg, kernel=p.kernel or (5 if paper_latent else 3), **common)
    model = hl.HWM(cfg).to(device)
    C, P = low.obs_channels, low.cfg.proprio_dim

    window = p.stride * p.n_waypoints + 1
    shards = [a.file("episodes.npz") for a in ctx.inputs["datagen"]]
    stream = WindowStream(shards, window, p.batch_size, ctx.seed, p.shards_in_memory, keys=("obs", "qvel", "action"))

    def waypoint_batch(step: int, rng_tag: int = 0):
        """-> z waypoints (B, N+1, C+P, h, w), chunks (B, N, stride, A), mask (B, N, stride)."""
        spacing = None
        if p.variable_spacing:
            rng = np.random.default_rng([ctx.seed % (2**63), 11, rng_tag, step])
            spacing = rng.integers(p.min_stride, p.stride + 1, (p.batch_size, p.n_waypoints))
        return hl.waypoint_batch(stream.batch(step), low, p.n_waypoints, p.stride, spacing, device)

    def step_loss(step: int):
        z, chunks, mask = waypoint_batch(step)
        codes = model.macro_actions(chunks, mask)  # (B, N, code_dim)
        z_hat = model.rollout(z[:, 0], codes)  # (B, N, C+P, h, w)
        terms = {"obs": F.mse_loss(z_hat[:, :, :C], z[:, 1:, :C]),  # the velocity follows the C observation entries
                 "proprio": F.mse_loss(z_hat[:, :, C:C + P], z[:, 1:, C:C + P])}
        loss = p.obs_coeff * terms["obs"] + p.proprio_coeff * terms["proprio"]
        return loss, {k: v.detach() for k, v in terms.items()}

    opt_cfg = OptimConfig(lr=p.lr, weight_decay=p.weight_decay, warmup_frac=p.warmup_frac,
                          final_lr_frac=p.final_lr_frac, steps=p.steps)
    ctx.log.info("HWM: %d params (%s), window %d", count_params(model), p.action_mode, window)
    t0 = time.perf_counter()
    model.train()
    metrics = train_loop(step_loss, {"model": model}, list(model.parameters()), opt_cfg,
                         ckpt_path=ctx.scratch / "checkpoint.npz", ckpt_every=p.ckpt_every,
                         progress=lambda f, m="": ctx.progress(0.85 * f, m), log=ctx.log.info, device=device)
    train_s = time.perf_counter() - t0
    model.eval()
    with open(ctx.out / "metrics.npz", "wb") as f:
        np.savez(f, **metrics)

    # --- macro-action bounds: per-dimension percentiles of training codes ---
    ctx.progress(0.85, "macro-action bounds")
    with torch.no_grad():
        codes = torch.cat([model.macro_actions(*waypoint_batch(s, rng_tag=1)[1:]).flatten(0, 1)
                           for s in range(p.bounds_batches)]).cpu().numpy()  # (n, code_dim)
    # 'lower' / 'higher' order statistics: the range provably holds >= 96% of the codes per dim
    lo = np.percentile(codes, p.bounds_percentiles[0], axis=0, method="lower")
    hi = np.percentile(codes, p.bounds_percentiles[1], axis=0, method="higher")
    model.code_low.copy_(torch.from_numpy(lo.astype(np.float32)))
    model.code_high.copy_(torch.from_numpy(hi.astype(np.float32)))
    inside = float(np.mean(np.all((codes >= lo) & (codes <= hi), axis=1)))
    inside_per_dim = np.mean((codes >= lo) & (codes <= hi), axis=0).tolist()

    # --- diagnostics: m high-level steps vs m*stride low-level steps ---
    ctx.progress(0.9, "diagnostics")
    model_cpu, low_cpu = model.to("cpu"), low.to("cpu")
    held = ctx.inputs.get("probegen") or ctx.inputs["datagen"][-1:]
    with np.load(held[0].file("episodes.npz"), allow_pickle=False) as d:
        ep = {k: d[k][:64] for k in ("obs", "qvel", "action")}
    E, T1 = ep["qvel"].shape[:2]
    z_ep = diag.encode_frames(low_cpu, ep["obs"].reshape(E * T1, *ep["obs"].shape[2:]), ep["qvel"].reshape(E * T1, 2))
    z_ep = z_ep.unflatten(0, (E, T1))
    actions = low_cpu.normalize_action(torch.from_numpy(ep["action"]))
    n_wp = min(p.n_waypoints, (T1 - 1) // p.stride)
    versus = diag.highlevel_vs_lowlevel(low_cpu, model_cpu, z_ep, actions, p.stride, n_wp,
                                        n_starts=p.diag_starts, seed=ctx.seed % (2**31))
    unchanged = low_digest() == digest_before
    if not unchanged:
        raise RuntimeError("low-level weights changed during high-level training")
    report = {
        "params": count_params(model),
        "config": json.loads(cfg.to_json()),
        "train_seconds": train_s,
        "final": {k: float(np.mean(v[-max(1, p.steps // 20):])) for k, v in metrics.items() if k not in ("step", "lr", "step_s")},
        "macro_bounds": {"low": lo.tolist(), "high": hi.tolist(), "fraction_inside_all_dims": inside,
                         "fraction_inside_per_dim": inside_per_dim, "n_codes": int(len(codes))},
        "highlevel_vs_lowlevel": versus,
        "lowlevel_digest": digest_before,
        "lowlevel_unchanged": unchanged,
    }
    (ctx.out / "diagnostics.json").write_text(json.dumps(report, indent=1))
    hl.save_hwm(ctx.out / "model.npz", model_cpu, meta={"stage": ctx.stage, "key": ctx.key, "params": asdict(p),
                                                       "lowlevel_key": ctx.one("train_pldm").key,
                                                       "lowlevel_digest": digest_before})
    ctx.progress(1.0, "done")
    return {
        "final_loss": report["final"]["loss"],
        "train_seconds": round(train_s, 1),
        "crossover_horizon": versus["crossover_horizon"],
        "highlevel_err": versus["highlevel_err"],
        "lowlevel_err": versus["lowlevel_err"],
    }
