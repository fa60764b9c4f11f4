"""The Push-T simulator as a world model: one CEM iteration's rollouts (N samples x T planned
steps of 5 env actions, 10 physics substeps each) -> reports/bench/pusht_sim.json.

`PushTEnv.advance` (chipmunk through pymunk's cffi handles) beside the same substeps through
pymunk's public `Space.step` and `Body` properties, measured side by side in one run, the same
states checked equal. The simulator rows of the Push-T sweep spend their time here.

    .venv/bin/python bench/bench_pusht_sim.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from hwm.pusht import env as E  # noqa: E402


def public_advance(env: E.PushTEnv, actions) -> None:
    """The same PD law and substeps as PushTEnv.advance, through pymunk's public API."""
    agent, dt = env.agent, 1.0 / E.SIM_HZ
    for ax, ay in actions:
        tx, ty = agent.position[0] + E.ACTION_SCALE * ax, agent.position[1] + E.ACTION_SCALE * ay
        for _ in range(E.SIM_HZ // E.CONTROL_HZ):
            vx, vy = agent.velocity
            agent.velocity = (vx + (E.K_P * (tx - agent.position[0]) - E.K_V * vx) * dt,
                              vy + (E.K_P * (ty - agent.position[1]) - E.K_V * vy) * dt)
            env.space.step(dt)


def rollouts(env: E.PushTEnv, advance, start, actions) -> tuple[float, np.ndarray]:
    """actions (N, T, 5, 2): every sample from `start` -> (seconds, final qpos (N, 5))."""
    t0, out = time.perf_counter(), []
    for sample in actions.tolist():
        env.reset_to(start)
        for step in sample:
            advance(env, step)
        out.append(env.qpos)
    return time.perf_counter() - t0, np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description="Push-T simulator rollouts: chipmunk handles vs pymunk's public API")
    ap.add_argument("--quick", action="store_true", help="16 samples, 2 repeats: a smoke check")
    ap.add_argument("--out", default="reports/bench/pusht_sim.json")
    args = ap.parse_args()
    n, repeats = (16, 2) if args.quick else (128, 5)
    rng = np.random.default_rng(0)
    start = [200.0, 230.0, 256.0, 256.0, 0.7]  # the agent beside the T: most samples push it
    actions = np.c_[rng.uniform(-0.4, 0.6, (n * 25, 1)), rng.uniform(-0.4, 0.4, (n * 25, 1))].reshape(n, 5, 5, 2)
    env = E.PushTEnv(render=False)
    best = {"advance": float("inf"), "public": float("inf")}
    for _ in range(repeats):  # interleaved, so both see the same machine load
        t_fast, q_fast = rollouts(env, E.PushTEnv.advance, start, actions)
        t_pub, q_pub = rollouts(env, public_advance, start, actions)
        best = {"advance": min(best["advance"], t_fast), "public": min(best["public"], t_pub)}
    substeps = n * 5 * 5 * (E.SIM_HZ // E.CONTROL_HZ)
    from stages.host import cpu_name

    out = {"host": {"cpu": cpu_name()}, "quick": args.quick, "samples": n, "planned_steps": 5, "substeps": substeps,
           "same_states": bool(np.array_equal(q_fast, q_pub)),
           "block_moved": int((np.linalg.norm(q_fast[:, 2:4] - np.array(start[2:4]), axis=1) > 1).sum()),
           "seconds": {k: round(v, 4) for k, v in best.items()},
           "us_per_substep": {k: round(1e6 * v / substeps, 3) for k, v in best.items()},
           "speedup": round(best["public"] / best["advance"], 2)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
