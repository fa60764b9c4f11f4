"""Authentication and confidentiality of the wire (docs/security.md).

Two layers, both keyed by the run token (32 random bytes in ``<store>/state/run-token``):

* The envelope: every request and reply that crosses zenoh is AES-256-GCM ciphertext under a key
  derived from the token (HKDF-SHA256). Its tag is checked over the raw bytes before anything is
  parsed, so an outsider's message costs one tag check, and nothing a peer without the token
  overhears (params, manifests, blobs) is readable. A reply's associated data names its request's
  nonce: it answers that request only.
* The message MAC (HMAC-SHA256 over kind, header and body digest), with a timestamp, a nonce and
  the coordinator instance in the header: checked by ``RequestGuard`` (no replays, no stale
  requests, no requests meant for an earlier coordinator process). In-process transports carry
  only this layer.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import threading
import time
from pathlib import Path
from typing import Any, Callable

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

TOKEN_FILE = "run-token"  # in the store's state/ directory
MAX_SKEW_S = 120.0  # a request older (or newer) than this is refused: replays expire
UNAUTHENTICATED = "unauthenticated: this worker's run token does not match the coordinator's"
SKEWED = f"request timestamp outside the {MAX_SKEW_S:.0f} s window: check the clocks"
OTHER_INSTANCE = "request for another coordinator instance (it restarted): register again"
MAGIC = b"HWM\x02"  # an enveloped message; anything else is plain (an outsider's, or a refusal to one)
NONCE = 12


def load_or_create_token(state_dir: Path) -> bytes:
    """The store's run token (created once, readable only by its owner)."""
    path = Path(state_dir) / TOKEN_FILE
    if not path.exists():
        tmp = path.with_name(f".{TOKEN_FILE}.{os.getpid()}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
        os.replace(tmp, path)
    return read_token(path)


def read_token(path: Path) -> bytes:
    """A token file: 64 hex digits. Raises ValueError naming the file and the fix."""
    try:
        text = Path(path).read_text().strip()
    except OSError as e:
        raise ValueError(f"run token {path}: cannot read ({e.strerror}); copy <store>/state/{TOKEN_FILE} "
                         f"from the coordinator's machine") from None
    return parse_token(text, f"run token {path}")


def parse_token(text: str, where: str) -> bytes:
    """64 lowercase hex digits -> the token's bytes; ValueError naming ``where`` and the fix."""
    if len(text) != 64 or any(c not in "0123456789abcdef" for c in text):
        raise ValueError(f"{where}: expected 64 hex digits; copy <store>/state/{TOKEN_FILE} "
                         f"from the coordinator's machine")
    return bytes.fromhex(text)


# -- envelope ---------------------------------------------------------------------------------
class Unauthentic(Exception):
    """Bytes that are not an envelope sealed with this run token (for this request)."""


class Envelope:
    """AES-256-GCM under a key derived from the run token (never the token itself)."""

    def __init__(self, token: bytes):
        key = HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=b"hwm wire envelope v2").derive(token)
        self._aead = AESGCM(key)

    def seal(self, aad: bytes, plain: bytes, nonce: bytes | None = None) -> tuple[bytes, bytes]:
        nonce = nonce or os.urandom(NONCE)
        return MAGIC + nonce + self._aead.encrypt(nonce, plain, aad), nonce

    def open(self, aad: bytes, data: bytes) -> tuple[bytes, bytes]:
        """(plaintext, nonce); Unauthentic for anything not sealed with this key and ``aad``."""
        if len(data) < len(MAGIC) + NONCE + 16 or not data.startswith(MAGIC):
            raise Unauthentic("not an envelope")
        nonce = bytes(data[len(MAGIC):len(MAGIC) + NONCE])
        try:
            return self._aead.decrypt(nonce, bytes(data[len(MAGIC) + NONCE:]), aad), nonce
        except InvalidTag:
            raise Unauthentic("bad tag") from None


def request_aad(name: str) -> bytes:
    return f"request:{name}".encode()


def reply_aad(name: str, request_nonce: bytes) -> bytes:
    return f"reply:{name}:".encode() + request_nonce


# -- message MAC ------------------------------------------------------------------------------
def mac(token: bytes, kind: str, header: dict[str, Any], body: bytes) -> str:
    fields = {k: v for k, v in header.items() if k != "mac"}
    msg = b"\0".join([kind.encode(), json.dumps(fields, sort_keys=True, separators=(",", ":")).encode(),
                      hashlib.sha256(body).digest()])
    return hmac.new(token, msg, hashlib.sha256).hexdigest()


