"""Train the PLDM low-level world model (encoder + predictor) and check its latent is plannable.

deps: `datagen` (training shards), `stats` (normalisation), `probegen` (held-out layouts: prober,
cost curve, prediction error); optional `layouts` (exact walls for the grid distances; without
it the walls are inferred from the cells the probe episodes visit).
outs: `model.npz` (weights + config + stats, see hwm.maze.pldm.load_pldm), `metrics.npz`
(per-step losses; phase-2 ones prefixed `predictor/`), `diagnostics.json`.

Phase 1 is the PLDM objective (encoder + predictor jointly). Phase 2 (`predictor_steps` > 0, a
CPU-profile addition, not in the paper) freezes the encoder and trains only the predictor on its
rollout error relative to "the latent stays the same": a short joint run leaves the predictor no
better than that baseline (measured), which makes planning blind.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from stages.api import JobContext


@dataclass
class Params:
    arch: str = "keypoint"  # "paper" (98x98 -> 16x43x43), "cpu" (64x64 -> 8x16x16), hwm.maze.pldm.CONFIGS,
    # or "keypoint" (64x64 -> keypoint + layout map, hwm.maze.keypoint: the CPU default, the one that plans)
    latent_channels: int = 0  # override the latent channel count C (0 = the arch's)
    latent_blur: float = -1.0  # fixed Gaussian blur of the latent, std in latent px (-1 = the arch's)
    steps: int = 1000  # optimiser steps (~10 min at batch 32 on one core for the cpu arch)
    batch_size: int = 32  # windows per step (paper: 128)
    window: int = 15  # frames per window (14 actions; rollout from frame 1)
    lr: float = 0.0088  # peak learning rate (the released code's batch-scaled value)
    weight_decay: float = 1e-6
    warmup_frac: float = 0.1  # linear warm-up fraction, then cosine
    final_lr_frac: float = 0.001  # cosine floor as a fraction of the peak
    # the PLDM objective's coefficients (the keypoint arch has its own, hwm.maze.keypoint.keypoint_loss)
    gamma_roll: float = 1.0  # rollout prediction weight
    gamma_tf: float = 0.0  # teacher-forcing weight
    std_coeff: float = 29.41  # VICReg std (alpha)
    cov_coeff: float = 17.87  # VICReg covariance (beta)
    std_time_coeff: float = 2.92  # temporal std (lambda)
    idm_coeff: float = 4.81  # fixed-head inverse dynamics (omega)
    proprio_coeff: float = 2.42  # velocity-plane prediction
    distance: str = "mse"  # "mse" (code) or "l1" (paper text)
    predictor_steps: int = 300  # phase 2: predictor-only steps on the frozen encoder, loss relative to copy (0 = off, as the paper)
    predictor_lr: float = 0.003  # phase 2 peak learning rate (warm-up + cosine)
    shards_in_memory: int = 4  # training shards held in RAM at once
    ckpt_every: int = 100  # checkpoint into ctx.scratch every N steps
    channels_last: bool = True  # NHWC conv layout (faster on CPU for these convs)
    probe_episodes: int = 100  # probe episodes used by the diagnostics (memory bound)
    prober_steps: int = 600  # Adam steps (batch 256) of the conv position prober
    d_max: int = 8  # cost-vs-distance curve for d = 1..d_max grid cells
    min_rise: float = 1.5  # plannable iff the curve strictly rises and cost(d_max) >= min_rise * cost(1)
    pred_horizon: int = 30  # horizon of the prediction-error-vs-horizon diagnostic
    max_random_better: float = 0.2  # "sees actions" (reported, no longer the gate): at most this fraction of random
    # action sequences ranked closer to where the recorded ones led (hwm.maze.diagnostics.action_discrimination; 0.5 = blind)
    # the plannable verdict (hwm.maze.diagnostics.closed_loop_check): flat MPPI with the model on `closed_loop_trials` goals
    # 1-4 cells away on the probe layouts must reach `min_share` of what the simulator as world model reaches, and
    # more than chance (0 trials = the old proxy: the cost rises with distance and the model sees its actions)
    closed_loop_trials: int = 10
    closed_loop_steps: int = 150
    min_share: float = 0.75
    require_plannable: bool = False  # fail the job when the latent is not plannable
    # keypoint arch only (hwm.maze.keypoint.keypoint_loss): heatmap-spread weight, ramped in
    # linearly over `spread_ramp` steps from step `spread_start` (after the idm term found the body)
    spread_coeff: float = 0.05
    spread_start: int = 100
    spread_ramp: int = 100
    # ... and scaled by (1 - idm / spread_idm_found)+: off until the keypoint follows the body (0: no gate)
    spread_idm_found: float = 0.5


def run(p: Params, ctx: JobContext) -> dict:
    import json
    import time

    import numpy as np
    import torch

    from hwm.maze.diagnostics import lowlevel_diagnostics
    from hwm.maze.env import RenderSpec
    from hwm.models.common import count_params
    from hwm.maze.pldm import save_pldm
    from hwm.maze.pldm_objective import predictor_finetune_loss
    from hwm.training import OptimConfig, WindowStream, resolve_device, seed_everything, train_loop

    torch.set_num_threads(max(1, ctx.threads))
    device = resolve_device(ctx.device)  # the job's device (hwm run --device / a worker's own), never a param
    seed_everything(ctx.seed)

    stats = json.loads(ctx.one("stats").file("stats.json").read_text())
    render = RenderSpec.from_dict(stats.get("render"), "stats.json")
    for a in ctx.inputs["probegen"]:  # the diagnostics put probe frames beside training frames
        RenderSpec.from_dict(a.summary.get("render"), f"probegen {a.key[:12]}").require_same(
            render, "the probe data", "the training data")
    model, loss_fn = build_model(p, stats, ctx.seed, device)
    cfg = model.cfg

    shards = [a.file("episodes.npz") for a in ctx.inputs["datagen"]]
    stream = WindowStream(shards, p.window, p.batch_size, ctx.seed, p.shards_in_memory,
                          keys=("obs", "qvel", "action"))
    res = stream.batch(0)["obs"].shape[2]
    if res != cfg.image_size:
        raise ValueError(f"arch {p.arch!r} expects {cfg.image_size}x{cfg.image_size} frames, data has {res}")

    def batch_tensors(step: int):
        b = stream.batch(step)
        obs = model.normalize_obs(torch.from_numpy(b["obs"]).to(device))  # (B, L, 3, H, W)
        vel = model.normalize_vel(torch.from_numpy(b["qvel"]).to(device))  # (B, L, 2)
        act = model.normalize_action(torch.from_numpy(b["action"]).to(device))  # (B, L-1, 2)
        return obs, vel, act

    def step_loss(step: int):
        return loss_fn(step, *batch_tensors(step))

    opt_cfg = OptimConfig(lr=p.lr, weight_decay=p.weight_decay, warmup_frac=p.warmup_frac,
                          final_lr_frac=p.final_lr_frac, steps=p.steps)
    ctx.log.info("PLDM %s: encoder %d + predictor %d params, %d shards, %d steps/epoch", p.arch,
                 count_params(model.encoder), count_params(model.predictor), len(shards), stream.steps_per_epoch())
    phase2_steps = p.predictor_steps if p.arch != "keypoint" else 0
    t0 = time.perf_counter()
    model.train()
    metrics = train_loop(step_loss, {"model": model}, list(model.parameters()), opt_cfg,
                         ckpt_path=ctx.scratch / "checkpoint.npz", ckpt_every=p.ckpt_every,
                         progress=lambda f, m="": ctx.progress(0.9 * f * p.steps / (p.steps + phase2_steps), m),
                         log=ctx.log.info, device=device)
    frames_per_s = p.batch_size * p.window / float(np.median(metrics["step_s"]))
    if phase2_steps > 0:  # phase 2: frozen encoder, predictor only (different batches: offset steps)
        ctx.log.info("phase 2: %d predictor-only steps", p.predictor_steps)
        model.encoder.requires_grad_(False)
        pred_cfg = OptimConfig(lr=p.predictor_lr, weight_decay=p.weight_decay, warmup_frac=p.warmup_frac,
                               final_lr_frac=p.final_lr_frac, steps=p.predictor_steps)
        pred_metrics = train_loop(lambda s: predictor_finetune_loss(model, *batch_tensors(p.steps + s)),
                                  {"model": model}, list(model.predictor.parameters()), pred_cfg,
                                  ckpt_path=ctx.scratch / "checkpoint_predictor.npz", ckpt_every=p.ckpt_every,
                                  progress=lambda f, m="": ctx.progress(0.9 * (p.steps + f * p.predictor_steps) / (p.steps + p.predictor_steps), m),
                                  log=ctx.log.info, device=device)
        metrics.update({f"predictor/{k}": v for k, v in pred_metrics.items()})
    train_s = time.perf_counter() - t0
    model.eval()
    with open(ctx.out / "metrics.npz", "wb") as f:
        np.savez(f, **metrics)

    # --- diagnostics on held-out layouts ---
    ctx.progress(0.9, "diagnostics")
    model_cpu = model.to("cpu").to(memory_format=torch.contiguous_format)
    probe = [np.load(a.file("episodes.npz"), allow_pickle=False) for a in ctx.inputs["probegen"]]
    walls_by_name = None
    if ctx.inputs.get("layouts"):
        from hwm.maze.layouts import to_walls

        lay = json.loads(ctx.one("layouts").file("layouts.json").read_text())
        walls_by_name = {n: to_walls(r) for split in ("train", "test") for n, r in lay[split].items()}
    report = lowlevel_diagnostics(model_cpu, probe, p, walls_by_name, ctx.seed, render)
    report.update({
        "params": {"encoder": count_params(model.encoder), "predictor": count_params(model.predictor)},
        "config": json.loads(cfg.to_json()),
        "train_seconds": train_s,
        "frames_per_s": frames_per_s,
        "final": {k: float(np.mean(v[-max(1, len(v) // 20):])) for k, v in metrics.items()
                  if k.split("/")[-1] not in ("step", "lr", "step_s")},
    })
    (ctx.out / "diagnostics.json").write_text(json.dumps(report, indent=1))
    meta = {"stage": ctx.stage, "key": ctx.key, "params": asdict(p), "plannable": report["plannable"]}
    if p.arch == "keypoint":
        from hwm.maze.keypoint import save_keypoint

        save_keypoint(ctx.out / "model.npz", model_cpu, meta)
    else:
        save_pldm(ctx.out / "model.npz", model_cpu, meta)
    warnings = []
    if not report["plannable"]:
        cl = report["closed_loop"] or {}
        warnings.append(
            f"not plannable: flat MPPI with it reached {cl.get('learned')} of goals 1-4 cells away (chance "
            f"{cl.get('random')}, the simulator {cl.get('oracle')}); sweep results on it are near chance "
            "(see its diagnostics.json, or `hwm report`)")
        ctx.log.warning("%s; cost vs distance rises: %s; random action sequences ranked better: %s", warnings[0],
                        report["cost_rises"], report["action_discrimination"]["random_better_fraction"])
        if p.require_plannable:
            raise RuntimeError("the model is not plannable (closed-loop success near goals below the share of the "
                               "simulator's it needs); see diagnostics.json")
    ctx.progress(1.0, "done")
    return {
        "warnings": warnings,  # printed by `hwm run` at the end of the run
        "plannable": report["plannable"],
        "prober_test_err_cells": report["prober"]["test_err_cells"],
        "cost_vs_distance": report["cost_vs_distance"]["cost"],
        "one_step_ratio": report["one_step"]["ratio"],
        "beats_copy_until": report["prediction"]["beats_copy_until"],
        "random_better_fraction": report["action_discrimination"]["random_better_fraction"],
        "closed_loop": report["closed_loop"],
        "final_loss": report["final"]["loss"],
        "train_seconds": round(train_s, 1),
        "frames_per_s": round(frames_per_s, 1),
    }


def build_model(p: Params, stats: dict, seed: int, device: str):
    """-> (model on device, loss_fn(step, obs, vel, act) -> (loss, terms)) for the chosen arch."""
    import torch

    from hwm.maze.pldm import CONFIGS, PLDM
    from hwm.maze.pldm_objective import FixedInverseDynamicsHead, PLDMLossConfig, pldm_loss

    norm = {k: stats[k] for k in ("obs_mean", "obs_std", "action_mean", "action_std", "vel_mean", "vel_std")}
    if p.arch == "keypoint":
        from hwm.maze.keypoint import KeypointWM, keypoint_loss, maze_config, spread_schedule

        model = KeypointWM(maze_config(), stats=norm).to(device)
        return model, lambda step, obs, vel, act: keypoint_loss(
            model, obs, vel, act, spread_coeff=spread_schedule(step, p.spread_start, p.spread_ramp, p.spread_coeff),
            idm_found=p.spread_idm_found)
    if p.arch not in CONFIGS:
        raise ValueError(f"arch must be 'keypoint' or one of {sorted(CONFIGS)}, got {p.arch!r}")
    cfg = CONFIGS[p.arch]()
    if p.latent_channels:
        layers = list(cfg.encoder_layers)
        layers[-1] = (p.latent_channels,) + tuple(layers[-1][1:])
        cfg.encoder_layers = tuple(layers)
    if p.latent_blur >= 0:
        cfg.latent_blur = p.latent_blur
    model = PLDM(cfg, stats=norm).to(device)
    if p.channels_last:
        model.to(memory_format=torch.channels_last)
    idm_head = FixedInverseDynamicsHead(cfg.latent_channels, cfg.action_dim, seed=seed % (2**31)).to(device)
    loss_cfg = PLDMLossConfig(gamma_roll=p.gamma_roll, gamma_tf=p.gamma_tf, std_coeff=p.std_coeff,
                              cov_coeff=p.cov_coeff, std_time_coeff=p.std_time_coeff, idm_coeff=p.idm_coeff,
                              proprio_coeff=p.proprio_coeff, distance=p.distance)
    return model, lambda step, obs, vel, act: pldm_loss(model, obs, vel, act, loss_cfg, idm_head)
