"""The coordinator: a zenoh router in this process, answering workers on behalf of a Scheduler.

It holds no job state of its own (that is the Scheduler's SQLite database); it translates
zenoh queries into Scheduler calls, serves and receives artifact blobs, watches workers'
liveliness tokens and expires leases. ``handlers()`` is the whole protocol, so tests can drive
it in-process through ``protocol.LocalTransport`` exactly as workers do over zenoh.
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import secrets
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from storage.errors import StoreError
from storage.store import Store, hold_scheduler_lock
from workers import auth as A, protocol as P
from workers.blobs import Blobs
from workers.codedigest import project_digest
from workers.scheduler import Scheduler


class CoordinatorError(Exception):
    """Cannot start (port in use, unsafe listen address): one line naming the fix."""


def check_listen(listen: str, *, allow_remote: bool, auth: tuple[str, str] | None,
                 auth_dictionary: Path | None, tls: dict[str, str] | None) -> tuple[str, int]:
    host, port = P.endpoint_host_port(listen)
    if not P.is_loopback(host):
        if not allow_remote:
            raise CoordinatorError(f"refusing to listen on {listen}: not a loopback address; pass --allow-remote "
                                   "(and configure --auth-dictionary or --tls) to accept workers from other machines")
        if not (auth_dictionary or auth) and not tls:
            raise CoordinatorError(f"refusing to listen on {listen} without authentication: configure zenoh "
                                   "user/password (--auth-dictionary FILE) or TLS (--tls-cert/--tls-key) first")
    return host, port


def listener_parser() -> argparse.ArgumentParser:
    """The listener's flags, one definition for ``hwm run`` and ``python -m workers.coordinator``."""
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--port", type=int, default=None,
                    help=f"coordinator port (default: a free port for a loopback run, {P.DEFAULT_PORT} with --allow-remote)")
    ap.add_argument("--listen", "--host", default="127.0.0.1", metavar="HOST",
                    help="coordinator listen address (default: loopback; others need --allow-remote and auth or TLS)")
    ap.add_argument("--allow-remote", action="store_true", help="allow listening on a non-loopback address")
    ap.add_argument("--auth-dictionary", type=Path, default=None, metavar="FILE",
                    help="zenoh user:password file that remote workers must match (see docs/multi-machine.md)")
    ap.add_argument("--tls-cert", default=None, metavar="PEM", help="TLS certificate for the listener")
    ap.add_argument("--tls-key", default=None, metavar="PEM", help="TLS private key for the listener")
    return ap


def listener_tls(args: argparse.Namespace) -> dict[str, str] | None:
    """The zenoh TLS settings of --tls-cert/--tls-key, or None (plain TCP)."""
    if not (args.tls_cert or args.tls_key):
        return None
    return {"listen_certificate": args.tls_cert, "listen_private_key": args.tls_key}


def read_auth_dictionary(path: Path) -> list[tuple[str, str]]:
    """The ``user:password`` lines of a zenoh auth dictionary; CoordinatorError (one line) if the
    file is missing, empty or has a line that is not ``user:password``."""
    try:
        lines = [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise CoordinatorError(f"auth dictionary {path}: cannot read ({e}); give a file of user:password lines") from None
    if not lines:
        raise CoordinatorError(f"auth dictionary {path} is empty; give it user:password lines "
                               f"(e.g. printf 'hwm:%s\\n' \"$(openssl rand -hex 16)\" > {path})")
    pairs = []
    for n, ln in enumerate(lines, 1):
        user, sep, pw = ln.partition(":")
        if not sep or not user or not pw:
            raise CoordinatorError(f"auth dictionary {path}, line {n}: expected user:password")
        pairs.append((user, pw))
    return pairs


def port_free(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # SO_REUSEADDR: connections of a killed coordinator in TIME_WAIT do not count, a listener does
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host if host != "localhost" else "127.0.0.1", port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                return False
            raise
    return True


def pick_port(host: str, port: int | None, allow_remote: bool) -> tuple[int, bool]:
    """(port, picked): the given one; else the well-known one where remote workers must find it,
    else a free one (a second checkout's run must not collide on the well-known port)."""
    if port is not None:
        return port, False
    if allow_remote:
        return P.DEFAULT_PORT, False
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host if host != "localhost" else "127.0.0.1", 0))
        return s.getsockname()[1], True


