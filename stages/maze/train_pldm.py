"""Train the PLDM low-level world model (encoder + predictor) and check its latent is plannable.

deps: `datagen` (training shards), `stats` (normalisation), `probegen` (held-out layouts: prober,
cost curve, prediction error); optional `layouts` (exact walls for the grid distances; without
it the walls are inferred from the cells the probe episodes visit).
outs: `model.npz` (weights + config + stats, see hwm.maze.pldm.load_pldm), `metrics.npz`
(per-step losses; phase-2 ones prefixed `predictor/`), `diagnostics.json`.

The recipe (two phases, the plannable verdict) is hwm.maze.train_lowlevel's.
"""
from __future__ import annotations

from dataclasses import asdict

from hwm.maze.recipes import LowLevelTraining as Params  # the stage's params, typed in one place
from stages.api import JobContext
from stages.training import write_training


def run(p: Params, ctx: JobContext) -> dict:
    import json

    import numpy as np
    import torch

    from hwm.maze.env import RenderSpec
    from hwm.maze.pldm import save_pldm
    from hwm.maze.train_lowlevel import train_lowlevel
    from hwm.training import resolve_device, seed_everything

    torch.set_num_threads(max(1, ctx.threads))
    device = resolve_device(ctx.device)  # the job's device (hwm run --device / a worker's own), never a param
    seed_everything(ctx.seed)
    stats = json.loads(ctx.one("stats").file("stats.json").read_text())
    render = RenderSpec.from_dict(stats.get("render"), "stats.json")
    for a in ctx.inputs["probegen"]:  # the diagnostics put probe frames beside training frames
        RenderSpec.from_dict(a.summary.get("render"), f"probegen {a.key[:12]}").require_same(
            render, "the probe data", "the training data")
    walls_by_name = None
    if ctx.inputs.get("layouts"):
        from hwm.maze.layouts import to_walls

        lay = json.loads(ctx.one("layouts").file("layouts.json").read_text())
        walls_by_name = {n: to_walls(r) for split in ("train", "test") for n, r in lay[split].items()}
    probe = [np.load(a.file("episodes.npz"), allow_pickle=False) for a in ctx.inputs["probegen"]]
    model, metrics, report = train_lowlevel(p, stats, [a.file("episodes.npz") for a in ctx.inputs["datagen"]], probe,
                                            walls_by_name, ctx.seed, device, ctx.scratch, render,
                                            progress=ctx.progress, log=ctx.log.info)
    from hwm.maze.keypoint import save_keypoint

    meta = {"stage": ctx.stage, "key": ctx.key, "params": asdict(p), "plannable": report["plannable"]}
    save = save_keypoint if p.arch == "keypoint" else save_pldm
    warnings = [] if report["plannable"] else [_not_plannable(p, report, ctx)]  # before the files: it may raise
    write_training(ctx, metrics, report, lambda path: save(path, model, meta))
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
        "train_seconds": round(report["train_seconds"], 1),
        "frames_per_s": round(report["frames_per_s"], 1),
    }


def _not_plannable(p: Params, report: dict, ctx: JobContext) -> str:
    """The run's warning for a latent that failed the plannable check (or the job's error when required)."""
    cl = report["closed_loop"] or {}
    warning = (f"not plannable: flat MPPI with it reached {cl.get('learned')} of goals 1-4 cells away (chance "
               f"{cl.get('random')}, the simulator {cl.get('oracle')}); sweep results on it are near chance "
               "(see its diagnostics.json, or `hwm report`)")
    ctx.log.warning("%s; cost vs distance rises: %s; random action sequences ranked better: %s", warning,
                    report["cost_rises"], report["action_discrimination"]["random_better_fraction"])
    if p.require_plannable:
        raise RuntimeError("the model is not plannable (closed-loop success near goals below the share of the "
                           "simulator's it needs); see diagnostics.json")
    return warning
