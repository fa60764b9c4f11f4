"""``hwm``: the command line. Every command takes --help, --pipeline and --store.

Kept import-light (no torch, no science code): deciding that everything is cached must take
well under a second.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

from storage.errors import StoreError
from storage.store import RUN_LOCK, SCHEDULER_LOCK, Store, default_root, hold_scheduler_lock, store_lock  # noqa: F401
from workers.spec import PROFILES_DEFAULT, PipelineError, load_pipeline

EXIT_USAGE = 2


def _common(p: argparse.ArgumentParser, profile: bool = True) -> None:
    p.add_argument("--pipeline", type=Path, default=Path("pipeline.yaml"), metavar="FILE",
                   help="pipeline file (default: ./pipeline.yaml)")
    p.add_argument("--store", type=Path, default=None, metavar="DIR",
                   help=f"artifact store root (default: $HWM_STORE or {default_root()})")
    if profile:
        p.add_argument("--profile", default=None,
                       help="quick | small | paper (default: small for run; the last run's profile otherwise)")
        p.add_argument("--set", dest="sets", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                       help="override one param, e.g. --set trials.file=my_trials.json (repeatable)")
        p.add_argument("--seed", type=int, default=None, help="pipeline seed (default: the file's 'seed', else 0)")
        p.add_argument("--only", default=None, metavar="STAGE[,STAGE]",
                       help="only these stages and what they depend on")
        p.add_argument("--family", default=None, metavar="NAME[,NAME]",
                       help="only these experiment families (the pipeline file's families:, e.g. maze, pusht)")


LAST_PROFILE = "last-profile"  # in the store's state/: what `hwm report` / `explain` / `status` default to


def _profile(args, store: Store) -> str:
    if args.profile or args.func is cmd_run:
        return args.profile or PROFILES_DEFAULT
    try:
        return (store.root / "state" / LAST_PROFILE).read_text().strip() or PROFILES_DEFAULT
    except OSError:
        return PROFILES_DEFAULT


def _load(args):
    store = Store(args.store)
    args.profile = _profile(args, store)
    pipeline = load_pipeline(args.pipeline, args.profile, args.sets, args.seed, getattr(args, "timeout", 0) or 0)
    targets = [s for s in (getattr(args, "only", None) or "").split(",") if s]
    targets += pipeline.family_stages([f for f in (getattr(args, "family", None) or "").split(",") if f])
    pipeline = pipeline.select(targets) if targets else pipeline.default_selection()
    return pipeline, store


def cmd_explain(args) -> int:
    from workers.engine import plan
    pipeline, store = _load(args)
    planned = plan(pipeline, store)
    width = max((len(p.job.id) for p in planned), default=10)
    for p in planned:
        print(f"{p.job.id:<{width}}  {p.job.key[:12]}  {'RUN ' if p.will_run else 'skip'}  {p.reason}"
              + (f" ({p.detail})" if p.detail else ""))
    n_run = sum(p.will_run for p in planned)
    print(f"{n_run} of {len(planned)} jobs will run" if n_run else f"all {len(planned)} jobs are cached")
    return 0


def cmd_run(args) -> int:
    if args.dry_run:
        return cmd_explain(args)
    from workers.engine import ingest_files
    from workers.execute import execute  # zenoh is imported only by the zenoh executor
    from workers.coordinator import CoordinatorError, listener_tls
    from workers.scheduler import SchedulerError

    t0 = time.perf_counter()
    pipeline, store = _load(args)
    try:  # held until the process ends: hwm gc waits for them, another run or coordinator is refused
        args.lock, args.scheduling = hold_scheduler_lock(store, "hwm run")
    except StoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    ingest_files(pipeline, store)
    (store.state_dir() / LAST_PROFILE).write_text(pipeline.profile + "\n")
    _variant(args, pipeline, store)
    # default: one local worker with a slot per core, so a job that asks for {cpu: 2} can get both
    workers, slots = (args.workers, 1) if args.workers else (1, os.cpu_count() or 1)
    try:
        outcomes = execute(pipeline, store, executor=args.executor, workers=workers, slots=slots, port=args.port,
                           device=args.device, listen_host=args.listen, allow_remote=args.allow_remote,
                           auth_dictionary=args.auth_dictionary, tls=listener_tls(args), tls_ca=args.tls_ca)
    except (CoordinatorError, SchedulerError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    failed = [o for o in outcomes if o.status in ("failed", "skipped")]
    stopped = [o for o in outcomes if o.status == "interrupted"]
    ran = sum(o.status == "done" for o in outcomes)
    total = len(pipeline.jobs())
    print(f"{ran} jobs ran, {total - len(outcomes)} cached, {len(failed)} failed or skipped"
          + (f", {len(stopped)} interrupted" if stopped else "") + f" ({time.perf_counter() - t0:.2f}s)", file=sys.stderr)
    for o in failed:
        print(f"  {o.status}: {o.job.id}: {o.error}", file=sys.stderr)
    if stopped:
        print(f"  interrupted: {', '.join(o.job.id for o in stopped[:5])}{' ...' if len(stopped) > 5 else ''} "
              "(finished jobs are kept; run the same command again to resume)", file=sys.stderr)
    from workers.reporting import publish_finished

    for line in publish_finished(pipeline, store, args.publish_dir):
        print(line, file=sys.stderr)
    print_warnings(pipeline, store)
    return 143 if stopped else 1 if failed else 0  # 128 + SIGTERM, as a shell reports it


def _variant(args, pipeline, store) -> None:
    """A run with --set publishes under reports/variants/<hash>/ unless --publish-dir is given (it
    overwrote reports/ with the variant's report), and records its keys for ``hwm gc``."""
    if not args.sets:
        return
    from workers.variants import record_variant, variant_label, variant_publish_dir
    if args.publish_dir is None:
        args.publish_dir = variant_publish_dir(args.sets)
        print(f"a --set run publishes under {args.publish_dir}/, not reports/ (--publish-dir DIR to choose)",
              file=sys.stderr)
    record_variant(store, [j.key for j in pipeline.jobs()], variant_label(args.sets, args.publish_dir))


def print_warnings(pipeline, store) -> None:
    """A stage's own verdict that its result is suspect (``summary["warnings"]``, e.g. a world model
    too poor to plan with) deserves a line at the end of the run, not only in a worker's log."""
    for job in pipeline.jobs():
        try:
            warnings = store.manifest(job.key)["summary"]["warnings"] if store.has(job.key) else []
        except Exception:  # none, or an unreadable manifest: the store check's business, not this hint's
            continue
        for text in warnings if isinstance(warnings, list) else [warnings]:
            print(f"warning: {job.id} ({job.key[:12]}): {text}", file=sys.stderr)


def cmd_status(args) -> int:
    pipeline, store = _load(args)
    from workers.engine import plan
    rows = []
    for p in plan(pipeline, store):
        if p.will_run:
            rows.append((p.job.id, "not run", "", p.reason))
        else:
            man = store.manifest(p.job.key)
            rows.append((p.job.id, "cached", f"{man.get('duration_s', 0):.1f}s",
                         f"{p.job.key[:12]} on {man.get('created_by', '?')}"))
    width = max((len(r[0]) for r in rows), default=10)
    for r in rows:
        print(f"{r[0]:<{width}}  {r[1]:<8} {r[2]:>8}  {r[3]}")
    state = store.root / "state"
    if (state / "scheduler.sqlite").exists():
        try:
            from workers.scheduler import Scheduler
            _print_scheduler(Scheduler.for_store(store, readonly=True).status())
        except Exception as e:  # status must still show the store when the scheduler DB is busy
            print(f"(scheduler state unavailable: {e})")
    return 0


def _print_scheduler(st: dict) -> None:
    """The coordinator's live state, for a person (``hwm status`` while a run goes on)."""
    rate = st.get("throughput_jobs_per_min")
    print(f"\nscheduler: {st['done']} done, {st['running']} running, {st['ready']} ready, "
          f"{st['pending']} waiting, {st['failed']} failed" + (f"; {rate:.1f} jobs/min" if rate else ""))
    for w in st["workers"]:
        state = "alive" if w["alive"] else "gone"
        jobs = ", ".join(f"{j['id']} {100 * (j['progress'] or 0):.0f}% {j['message'] or ''}".rstrip()
                         for j in w.get("jobs", [])) or "idle"
        print(f"  worker {w['worker']} on {w['host']}: {w['slots']} slots, {state}, "
              f"last heartbeat {w['last_seen_s']:.0f} s ago, {jobs}")
    for f in st.get("failed_jobs", []):
        print(f"  failed: {f['id']}: {f['error']}")


def cmd_report(args) -> int:
    from workers.engine import ingest_files
    from workers.reporting import build_report_from_store
    pipeline, store = _load(args)
    ingest_files(pipeline, store)
    if args.sets and args.publish_dir is None:  # as `hwm run --set`: never over reports/
        from workers.variants import variant_publish_dir
        args.publish_dir = variant_publish_dir(args.sets)
        print(f"a --set report is published under {args.publish_dir}/ (--publish-dir DIR to choose)", file=sys.stderr)
    return build_report_from_store(pipeline, store, stage=args.stage, publish_dir=args.publish_dir)


def cmd_gc(args) -> int:
    """Remove artifacts no profile of the pipeline references (asks first unless --yes)."""
    store = Store(args.store)
    lock = store_lock(store, exclusive=True)
    if lock is None:  # a running job's temporary directory and inputs must not vanish under it
        print(f"error: an hwm run is using {store.root}; run gc after it ends", file=sys.stderr)
        return 1
    with lock:
        return _gc(args, store)


def _gc(args, store: Store) -> int:
    import yaml
    profiles = list((yaml.safe_load(args.pipeline.read_text()) or {}).get("profiles") or {}) or ["default"]
    live: set[str] = set()
    for prof in profiles:
        pipeline = load_pipeline(args.pipeline, prof)
        live |= {j.key for j in pipeline.jobs()} | set(pipeline.file_inputs())
    dead = [k for k in store.keys() if k not in live]
    junk = [p for sub in ("tmp", "quarantine") if (store.root / sub).is_dir() for p in (store.root / sub).iterdir()]
    from workers.variants import describe, forget
    print(f"{len(dead)} unreferenced artifacts, {len(junk)} temporary/quarantined entries under {store.root}"
          + (", by stage:" if dead else ""))
    for line in describe(store, dead):  # a variant's results (make handwritten) by name, before asking
        print(line)
    if not (dead or junk):
        return 0
    if not args.yes and (not sys.stdin.isatty() or input("delete them? [y/N] ").strip().lower() != "y"):
        print("nothing deleted (pass --yes to delete without asking)")
        return 0
    for k in dead:
        shutil.rmtree(store.artifact_dir(k), ignore_errors=True)
    forget(store, dead)
    for p in junk:
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    print("deleted")
    return 0


def cmd_verify(args) -> int:
    """Re-hash artifacts (all, or those of --profile / --only), recompute each key from its manifest,
    and quarantine every one that fails, so the next `hwm run` recomputes it instead of handing it
    to a stage."""
    from tqdm import tqdm

    from storage.errors import CorruptArtifactError
    from workers.pipeline import manifest_key_problem
    store = Store(args.store)
    if args.profile or args.only:
        pipeline, store = _load(args)
        keys = [j.key for j in pipeline.jobs() if store.artifact_dir(j.key).exists()]
    else:
        keys = list(store.keys())
    bad = 0
    for key in tqdm(keys, unit="artifact", file=sys.stderr, disable=not sys.stderr.isatty()):
        try:
            store.verify(key, manifest_key_problem)  # the key must follow from the manifest, too
        except (CorruptArtifactError, KeyError) as e:
            bad += 1
            tqdm.write(f"corrupt: {e}", file=sys.stderr)
    print(f"{len(keys) - bad} of {len(keys)} artifacts verified"
          + (f", {bad} quarantined (the next `hwm run` recomputes them)" if bad else ""))
    return 1 if bad else 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hwm", description="Reproduce 'Hierarchical Planning with Latent World Models': "
                                 "a content-addressed pipeline of stages run by workers over zenoh.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from workers.coordinator import listener_parser  # one definition of the listener's flags, as the worker's
    p = sub.add_parser("run", parents=[listener_parser()], help="run the pipeline (skips cached jobs)",
                       description="Run every job whose key is not in the store.")
    _common(p)
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes with one slot each (default: one worker with a slot per CPU core)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda (default: auto = CUDA when present)")
    p.add_argument("--dry-run", action="store_true", help="print what would run and why, run nothing")
    p.add_argument("--publish-dir", type=Path, default=None, metavar="DIR",
                   help="publish under DIR instead of the first directory of each stage's 'publish:' (reports/ -> DIR/, "
                        "reports/pusht -> DIR/pusht; default for a --set run: reports/variants/<hash of the --set values>)")
    p.add_argument("--timeout", type=float, default=0, metavar="SECONDS",
                   help="kill and fail a job running longer than this, for stages without their own "
                        "'timeout:' in pipeline.yaml (default: no limit)")
    p.add_argument("--executor", choices=["zenoh", "local"], default=os.environ.get("HWM_EXECUTOR", "zenoh"),
                   help="zenoh: coordinator + zenoh workers, others may join (default); local: the same scheduler "
                        "and worker in this process, jobs in subprocesses, no network")
    p.add_argument("--tls-ca", default=None, metavar="PEM",
                   help="the CA that signed --tls-cert (this run's own workers verify the coordinator with it)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("explain", help="for every job: will it run, and why", description="Dry run: new / code changed / params changed / input changed / cached.")
    _common(p)
    p.set_defaults(func=cmd_explain)

    p = sub.add_parser("status", help="what ran, what is cached, what failed", description="Jobs of a profile with their store state and durations; the scheduler's live state when a run is going.")
    _common(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("report", help="rebuild reports from stored results (no recompute)",
                       description="Build only the stages that declare publish: (or partial_inputs:) from whatever results "
                                   "are stored; a partial_inputs stage lists what is missing, nothing upstream is computed.")
    _common(p)
    p.add_argument("--stage", default=None, metavar="NAME",
                   help="only this stage (default: every stage that declares publish: or partial_inputs:)")
    p.add_argument("--publish-dir", type=Path, default=None, metavar="DIR",
                   help="publish under DIR instead of the first directory of each stage's 'publish:'")
    p.set_defaults(func=cmd_report)

    from workers.worker_main import build_parser as worker_parser, main as worker_main  # one definition of its flags
    p = sub.add_parser("worker", parents=[worker_parser()], add_help=False, help="join a run as a worker over zenoh",
                       description="Pull jobs from a coordinator and run them.")
    p.set_defaults(func=worker_main)

    p = sub.add_parser("verify", help="re-hash stored artifacts, quarantine the corrupt ones",
                       description="Check every file of every artifact (or of one profile's jobs) against its "
                                   "manifest's sha256 and codec; a failing artifact is moved to quarantine/.")
    _common(p)
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("gc", help="delete artifacts no profile references (asks first)", description="Garbage-collect the store.")
    _common(p, profile=False)
    p.add_argument("--yes", action="store_true", help="delete without asking")
    p.set_defaults(func=cmd_gc)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (PipelineError, StoreError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted: finished jobs are kept; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
