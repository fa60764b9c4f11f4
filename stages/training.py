"""What every training stage writes once its recipe (hwm/<family>/train_*.py) returns."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from stages.api import JobContext


def write_training(ctx: JobContext, metrics: dict, report: dict, save_model: Callable[[Path], None]) -> None:
    """metrics.npz (per-step losses), diagnostics.json (the recipe's report) and model.npz
    (save_model(path): the family's no-pickle checkpoint) into ctx.out."""
    import numpy as np

    with open(ctx.out / "metrics.npz", "wb") as f:
        np.savez(f, **metrics)
    (ctx.out / "diagnostics.json").write_text(json.dumps(report, indent=1))
    save_model(ctx.out / "model.npz")
    ctx.progress(1.0, "done")
