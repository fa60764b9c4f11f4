"""Stage `layouts`: draw the Diverse Maze train and test layouts -> layouts.json.

`{"format": "hwm-maze-layouts/1", "train": {"T00": [10 rows]}, "test": {"E00": [...]}, "rules": {...}}`
(`#` wall, `O` free, rows top to bottom). Test layouts exclude the training ones.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

from stages.api import JobContext


@dataclass
class Params:
    n_train: int = 25  # training layouts (paper: 25)
    n_test: int = 20  # held-out test layouts (paper: 20)
    size: int = 10  # grid side including the wall border (8x8 random interior)
    p_free: float = 0.5  # probability an interior cell starts free
    ca_passes: int = 2  # cellular-automaton passes (free cell with > 6 free 8-neighbours -> wall)
    min_free: float = 0.5  # accepted interior free fraction, lower bound
    max_free: float = 0.8  # accepted interior free fraction, upper bound
    max_diameter: int = 20  # longest BFS shortest path must be below this


def run(p: Params, ctx: JobContext) -> dict:
    from hwm.maze.layouts import LAYOUTS_FORMAT, LayoutRules, diameter, generate_layouts, to_walls

    rules = LayoutRules(size=p.size, p_free=p.p_free, ca_passes=p.ca_passes, min_free=p.min_free,
                        max_free=p.max_free, max_diameter=p.max_diameter)
    train, test = generate_layouts(ctx.seed, p.n_train, p.n_test, rules)
    doc = {"format": LAYOUTS_FORMAT, "train": train, "test": test, "rules": rules.__dict__, "seed": ctx.seed}
    (ctx.out / "layouts.json").write_text(json.dumps(doc, indent=1) + "\n")
    diameters = [diameter(to_walls(r)) for r in (*train.values(), *test.values())]
    return {"n_train": len(train), "n_test": len(test), "max_diameter": max(diameters)}

