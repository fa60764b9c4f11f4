"""``hwm worker`` (and ``python -m workers.worker_main``): the worker's flags, its run token, and
the entry point that starts a `workers.worker.Worker`, or runs one job as its child (``--exec``)."""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from storage.errors import StoreError
from storage.store import Store
from workers import protocol as P
from workers.jobproc import _exec_child
from workers.worker import EXIT_REFUSED, Worker


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hwm worker", description="Pull jobs from a coordinator and run them.")
    ap.add_argument("--connect", default=f"tcp/127.0.0.1:{P.DEFAULT_PORT}",
                    help="coordinator endpoint, as `hwm run` prints it (default: %(default)s)")
    ap.add_argument("--slots", type=int, default=1, help="jobs (CPU slots) to run at once")
    ap.add_argument("--gpus", type=int, default=0, help="GPUs this worker offers")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--store", type=Path, help="local artifact cache (default: $TMPDIR/hwm-worker-UID)")
    ap.add_argument("--shared-store", action="store_true",
                    help="use the coordinator's store on a shared filesystem (--store names its local path)")
    ap.add_argument("--user", help="zenoh user (coordinator with --auth-dictionary)")
    ap.add_argument("--password-env", default="HWM_ZENOH_PASSWORD", help="environment variable holding the password")
    ap.add_argument("--tls-ca", help="root CA certificate for a TLS coordinator")
    ap.add_argument("--token-file", type=Path,
                    help="the run token (a copy of <store>/state/run-token of the coordinator's store; default: "
                         "$HWM_RUN_TOKEN, else the --store's own when it is the coordinator's store)")
    ap.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--exit-when-idle", "--max-idle-s", dest="max_idle_s", type=float, metavar="SECONDS",
                    help="exit after SECONDS with nothing to do, or with no coordinator (the run ended; batch jobs)")
    ap.add_argument("--isolation", choices=["subprocess", "inprocess"], default="subprocess",
                    help="inprocess: run jobs in the worker itself (benchmarks only: no crash isolation)")
    ap.add_argument("--stats-file", type=Path, help="write counters and per-job dispatch times here on exit")
    return ap


def worker_token(args: argparse.Namespace) -> bytes:
    """--token-file, else $HWM_RUN_TOKEN (set for the local workers of ``hwm run``), else the
    token of a shared --store; ValueError (one line, with the fix) when there is none."""
    if args.token_file:
        return P.read_token(args.token_file)
    if env := os.environ.get("HWM_RUN_TOKEN", ""):
        return P.parse_token(env, "$HWM_RUN_TOKEN")
    if args.shared_store and args.store and (Path(args.store) / "state" / P.TOKEN_FILE).exists():
        return P.read_token(Path(args.store) / "state" / P.TOKEN_FILE)
    raise ValueError(f"no run token: pass --token-file (a copy of <store>/state/{P.TOKEN_FILE} "
                     f"from the coordinator's machine)")


def main(argv: list[str] | argparse.Namespace | None = None) -> int:
    """``hwm worker``. Takes argv, or the CLI's parsed Namespace (missing options get defaults)."""
    if isinstance(argv, argparse.Namespace):
        args = build_parser().parse_args([])
        vars(args).update({k: v for k, v in vars(argv).items() if k in vars(args)})
    else:
        argv = list(sys.argv[1:] if argv is None else argv)
        if argv and argv[0] == "--exec":
            return _exec_child(argv[1:])
        args = build_parser().parse_args(argv)
    auth = (args.user, os.environ.get(args.password_env, "")) if args.user else None
    tls = {"root_ca_certificate": args.tls_ca} if args.tls_ca else None
    shared: bool | str = str(args.store) if args.shared_store and args.store else args.shared_store
    try:
        token = worker_token(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    try:
        w = Worker(args.connect, slots=args.slots, gpus=args.gpus, store=Store(args.store) if args.store else None,
                   shared_store=shared, auth=auth, tls=tls, parent_pid=args.parent_pid, device=args.device,
                   isolation=args.isolation, token=token)
    except StoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: w.shutdown())
    try:
        return w.run(max_idle_s=args.max_idle_s)
    except SystemExit as e:
        if isinstance(e.code, str):
            print(f"error: {e.code}", file=sys.stderr)
            return EXIT_REFUSED
        raise
    finally:
        if args.stats_file:
            args.stats_file.write_text(json.dumps({**w.stats, "dispatch_s": w.dispatch_s}))


if __name__ == "__main__":
    sys.exit(main())
