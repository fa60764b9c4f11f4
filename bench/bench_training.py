"""Training throughput of the PLDM configs next to a FLOP-based bound (for `make bench`).

    .venv/bin/python bench/bench_training.py [--threads 1] [--configs cpu,paper] [--quick] [--out F]
    (-> reports/bench/training.json; --quick: the cpu config, batch 2, one timed step: a smoke check)

bound = (GFLOP/s of a large 3x3 conv timed in the same run) / (training FLOP per frame), with
training FLOP = 3 x forward conv FLOP (forward + two backward products).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from hwm.maze.pldm import CONFIGS, PLDM  # noqa: E402
from hwm.maze.pldm_objective import FixedInverseDynamicsHead, PLDMLossConfig, pldm_loss  # noqa: E402


def conv_flops_per_frame(model: PLDM, rollout_steps: int, window: int) -> float:
    """Forward conv FLOP per training frame: encoder on every frame + predictor per rollout step."""
    flops = {"enc": 0.0, "pred": 0.0}

    def hook(name):
        def f(mod, inp, out):
            k = mod.weight[0].numel()  # c_in * kh * kw
            flops[name] += 2.0 * k * out.numel() / out.shape[0]
        return f

    hs = [m.register_forward_hook(hook("enc")) for m in model.encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    hs += [m.register_forward_hook(hook("pred")) for m in model.predictor.modules() if isinstance(m, torch.nn.Conv2d)]
    s = model.cfg.image_size
    with torch.no_grad():
        z = model.encode(torch.zeros(1, 3, s, s), torch.zeros(1, 2))
        model.predict(z, torch.zeros(1, 2))
    for h in hs:
        h.remove()
    return flops["enc"] + flops["pred"] * rollout_steps / window


def large_conv_gflops(seconds: float = 1.0) -> float:
    x = torch.randn(32, 64, 64, 64).contiguous(memory_format=torch.channels_last)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1).to(memory_format=torch.channels_last)
    flop = 2.0 * 64 * 9 * 64 * 64 * 64 * 32
    with torch.no_grad():
        conv(x)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            conv(x)
            n += 1
    return flop * n / (time.perf_counter() - t0) / 1e9


def training_throughput(arch: str, batch: int, window: int = 15, steps: int = 3, channels_last: bool = True) -> dict:
    torch.manual_seed(0)
    cfg = CONFIGS[arch]()
    model = PLDM(cfg)
    if channels_last:
        model.to(memory_format=torch.channels_last)
    head = FixedInverseDynamicsHead(cfg.latent_channels, cfg.action_dim)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    s = cfg.image_size
    obs, vel, act = torch.randn(batch, window, 3, s, s), torch.randn(batch, window, 2), torch.randn(batch, window - 1, 2)
    times = []
    for i in range(steps + 1):  # the first step warms up
        t0 = time.perf_counter()
        loss, _ = pldm_loss(model, obs, vel, act, PLDMLossConfig(), head)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    step_s = sorted(times[1:])[len(times[1:]) // 2]
    return {"arch": arch, "batch": batch, "window": window, "step_s": step_s,
            "frames_per_s": batch * window / step_s,
            "train_gflop_per_frame": 3 * conv_flops_per_frame(model, window - 1, window) / 1e9}


def main() -> None:
    ap = argparse.ArgumentParser(description="PLDM training throughput next to a FLOP-based bound")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--configs", default="cpu,paper")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--quick", action="store_true", help="cpu config, batch 2, one timed step (seconds)")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "training.json")
    args = ap.parse_args()
    if args.quick:
        args.configs, args.batch = "cpu", 2
    torch.set_num_threads(args.threads)
    gflops = large_conv_gflops(0.2 if args.quick else 1.0)
    rows = []
    for arch in args.configs.split(","):
        r = training_throughput(arch, args.batch, **({"window": 4, "steps": 1} if args.quick else {}))
        r["bound_frames_per_s"] = gflops / r["train_gflop_per_frame"]
        r["large_conv_gflops"] = gflops
        rows.append(r)
        print(json.dumps(r))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"host": platform.node(), "cpu": platform.processor(), "cores": os.cpu_count(),
                                    "threads": args.threads, "batch": args.batch, "quick": args.quick,
                                    "results": rows}, indent=1))


if __name__ == "__main__":
    main()
