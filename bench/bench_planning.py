"""Planning throughput and batched-evaluation speed-up -> reports/bench/planning.json.

1. Predictor sample-steps/s inside a batched MPPI replan (B episodes x N samples x T steps)
   for the low-level (PLDM) and high-level (HWM) predictors, converted to GFLOP/s with the
   conv FLOP count, next to the throughput of one large conv measured in the same run
   (the CPU's practical conv peak; the issue's target: planning >= 50% of it).
2. Closed-loop evaluation of the same trials batched (one planning computation for all) vs one
   trial at a time, same seeds, same step budget: wall time and planning time.
Untrained (random-init) models: throughput does not depend on the weights.

    .venv/bin/python bench/bench_planning.py [--threads 1] [--arch cpu] [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hwm.maze.highlevel import HWM, config_for  # noqa: E402
from hwm.maze.highlevel import cpu_config as hl_cpu_config  # noqa: E402
from hwm.maze.pldm import CONFIGS, PLDM  # noqa: E402
from hwm.maze.closed_loop import channels_last_rollout  # noqa: E402
from hwm.planners.costs import StepMSECost  # noqa: E402
from hwm.planners.hierarchical import FlatPlanner  # noqa: E402
from hwm.planners.mppi import MPPI, MPPIConfig  # noqa: E402


def conv_flops(module: torch.nn.Module, *inputs) -> int:
    """Multiply-adds x 2 of every Conv2d / Linear in one forward pass."""
    total = 0

    def hook(m, inp, out):
        nonlocal total
        if isinstance(m, torch.nn.Conv2d):
            k = m.kernel_size[0] * m.kernel_size[1] * m.in_channels // m.groups
            total += 2 * out.numel() * k
        elif isinstance(m, torch.nn.Linear):
            total += 2 * out.numel() * m.in_features

    hs = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    with torch.no_grad():
        module(*inputs)
    for h in hs:
        h.remove()
    return total


def timed(fn, repeats: int) -> float:
    """Best of ``repeats`` calls (the first includes allocation and kernel selection)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def large_conv_gflops(repeats: int) -> dict:
    """A 3x3 64->64 conv on 32 x 64 x 64 x 32 (NHWC): the CPU's practical conv throughput."""
    conv = torch.nn.Conv2d(64, 64, 3, padding=1).to(memory_format=torch.channels_last)
    x = torch.randn(32, 64, 32, 32).to(memory_format=torch.channels_last)
    flops = conv_flops(conv, x)
    with torch.no_grad():
        s = timed(lambda: conv(x), repeats)
    return {"shape": "conv3x3 64->64, input (32, 64, 32, 32) channels_last", "gflop_per_s": flops / s / 1e9}


def planning_throughput(model, predict_flops: int, z0, action_dim, B, N, T, repeats, bounds=None,
                        channels_last=False, max_rows=256) -> dict:
    """One MPPI replan for B episodes: predictor steps/s = B * N * T / replan time."""
    cfg = MPPIConfig(samples=N, horizon=T, action_dim=action_dim, max_norm=None if bounds else 1.0,
                     lower=bounds and bounds[0], upper=bounds and bounds[1], max_rows=max_rows)
    rollout = channels_last_rollout(model) if channels_last else model.to(memory_format=torch.contiguous_format).rollout
    planner = MPPI(rollout, StepMSECost(model_obs_channels(model)), cfg)
    planner.reset(list(range(B)))
    z = z0.expand(B, *z0.shape[1:]).contiguous()
    s = timed(lambda: planner.plan(z, z), repeats)
    steps_per_s = B * N * T / s
    return {"B": B, "N": N, "T": T, "channels_last": channels_last, "rows_per_chunk": cfg.max_rows, "replan_s": s, "sample_steps_per_s": steps_per_s,
            "mflop_per_step": predict_flops / 1e6, "gflop_per_s": steps_per_s * predict_flops / 1e9}


def model_obs_channels(model) -> int:
    return model.obs_channels if hasattr(model, "obs_channels") else model.cfg.obs_channels


