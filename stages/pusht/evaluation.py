"""Push-T's evaluation job for the template (stages/evaluation.py), shared by `pusht_sweep` (the
simulator and chance) and `pusht_plan` (the learned models) once their planner is built."""
from __future__ import annotations

from dataclasses import asdict

from stages.api import JobContext
from stages.evaluation import Evaluation, run_evaluation


def evaluate_pusht(p, ctx: JobContext, chosen, planner, encode, resolution: int | None, budget: dict,
                   trials_key: str, split: str, max_steps: int) -> dict:
    """p: the stage's Params (method, d, frameskip; stored with the results)."""
    from hwm.pusht.planning import run_trials, sweep_results

    def write(records, host, wall_s):
        text, summary = sweep_results(p.method, p.d, budget, asdict(p), host, trials_key, split, ctx.key, max_steps,
                                      wall_s, records)
        (ctx.out / "results.json").write_text(text)
        return summary

    return run_evaluation(ctx, Evaluation(
        describe=f"{p.method} at d = {p.d}: {len(chosen)} {split} trials, budget {budget}",
        run=lambda progress: run_trials(chosen, planner, encode, ctx.seed, p.frameskip, resolution, progress)[0],
        write=write))
