"""Code digest of a stage: its module plus every project module it imports, transitively.

Imports are found by parsing source (``ast``), never by importing: answering "is this job
cached?" must not pay for ``import torch``. Imports inside functions count too (stage modules
import heavy science code inside ``run``).
"""
from __future__ import annotations

import ast
import hashlib
import json
import os
import stat
from functools import lru_cache
from pathlib import Path

PROJECT_PACKAGES = ("hwm", "stages", "workers", "storage")
REPO_ROOT = Path(__file__).resolve().parent.parent  # the checkout this code runs from


class UnsafeCodeRoot(ValueError):
    """A job's code root that another user could write: importing from it runs their code."""


def _others_can_write(st: os.stat_result, ancestor: bool) -> bool:
    if st.st_uid not in (0, os.getuid()):
        return True
    # a sticky ancestor (/tmp) lets others add entries but not replace ours
    return bool(st.st_mode & 0o022) and not (ancestor and st.st_mode & stat.S_ISVTX)


def safe_code_roots(roots, note=lambda m: None) -> list[Path]:
    """The job's ``code_roots`` that may go on the import path here: a root that does not exist on
    this host is dropped (``note``: one line; someone could create it later), and one that another
    user can write (it, or a directory above it) is refused with UnsafeCodeRoot (one line)."""
    safe = []
    for root in map(Path, roots):
        if not root.is_absolute() or not root.is_dir():
            note(f"code root {root} does not exist on this host; not importing from it (this checkout's code is used)")
            continue
        real = root.resolve()
        for i, d in enumerate([real, *real.parents]):
            if _others_can_write(os.stat(d), ancestor=i > 0):
                raise UnsafeCodeRoot(f"code root {root}: {d} is writable by other users (mode {stat.S_IMODE(os.stat(d).st_mode):o}, "
                                     f"uid {os.stat(d).st_uid}); refusing to import from it: chmod go-w {d}, or run from a checkout of your own")
        safe.append(root)
    return safe


def project_digest(root: Path = REPO_ROOT) -> str:
    """sha256 over every project source file: a worker must run the coordinator's code (a job's own
    key uses the narrower ``code_digest`` of its stage module)."""
    return _files_digest((p.relative_to(root), p) for d in PROJECT_PACKAGES for p in sorted((root / d).rglob("*.py"))
                         if "__pycache__" not in p.parts)


def _files_digest(files) -> str:
    """sha256 over (relative path, content sha256) of each ``(relative path, path)``."""
    h = hashlib.sha256()
    for rel, path in files:
        h.update(rel.as_posix().encode() + b"\0")
        h.update(hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()


def module_file(roots: tuple[Path, ...], module: str) -> Path | None:
    """The source file of ``module`` if it belongs to the project (under one of ``roots``)."""
    parts = module.split(".")
    for root in roots:
        if parts[0] not in PROJECT_PACKAGES and not (root / parts[0]).exists() and not (root / f"{parts[0]}.py").exists():
            continue
        base = root.joinpath(*parts)
        for cand in (base.with_suffix(".py"), base / "__init__.py"):
            if cand.is_file():
                return cand
    return None


def _import_statements(body: list[ast.stmt]):
    """Every import statement in ``body`` and the blocks nested in it. Imports are statements, so
    expressions (most of a tree) are never visited: 5-10x faster than ``ast.walk``."""
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            block = getattr(node, field, None)
            if isinstance(block, list):
                yield from _import_statements(block)


# Parsing is most of a cached `hwm run`: the imports of a file are kept on disk under the sha256 of
# its bytes, so an entry can never describe other content than the file has now.
IMPORTS_CACHE = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "hwm" / "imports-v1.json"
_parsed: dict[str, list[str]] | None = None
_unsaved = False


def _cache() -> dict[str, list[str]]:
    global _parsed
    if _parsed is None:
        try:
            _parsed = {k: v for k, v in json.loads(IMPORTS_CACHE.read_text()).items() if isinstance(v, list)}
        except (OSError, ValueError, AttributeError):
            _parsed = {}
    return _parsed


def _save_cache() -> None:
    global _unsaved
    if _unsaved:
        try:
            IMPORTS_CACHE.parent.mkdir(parents=True, exist_ok=True)
            tmp = IMPORTS_CACHE.with_name(f"{IMPORTS_CACHE.name}.{os.getpid()}")
            tmp.write_text(json.dumps(_cache()))
            os.replace(tmp, IMPORTS_CACHE)
            _unsaved = False
        except OSError:  # a read-only home only costs the parse next time
            pass


@lru_cache(maxsize=None)
def _imports_of(path: Path, mtime_ns: int) -> tuple[str, ...]:
    global _unsaved
    source = path.read_bytes()
    digest = hashlib.sha256(source).hexdigest()
    if (hit := _cache().get(digest)) is not None:  # never holds a file's relative imports (below)
        return tuple(hit)
    names = _parse_imports(path, source)
    if not any(n.startswith("\0") for n in names):  # relative imports name the file's own folder
        _cache()[digest] = list(names)
        _unsaved = True
    return names


def _parse_imports(path: Path, source: bytes) -> tuple[str, ...]:
    tree = ast.parse(source, filename=str(path))
    names: set[str] = set()
    for node in _import_statements(tree.body):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against this file's package
                pkg = path.parents[node.level - 1]
                names.add(f"\0{pkg}\0{node.module or ''}")
                for a in node.names:
                    names.add(f"\0{pkg}\0{(node.module + '.' if node.module else '')}{a.name}")
            elif node.module:
                names.add(node.module)
                names.update(f"{node.module}.{a.name}" for a in node.names)  # submodule imports
    # importing a.b.c runs a/__init__ and a/b/__init__ too
    parents = {n.rsplit(".", i)[0] for n in names if not n.startswith("\0") for i in range(1, n.count(".") + 1)}
    return tuple(sorted(names | parents))


def _resolve(roots: tuple[Path, ...], name: str) -> Path | None:
    if name.startswith("\0"):
        _, pkg, rel = name.split("\0")
        for root in roots:
            if Path(pkg).is_relative_to(root):
                mod = ".".join(Path(pkg).relative_to(root).parts + tuple(p for p in rel.split(".") if p))
                return module_file((root,), mod)
        return None
    return module_file(roots, name)


def module_closure(roots: tuple[Path, ...], module: str) -> list[Path]:
    """All project source files reachable from ``module`` by imports."""
    roots = tuple(r.resolve() for r in roots)
    start = module_file(roots, module)
    if start is None:
        raise ModuleNotFoundError(module)
    seen: set[Path] = set()
    todo = [start]
    while todo:
        if (path := todo.pop()) not in seen:
            seen.add(path)
            todo.extend(dep for name in _imports_of(path, path.stat().st_mtime_ns)
                        if (dep := _resolve(roots, name)) is not None and dep not in seen)
    _save_cache()
    return sorted(seen)


def code_digest(roots: tuple[Path, ...], module: str) -> str:
    """sha256 over (relative path, content hash) of every file in the module's import closure."""
    roots = tuple(r.resolve() for r in roots)
    return _files_digest((next(path.relative_to(r) for r in roots if path.is_relative_to(r)), path)
                         for path in module_closure(roots, module))
