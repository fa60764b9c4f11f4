"""A toy stage for the worker tests and the dispatch benchmark (stage contract of stages/api.py).

``run`` spends a little time (sleep or CPU spin), optionally appends one line per execution to
``p.log`` (so tests can count how often a job really ran), sums its inputs' values and writes
``out.json``.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass

from stages.api import JobContext


@dataclass
class Params:
    x: int = 0  # the matrix value carried to the output
    sleep_s: float = 0.0  # wall time to spend, in steps of 0.1 s (simulates I/O-bound work)
    spin: int = 0  # CPU-bound loop iterations (for the throughput benchmark)
    log: str = ""  # file that gets one "key pid" line per execution ("" = no log)
    payload_kb: int = 0  # extra bytes written to blob.bin (exercises chunked transfer)


def run(p: Params, ctx: JobContext) -> dict:
    if p.log:
        with open(p.log, "a") as f:  # O_APPEND: concurrent short lines do not interleave
            f.write(f"{ctx.key} {os.getpid()}\n")
    steps = max(1, round(p.sleep_s / 0.1))
    for i in range(steps):
        if p.sleep_s > 0:
            time.sleep(p.sleep_s / steps)
        ctx.progress((i + 1) / steps, f"step {i + 1}/{steps}")
    acc = 0
    for i in range(p.spin):  # pure-Python work: holds one core
        acc = (acc * 31 + i) % 1_000_003
    total = p.x
    for arts in ctx.inputs.values():
        for art in arts:
            total += json.loads(art.file("out.json").read_text())["total"]
    (ctx.out / "out.json").write_text(json.dumps({"x": p.x, "total": total, "acc": acc}))
    if p.payload_kb:
        rng = __import__("random").Random(ctx.seed)
        (ctx.out / "blob.bin").write_bytes(rng.randbytes(p.payload_kb * 1024))
    return {"total": total}
