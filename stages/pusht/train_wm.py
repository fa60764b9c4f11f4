"""Stage `pusht_train_wm`: the Push-T low-level world model (hwm.pusht.wm) from pixels.

The recipe (an autoencoder, frozen; then the predictor on its latent) is hwm.pusht.train_lowlevel's:
`encoder: pose` reads the block's pose (hwm.pusht.pose), `encoder: keypoints` K keypoints
(hwm.pusht.wm; docs/experiments.md compares them). Both phases resume after a kill.

deps: `pusht_datagen` (training shards), `pusht_valgen` (held-out episodes for the diagnostics).
outs: `model.npz` (hwm.pusht.wm.load_pusht_wm), `metrics.npz` (per-step losses, phase 2's
prefixed `predictor/`), `diagnostics.json`:
- `probe`: how much of the block's pose an affine map reads from the block's channel on held-out
  frames (R² of block x, y, cos and sin of the angle; mean position and angle errors);
- `prediction`: the predictor's keypoint error after 1..horizon planned steps on held-out
  windows, beside "nothing moves" (copy).
"""
from __future__ import annotations

from dataclasses import asdict

from hwm.pusht.recipes import LowLevelTraining as Params  # the stage's params, typed in one place
from stages.api import JobContext
from stages.training import write_training


def run(p: Params, ctx: JobContext) -> dict:
    import torch

    from hwm.pusht import wm
    from hwm.pusht.train_lowlevel import train_lowlevel
    from hwm.pusht.training import load_episodes
    from hwm.training import seed_everything

    torch.set_num_threads(max(1, ctx.threads))
    seed_everything(ctx.seed)
    train = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_datagen"]])
    val = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_valgen"]])
    model, metrics, report = train_lowlevel(p, train, val, ctx.seed, ctx.scratch, progress=ctx.progress,
                                            log=ctx.log.info)
    write_training(ctx, metrics, report,
                   lambda path: wm.save_pusht_wm(path, model, {"stage": ctx.stage, "key": ctx.key, "params": asdict(p)}))
    probe = report["probe"]
    return {"block_pos_err": probe["block_pos_err"], "block_angle_err_deg": probe["block_angle_err_deg"],
            "pred_vs_copy": report["prediction"]["ratio"], "train_seconds": round(report["train_seconds"], 1)}
