"""Cost of the wire's defences (issue 26) -> reports/bench/security.json.

1. Envelope (AES-256-GCM, workers/auth.py): seal + open per MB, beside sha256 and the message
   MAC over the same bytes (the cost the wire already paid).
2. Replay guard: per-request cost with the nonces that 20 / 160 / 640 req/s leave in the 240 s
   window (it was 0.04 ms at 20 req/s and 19 ms at 640 req/s before the time buckets).
3. The coordinator's request rate at 64 idle slots: 64 registered workers polling ``claim`` with
   nothing to hand out, through the full bytes path (envelope, MAC, guard, instance, scheduler)
   of ``Coordinator.serve``, in-process (no zenoh: the coordinator's own cost). An idle slot polls
   every 50 ms, so 64 slots ask for 1280 req/s.
4. Honest calls under a flood: ``status`` latency alone, and with a thread pushing 50 MB
   unauthenticated headers at the same coordinator.

Run: .venv/bin/python bench/bench_security.py [--quick] [--out reports/bench/security.json]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from storage.store import Store  # noqa: E402
from tests.test_hostile import FakeSession  # noqa: E402
from workers import auth as A, protocol as P  # noqa: E402
from workers.coordinator import Coordinator  # noqa: E402
from workers.scheduler import Scheduler  # noqa: E402


def per_mb(fn, data: bytes, reps: int) -> float:
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn(data)
        best = min(best, time.perf_counter() - t)
    return 1000 * best / (len(data) / 2**20)


def envelope_cost(quick: bool) -> dict:
    token, data = os.urandom(32), os.urandom(4 << 20)
    env, reps = A.Envelope(token), 3 if quick else 10
    return {"chunk_bytes": len(data),
            "envelope_seal_open_ms_per_mb": round(per_mb(lambda d: env.open(b"a", env.seal(b"a", d)[0]), data, reps), 3),
            "sha256_ms_per_mb": round(per_mb(lambda d: hashlib.sha256(d).digest(), data, reps), 3),
            "message_mac_ms_per_mb": round(per_mb(lambda d: A.mac(token, "k", {"a": 1}, d), data, reps), 3)}


def guard_cost(quick: bool) -> dict:
    token, out = b"k" * 32, {}
    now = [1e9]
    for rate in (20, 160, 640):
        guard = A.RequestGuard(token, lambda: now[0])
        n_window = rate * int(2 * A.MAX_SKEW_S)
        hs = []
        for i in range(n_window if not quick else min(n_window, 40_000)):
            h = {"v": 2, "nonce": os.urandom(16).hex(), "ts": now[0] - A.MAX_SKEW_S + i / rate}
            hs.append({**h, "mac": A.mac(token, "request:status", h, b"")})
        for h in hs:
            guard.problem("status", h, b"")
        probe = []
        for _ in range(2000):
            h = {"v": 2, "nonce": os.urandom(16).hex(), "ts": now[0]}
            probe.append({**h, "mac": A.mac(token, "request:status", h, b"")})
        t = time.perf_counter()
        for h in probe:
            guard.problem("status", h, b"")
        out[f"{rate}_req_s"] = {"nonces_remembered": guard.remembered(),
                                "ms_per_request": round(1000 * (time.perf_counter() - t) / len(probe), 4)}
    return out


def idle_slots_rate(tmp: Path, quick: bool, slots: int = 64) -> dict:
    coord = Coordinator(Store(tmp / "s"), Scheduler(tmp / "db.sqlite"), code_digest="same", log=lambda m: None)
    transports = []
    for i in range(slots):
        t = P.ZenohTransport(FakeSession(coord, []), token=coord.token)
        t.session.get = _unwrapped(t.session)
        assert t.request("register", {"worker": f"w{i}", "code_digest": "same", "slots": 1})[0]["ok"]
        transports.append((f"w{i}", t))
    n, t0 = (1000 if quick else 5000), time.perf_counter()
    for i in range(n):
        w, t = transports[i % slots]
        assert t.request("claim", {"worker": w, "resources": {"cpu": 1, "gpu": 0}})[0]["ok"]
    rate = n / (time.perf_counter() - t0)
    coord.close()
    coord.scheduler.close()
    return {"slots": slots, "requests": n, "claims_per_s": round(rate), "demand_per_s_at_50ms_poll": slots * 20,
            "ms_per_request": round(1000 / rate, 3)}


def _unwrapped(session):
    """FakeSession.get without zenoh's keyword arguments (the request path is the real one)."""
    def get(key, payload, **_kw):
        return FakeSession.get(session, key, payload)
    return get


def flood(tmp: Path, quick: bool) -> dict:
    coord = Coordinator(Store(tmp / "f"), Scheduler(tmp / "f.sqlite"), code_digest="same", log=lambda m: None)
    t = P.ZenohTransport(FakeSession(coord, []), token=coord.token)
    big = struct.pack(">I", 50 << 20) + b"{" + b" " * (50 << 20)  # a 50 MB header, unauthenticated
    fn, stop, refused = coord.handlers()["status"], threading.Event(), [0]

    def flooder():
        while not stop.is_set():
            coord.serve("status", fn, big)
            refused[0] += 1

    def latency(n):
        out = []
        for _ in range(n):
            s = time.perf_counter()
            assert t.request("status", {})[0]["ok"]
            out.append(1000 * (time.perf_counter() - s))
        return round(statistics.median(out), 3)
    n = 100 if quick else 500
    alone = latency(n)
    th = threading.Thread(target=flooder, daemon=True)
    th.start()
    t0 = time.perf_counter()
    flooded = latency(n)
    stop.set()
    th.join()
    res = {"status_ms_median_alone": alone, "status_ms_median_under_flood": flooded,
           "flood_messages_refused_per_s": round(refused[0] / (time.perf_counter() - t0))}
    coord.close()
    coord.scheduler.close()
    return res


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (a minute or less)")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "security.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        res = {"machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                           "load_avg_1m": round(os.getloadavg()[0], 2)}, "quick": args.quick,
               "envelope": envelope_cost(args.quick), "replay_guard": guard_cost(args.quick),
               "idle_slots": idle_slots_rate(Path(d), args.quick), "flood": flood(Path(d), args.quick)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
