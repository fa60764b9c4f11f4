"""Stage `franka_train_hwm`: the Franka HWM high level (hwm.franka.highlevel: 4-D macro-actions over
N = 3 waypoints with a random middle one) over the frozen learned low level's latent.

deps: `franka_train_wm` (the frozen encoder: the state space), `franka_datagen` (training shards),
`franka_valgen` (held-out play for the diagnostics).
outs: `model.npz` (hwm.franka.highlevel.load_franka_hwm; `code_low` / `code_high`: the planner's
box), `metrics.npz`, `diagnostics.json` (held-out waypoint error beside "nothing moves").
"""
from __future__ import annotations

from dataclasses import asdict

from hwm.franka.recipes import HighLevelTraining as Params  # the stage's params, typed in one place
from stages.api import JobContext
from stages.training import write_training


def run(p: Params, ctx: JobContext) -> dict:
    import torch

    from hwm.franka.highlevel import save_franka_hwm
    from hwm.franka.train_highlevel import train_highlevel
    from hwm.franka.train_lowlevel import load_play
    from hwm.franka.wm import load_franka_wm
    from hwm.training import seed_everything

    torch.set_num_threads(max(1, ctx.threads))
    seed_everything(ctx.seed)
    low, _ = load_franka_wm(ctx.one("franka_train_wm").file("model.npz"))
    train = load_play([a.file("episodes.npz") for a in ctx.inputs["franka_datagen"]])
    val = load_play([a.file("episodes.npz") for a in ctx.inputs["franka_valgen"]])
    model, metrics, report = train_highlevel(p, low, train, val, ctx.seed, ctx.scratch, progress=ctx.progress,
                                             log=ctx.log.info)
    write_training(ctx, metrics, report,
                   lambda path: save_franka_hwm(path, model, {"stage": ctx.stage, "key": ctx.key, "params": asdict(p)}))
    return {"pred_vs_copy": report["prediction"]["ratio"], "train_seconds": round(report["train_seconds"], 1)}
