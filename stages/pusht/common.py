"""What Push-T's two evaluation stages (`pusht_sweep`: simulator and chance; `pusht_plan`: the
learned models) share after their planner is built: plan every trial closed loop, write
results.json, return the job's summary."""
from __future__ import annotations

from dataclasses import asdict

from stages.api import JobContext


def plan_and_write(p, ctx: JobContext, chosen, planner, encode, resolution: int | None, budget: dict,
                   trials_key: str, split: str, max_steps: int) -> dict:
    """p: the stage's Params (method, d, frameskip; stored with the results)."""
    import time

    import torch

    from hwm.pusht.planning import run_trials, sweep_results
    from stages.host import host_description

    ctx.log.info("%s at d = %d: %d %s trials, budget %s", p.method, p.d, len(chosen), split, budget)
    t0 = time.perf_counter()
    records, _ = run_trials(chosen, planner, encode, ctx.seed, p.frameskip, resolution,
                            progress=lambda f, m="": ctx.progress(f, m))
    host = {**host_description(), "threads": torch.get_num_threads(), "device": "cpu"}
    text, summary = sweep_results(p.method, p.d, budget, asdict(p), host, trials_key, split, ctx.key, max_steps,
                                  time.perf_counter() - t0, records)
    (ctx.out / "results.json").write_text(text)
    return summary
