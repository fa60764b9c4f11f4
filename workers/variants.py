"""Runs with ``--set`` (a variant of the pipeline, e.g. ``make handwritten``): where they publish,
and what ``hwm gc`` says before it deletes their results.

A variant's results are keyed like any other job, but no profile of ``pipeline.yaml`` refers to
them, so ``hwm gc`` deletes them. It must say so by name first: each ``hwm run --set`` records
its job keys with a label in ``<store>/state/variants.json``.
"""
from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from pathlib import Path

from storage.store import Store, write_json_atomic

VARIANTS = "variants.json"  # in the store's state/: job key -> the variant that ran it
VARIANTS_DIR = Path("reports") / "variants"


def variant_publish_dir(sets: list[str]) -> Path:
    """``reports/variants/<8 hex of the sorted --set values>``: a variant never overwrites reports/."""
    digest = hashlib.sha256("\n".join(sorted(sets)).encode()).hexdigest()[:8]
    return VARIANTS_DIR / digest


def variant_label(sets: list[str], publish_dir: Path | None) -> str:
    label = " ".join(f"--set {s}" for s in sets)
    return label + (f", published to {publish_dir}/" if publish_dir else "")


def read_variants(store: Store) -> dict[str, str]:
    try:
        data = json.loads((store.root / "state" / VARIANTS).read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):  # none recorded, or unreadable: gc then names stages only
        return {}


def record_variant(store: Store, keys, label: str) -> None:
    known = read_variants(store)
    new = {**known, **{k: label for k in keys}}
    if new != known:
        write_json_atomic(store.state_dir() / VARIANTS, new)


def forget(store: Store, keys) -> None:
    """Drop the records of deleted artifacts."""
    known = read_variants(store)
    left = {k: v for k, v in known.items() if k not in set(keys)}
    if left != known:
        write_json_atomic(store.state_dir() / VARIANTS, left)


def describe(store: Store, keys: list[str]) -> list[str]:
    """One line per (stage, variant) of ``keys``: how many artifacts and some of their job ids."""
    variants = read_variants(store)
    groups: dict[tuple[str, str], list[str]] = defaultdict(list)
    for key in keys:
        try:
            man = store.manifest(key)
            stage, job_id = str(man.get("stage", "?")), str(man.get("id", key[:12]))
        except Exception:  # noqa: BLE001 - an unreadable manifest is still deleted; say what is known
            stage, job_id = "?", key[:12]
        groups[(stage, variants.get(key, ""))].append(job_id)
    lines = []
    for (stage, variant), ids in sorted(groups.items()):
        shown = ", ".join(sorted(ids)[:3]) + (f" and {len(ids) - 3} more" if len(ids) > 3 else "")
        lines.append(f"  {stage}: {len(ids)} ({shown})" + (f" [variant {variant}]" if variant else ""))
    return lines
