"""Wire protocol between the coordinator and workers (over zenoh, or in-process in tests).

Every message is one zenoh query and its reply. Payload framing (both ways):

    4 bytes big-endian header length | header: UTF-8 JSON object | body: raw bytes (blobs)

Key expressions, under a namespace (default ``hwm``):

    <ns>/rpc/<name>          queryables on the coordinator, one per name in ``RPCS``
    <ns>/worker/<worker_id>  liveliness token of each worker

Request headers carry ``"v": PROTOCOL_VERSION``; replies carry ``"ok": bool`` and, when false,
``"error"`` (one line). Requests (fields besides ``v``):

    register     worker, host, pid, slots, resources {cpu, gpu}, code_digest
                 -> ok, lease_s, heartbeat_s, instance (this coordinator process), shared_store
                 (the coordinator's store root or null);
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
    blob_put_begin key, manifest, worker, attempt -> ok, upload (id) or exists: true
    blob_put_chunk upload, file, offset, sha256; body = the bytes -> ok
    blob_put_end upload -> ok, committed

Blobs move in chunks of at most ``CHUNK_SIZE`` (zenoh drops big messages under congestion);
every chunk and every whole file is checked against sha256 on arrival, and nothing is unpickled.

Authentication (docs/security.md, workers/auth.py): over zenoh every message is sealed in an
AES-256-GCM envelope keyed by the run token (its tag checked before anything is parsed); inside,
every request and reply carries ``mac``, an HMAC-SHA256 with the run token over the message's
kind, header and body digest; a request also carries ``nonce``, ``ts`` and (after register)
``instance`` (the coordinator refuses stale, replayed or other-instance ones), and a reply's MAC
covers its request's nonce, so it answers that request only. A worker asks every queryable
(``QueryTarget.ALL``) and takes the first reply that opens and has a valid MAC: a peer without
the token can neither call the coordinator, nor answer for it, nor read what travels.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import struct
from pathlib import Path
from typing import Any, Callable, Protocol

from workers import auth as A, zenohconf as Z

PROTOCOL_VERSION = 2  # 2: the envelope (workers/auth.py), coordinator instances
DEFAULT_PORT = 7447
CHUNK_SIZE = 4 << 20  # bytes per blob piece (must stay <= 16 MB)
MAX_HEADER = 1 << 20  # bytes of JSON header in one message (a manifest with its params fits easily)
MAX_MESSAGE = 4 + MAX_HEADER + CHUNK_SIZE + 64  # the largest message an honest peer sends (64: envelope)
MAX_PLAIN_REPLY = 4096  # a plaintext reply (a refusal to a worker without the token) is small
RPCS = ("register", "claim", "heartbeat", "complete", "fail", "status",
        "blob_manifest", "blob_get", "blob_put_begin", "blob_put_chunk", "blob_put_end")


class ProtocolError(Exception):
    """A reply said no (``ok: false``) or did not come: one line naming the cause."""


class NoReply(ProtocolError):
    """Nobody answered (coordinator not there yet, or gone): retry later."""


# -- framing ----------------------------------------------------------------------------------
def pack(header: dict[str, Any], body: bytes = b"") -> bytes:
    h = json.dumps(header, separators=(",", ":")).encode()
    if len(h) > MAX_HEADER:
        raise ProtocolError(f"message header of {len(h)} bytes is over the {MAX_HEADER} byte limit: "
                            "send big data as a body (blob), not in the header")
    return struct.pack(">I", len(h)) + h + bytes(body)


def unpack(data: bytes, max_header: int | None = None) -> tuple[dict[str, Any], bytes]:
    """(header, body) of one message; ProtocolError for anything else, whatever its shape, size or
    depth (a peer's garbage must never raise anything but ProtocolError)."""
    max_header = MAX_HEADER if max_header is None else max_header
    if len(data) < 4:
        raise ProtocolError("truncated message")
    (n,) = struct.unpack(">I", data[:4])
    if n > max_header:  # bounded before parsing: a huge header costs nothing
        raise ProtocolError(f"message header of {n} bytes is over the {max_header} byte limit")
    if 4 + n > len(data):
        raise ProtocolError("truncated message header")
    try:
        header = json.loads(bytes(data[4:4 + n]))
    except (ValueError, RecursionError) as e:  # not UTF-8 / not JSON / nested past the parser's limit
        raise ProtocolError(f"undecodable message header ({type(e).__name__})") from None
    if not isinstance(header, dict):
        raise ProtocolError("message header is not a JSON object")
    return header, data[4 + n:]


def rpc_key(ns: str, name: str) -> str:
    return f"{ns}/rpc/{name}"


def worker_token_key(ns: str, worker_id: str) -> str:
    return f"{ns}/worker/{worker_id}"


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


# -- authentication (workers/auth.py) -----------------------------------------------------------
TOKEN_FILE, MAX_SKEW_S, UNAUTHENTICATED, SKEWED = A.TOKEN_FILE, A.MAX_SKEW_S, A.UNAUTHENTICATED, A.SKEWED
load_or_create_token, read_token, parse_token = A.load_or_create_token, A.read_token, A.parse_token
_mac, seal_request, seal_reply, reply_is_authentic = A.mac, A.seal_request, A.seal_reply, A.reply_is_authentic
RequestGuard, guarded = A.RequestGuard, A.guarded


# -- transports -------------------------------------------------------------------------------
class Transport(Protocol):
    def request(self, name: str, header: dict[str, Any], body: bytes = b"",
                timeout: float = 5.0) -> tuple[dict[str, Any], bytes]:
        """Send one request; return the reply (raises NoReply if nobody answered)."""


Handler = Callable[[dict[str, Any], bytes], tuple[dict[str, Any], bytes]]


def _accept(token: bytes | None, name: str, request: dict[str, Any], replies) -> tuple[dict[str, Any], bytes]:
    """The first authentic reply; a refusal for a bad token is fatal; anything else is ignored."""
    refused = None
    for h, b in replies:
        if isinstance(h, dict) and token is not None and h.get("error") == A.SKEWED and reply_is_authentic(
                token, name, request, h, b):
            raise ProtocolError(f"{name}: {A.SKEWED}")
        if not isinstance(h, dict):
            continue
        try:
            authentic = token is None or reply_is_authentic(token, name, request, h, b)
        except Exception:  # noqa: BLE001 - a header the MAC cannot even be computed over is not authentic
            continue
        if authentic:
            return h, b
        if h.get("error") == UNAUTHENTICATED:
            refused = h
    if refused is not None:
        raise AuthenticationError(f"{name}: {UNAUTHENTICATED}; give it the run token "
                                  f"(<store>/state/{TOKEN_FILE} of the coordinator's store) with --token-file")
    raise NoReply(f"{name}: no coordinator answered")


class AuthenticationError(ProtocolError):
    """The coordinator refused this worker's token: retrying cannot help."""


def _outgoing(token: bytes | None, name: str, header: dict[str, Any], body: bytes,
              instance: str | None) -> dict[str, Any]:
    """A request header with the protocol version and the coordinator instance it is meant for
    (MAC-bound: a captured request is void once that coordinator process is gone), signed unless
    ``token`` is None (an outsider)."""
    header = {"v": PROTOCOL_VERSION, **header}
    if instance is not None and name != "register":
        header["instance"] = instance
    return header if token is None else seal_request(token, name, header, body)


class _Instance:
    """A transport remembers the coordinator instance its last ``register`` was answered by."""
    instance: str | None = None

    def _learn(self, name: str, reply: tuple[dict[str, Any], bytes]) -> tuple[dict[str, Any], bytes]:
        if name == "register" and reply[0].get("ok") and isinstance(reply[0].get("instance"), str):
            self.instance = reply[0]["instance"]
        return reply


class LocalTransport(_Instance):
    """Calls the coordinator's handlers directly: the same protocol, in-process (tests).
    ``token`` None sends unsigned requests (what an outsider can do)."""

    def __init__(self, handlers: dict[str, Handler], token: bytes | None = None):
        self.handlers, self.token = handlers, token

    def request(self, name, header, body=b"", timeout=5.0):
        header = _outgoing(self.token, name, header, body, self.instance)
        reply = unpack(pack(*self.handlers[name](*unpack(pack(header, body)))))
        return self._learn(name, _accept(self.token, name, header, [reply]))


class ZenohTransport(_Instance):
    """Requests as zenoh queries to every queryable (a rogue one cannot hide the coordinator's
    reply), congestion control BLOCK (never dropped under load), no reply consolidation. With a
    token, every request and reply travels in the envelope (``auth.Envelope``): a peer without the
    token reads nothing and cannot answer."""

    def __init__(self, session, ns: str = "hwm", token: bytes | None = None):
        self.session, self.ns, self.token = session, ns, token
        self.envelope = A.Envelope(token) if token is not None else None

    def request(self, name, header, body=b"", timeout=5.0):
        import zenoh

        header = _outgoing(self.token, name, header, body, self.instance)
        payload, nonce = pack(header, body), b""
        if self.envelope is not None:
            payload, nonce = self.envelope.seal(A.request_aad(name), payload)
        replies = self.session.get(rpc_key(self.ns, name), payload=payload, timeout=timeout,
                                   congestion_control=zenoh.CongestionControl.BLOCK, target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        return self._learn(name, _accept(self.token, name, header, _decoded(replies, self.envelope,
                                                                           A.reply_aad(name, nonce))))


def _decoded(replies, envelope: A.Envelope | None, aad: bytes):
    """The (header, body) of each reply that opens (the envelope's tag is checked before anything
    is parsed) or, small and plain, may be a refusal to a worker without the token; anything else
    (an error reply, garbage of any shape, size or depth from some peer) is no reply."""
    for reply in replies:
        try:
            if reply.ok is None:
                continue
            raw = reply.ok.payload.to_bytes()
            if len(raw) > MAX_MESSAGE:
                continue
            if envelope is not None:
                try:
                    yield unpack(envelope.open(aad, raw)[0])
                    continue
                except A.Unauthentic:
                    pass
            if len(raw) <= MAX_PLAIN_REPLY:
                yield unpack(raw)
        except Exception:  # noqa: BLE001 - whatever a peer sends, it is not the coordinator's reply
            continue


def call(transport: Transport, name: str, header: dict[str, Any], body: bytes = b"",
         timeout: float = 5.0) -> tuple[dict[str, Any], bytes]:
    """``request`` that raises ProtocolError on ``ok: false``."""
    h, b = transport.request(name, header, body, timeout)
    if not h.get("ok"):
        raise ProtocolError(f"{name}: {h.get('error', 'refused')}")
    return h, b


# -- zenoh configuration (workers/zenohconf.py) ------------------------------------------------
zenoh_config, router_acl = Z.zenoh_config, Z.router_acl
endpoint_host_port, is_loopback = Z.endpoint_host_port, Z.is_loopback


# -- blob transfer ----------------------------------------------------------------------------
def serve_chunk(path: Path, offset: int, size: int) -> tuple[dict[str, Any], bytes]:
    size = min(int(size), CHUNK_SIZE)
    with open(path, "rb") as f:
        f.seek(offset)
        data = f.read(size)
    return {"ok": True, "sha256": sha256_bytes(data), "total": path.stat().st_size}, data


def _pieces(size: int, chunk_size: int) -> list[tuple[int, int]]:
    """(offset, length) of each piece of a file of ``size`` bytes: one piece even for an empty
    file, so that the receiver creates it."""
    return [(offset, min(chunk_size, size - offset)) for offset in range(0, max(size, 1), chunk_size)]


def fetch_artifact(transport: Transport, store, key: str, *, chunk_size: int = CHUNK_SIZE,
                   retries: int = 3, timeout: float = 30.0, stats: dict | None = None) -> dict[str, Any]:
    """Copy artifact ``key`` from the coordinator's store into ``store`` (hash-verified).

    A chunk whose bytes do not match its sha256, or a file that does not match the manifest,
    is thrown away and fetched again (up to ``retries`` times); it is never committed.
    """
    stats = stats if stats is not None else {}
    h, _ = call(transport, "blob_manifest", {"key": key}, timeout=timeout)
    manifest = h["manifest"]
    if store.has(key):  # a local copy counts only as the coordinator's files (the runner re-hashes them)
        if store.manifest(key).get("files") == manifest.get("files"):
            return store.manifest(key)
        store.quarantine(key)
    tmp = Path(store.new_tmp())
    try:
        for name, meta in sorted(manifest["files"].items()):
            dst = tmp / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            for _ in range(retries + 1):
                if meta["sha256"] == _fetch_file(transport, key, name, meta["size"], dst, chunk_size, retries,
                                                 timeout, stats):
                    break
                stats["rejected_files"] = stats.get("rejected_files", 0) + 1
            else:
                raise ProtocolError(f"blob {key[:12]}/{name}: does not match its sha256 after {retries + 1} tries")
        store.commit(key, tmp, manifest)  # re-hashes every file against the manifest
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return store.manifest(key)


def _fetch_file(transport: Transport, key: str, name: str, size: int, dst: Path, chunk_size: int, retries: int,
                timeout: float, stats: dict) -> str:
    """Write one file of an artifact to ``dst``, each chunk checked against its sha256 (fetched up to
    ``retries`` more times); return the sha256 of the whole file."""
    digest = hashlib.sha256()
    with open(dst, "wb") as f:
        for offset, n in _pieces(size, chunk_size):
            for _ in range(retries + 1):
                ch, data = call(transport, "blob_get", {"key": key, "file": name, "offset": offset, "size": n},
                                timeout=timeout)
                if len(data) == n and sha256_bytes(data) == ch["sha256"]:
                    break
                stats["rejected_chunks"] = stats.get("rejected_chunks", 0) + 1
            else:
                raise ProtocolError(f"blob {key[:12]}/{name}: chunk at {offset} corrupt {retries + 1} times")
            f.write(data)
            digest.update(data)
            stats["bytes"] = stats.get("bytes", 0) + n
        f.flush()
        os.fsync(f.fileno())
    return digest.hexdigest()


def upload_artifact(transport: Transport, store, key: str, *, worker: str, attempt: int | None = None,
                    chunk_size: int = CHUNK_SIZE, timeout: float = 30.0) -> bool:
    """Send artifact ``key`` from ``store`` to the coordinator's store. True if newly committed.
    ``worker``, ``attempt``: the sender and its lease, which it must hold from the first chunk to the
    commit (the coordinator refuses others)."""
    manifest = store.manifest(key)
    begin = {"key": key, "manifest": manifest, "worker": worker, **({"attempt": attempt} if attempt else {})}
    h, _ = call(transport, "blob_put_begin", begin, timeout=timeout)
    if h.get("exists"):
        return False
    upload = h["upload"]
    for name, meta in sorted(manifest["files"].items()):
        with open(Path(store.artifact_dir(key)) / name, "rb") as f:
            for offset, n in _pieces(meta["size"], chunk_size):
                data = f.read(n)
                call(transport, "blob_put_chunk",
                     {"upload": upload, "file": name, "offset": offset, "sha256": sha256_bytes(data)},
                     data, timeout=timeout)
    h, _ = call(transport, "blob_put_end", {"upload": upload}, timeout=timeout)
    return bool(h.get("committed"))


def zenoh_error(e: BaseException) -> str:
    """A zenoh error's first line without the " at /root/.cargo/.../orchestrator.rs:447." that
    zenoh appends: a path inside the library's build, of no use to the person reading the line."""
    line = (str(e).splitlines() or [type(e).__name__])[0]
    return re.sub(r"\s+at /\S+\.rs:\d+\.?$", "", line).rstrip() or type(e).__name__


def backoff(attempt: int, base: float = 0.2, cap: float = 5.0) -> float:
    return min(cap, base * (2 ** min(attempt, 10)))

