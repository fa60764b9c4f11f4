"""The coordinator: a zenoh router in this process, answering workers on behalf of a Scheduler.

It holds no job state of its own (that is the Scheduler's SQLite database); it translates
zenoh queries into Scheduler calls, serves and receives artifact blobs, watches workers'
liveliness tokens and expires leases. ``handlers()`` is the whole protocol, so tests can drive
it in-process through ``protocol.LocalTransport`` exactly as workers do over zenoh.
"""
from __future__ import annotations

import argparse
import errno
import json
import os
import shutil
import signal
import socket
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from storage.errors import CorruptArtifactError
from storage.store import Store, check_file_name, check_key, inside
from workers import protocol as P
from workers.codedigest import REPO_ROOT, project_digest
from workers.scheduler import Scheduler


class CoordinatorError(Exception):
    """Cannot start (port in use, unsafe listen address): one line naming the fix."""


def check_listen(listen: str, *, allow_remote: bool, auth: tuple[str, str] | None,
                 auth_dictionary: Path | None, tls: dict[str, str] | None) -> tuple[str, int]:
    host, port = P.endpoint_host_port(listen)
    if not P.is_loopback(host):
        if not allow_remote:
            raise CoordinatorError(
                f"refusing to listen on {listen}: not a loopback address; pass --allow-remote "
                f"(and configure --auth-dictionary or --tls) to accept workers from other machines")
        if not (auth_dictionary or auth) and not tls:
            raise CoordinatorError(
                f"refusing to listen on {listen} without authentication: configure zenoh user/password "
                f"(--auth-dictionary FILE) or TLS (--tls-cert/--tls-key) first")
    return host, port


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