def eval_speedup(low: PLDM, n_trials: int, samples: int, horizon: int, max_steps: int) -> dict:
    """Batched vs one-at-a-time closed-loop evaluation of the same trials and seeds."""
    from hwm.maze.env import MazeEnv, RenderSpec, cell_to_world
    from hwm.eval import EvalTrial, evaluate
    from hwm.maze.closed_loop import pldm_action_fn, pldm_encode_fn

    layout = ["##########"] + ["#OOOOOOOO#"] * 8 + ["##########"]
    rng = np.random.default_rng(0)
    trials = [EvalTrial(cell_to_world(rng.uniform(1.3, 8.7, 2)), np.zeros(2), cell_to_world(rng.uniform(1.3, 8.7, 2)),
                        seed=i, env_key=layout) for i in range(n_trials)]
    res = low.cfg.image_size

    def make_planner():
        cfg = MPPIConfig(samples=samples, horizon=horizon, action_dim=2)
        return FlatPlanner(MPPI(channels_last_rollout(low), StepMSECost(low.obs_channels, 3), cfg), max_steps=max_steps)

    def run(batch):
        t0 = time.perf_counter()
        r = evaluate(batch, lambda tr: MazeEnv(tr.env_key, render=RenderSpec(resolution=res)), pldm_encode_fn(low), pldm_action_fn(low),
                     make_planner(), k=4)
        return time.perf_counter() - t0, sum(x["planning_time_s"] for x in r.records), r

    wall_b, plan_b, rb = run(trials)
    singles = [run([tr]) for tr in trials]
    wall_s, plan_s = sum(s[0] for s in singles), sum(s[1] for s in singles)
    same = all(np.allclose(rb.xy[i], s[2].xy[0], atol=1e-4, equal_nan=True) for i, s in enumerate(singles))
    return {"trials": n_trials, "samples": samples, "horizon": horizon, "max_steps": max_steps,
            "batched_wall_s": wall_b, "sequential_wall_s": wall_s, "wall_speedup": wall_s / wall_b,
            "batched_planning_s": plan_b, "sequential_planning_s": plan_s, "planning_speedup": plan_s / plan_b,
            "trajectories_identical": bool(same)}


def main() -> None:
    ap = argparse.ArgumentParser(description="planning throughput and batched-evaluation speed-up")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--arch", default="cpu", choices=sorted(CONFIGS))
    ap.add_argument("--quick", action="store_true", help="tiny sizes (seconds): a smoke check")
    ap.add_argument("--out", default="reports/bench/planning.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    repeats = 2

    low = PLDM(CONFIGS[args.arch]()).eval()
    high = HWM(hl_cpu_config(low.cfg) if args.arch == "cpu" else config_for(low.cfg)).eval()
    s = low.cfg.image_size
    z0 = low.encode(torch.zeros(1, 3, s, s), torch.zeros(1, 2)).detach()
    low_flops = conv_flops(low.predictor, z0, torch.zeros(1, 2))
    code = torch.zeros(1, high.cfg.code_dim)
    high_flops = conv_flops(high.predictor, z0, code)
    ones = [1.0] * high.cfg.code_dim

    from stages.host import cpu_name

    out = {"host": {"cpu": cpu_name(), "threads": torch.get_num_threads(), "torch": torch.__version__}, "arch": args.arch,
           "quick": args.quick}
    out["large_conv"] = large_conv_gflops(repeats)
    if args.quick:
        shapes_low = [(2, 16, 8)]
        shapes_high = [(2, 16, 3)]
    else:  # small-profile-like batches: B trials x N samples
        shapes_low = [(1, 64, 40), (20, 64, 20), (20, 250, 5)]
        shapes_high = [(20, 200, 3)]
    out["low_level"] = [planning_throughput(low, low_flops, z0, 2, B, N, T, repeats) for B, N, T in shapes_low]
    # the same replan in the NHWC layout, and without row chunking (all B * N rows per conv call)
    out["low_level_variants"] = [
        planning_throughput(low, low_flops, z0, 2, *shapes_low[-1], repeats, channels_last=True),
        planning_throughput(low, low_flops, z0, 2, *shapes_low[-1], repeats, max_rows=10**9),
    ]
    out["high_level"] = [planning_throughput(high, high_flops, z0, high.cfg.code_dim, B, N, T, repeats,
                                             bounds=([-x for x in ones], ones)) for B, N, T in shapes_high]
    best = max(r["gflop_per_s"] for r in out["low_level"] + out["high_level"])
    out["best_planning_fraction_of_conv"] = best / out["large_conv"]["gflop_per_s"]
    if args.quick:
        out["eval"] = [eval_speedup(low, n_trials=2, samples=8, horizon=6, max_steps=6)]
    else:  # batching pays where one episode's N samples are too few rows for an efficient conv
        out["eval"] = [eval_speedup(low, n_trials=6, samples=n, horizon=20, max_steps=24) for n in (16, 64)]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