def seal_request(token: bytes, name: str, header: dict[str, Any], body: bytes = b"") -> dict[str, Any]:
    header = {**header, "nonce": secrets.token_hex(16), "ts": time.time()}
    return {**header, "mac": mac(token, f"request:{name}", header, body)}


def seal_reply(token: bytes, name: str, request: dict[str, Any], header: dict[str, Any],
               body: bytes = b"") -> dict[str, Any]:
    return {**header, "mac": mac(token, f"reply:{name}:{request.get('nonce')}", header, body)}


def reply_is_authentic(token: bytes, name: str, request: dict[str, Any], header: dict[str, Any],
                       body: bytes) -> bool:
    m = header.get("mac")
    return isinstance(m, str) and hmac.compare_digest(m, mac(token, f"reply:{name}:{request.get('nonce')}", header, body))


class RequestGuard:
    """The coordinator's check of each request: a valid MAC, a fresh timestamp, a new nonce.

    Nonces are kept in buckets of BUCKET_S seconds by their request's timestamp (a replay has the
    same, MAC-bound timestamp, so it lands in the same bucket); once a bucket's requests are all
    past the window, the whole bucket is dropped. Cost per request is constant, whatever the load
    (the old single dict was rebuilt on every request past 4096 nonces: 19 ms at 640 req/s)."""

    BUCKET_S = 10.0

    def __init__(self, token: bytes, clock: Callable[[], float] = time.time):
        self.token, self.clock = token, clock
        self._buckets: dict[int, set[str]] = {}  # floor(ts / BUCKET_S) -> nonces of requests in it
        self._lock = threading.Lock()  # zenoh calls handlers from several threads

    def problem(self, name: str, header: dict[str, Any], body: bytes) -> str | None:
        m = header.get("mac")
        if not isinstance(m, str) or not hmac.compare_digest(m, mac(self.token, f"request:{name}", header, body)):
            return UNAUTHENTICATED
        now, ts, nonce = self.clock(), header.get("ts"), header.get("nonce")
        if not isinstance(ts, (int, float)) or not abs(now - ts) <= MAX_SKEW_S:  # (NaN fails too)
            return SKEWED
        if not isinstance(nonce, str):
            return "replayed request: refused"
        bucket = int(ts // self.BUCKET_S)
        with self._lock:
            seen = self._buckets.get(bucket)
            if seen is None:  # a new bucket: drop those whose every request is now outside the window
                oldest = int((now - MAX_SKEW_S) // self.BUCKET_S)
                for b in [b for b in self._buckets if b < oldest]:
                    del self._buckets[b]
                seen = self._buckets[bucket] = set()
            if nonce in seen:
                return "replayed request: refused"
            seen.add(nonce)
        return None

    def remembered(self) -> int:
        """Nonces held now (for tests and benchmarks)."""
        with self._lock:
            return sum(map(len, self._buckets.values()))


Handler = Callable[[dict[str, Any], bytes], tuple[dict[str, Any], bytes]]


def guarded(name: str, token: bytes, guard: RequestGuard, handler: Handler,
            log: Callable[[str], None] = lambda m: None, instance: str | None = None) -> Handler:
    """A coordinator handler that answers only authenticated requests and signs its replies;
    with ``instance``, only requests meant for this coordinator process (not a restarted one's)."""
    def handle(h, b):
        problem = guard.problem(name, h, b)
        if problem == UNAUTHENTICATED:  # unsigned: the sender has no token to check a signature with
            return {"ok": False, "error": problem, "fatal": True}, b""
        if problem is not None:  # a token holder (its MAC is good): tell it why, signed, so it believes it
            if problem == SKEWED:
                log(f"{name} from {h.get('worker', '?')}: {SKEWED} (its ts {h.get('ts')}, ours {guard.clock():.0f})")
            return seal_reply(token, name, h, {"ok": False, "error": problem}), b""
        if instance is not None and h.get("instance") != instance:
            return seal_reply(token, name, h, {"ok": False, "error": OTHER_INSTANCE, "register": True}), b""
        rh, rb = handler(h, b)
        return seal_reply(token, name, h, rh, rb), rb
    return handle
