"""The coordinator's side of blob transfer: serving artifacts, receiving uploads.

Every upload is bounded by its manifest (each chunk lies inside its file's declared size, so
nobody makes the coordinator write sparse 4 GiB files), belongs to one lease (the worker and
attempt that began it; checked again at commit, so a result begun under a lease that has since
moved on never lands) and is reaped when idle for ``idle_s`` or when its lease is gone.
"""
from __future__ import annotations

import re
import shutil
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from storage.errors import CorruptArtifactError
from storage.store import Store, check_file_name, check_key, inside
from workers import protocol as P

UNKNOWN_UPLOAD = {"ok": False, "error": "unknown upload (coordinator restarted, or it was idle too long): start again"}
UPLOAD_IDLE_S = 300.0  # an upload with no chunk for this long was abandoned
MAX_FILES = 100_000  # files in one artifact
MAX_FILE_SIZE = 1 << 40  # bytes of one file (1 TiB): a bound on what a manifest may declare
_SHA = re.compile(r"[0-9a-f]{64}")


def check_upload_manifest(man: Any) -> dict[str, Any]:
    """A manifest as an upload may declare it: at most MAX_FILES valid names, each with a sha256 and
    a size in [0, MAX_FILE_SIZE]; ValueError (one line) otherwise."""
    files = man.get("files") if isinstance(man, dict) else None
    if not isinstance(files, dict) or len(files) > MAX_FILES:
        raise ValueError(f"upload manifest: 'files' must map at most {MAX_FILES} names to sha256 and size")
    for name, meta in files.items():
        check_file_name(name)
        size = meta.get("size") if isinstance(meta, dict) else None
        if not (isinstance(size, int) and not isinstance(size, bool) and 0 <= size <= MAX_FILE_SIZE
                and isinstance(meta.get("sha256"), str) and _SHA.fullmatch(meta["sha256"])):
            raise ValueError(f"upload manifest: file {name[:80]!r} needs a sha256 (64 hex digits) and a size "
                             f"of 0 to {MAX_FILE_SIZE} bytes")
    return man


class Blobs:
    def __init__(self, store: Store, scheduler, log: Callable[[str], None], idle_s: float = UPLOAD_IDLE_S,
                 clock: Callable[[], float] = time.time):
        self.store, self.scheduler, self.log, self.idle_s, self.clock = store, scheduler, log, idle_s, clock
        self._lock = threading.Lock()
        self._uploads: dict[str, dict[str, Any]] = {}  # upload id -> key, manifest, tmp, worker, attempt, t

    def manifest(self, h, _b):
        try:
            return {"ok": True, "manifest": self.store.manifest(h["key"])}, b""
        except KeyError:
            return {"ok": False, "error": f"artifact {h['key'][:12]} not in the coordinator's store"}, b""

    def get(self, h, _b):
        key, name = check_key(h.get("key")), check_file_name(h.get("file"))
        man = self.store.manifest(key)
        if name not in man["files"]:
            return {"ok": False, "error": f"artifact {key[:12]} has no file {name!r}"}, b""
        root = Path(self.store.artifact_dir(key))
        if not inside(root, root / name):  # never follow a link out of the store
            return {"ok": False, "error": f"artifact {key[:12]}: {name!r} is not a regular file inside it"}, b""
        return P.serve_chunk(root / name, int(h["offset"]), int(h["size"]))

    def begin(self, h, _b):
        key, worker = check_key(h.get("key")), h["worker"]
        job = self.scheduler.job(key) or {}
        attempt = int(h["attempt"]) if h.get("attempt") is not None else job.get("attempt")
        if not self.scheduler.holds(worker, key, attempt):  # results come only from the job's current lease
            return {"ok": False, "error": f"worker {worker} holds no lease on job {key[:12]}; upload refused"}, b""
        man = check_upload_manifest(h.get("manifest"))
        spec = self.scheduler.spec(key) or {}
        wrong = [f for f in ("stage", "params", "inputs", "code_digest", "seed") if man.get(f) != spec.get(f)]
        if wrong:  # a result is accepted only as what was planned under its key
            return {"ok": False, "error": f"the manifest of {key[:12]} does not match its job ({', '.join(wrong)}); "
                                          "upload refused"}, b""
        if self.store.has(key):
            return {"ok": True, "exists": True}, b""
        upload = uuid.uuid4().hex
        with self._lock:
            self._uploads[upload] = {"key": key, "manifest": man, "tmp": Path(self.store.new_tmp()), "worker": worker,
                                     "attempt": attempt, "t": self.clock()}
        return {"ok": True, "upload": upload}, b""

    def chunk(self, h, body):
        up = self._uploads.get(h["upload"])
        if up is None:
            return UNKNOWN_UPLOAD, b""
        if P.sha256_bytes(body) != h["sha256"]:
            return {"ok": False, "error": f"chunk of {h['file']} at {h['offset']} does not match its sha256"}, b""
        name, offset = check_file_name(h.get("file")), h.get("offset")
        if name not in up["manifest"]["files"]:
            return {"ok": False, "error": f"file {name!r} is not in the manifest"}, b""
        size = up["manifest"]["files"][name]["size"]
        if not isinstance(offset, int) or offset < 0 or offset + len(body) > size:
            return {"ok": False, "error": f"chunk of {name} at {str(offset)[:20]} (+{len(body)} bytes) lies outside "
                                          f"its declared {size} bytes; upload refused"}, b""
        up["t"] = self.clock()
        dst = up["tmp"] / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        with open(dst, "r+b" if dst.exists() else "wb") as f:
            f.seek(offset)
            f.write(body)
        return {"ok": True}, b""

    def end(self, h, _b):
        with self._lock:
            up = self._uploads.pop(h["upload"], None)
        if up is None:
            return UNKNOWN_UPLOAD, b""
        try:
            if not self.scheduler.holds(up["worker"], up["key"], up["attempt"]):  # the lease moved on meanwhile
                return {"ok": False, "error": f"worker {up['worker']} no longer holds the lease on job "
                                              f"{up['key'][:12]} (attempt {up['attempt']}); upload dropped"}, b""
            committed = self.store.commit(up["key"], up["tmp"], up["manifest"])  # checks every file's hash
        except CorruptArtifactError as e:
            return {"ok": False, "error": str(e)}, b""
        finally:
            shutil.rmtree(up["tmp"], ignore_errors=True)
        return {"ok": True, "committed": committed}, b""

    def reap(self, now: float | None = None) -> list[str]:
        """Drop uploads idle for ``idle_s``, or whose lease is gone; returns their keys."""
        now = self.clock() if now is None else now
        with self._lock:
            dead = [u for u, up in self._uploads.items() if now - up["t"] > self.idle_s
                    or not self.scheduler.holds(up["worker"], up["key"], up["attempt"])]
            gone = [self._uploads.pop(u) for u in dead]
        for up in gone:
            shutil.rmtree(up["tmp"], ignore_errors=True)
            self.log(f"dropped an abandoned upload of {up['key'][:12]} from {up['worker']}")
        return [up["key"] for up in gone]

    def close(self) -> None:
        with self._lock:
            gone, self._uploads = list(self._uploads.values()), {}
        for up in gone:
            shutil.rmtree(up["tmp"], ignore_errors=True)