class Coordinator:
    def __init__(
        self,
        store: Store,
        scheduler: Scheduler,
        listen: str = f"tcp/127.0.0.1:{P.DEFAULT_PORT}",
        *,
        ns: str = "hwm",
        allow_remote: bool = False,
        auth: tuple[str, str] | None = None,
        auth_dictionary: Path | None = None,
        tls: dict[str, str] | None = None,
        code_digest: str | None = None,
        heartbeat_s: float | None = None,
        expire_every_s: float = 0.25,
        shared_store: bool = True,
        token: bytes | None = None,
        log: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True),
    ):
        self.store, self.scheduler, self.listen, self.ns = store, scheduler, listen, ns
        self.allow_remote, self.auth, self.auth_dictionary, self.tls = allow_remote, auth, auth_dictionary, tls
        self.code_digest = code_digest or os.environ.get("HWM_CODE_DIGEST") or project_digest()
        self.heartbeat_s = heartbeat_s or max(0.05, scheduler.lease_s / 4)
        self.expire_every_s = expire_every_s
        self.shared_store = shared_store
        # every request must be signed with this (protocol.py, "Authentication")
        self.token = token if token is not None else P.load_or_create_token(store.state_dir())
        self._guard = P.RequestGuard(self.token)
        self.log = log
        self.session = None
        self._decls: list[Any] = []
        self._stop = threading.Event()
        self._expiry: threading.Thread | None = None
        self._registered: dict[str, dict[str, Any]] = {}
        self._uploads: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self.lost_at: dict[str, float] = {}  # worker -> time its liveliness token went away

    # -- life cycle --------------------------------------------------------------------------
    def start(self) -> "Coordinator":
        import zenoh

        host, port = check_listen(self.listen, allow_remote=self.allow_remote, auth=self.auth,
                                  auth_dictionary=self.auth_dictionary, tls=self.tls)
        if self.auth_dictionary is not None:
            read_auth_dictionary(self.auth_dictionary)
        if not port_free(host, port):
            raise CoordinatorError(f"port {port} is already in use on {host}; choose another with --port")
        self._reconcile_store()
        cfg = P.zenoh_config("router", listen=[self.listen], auth=self.auth,
                             auth_dictionary=self.auth_dictionary, tls=self.tls, private_rpc_ns=self.ns)
        try:
            self.session = zenoh.open(cfg)
        except Exception as e:  # noqa: BLE001 - zenoh raises ZError for everything
            if "in use" in str(e).lower():
                raise CoordinatorError(f"port {port} is already in use on {host}; choose another with --port") from None
            raise CoordinatorError(f"cannot start the zenoh router on {self.listen}: {str(e).splitlines()[0]}") from None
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
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - already gone
                pass
        self._decls.clear()
        if self.session is not None:
            try:
                self.session.close()
            finally:
                self.session = None
        for up in list(self._uploads.values()):
            shutil.rmtree(up["tmp"], ignore_errors=True)
        self._uploads.clear()

    def __enter__(self) -> "Coordinator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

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
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                header, body = P.unpack(payload)
                if header.get("v") != P.PROTOCOL_VERSION:
                    rh, rb = {"ok": False, "error": f"protocol version {header.get('v')} != {P.PROTOCOL_VERSION}"}, b""
                else:
                    rh, rb = fn(header, body)
            except Exception as e:  # noqa: BLE001 - answer, never leave a worker waiting
                rh, rb = {"ok": False, "error": f"{type(e).__name__}: {e}".splitlines()[0]}, b""
            query.reply(query.key_expr, P.pack(rh, rb))
        return cb

    # -- protocol ----------------------------------------------------------------------------
    def handlers(self) -> dict[str, P.Handler]:
        table = {
            "register": self._register, "claim": self._claim, "heartbeat": self._heartbeat,
            "complete": self._complete, "fail": self._fail, "status": self._status,
            "blob_manifest": self._blob_manifest, "blob_get": self._blob_get,
            "blob_put_begin": self._put_begin, "blob_put_chunk": self._put_chunk, "blob_put_end": self._put_end,
        }
        return {name: P.guarded(name, self.token, self._guard, _refusing_errors(fn)) for name, fn in table.items()}

    def _register(self, h, _b):
        refusal = P.check_digest(h.get("code_digest", ""), self.code_digest)
        if refusal:
            self.log(f"{refusal} (worker {h.get('worker')} on {h.get('host')})")
            return {"ok": False, "error": refusal, "fatal": True}, b""
        info = {k: h.get(k) for k in ("host", "pid", "slots", "resources", "code_digest")}
        self.scheduler.register_worker(h["worker"], info)
        self._registered[h["worker"]] = info
        return {"ok": True, "lease_s": self.scheduler.lease_s, "heartbeat_s": self.heartbeat_s,
                "shared_store": str(self.store.root.resolve()) if self.shared_store else None}, b""

    def _known(self, h) -> dict[str, Any] | None:
        if h.get("worker") not in self._registered:
            return {"ok": False, "error": "unknown worker: register first", "register": True}
        return None

    def _claim(self, h, _b):
        if (r := self._known(h)) is not None:
            return r, b""
        job = self.scheduler.claim(h["worker"], h.get("resources"))
        return {"ok": True, "job": job}, b""

    def _heartbeat(self, h, _b):
        if (r := self._known(h)) is not None:
            return r, b""
        ok = self.scheduler.heartbeat(h["worker"], h["key"], int(h["attempt"]), float(h.get("progress", 0.0)),
                                      h.get("message", ""))
        return {"ok": True, "current": ok}, b""

    def _complete(self, h, _b):
        if (r := self._known(h)) is not None:
            return r, b""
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
        if (r := self._known(h)) is not None:
            return r, b""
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

    def _blob_manifest(self, h, _b):
        try:
            return {"ok": True, "manifest": self.store.manifest(h["key"])}, b""
        except KeyError:
            return {"ok": False, "error": f"artifact {h['key'][:12]} not in the coordinator's store"}, b""

    def _blob_get(self, h, _b):
        key, name = check_key(h.get("key")), check_file_name(h.get("file"))
        man = self.store.manifest(key)
        if name not in man["files"]:
            return {"ok": False, "error": f"artifact {key[:12]} has no file {name!r}"}, b""
        root = Path(self.store.artifact_dir(key))
        if not inside(root, root / name):  # never follow a link out of the store
            return {"ok": False, "error": f"artifact {key[:12]}: {name!r} is not a regular file inside it"}, b""
        return P.serve_chunk(root / name, int(h["offset"]), int(h["size"]))

    def _put_begin(self, h, _b):
        if (r := self._known(h)) is not None:
            return r, b""
        key = check_key(h.get("key"))
        if not self.scheduler.holds(h["worker"], key):  # results come only from the job's current lease holder
            return {"ok": False, "error": f"worker {h['worker']} holds no lease on job {key[:12]}; upload refused"}, b""
        for name in (h.get("manifest") or {}).get("files", {}):
            check_file_name(name)
        spec, man = self.scheduler.spec(key) or {}, h.get("manifest") or {}
        wrong = [f for f in ("stage", "params", "inputs", "code_digest", "seed") if man.get(f) != spec.get(f)]
        if wrong:  # a result is accepted only as what was planned under its key
            return {"ok": False, "error": f"the manifest of {key[:12]} does not match its job ({', '.join(wrong)}); "
                                          "upload refused"}, b""
        if self.store.has(key):
            return {"ok": True, "exists": True}, b""
        upload = uuid.uuid4().hex
        with self._lock:
            self._uploads[upload] = {"key": key, "manifest": h["manifest"], "tmp": Path(self.store.new_tmp()),
                                     "t": time.time()}
        return {"ok": True, "upload": upload}, b""

    def _put_chunk(self, h, body):
        up = self._uploads.get(h["upload"])
        if up is None:
            return {"ok": False, "error": "unknown upload (coordinator restarted?): start again"}, b""
        if P.sha256_bytes(body) != h["sha256"]:
            return {"ok": False, "error": f"chunk of {h['file']} at {h['offset']} does not match its sha256"}, b""
        name = check_file_name(h.get("file"))
        if name not in up["manifest"]["files"]:
            return {"ok": False, "error": f"file {name!r} is not in the manifest"}, b""
        dst = up["tmp"] / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        with open(dst, "r+b" if dst.exists() else "wb") as f:
            f.seek(int(h["offset"]))
            f.write(body)
        return {"ok": True}, b""

    def _put_end(self, h, _b):
        with self._lock:
            up = self._uploads.pop(h["upload"], None)
        if up is None:
            return {"ok": False, "error": "unknown upload (coordinator restarted?): start again"}, b""
        try:
            committed = self.store.commit(up["key"], up["tmp"], up["manifest"])  # checks every file's hash
        except CorruptArtifactError as e:
            return {"ok": False, "error": str(e)}, b""
        finally:
            shutil.rmtree(up["tmp"], ignore_errors=True)
        return {"ok": True, "committed": committed}, b""


