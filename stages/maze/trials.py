"""Stage `trials`: evaluation trials on the test layouts from recorded probe states -> trials.json.

Format `hwm-maze-trials/1` (see hwm/maze/trials.py). Starts are random recorded states of the
probe episodes on each test layout (velocity set to 0); test layouts are used cyclically. `split`
draws the starts from one half of each layout's probe episodes: `validation` (the sweep's budgets
are chosen on these) or `test` (the tables); meta.split says which (hwm.analysis.selection).

`file` replaces the sampling by a hand-written trials file (`hwm run --set trials.file=F`): the
engine stores the file as an input artifact and hashes its content into the key; it is
validated here and copied as trials.json, so the sweep evaluates exactly its trials (each sweep
point the trials of its band: the file must have trials for every band the sweep plans).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from stages.api import JobContext


@dataclass
class Params:
    trials_per_band: int = 40  # trials per distance band (paper: 40, i.e. each of 20 test layouts twice)
    bands: list[list[int]] = field(default_factory=lambda: [[5, 8], [9, 12], [13, 16]])  # BFS distance bands [lo, hi]
    source: str = "probegen"  # upstream stage with probe episodes on the test layouts
    file: str = field(default="", metadata={"file": True})  # hand-written hwm-maze-trials/1 file ("" = sample)
    split: str = "test"  # which half of each layout's probe episodes: "validation" or "test" (a file is test trials)


MAZE_SHAPE = (10, 10)  # evaluation (hwm.maze.env conversions, renders, trained models) assumes it


def read_file(path):
    """A hand-written trials file, strictly: UTF-8, JSON without NaN / Infinity, no true/false
    where numbers belong, 10 x 10 layouts; then hwm.maze.trials' own checks. TrialsError (one
    line) on the first problem."""
    import json
    from pathlib import Path

    from hwm.maze.trials import TrialsError, load_trials

    path = Path(path).expanduser()
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise TrialsError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise TrialsError(f"{path}: not UTF-8 text (byte {e.start}); save it as UTF-8 JSON") from None

    def no_constant(name):
        raise TrialsError(f"{path}: {name} is not a number; write finite numbers")

    doc = None
    try:
        doc = json.loads(text, parse_constant=no_constant)
    except json.JSONDecodeError:
        pass  # load_trials words it, with line and column
    if isinstance(doc, dict):
        for n, t in enumerate(doc["trials"] if isinstance(doc.get("trials"), list) else []):
            for k in ("band", "start", "goal"):
                if isinstance(t, dict) and isinstance(t.get(k), list) and any(isinstance(v, bool) for v in t[k]):
                    raise TrialsError(f"{path}: trial {n}: {k}: expected numbers, got {json.dumps(t[k])}")
        for name, rows in (doc["layouts"] if isinstance(doc.get("layouts"), dict) else {}).items():
            if isinstance(rows, list) and rows and isinstance(rows[0], str) and (len(rows), len(rows[0])) != MAZE_SHAPE:
                raise TrialsError(f"{path}: layout {name!r} is {len(rows)}x{len(rows[0])}; evaluation supports "
                                  f"{MAZE_SHAPE[0]}x{MAZE_SHAPE[1]} mazes (the models are trained on them)")
    return load_trials(path)


def validate(params: dict, matrix: list[dict]) -> str | None:
    """A hand-written trials file is checked when the pipeline loads, before anything runs."""
    if not params.get("file"):
        return None
    from hwm.maze.trials import TrialsError

    try:
        read_file(params["file"])
    except TrialsError as e:
        return f"file: {e}"
    return None


def run(p: Params, ctx: JobContext) -> dict:
    import numpy as np

    from hwm.maze.layouts import load_layouts
    from hwm.maze.env import world_to_cell
    from hwm.maze.trials import sample_trials

    if p.file:
        trials = read_file(p.file)  # TrialsError names the file and the problem
        trials.meta = {**trials.meta, "source": "file", "job_key": ctx.key, "split": "test"}
        return _save(trials, ctx)
    _, test = load_layouts(ctx.one("layouts").file("layouts.json"))
    shards = ctx.inputs.get(p.source)
    if not shards:
        raise KeyError(f"stage {ctx.stage!r} has no input from {p.source!r}; add it to deps in pipeline.yaml")
    states: dict[str, list] = {name: [] for name in test}
    for art in sorted(shards, key=lambda a: a.params.get("shard", 0)):
        with np.load(art.file("episodes.npz"), allow_pickle=False) as z:
            names, layout, qpos = z["layout_names"], z["layout"], z["qpos"]  # qpos (E, T+1, 2) world xy
            for e in range(len(layout)):
                states[str(names[layout[e]])].append(world_to_cell(qpos[e].astype(np.float64)))
    if p.split not in ("validation", "test"):
        raise ValueError(f"split must be 'validation' or 'test', got {p.split!r}")
    missing = sorted(n for n, s in states.items() if len(s) < 2)
    if missing:
        raise ValueError(f"test layouts {missing} have fewer than 2 probe episodes (one per split); "
                         f"raise {p.source}.episodes_per_layout")
    half = {n: len(s) // 2 for n, s in states.items()}  # validation: the first half of each layout's episodes
    start_states = {n: np.concatenate(s[: half[n]] if p.split == "validation" else s[half[n]:])
                    for n, s in states.items()}  # (N, 2) (row, col) cell units
    bands = tuple((int(lo), int(hi)) for lo, hi in p.bands)
    trials = sample_trials(np.random.default_rng(ctx.seed), test, start_states, p.trials_per_band, bands)
    trials.meta = {"seed": ctx.seed, "job_key": ctx.key, "source": p.source, "split": p.split}
    return _save(trials, ctx)


def _save(trials, ctx: JobContext) -> dict:
    from hwm.maze.trials import load_trials

    trials.save(ctx.out / "trials.json")
    load_trials(ctx.out / "trials.json")  # validate exactly what evaluation will read
    in_band = sum(t.band[0] <= t.distance <= t.band[1] for t in trials.trials)
    bands = sorted({tuple(t.band) for t in trials.trials})
    return {"trials": len(trials.trials), "in_band": int(in_band), "layouts": len(trials.layouts),
            "bands": [list(b) for b in bands], "source": trials.meta.get("source"), "split": trials.meta.get("split")}
