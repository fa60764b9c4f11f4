"""How the report writes its numbers and names in text (summary.json keeps the numbers)."""
from __future__ import annotations

import math
from typing import Any, Iterable


def host_label(host: dict[str, Any], with_hostname: bool = False) -> str:
    gpu = f", {host['gpu']}" if host.get("gpu") else ""
    s = f"{host.get('cpu', 'unknown CPU')} ({host.get('threads', '?')} threads, {host.get('device', '?')}{gpu})"
    if with_hostname and host.get("hostname"):
        s += f" on {host['hostname']}"
    return s


def budget_label(budget: dict[str, Any], keys: Iterable[str] | None = None) -> str:
    keys = sorted(budget) if keys is None else [k for k in sorted(budget) if k in set(keys)]
    return ", ".join(f"{k}={budget[k]}" for k in keys) or "default"


def short_budget(budget: dict[str, Any], keys: Iterable[str]) -> str:
    """Compact label for plot annotations: only the keys that vary, abbreviated (hl_samples → hs)."""
    abbr = lambda k: "".join(w[0] for w in k.split("_") if w)  # noqa: E731
    return " ".join(f"{abbr(k)}{budget[k]}" for k in sorted(budget) if k in set(keys))


def band_str(band: tuple[int, int]) -> str:
    return f"[{band[0]},{band[1]}]"


def band_file(band: tuple[int, int]) -> str:
    return f"{band[0]}-{band[1]}"


def pct(x: float | None, digits: int = 1) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.{digits}f}"


def ci_str(ci: tuple[float, float]) -> str:
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def time_str(t: float) -> str:
    return "–" if t is None or not math.isfinite(t) else f"{t:.3g}"



# One short name per maze method, used first in every table row, legend and sentence, so a reader
# matches them across the report (summary.json and trials.csv keep the method ids).
METHOD_NAMES = {"random": "chance", "flat": "flat", "flat/cem": "flat CEM", "hierarchical": "hierarchical",
                "hierarchical/cem": "hierarchical CEM", "bfs": "BFS subgoals", "oracle": "simulator"}


def method_label(method: str) -> str:
    return METHOD_NAMES.get(method, method)


def low_level_model(diagnostics: dict[str, Any] | None) -> str:
    """What the low level is, from the config its train_pldm artifact records (diagnostics.json's
    ``config``): the keypoint model says ``kind: keypoint``; the conv PLDM configs have no kind."""
    config = (diagnostics or {}).get("config")
    if not isinstance(config, dict):
        return "low-level model"
    kind = config.get("kind")
    return "keypoint world model" if kind == "keypoint" else "PLDM" if kind is None else str(kind)