def _refusing_errors(fn: P.Handler) -> P.Handler:
    """A handler whose exceptions (a malformed or forged request) become a one-line refusal."""
    def handler(h, b):
        try:
            return fn(h, b)
        except (KeyError, ValueError, TypeError) as e:
            return {"ok": False, "error": f"{type(e).__name__}: {e}".splitlines()[0]}, b""
    return handler


def serve(coord: Coordinator, *, until_done: bool = False, poll_s: float = 0.2) -> int:
    """Run ``coord`` until SIGTERM/SIGINT (or until every job finished); always closes."""
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        coord.start()
        while not stop.wait(poll_s):
            if until_done and coord.scheduler.finished():
                break
        return 0
    finally:
        coord.close()
        for s, h in old.items():
            signal.signal(s, h)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m workers.coordinator",
                                 description="Serve a run's jobs to zenoh workers (normally started by `hwm run`).")
    ap.add_argument("--store", type=Path, required=True, help="artifact store root")
    ap.add_argument("--jobs", type=Path, help="JSON list of job dicts to add (topological order)")
    ap.add_argument("--pipeline", type=Path, help="add the jobs of this pipeline.yaml that are not cached")
    ap.add_argument("--profile", help="profile of --pipeline")
    ap.add_argument("--host", default="127.0.0.1", help="listen address (non-loopback needs --allow-remote + auth/TLS)")
    ap.add_argument("--port", type=int, default=P.DEFAULT_PORT, help="listen port")
    ap.add_argument("--allow-remote", action="store_true", help="allow a non-loopback listen address")
    ap.add_argument("--auth-dictionary", type=Path, help="zenoh user:password dictionary file")
    ap.add_argument("--tls-cert", help="TLS certificate (PEM)")
    ap.add_argument("--tls-key", help="TLS private key (PEM)")
    ap.add_argument("--lease-s", type=float, default=30.0, help="job lease (renewed by heartbeats)")
    ap.add_argument("--max-attempts", type=int, default=3, help="attempts before a job is failed")
    ap.add_argument("--no-shared-store", action="store_true", help="never offer the store path to workers")
    ap.add_argument("--until-done", action="store_true", help="exit when every job is done or failed")
    args = ap.parse_args(argv)
    store = Store(args.store)
    sched = Scheduler.for_store(store, lease_s=args.lease_s, max_attempts=args.max_attempts)
    if args.jobs:
        sched.add_jobs(json.loads(args.jobs.read_text()))
    if args.pipeline:
        from workers.engine import ingest_files, plan
        from workers.spec import PipelineError, load_pipeline

        try:
            pipeline = load_pipeline(args.pipeline, args.profile)
        except PipelineError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        ingest_files(pipeline, store)
        sched.add_jobs(p.job.to_dict() for p in plan(pipeline, store) if p.will_run)
    tls = None
    if args.tls_cert or args.tls_key:
        tls = {"listen_certificate": args.tls_cert, "listen_private_key": args.tls_key}
    proto = "tls" if tls else "tcp"
    coord = Coordinator(store, sched, f"{proto}/{args.host}:{args.port}", allow_remote=args.allow_remote,
                        auth_dictionary=args.auth_dictionary, tls=tls, shared_store=not args.no_shared_store)
    try:
        return serve(coord, until_done=args.until_done)
    except CoordinatorError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        sched.close()


if __name__ == "__main__":
    sys.exit(main())

