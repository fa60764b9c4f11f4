"""Content-addressed artifact store.

Layout under the store root (default ``.hwm/``, env ``HWM_STORE``, flag ``--store``):

    artifacts/<key>/            one finished artifact: its files + manifest.json (written last)
    tmp/                        work-in-progress directories (same filesystem: rename is atomic)
    scratch/<key>/              per-job scratch that survives a crash (checkpoints)
    quarantine/<key>.<time>/    artifacts that failed verification, kept for inspection
    locks/<stage>/<id>.json     what the last run of each job used (for ``hwm explain``)
    files/<sha256>              file-valued params (e.g. a hand-written trials file), by content
    state/                      the scheduler's SQLite database

An artifact is complete iff ``artifacts/<key>/manifest.json`` exists: it is written after every
file was fsynced, inside a temporary directory that is then renamed into place, so a writer
killed at any point leaves either nothing or a whole artifact.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import socket
import stat
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from storage.codecs import check_file
from storage.errors import CorruptArtifactError, StoreError

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "hwm-artifact/1"
_CHUNK = 1 << 20


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON next to ``path`` then rename over it: readers see the old or the new file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def default_root() -> Path:
    return Path(os.environ.get("HWM_STORE", ".hwm"))


_KEY = re.compile(r"[0-9a-f]{64}")


def check_key(key: Any) -> str:
    """A job key as it may name a store path: 64 lowercase hex digits, nothing else (a key from the
    wire such as ``../../x`` would otherwise address a path outside the store)."""
    if not isinstance(key, str) or not _KEY.fullmatch(key):
        raise ValueError(f"invalid artifact key {str(key)[:80]!r}: expected 64 lowercase hex digits")
    return key


def check_file_name(name: Any) -> str:
    """A file name inside an artifact: a relative POSIX path of plain parts (no '..', no '.', no
    backslash, not absolute)."""
    parts = name.split("/") if isinstance(name, str) else []
    if not parts or any(p in ("", ".", "..") or "\\" in p or "\0" in p for p in parts):
        raise ValueError(f"invalid artifact file name {str(name)[:80]!r}")
    return name


def inside(root: Path, path: Path) -> bool:
    """True when ``path`` is a regular file whose real location (symlinks resolved) is under ``root``."""
    try:
        real, base = path.resolve(strict=True), root.resolve(strict=True)
    except (OSError, RuntimeError):
        return False
    return real.is_file() and not path.is_symlink() and base in real.parents


def owned_dir(path: Path | str, private: bool = True) -> Path:
    """``path`` as a directory this user owns: created 0700 if missing; refused (StoreError, one
    line) if it is a link or not a directory, belongs to another user, or others may write it
    (``private``: read or write it). A worker's store in a shared temp dir could otherwise have
    been made by another local user, with artifacts of their choosing in it."""
    path = Path(path)
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    st = os.lstat(path)
    fix = "remove it (or pass --store DIR of your own)"
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise StoreError(f"store {path} is a link or not a directory; {fix}")
    if st.st_uid != os.getuid():
        raise StoreError(f"store {path} belongs to uid {st.st_uid}, not to this user (uid {os.getuid()}): "
                         f"another user may have planted it; {fix}")
    if st.st_mode & (0o077 if private else 0o022):
        raise StoreError(f"store {path} has mode {stat.S_IMODE(st.st_mode):o}: other users can "
                         f"{'reach' if private else 'write'} it; chmod 700 {path}, or {fix}")
    return path


RUN_LOCK = "run.lock"  # in the store's state/: every `hwm run` holds it shared, `hwm gc` exclusively
# ... and the one process that schedules the store (`hwm run`, `python -m workers.coordinator`) holds
# this one exclusively: two coordinators on one scheduler database would hand each other's jobs to
# their own workers (measured)
SCHEDULER_LOCK = "scheduler.lock"


UNWRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM)


def unwritable(root: Path, e: OSError) -> StoreError:
    """The one line for a store this process cannot write (a read-only mount, another's files)."""
    return StoreError(f"store {root} is not writable ({e.strerror}: {e.filename}); give a writable "
                      "--store DIR (or $HWM_STORE), or remount it read-write")


def store_lock(store: "Store", exclusive: bool, name: str = RUN_LOCK):
    """An advisory lock on the store (released when the returned file is closed, or the process
    dies); None if an exclusive lock is wanted and another process holds it."""
    import fcntl

    try:
        f = open(store.state_dir() / name, "a+")
    except OSError as e:
        if e.errno in UNWRITABLE:
            raise unwritable(store.root, e) from None
        raise
    try:
        fcntl.flock(f, (fcntl.LOCK_EX | fcntl.LOCK_NB) if exclusive else fcntl.LOCK_SH)
    except BlockingIOError:
        f.close()
        return None
    return f


def hold_scheduler_lock(store: "Store", what: str):
    """Take the shared run lock (``hwm gc`` waits for it) and the exclusive scheduler lock, noting
    ``what`` holds it; (run lock, scheduler lock), or StoreError naming the holder."""
    import time as _time

    run = store_lock(store, exclusive=False)
    sched = store_lock(store, exclusive=True, name=SCHEDULER_LOCK)
    if sched is None:
        run.close()
        holder = (store.state_dir() / SCHEDULER_LOCK).read_text().strip() or "another process"
        raise StoreError(f"another hwm run ({holder}) is using the store {store.root}; wait for it to end, "
                         "or give this run its own --store")
    sched.truncate(0)
    sched.write(f"{what}: pid {os.getpid()}, started {_time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    sched.flush()
    return run, sched


class Store:
    def __init__(self, root: Path | str | None = None):
        self.root = Path(root) if root is not None else default_root()
        # a file where the store (or a directory above it) should be: one line now, not a
        # NotADirectoryError from deep inside the first lookup
        for p in (self.root, *self.root.parents):
            if p.exists():
                if not p.is_dir():
                    raise StoreError(f"store {self.root}: {p} is a file, not a directory; give --store "
                                     f"(or $HWM_STORE) a directory, or move the file away")
                break

    # -- paths -------------------------------------------------------------------------------
    def artifact_dir(self, key: str) -> Path:
        return self.root / "artifacts" / check_key(key)

    def scratch_dir(self, key: str) -> Path:
        p = self.root / "scratch" / check_key(key)
        p.mkdir(parents=True, exist_ok=True)
        return p

    def state_dir(self) -> Path:
        p = self.root / "state"  # the run token and the scheduler database: the owner's only
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.mkdir(mode=0o700, exist_ok=True)
        except OSError as e:
            if e.errno in UNWRITABLE:
                raise unwritable(self.root, e) from None
            raise
        return p

    def lock_path(self, stage: str, job_id: str) -> Path:
        safe = hashlib.sha256(job_id.encode()).hexdigest()[:16]
        return self.root / "locks" / stage / f"{safe}.json"

    def new_tmp(self) -> Path:
        base = self.root / "tmp"
        base.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(dir=base, prefix=f"{os.getpid()}."))

    # -- queries -----------------------------------------------------------------------------
    def manifest(self, key: str) -> dict[str, Any]:
        path = self.artifact_dir(key) / MANIFEST
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise KeyError(key) from None
        except json.JSONDecodeError as e:
            raise CorruptArtifactError(f"artifact {key[:12]}: unreadable manifest ({e})") from None

    def has(self, key: str) -> bool:
        """Cheap completeness check: manifest present and every file of the right size.

        Catches truncation without reading data; full hashes are checked by ``verify`` on read.
        """
        try:
            man = self.manifest(key)
        except (KeyError, CorruptArtifactError):
            return False
        d = self.artifact_dir(key)
        for name, meta in man["files"].items():
            try:
                if (d / name).stat().st_size != meta["size"]:
                    return False
            except FileNotFoundError:
                return False
        return True

    def keys(self) -> Iterator[str]:
        base = self.root / "artifacts"
        if base.is_dir():
            for p in sorted(base.iterdir()):
                if (p / MANIFEST).exists():
                    yield p.name

    def verify(self, key: str, key_check: Callable[[str, dict], str | None] | None = None) -> dict[str, Any]:
        """Check every file's sha256 (and codec-level integrity), and with ``key_check`` (e.g.
        ``workers.pipeline.manifest_key_problem``) that the key follows from the manifest;
        quarantine and raise on mismatch."""
        man = self.manifest(key)
        d = self.artifact_dir(key)
        for name, meta in [("", None), *man["files"].items()]:
            p = d / name
            problem = None
            if meta is None:  # first: the manifest itself
                problem = key_check(key, man) if key_check is not None else None
            elif not p.exists():
                problem = f"file {name} is missing"
            elif p.stat().st_size != meta["size"]:
                problem = f"file {name} has {p.stat().st_size} bytes, manifest says {meta['size']}"
            elif sha256_file(p) != meta["sha256"]:
                problem = f"file {name} does not match its sha256"
            else:
                try:
                    check_file(p)
                except CorruptArtifactError as e:
                    problem = str(e)
            if problem:
                where = self.quarantine(key)
                raise CorruptArtifactError(
                    f"artifact {man.get('stage', '?')}/{key[:12]} is corrupt ({problem}); "
                    f"moved to {where} and will be recomputed"
                )
        return man

    # -- writes ------------------------------------------------------------------------------
    def commit(self, key: str, tmp_dir: Path, manifest: dict[str, Any]) -> bool:
        """Seal ``tmp_dir`` as artifact ``key``. Returns False if it already existed (kept as is).

        ``manifest`` gets ``files`` (sha256 + size of every file), host and time filled in.
        If it already lists ``files`` (an artifact received from a peer), they are checked.
        """
        tmp_dir = Path(tmp_dir)
        final = self.artifact_dir(key)
        if self.has(key):
            shutil.rmtree(tmp_dir, ignore_errors=True)
            return False
        files: dict[str, dict[str, Any]] = {}
        for p in sorted(tmp_dir.rglob("*")):
            if p.is_file() and p.name != MANIFEST:
                check_file(p)  # a half-written npz/MCAP is never sealed
                with open(p, "rb+") as f:
                    os.fsync(f.fileno())
                files[p.relative_to(tmp_dir).as_posix()] = {"sha256": sha256_file(p), "size": p.stat().st_size}
        expected = manifest.get("files")
        if expected is not None and expected != files:
            shutil.rmtree(tmp_dir, ignore_errors=True)
            raise CorruptArtifactError(f"artifact {key[:12]}: received files do not match the sender's manifest")
        man = dict(manifest)
        man.update(format=MANIFEST_FORMAT, key=key, files=files)
        man.setdefault("created_by", socket.gethostname())
        man.setdefault("created_at", time.time())
        with open(tmp_dir / MANIFEST, "w") as f:
            json.dump(man, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        fsync_dir(tmp_dir)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # an incomplete leftover (no manifest or bad size): set it aside
            self.quarantine(key)
        try:
            os.rename(tmp_dir, final)
        except OSError:  # another writer won the race with a complete artifact
            shutil.rmtree(tmp_dir, ignore_errors=True)
            return False
        fsync_dir(final.parent)
        return True

    def quarantine(self, key: str) -> Path | None:
        src = self.artifact_dir(key)
        if not src.exists():
            return None
        dst = self.root / "quarantine" / f"{key}.{int(time.time() * 1000)}"
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.rename(src, dst)
        return dst

    def put_file(self, path: Path) -> str:
        """Import a user file (e.g. a trials JSON) by content; returns its sha256."""
        digest = sha256_file(path)
        dst = self.root / "files" / digest
        if not dst.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.new_tmp() / "f"
            shutil.copyfile(path, tmp)
            os.replace(tmp, dst)
        return digest

    def file_path(self, digest: str) -> Path:
        return self.root / "files" / digest

    def remove_scratch(self, key: str) -> None:
        shutil.rmtree(self.root / "scratch" / key, ignore_errors=True)
