"""Stage `pusht_train_hwm`: the HWM high level for Push-T (hwm.pusht.highlevel) over the
frozen low level's latent: a macro-action encoder A_psi (dimension 4, the paper's) and the
high-level predictor F2, trained on random segments of N waypoints.

deps: `pusht_train_wm` (frozen encoder: the state space), `pusht_datagen` (training shards),
`pusht_valgen` (held-out episodes for the diagnostics).
outs: `model.npz` (hwm.pusht.highlevel.load_pusht_hwm; `code_low` / `code_high` hold the
per-dimension 2nd-98th percentile of training macro-actions, the planner's box), `metrics.npz`,
`diagnostics.json` (held-out waypoint error after 1..N-1 macro-steps beside "nothing moves").
"""
from __future__ import annotations

from dataclasses import asdict

from hwm.pusht.recipes import HighLevelTraining as Params  # the stage's params, typed in one place
from stages.api import JobContext
from stages.training import write_training


def run(p: Params, ctx: JobContext) -> dict:
    import torch

    from hwm.pusht import highlevel as hl
    from hwm.pusht.train_highlevel import train_highlevel
    from hwm.pusht.training import load_episodes
    from hwm.pusht.wm import load_pusht_wm
    from hwm.training import seed_everything

    torch.set_num_threads(max(1, ctx.threads))
    seed_everything(ctx.seed)
    low, _ = load_pusht_wm(ctx.one("pusht_train_wm").file("model.npz"))
    train = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_datagen"]])
    val = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_valgen"]])
    model, metrics, report = train_highlevel(p, low, train, val, ctx.seed, ctx.scratch, progress=ctx.progress,
                                             log=ctx.log.info)
    write_training(ctx, metrics, report,
                   lambda path: hl.save_pusht_hwm(path, model, {"stage": ctx.stage, "key": ctx.key, "params": asdict(p)}))
    return {"pred_vs_copy": round(report["prediction"]["ratio"], 4), "train_seconds": round(report["train_seconds"], 1)}
