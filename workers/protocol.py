"""Wire protocol between the coordinator and workers (over zenoh, or in-process in tests).

Every message is one zenoh query and its reply. Payload framing (both ways):

    4 bytes big-endian header length | header: UTF-8 JSON object | body: raw bytes (blobs)

Key expressions, under a namespace (default ``hwm``):

    <ns>/rpc/<name>          queryables on the coordinator, one per name in ``RPCS``
    <ns>/worker/<worker_id>  liveliness token of each worker

Request headers carry ``"v": PROTOCOL_VERSION``; replies carry ``"ok": bool`` and, when false,
``"error"`` (one line). Requests (fields besides ``v``):

    register     worker, host, pid, slots, resources {cpu, gpu}, code_digest
                 -> ok, lease_s, heartbeat_s, shared_store (the coordinator's store root or null);
                 ok false + fatal: refused (code digest mismatch), do not retry
    any request from a worker the coordinator does not know (it restarted) -> ok false + register
    claim        worker, resources (free cpu/gpu now) -> ok, job (job dict + attempt) or null
    heartbeat    worker, key, attempt, progress, message -> ok, current (false: stop the job)
    complete     worker, key, attempt -> ok, recorded (false: stale/duplicate, ignored);
                 ok false + missing: the artifact is not in the coordinator's store (upload it)
    fail         worker, key, attempt, error -> ok, recorded
                 (complete and fail may carry claim: {cpu, gpu}; the reply then has job, as claim's)
    status       -> ok, status (Scheduler.status())
    blob_manifest key -> ok, manifest
    blob_get     key, file, offset, size -> ok, sha256 (of this chunk), total; body = the bytes
    blob_put_begin key, manifest -> ok, upload (id) or exists: true
    blob_put_chunk upload, file, offset, sha256; body = the bytes -> ok
    blob_put_end upload -> ok, committed

Blobs move in chunks of at most ``CHUNK_SIZE`` (zenoh drops big messages under congestion);
every chunk and every whole file is checked against sha256 on arrival, and nothing is unpickled.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
import time
from pathlib import Path
from typing import Any, Callable, Protocol

PROTOCOL_VERSION = 1
DEFAULT_PORT = 7447
CHUNK_SIZE = 4 << 20  # bytes per blob piece (must stay <= 16 MB)
RPCS = (
    "register", "claim", "heartbeat", "complete", "fail", "status",
    "blob_manifest", "blob_get", "blob_put_begin", "blob_put_chunk", "blob_put_end",
)
PROJECT_DIRS = ("hwm", "stages", "storage", "workers")
REPO_ROOT = Path(__file__).resolve().parent.parent


class ProtocolError(Exception):
    """A reply said no (``ok: false``) or did not come: one line naming the cause."""


class NoReply(ProtocolError):
    """Nobody answered (coordinator not there yet, or gone): retry later."""


# -- framing ----------------------------------------------------------------------------------
def pack(header: dict[str, Any], body: bytes = b"") -> bytes:
    h = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack(">I", len(h)) + h + bytes(body)


def unpack(data: bytes) -> tuple[dict[str, Any], bytes]:
    if len(data) < 4:
        raise ProtocolError("truncated message")
    (n,) = struct.unpack(">I", data[:4])
    if 4 + n > len(data):
        raise ProtocolError("truncated message header")
    return json.loads(data[4:4 + n]), data[4 + n:]


def rpc_key(ns: str, name: str) -> str:
    return f"{ns}/rpc/{name}"


def worker_token_key(ns: str, worker_id: str) -> str:
    return f"{ns}/worker/{worker_id}"


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


# -- code identity ----------------------------------------------------------------------------
def project_digest(root: Path = REPO_ROOT) -> str:
    """sha256 over every project source file: a worker must run the coordinator's code."""
    h = hashlib.sha256()
    for d in PROJECT_DIRS:
        for p in sorted((root / d).rglob("*.py")):
            if "__pycache__" in p.parts:
                continue
            h.update(p.relative_to(root).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def check_digest(worker_digest: str, coord_digest: str) -> str | None:
    """None if equal, else the one-line refusal naming both versions."""
    if worker_digest == coord_digest:
        return None
    return (f"refused: worker code {worker_digest[:12]} differs from coordinator code {coord_digest[:12]}; "
            f"run the same checkout on both machines")


# -- transports -------------------------------------------------------------------------------
class Transport(Protocol):
    def request(self, name: str, header: dict[str, Any], body: bytes = b"",
                timeout: float = 5.0) -> tuple[dict[str, Any], bytes]:
        """Send one request; return the reply (raises NoReply if nobody answered)."""


Handler = Callable[[dict[str, Any], bytes], tuple[dict[str, Any], bytes]]


class LocalTransport:
    """Calls the coordinator's handlers directly: the same protocol, in-process (tests)."""

    def __init__(self, handlers: dict[str, Handler]):
        self.handlers = handlers

    def request(self, name, header, body=b"", timeout=5.0):
        header = {"v": PROTOCOL_VERSION, **header}
        h, b = unpack(pack(*self.handlers[name](*unpack(pack(header, body)))))
        return h, b


class ZenohTransport:
    """Requests as zenoh queries (congestion control BLOCK: never dropped under load)."""

    def __init__(self, session, ns: str = "hwm"):
        self.session, self.ns = session, ns

    def request(self, name, header, body=b"", timeout=5.0):
        import zenoh

        header = {"v": PROTOCOL_VERSION, **header}
        replies = self.session.get(
            rpc_key(self.ns, name), payload=pack(header, body), timeout=timeout,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        for reply in replies:
            if reply.ok is not None:
                return unpack(reply.ok.payload.to_bytes())
            raise ProtocolError(f"{name}: {reply.err.payload.to_string()}")
        raise NoReply(f"{name}: no coordinator answered")


def call(transport: Transport, name: str, header: dict[str, Any], body: bytes = b"",
         timeout: float = 5.0) -> tuple[dict[str, Any], bytes]:
    """``request`` that raises ProtocolError on ``ok: false``."""
    h, b = transport.request(name, header, body, timeout)
    if not h.get("ok"):
        raise ProtocolError(f"{name}: {h.get('error', 'refused')}")
    return h, b


# -- zenoh configuration ----------------------------------------------------------------------
def zenoh_config(mode: str, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 auth: tuple[str, str] | None = None, auth_dictionary: Path | None = None,
                 tls: dict[str, str] | None = None, lease_ms: int | None = None):
    """A zenoh Config: scouting off (no multicast surprises), explicit endpoints only."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    if auth is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(auth[0]))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(auth[1]))
    if auth_dictionary is not None:
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(auth_dictionary)))
    for k, v in (tls or {}).items():  # e.g. listen_private_key, listen_certificate, root_ca_certificate
        c.insert_json5(f"transport/link/tls/{k}", json.dumps(str(v)))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return c


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    """``tcp/127.0.0.1:7447`` -> ("127.0.0.1", 7447)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    return host.strip("[]"), int(port.split("#")[0])


def is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


# -- blob transfer ----------------------------------------------------------------------------
def serve_chunk(path: Path, offset: int, size: int) -> tuple[dict[str, Any], bytes]:
    size = min(int(size), CHUNK_SIZE)
    with open(path, "rb") as f:
        f.seek(offset)
        data = f.read(size)
    return {"ok": True, "sha256": sha256_bytes(data), "total": path.stat().st_size}, data


def fetch_artifact(transport: Transport, store, key: str, *, chunk_size: int = CHUNK_SIZE,
                   retries: int = 3, timeout: float = 30.0, stats: dict | None = None) -> dict[str, Any]:
    """Copy artifact ``key`` from the coordinator's store into ``store`` (hash-verified).

    A chunk whose bytes do not match its sha256, or a file that does not match the manifest,
    is thrown away and fetched again (up to ``retries`` times); it is never committed.
    """
    if store.has(key):
        return store.manifest(key)
    stats = stats if stats is not None else {}
    h, _ = call(transport, "blob_manifest", {"key": key}, timeout=timeout)
    manifest = h["manifest"]
    tmp = Path(store.new_tmp())
    try:
        for name, meta in sorted(manifest["files"].items()):
            dst = tmp / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            for attempt in range(retries + 1):
                digest = hashlib.sha256()
                with open(dst, "wb") as f:
                    offset = 0
                    while True:  # one request even for an empty file
                        n = min(chunk_size, meta["size"] - offset)
                        for chunk_try in range(retries + 1):
                            ch, data = call(transport, "blob_get",
                                            {"key": key, "file": name, "offset": offset, "size": n},
                                            timeout=timeout)
                            if len(data) == n and sha256_bytes(data) == ch["sha256"]:
                                break
                            stats["rejected_chunks"] = stats.get("rejected_chunks", 0) + 1
                        else:
                            raise ProtocolError(f"blob {key[:12]}/{name}: chunk at {offset} corrupt {retries + 1} times")
                        f.write(data)
                        digest.update(data)
                        offset += n
                        stats["bytes"] = stats.get("bytes", 0) + n
                        if offset >= meta["size"]:
                            break
                    f.flush()
                    os.fsync(f.fileno())
                if digest.hexdigest() == meta["sha256"]:
                    break
                stats["rejected_files"] = stats.get("rejected_files", 0) + 1
            else:
                raise ProtocolError(f"blob {key[:12]}/{name}: does not match its sha256 after {retries + 1} tries")
        store.commit(key, tmp, manifest)  # re-hashes every file against the manifest
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return store.manifest(key)


def upload_artifact(transport: Transport, store, key: str, *, worker: str, chunk_size: int = CHUNK_SIZE,
                    timeout: float = 30.0) -> bool:
    """Send artifact ``key`` from ``store`` to the coordinator's store. True if newly committed.
    ``worker``: the sender, which must hold the job's lease (the coordinator refuses others)."""
    manifest = store.manifest(key)
    h, _ = call(transport, "blob_put_begin", {"key": key, "manifest": manifest, "worker": worker}, timeout=timeout)
    if h.get("exists"):
        return False
    upload = h["upload"]
    d = Path(store.artifact_dir(key))
    for name, meta in sorted(manifest["files"].items()):
        with open(d / name, "rb") as f:
            offset = 0
            while True:  # one piece even for an empty file, so the receiver creates it
                data = f.read(chunk_size)
                call(transport, "blob_put_chunk",
                     {"upload": upload, "file": name, "offset": offset, "sha256": sha256_bytes(data)},
                     data, timeout=timeout)
                offset += len(data)
                if offset >= meta["size"]:
                    break
    h, _ = call(transport, "blob_put_end", {"upload": upload}, timeout=timeout)
    return bool(h.get("committed"))


def backoff(attempt: int, base: float = 0.2, cap: float = 5.0) -> float:
    return min(cap, base * (2 ** min(attempt, 10)))


def now() -> float:
    return time.time()
