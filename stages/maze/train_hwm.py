"""Train the HWM high-level model (macro-action encoder A_psi + predictor F^(2)) over the frozen
PLDM latent.

deps: `train_pldm` (frozen encoder, shared state space), `datagen` (training shards), `stats`;
optional `probegen` (held-out episodes for the diagnostics; else a training shard is used).
outs: `model.npz` (hwm.maze.highlevel.load_hwm; includes `macro_low` / `macro_high`, the
per-dimension 2nd-98th percentile of training macro-actions), `metrics.npz`, `diagnostics.json`.
"""
from __future__ import annotations

from dataclasses import asdict

from hwm.maze.recipes import HighLevelTraining as Params  # the stage's params, typed in one place
from stages.api import JobContext
from stages.training import write_training


def run(p: Params, ctx: JobContext) -> dict:
    import torch

    from hwm.maze import highlevel as hl
    from hwm.maze.pldm import load_pldm
    from hwm.maze.train_highlevel import train_highlevel
    from hwm.training import resolve_device, seed_everything

    torch.set_num_threads(max(1, ctx.threads))
    device = resolve_device(ctx.device)  # the job's device (hwm run --device / a worker's own), never a param
    seed_everything(ctx.seed)
    low, _ = load_pldm(ctx.one("train_pldm").file("model.npz"), map_location=device)
    held = ctx.inputs.get("probegen") or ctx.inputs["datagen"][-1:]
    model, metrics, report = train_highlevel(p, low, [a.file("episodes.npz") for a in ctx.inputs["datagen"]],
                                             held[0].file("episodes.npz"), ctx.seed, device, ctx.scratch,
                                             progress=ctx.progress, log=ctx.log.info)
    write_training(ctx, metrics, report, lambda path: hl.save_hwm(path, model, meta={
        "stage": ctx.stage, "key": ctx.key, "params": asdict(p), "lowlevel_key": ctx.one("train_pldm").key,
        "lowlevel_digest": report["lowlevel_digest"]}))
    versus = report["highlevel_vs_lowlevel"]
    return {
        "final_loss": report["final"]["loss"],
        "train_seconds": round(report["train_seconds"], 1),
        "crossover_horizon": versus["crossover_horizon"],
        "highlevel_err": versus["highlevel_err"],
        "lowlevel_err": versus["lowlevel_err"],
    }
