"""Stage `franka_train_wm`: the Franka low-level world model (hwm.franka.wm) from the play data's
pixels and the arm's proprioception (the end effector and the gripper; no object state).

The recipe (a keypoint autoencoder, frozen; then the predictor on its latent) is
hwm.franka.train_lowlevel's. Both phases resume after a kill.

deps: `franka_datagen` (training shards), `franka_valgen` (held-out play for the diagnostics).
outs: `model.npz` (hwm.franka.wm.load_franka_wm), `metrics.npz` (per-step losses, phase 2's
prefixed `predictor/`), `diagnostics.json`:
- `probe`: a linear read-out of the cube's position and the drawer's opening from the keypoints
  on held-out frames (mean error in metres, beside the error of predicting the mean);
- `prediction`: the keypoints' error after 1..horizon steps on held-out windows beside "nothing moves";
- `encoder_restarts`: with `ae_restarts` > 1, each candidate's cube read-out after `restart_steps`
  (fit and scored on disjoint training episodes) and the one chosen.
"""
from __future__ import annotations

from dataclasses import asdict

from hwm.franka.recipes import LowLevelTraining as Params  # the stage's params, typed in one place
from stages.api import JobContext
from stages.training import write_training


def run(p: Params, ctx: JobContext) -> dict:
    import torch

    from hwm.franka.train_lowlevel import load_play, train_lowlevel
    from hwm.franka.wm import save_franka_wm
    from hwm.training import seed_everything

    torch.set_num_threads(max(1, ctx.threads))
    seed_everything(ctx.seed)
    train = load_play([a.file("episodes.npz") for a in ctx.inputs["franka_datagen"]])
    val = load_play([a.file("episodes.npz") for a in ctx.inputs["franka_valgen"]])
    model, metrics, report = train_lowlevel(p, train, val, ctx.seed, ctx.scratch, progress=ctx.progress,
                                            log=ctx.log.info)
    write_training(ctx, metrics, report,
                   lambda path: save_franka_wm(path, model, {"stage": ctx.stage, "key": ctx.key, "params": asdict(p)}))
    probe = report["probe"]
    return {"cube_probe_cm": round(100 * probe["cube_m"], 2), "cube_mean_cm": round(100 * probe["cube_mean_m"], 2),
            "pred_vs_copy": report["prediction"]["ratio"], "train_seconds": round(report["train_seconds"], 1)}