class Coordinator:
    def __init__(self, store: Store, scheduler: Scheduler, listen: str = f"tcp/127.0.0.1:{P.DEFAULT_PORT}", *,
                 ns: str = "hwm", allow_remote: bool = False, auth: tuple[str, str] | None = None,
                 auth_dictionary: Path | None = None, tls: dict[str, str] | None = None, code_digest: str | None = None,
                 heartbeat_s: float | None = None, expire_every_s: float = 0.25, shared_store: bool = True,
                 token: bytes | None = None, upload_idle_s: float | None = None, log: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True)):
        self.store, self.scheduler, self.listen, self.ns = store, scheduler, listen, ns
        self.allow_remote, self.auth, self.auth_dictionary, self.tls = allow_remote, auth, auth_dictionary, tls
        self.code_digest = code_digest or os.environ.get("HWM_CODE_DIGEST") or project_digest()
        self.heartbeat_s = heartbeat_s or max(0.05, scheduler.lease_s / 4)
        self.expire_every_s, self.shared_store, self.log = expire_every_s, shared_store, log
        # every request must be signed with this (protocol.py, "Authentication")
        self.token = token if token is not None else P.load_or_create_token(store.state_dir())
        self._guard = P.RequestGuard(self.token)
        self._envelope = A.Envelope(self.token)
        self.instance = secrets.token_hex(16)  # this process; workers learn it at register
        self.session, self._expiry, self._decls = None, None, []
        self._stop, self._lock = threading.Event(), threading.Lock()
        self._registered: dict[str, dict[str, Any]] = {}  # worker -> its register info, since this process started
        self.blobs = Blobs(store, scheduler, log, **({"idle_s": upload_idle_s} if upload_idle_s else {}))
        (self._blob_manifest, self._blob_get, self._blob_put_begin, self._blob_put_chunk,
         self._blob_put_end) = (self.blobs.manifest, self.blobs.get, self.blobs.begin, self.blobs.chunk, self.blobs.end)
        self.lost_at: dict[str, float] = {}  # worker -> time its liveliness token went away

    # -- life cycle --------------------------------------------------------------------------
    def start(self) -> "Coordinator":
        import zenoh

        host, port = check_listen(self.listen, allow_remote=self.allow_remote, auth=self.auth,
                                  auth_dictionary=self.auth_dictionary, tls=self.tls)
        if self.auth_dictionary is not None:
            read_auth_dictionary(self.auth_dictionary)
        in_use = CoordinatorError(f"port {port} is already in use on {host}; choose another with --port")
        if not port_free(host, port):
            raise in_use
        self._reconcile_store()
        cfg = P.zenoh_config("router", listen=[self.listen], auth=self.auth,
                             auth_dictionary=self.auth_dictionary, tls=self.tls, private_rpc_ns=self.ns)
        try:
            self.session = zenoh.open(cfg)
        except Exception as e:  # noqa: BLE001 - zenoh raises ZError for everything
            if "in use" in str(e).lower():
                raise in_use from None
            raise CoordinatorError(f"cannot start the zenoh router on {self.listen}: {P.zenoh_error(e)}") from None
        try:
            for name, fn in self.handlers().items():
                self._decls.append(self.session.declare_queryable(P.rpc_key(self.ns, name), self._callback(name, fn)))
            self._decls.append(self.session.liveliness().declare_subscriber(
                P.worker_token_key(self.ns, "*"), self._on_liveliness, history=True))
            self._start_expiry()
        except BaseException:
            self.close()
            raise
        return self

    def start_inprocess(self) -> "Coordinator":
        """Serve workers of this process only (``handlers()`` through ``protocol.LocalTransport``):
        no zenoh, no port. Leases still expire, so a stuck slot's job is re-queued."""
        self._reconcile_store()
        self._start_expiry()
        return self

    def _start_expiry(self) -> None:
        self._expiry = threading.Thread(target=self._expire_loop, name="lease-expiry", daemon=True)
        self._expiry.start()

    def close(self) -> None:
        self._stop.set()
        if self._expiry is not None:
            self._expiry.join(timeout=5)
        for d in reversed(self._decls):
            with contextlib.suppress(Exception):  # already gone
                d.undeclare()
        self._decls.clear()
        if self.session is not None:
            try:
                self.session.close()
            finally:
                self.session = None
        self.blobs.close()

    def _reconcile_store(self) -> None:
        """Jobs committed to the store but not recorded (coordinator died in between) are done."""
        for j in self.scheduler.jobs():
            if j["state"] in ("pending", "running") and self.store.has(j["key"]):
                self.scheduler.mark_done(j["key"])

    def _expire_loop(self) -> None:
        while not self._stop.wait(self.expire_every_s):
            try:
                for key in self.scheduler.expire_leases():
                    self.log(f"lease expired, re-queued {self._job_id(key)}")
                self.blobs.reap()
            except Exception as e:  # noqa: BLE001 - keep expiring after a transient DB error
                self.log(f"lease expiry: {e}")

    def _job_id(self, key: str) -> str:
        j = self.scheduler.job(key)
        return j["id"] if j else key[:12]

    def _on_liveliness(self, sample) -> None:
        import zenoh

        worker = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.lost_at[worker] = time.time()
            self._registered.pop(worker, None)
            keys = self.scheduler.worker_lost(worker)
            if keys:
                self.log(f"worker {worker} lost; re-queued {', '.join(self._job_id(k) for k in keys)}")

    def _callback(self, name: str, fn):
        def cb(query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            query.reply(query.key_expr, self.serve(name, fn, payload))
        return cb

    def serve(self, name: str, fn: P.Handler, payload: bytes) -> bytes:
        """One request's bytes -> its reply's bytes (what the zenoh queryable of ``name`` does).
        Sizes are bounded and the envelope's tag checked before anything is parsed: an outsider's
        message, however big, costs one length check or one tag check."""
        if len(payload) > P.MAX_MESSAGE:
            return P.pack({"ok": False, "error": f"message of {len(payload)} bytes is over the {P.MAX_MESSAGE} byte limit"})
        try:
            payload, nonce = self._envelope.open(A.request_aad(name), payload)
        except A.Unauthentic:
            return P.pack({"ok": False, "error": P.UNAUTHENTICATED, "fatal": True})
        try:
            header, body = P.unpack(payload)
            if header.get("v") != P.PROTOCOL_VERSION:
                rh, rb = {"ok": False, "error": f"protocol version {header.get('v')} != {P.PROTOCOL_VERSION}"}, b""
            else:
                rh, rb = fn(header, body)
        except Exception as e:  # noqa: BLE001 - answer, never leave a worker waiting
            rh, rb = {"ok": False, "error": f"{type(e).__name__}: {e}".splitlines()[0]}, b""
        return self._envelope.seal(A.reply_aad(name, nonce), P.pack(rh, rb))[0]

    # -- protocol ----------------------------------------------------------------------------
    def handlers(self) -> dict[str, P.Handler]:
        registered_only = ("claim", "heartbeat", "complete", "fail", "blob_put_begin")
        # requests that change a job's state are valid for this coordinator process only (replays
        # of a captured one to a restarted coordinator on the same store are void)
        bound = (*registered_only, "blob_put_chunk", "blob_put_end")
        return {name: P.guarded(name, self.token, self._guard, self._refusing_errors(
                    getattr(self, f"_{name}"), name in registered_only), log=self.log,
                    instance=self.instance if name in bound else None) for name in P.RPCS}  # "register": _register

    def _register(self, h, _b):
        if (theirs := str(h.get("code_digest", ""))) != self.code_digest:  # a worker must run our code
            refusal = (f"refused: worker code {theirs[:12]} differs from coordinator code {self.code_digest[:12]}; "
                       "run the same checkout on both machines")
            self.log(f"{refusal} (worker {h.get('worker')} on {h.get('host')})")
            return {"ok": False, "error": refusal, "fatal": True}, b""
        info = {k: h.get(k) for k in ("host", "pid", "slots", "resources", "code_digest")}
        self.scheduler.register_worker(h["worker"], info)
        self._registered[h["worker"]] = info
        return {"ok": True, "lease_s": self.scheduler.lease_s, "heartbeat_s": self.heartbeat_s, "instance": self.instance,
                "shared_store": str(self.store.root.resolve()) if self.shared_store else None}, b""

    def _refusing_errors(self, fn: P.Handler, registered_only: bool) -> P.Handler:
        """``fn``, whose exceptions (a malformed or forged request) become a one-line refusal; if
        ``registered_only``, a worker not registered here (e.g. after a restart) is told to register."""
        def handler(h, b):
            if registered_only and h.get("worker") not in self._registered:
                return {"ok": False, "error": "unknown worker: register first", "register": True}, b""
            try:
                return fn(h, b)
            except (KeyError, ValueError, TypeError) as e:
                return {"ok": False, "error": f"{type(e).__name__}: {e}".splitlines()[0]}, b""
        return handler

    def _claim(self, h, _b):
        job = self.scheduler.claim(h["worker"], h.get("resources"))
        return {"ok": True, "job": job}, b""

    def _heartbeat(self, h, _b):
        ok = self.scheduler.heartbeat(h["worker"], h["key"], int(h["attempt"]), float(h.get("progress", 0.0)),
                                      h.get("message", ""))
        return {"ok": True, "current": ok}, b""

    def _complete(self, h, _b):
        key = h["key"]
        if not self.store.has(key):
            return {"ok": False, "error": f"artifact {key[:12]} is not in the coordinator's store; upload it first",
                    "missing": True}, b""
        recorded = self.scheduler.complete(h["worker"], key, int(h["attempt"]))
        if not recorded:
            self.log(f"ignored stale result for {self._job_id(key)} attempt {h['attempt']} from {h['worker']}")
        return {"ok": True, "recorded": recorded, **self._claim_next(h)}, b""

    def _claim_next(self, h) -> dict[str, Any]:
        """``claim`` piggybacked on complete/fail: the next job in the same round trip."""
        if h.get("claim") is None:
            return {}
        return {"job": self.scheduler.claim(h["worker"], h["claim"])}

    def _fail(self, h, _b):
        recorded = self.scheduler.fail(h["worker"], h["key"], int(h["attempt"]), str(h.get("error", ""))[:2000],
                                       final=h.get("final") is True)
        if recorded:  # an input found corrupt was quarantined: recompute it before this job runs again
            for dep in (self.scheduler.job(h["key"]) or {}).get("deps", []):
                rec = self.scheduler.job(dep)
                if rec and rec["state"] == "done" and not self.store.has(dep):
                    self.log(f"input {rec['id']} is gone from the store (corrupt?); recomputing it")
                    self.scheduler.reset(dep)
        return {"ok": True, "recorded": recorded, **self._claim_next(h)}, b""

    def _status(self, _h, _b):
        return {"ok": True, "status": self.scheduler.status()}, b""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m workers.coordinator", parents=[listener_parser()],
                                 description="Serve jobs to zenoh workers without running any here (`hwm run` "
                                             "runs its coordinator in its own process).")
    ap.add_argument("--store", type=Path, required=True, help="artifact store root")
    ap.add_argument("--jobs", type=Path, help="JSON list of job dicts to add (topological order)")
    ap.add_argument("--pipeline", type=Path, help="add the jobs of this pipeline.yaml that are not cached")
    ap.add_argument("--profile", help="profile of --pipeline")
    ap.add_argument("--lease-s", type=float, default=30.0, help="job lease (renewed by heartbeats)")
    ap.add_argument("--max-attempts", type=int, default=3, help="attempts before a job is failed")
    ap.add_argument("--no-shared-store", action="store_true", help="never offer the store path to workers")
    ap.add_argument("--until-done", action="store_true", help="exit when every job is done or failed")
    args = ap.parse_args(argv)
    store = Store(args.store)
    try:  # the locks `hwm run` takes: `hwm gc` must not run under this coordinator, nor a second one
        locks = hold_scheduler_lock(store, "python -m workers.coordinator")  # held until exit
    except StoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    sched = Scheduler.for_store(store, lease_s=args.lease_s, max_attempts=args.max_attempts)
    if args.jobs:
        sched.add_jobs(json.loads(args.jobs.read_text()))
    tls = listener_tls(args)
    port = args.port or P.DEFAULT_PORT  # a coordinator alone serves workers started elsewhere: a known port
    coord = Coordinator(store, sched, f"{'tls' if tls else 'tcp'}/{args.listen}:{port}",
                        allow_remote=args.allow_remote, auth_dictionary=args.auth_dictionary, tls=tls,
                        shared_store=not args.no_shared_store)
    stop = threading.Event()  # SIGTERM/SIGINT, or every job finished with --until-done
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    from workers.spec import PipelineError, load_pipeline
    try:
        if args.pipeline:
            from workers.engine import ingest_files, plan
            pipeline = load_pipeline(args.pipeline, args.profile)
            ingest_files(pipeline, store)
            sched.add_jobs(p.job.to_dict() for p in plan(pipeline, store) if p.will_run)
        coord.start()
        while not stop.wait(0.2) and not (args.until_done and sched.finished()):
            pass
        return 0
    except (CoordinatorError, PipelineError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        coord.close()
        sched.close()
        for f in locks:
            f.close()


if __name__ == "__main__":
    sys.exit(main())

