"""What a reader of the maze report sees (issue 29, "The report"): results before provenance, every
method of the ladder in the summary table, one name and one colour per method, the low level named
by the model it is, no contradiction about the cost curve, and the trials' origin stated."""
from __future__ import annotations

import copy
import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb

from hwm.analysis import plots
from hwm.maze import report
from hwm.maze.artifacts import load_sweep_dir, load_training_dir
from tests.test_report import _context, write_fake_store

REPO = Path(__file__).resolve().parents[1]
HANDWRITTEN = REPO / "docs" / "trials" / "handwritten.json"


def _sweeps_with_every_method(store_out: dict) -> list:
    """The fake store's flat / hierarchical points plus a chance, flat CEM, BFS and simulator row
    (copies of the flat points under the other method ids, as stages.maze.sweep writes them)."""
    sweeps = [load_sweep_dir(p, k, prm) for k, p, prm in store_out["sweep"]]
    flat = [s for s in sweeps if s.results.method == "flat" and s.results.budget["samples"] == 250]
    for i, (method, planner) in enumerate((("random", "mppi"), ("flat", "cem"), ("bfs", "mppi"), ("oracle", "mppi"))):
        for j, s in enumerate(flat):
            extra = copy.deepcopy(s)
            extra.key = f"{i}{j}".ljust(64, "e")
            extra.results.method, extra.results.planner = method, planner
            sweeps.append(extra)
    return sweeps


def _trainings(store_out: dict, low_config: dict | None) -> dict:
    (low,), (high,) = store_out["train_pldm"], store_out["train_hwm"]
    out = {"low": load_training_dir(low[1], low[0]), "high": load_training_dir(high[1], high[0])}
    if low_config is not None:
        out["low"].diagnostics["config"] = low_config
    return out


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The report of a keypoint low level with every method, and the Pareto legends it drew."""
    root = tmp_path_factory.mktemp("reading")
    store_out = write_fake_store(root, n_trials=6)
    legends: list[list[tuple[str, tuple]]] = []
    save = plots._save

    def recording_save(fig, path, caption=None, top=1.0):
        if Path(path).name.startswith("pareto_"):
            handles, labels = fig.axes[0].get_legend_handles_labels()
            legends.append([(lab, to_rgb(_handle_color(h))) for h, lab in zip(handles, labels)])
        return save(fig, path, caption, top)

    plots._save = recording_save
    try:
        report.build_report(root / "rep", _sweeps_with_every_method(store_out),
                            _trainings(store_out, {"kind": "keypoint", "keypoints": 1}), profile="small",
                            provenance={"commit": "c" * 40, "inputs": {"sweep": ["s" * 64]}})
    finally:
        plots._save = save
    return (root / "rep" / "report.md").read_text(), legends


def _handle_color(h):
    for get in (lambda: h.get_color(), lambda: h.lines[0].get_color(), lambda: h.get_edgecolor()[0]):
        try:
            return get()
        except (AttributeError, IndexError, TypeError):
            continue
    raise AssertionError(f"no colour on legend handle {h!r}")


def _headings(md: str) -> list[str]:
    return [line for line in md.splitlines() if line.startswith("## ")]


def test_the_provenance_block_stands_below_the_results(built):
    md, _ = built
    heads = _headings(md)
    assert heads[-1] == "## Provenance", heads
    assert heads.index("## Provenance") > heads.index("## All evaluated points")
    assert md.index("commit: `" + "c" * 40) > md.index("## Success rate per band")


def test_flat_cem_has_its_row_in_the_summary_table(built):
    md, _ = built
    overview = md.split("## Success rate per band")[1].split("\n## ")[0]
    rows = [r for r in overview.splitlines() if r.startswith("| flat CEM")]
    assert len(rows) == 1 and re.search(r"\d+\.\d \[", rows[0]), overview
    band = md.split("## Band D∈[3,6]")[1].split("### Matched budget")[0]
    assert any(r.startswith("| flat CEM |") for r in band.splitlines()), band


def test_chance_is_called_chance_everywhere(built):
    md, legends = built
    labels = [lab for legend in legends for lab, _ in legend]
    assert any(lab.startswith("chance") for lab in labels), labels
    assert not [lab for lab in labels if "random" in lab], labels
    method_cells = [r.split("|")[2].strip() for r in md.split("## All evaluated points")[1].splitlines()
                    if r.startswith("| [")]
    assert "chance" in method_cells and "random" not in method_cells
    assert "| random |" not in md and "random low_horizon" not in md and "random horizon" not in md


def test_every_method_has_its_own_colour_in_the_pareto_plot(built):
    _, legends = built
    for legend in legends:
        by_method = {}
        for lab, rgb in legend:
            if lab.endswith(": Pareto frontier"):
                by_method[lab.split(" (")[0].split(":")[0]] = np.array(rgb)
        assert {"chance", "flat", "flat CEM", "hierarchical", "BFS subgoals", "simulator"} <= set(by_method), by_method
        names = sorted(by_method)
        for i, a in enumerate(names):
            for b in names[i + 1:]:  # flat CEM and the simulator were two purples 0.2 apart
                assert np.linalg.norm(by_method[a] - by_method[b]) > 0.3, (a, b, by_method[a], by_method[b])


def test_the_low_level_is_named_by_the_model_its_artifact_records(built, tmp_path):
    md, legends = built
    labels = [lab for legend in legends for lab, _ in legend]
    assert "PLDM" not in md and not [lab for lab in labels if "PLDM" in lab]
    assert "low level (keypoint world model, train_pldm)" in md
    assert any("keypoint world model" in lab for lab in labels if lab.startswith("flat"))
    # a conv PLDM low level (config without a kind) is called PLDM
    store_out = write_fake_store(tmp_path, n_trials=4)
    sweeps = [load_sweep_dir(p, k, prm) for k, p, prm in store_out["sweep"][:4]]
    report.build_report(tmp_path / "rep", sweeps, _trainings(store_out, {"channels": 16}), profile="paper")
    assert "low level (PLDM, train_pldm)" in (tmp_path / "rep" / "report.md").read_text()


def test_a_cost_curve_with_undefined_far_distances_is_drawn_not_called_missing(tmp_path):
    """`quick` has probe pairs only up to 3 cells apart: the costs further out are NaN. The report
    said "No cost_vs_distance" above a table of cost_vs_distance.* values."""
    store_out = write_fake_store(tmp_path, n_trials=4)
    trainings = _trainings(store_out, None)
    trainings["low"].diagnostics["cost_vs_distance"] = {
        "d": list(range(1, 9)), "cost": [0.1, 0.2, 0.3] + [float("nan")] * 5, "cost_same_cell": 0.01,
        "cost_random": 0.4, "pairs": [800, 678, 344, 0, 0, 0, 0, 0]}
    sweeps = [load_sweep_dir(p, k, prm) for k, p, prm in store_out["sweep"][:2]]
    report.build_report(tmp_path / "rep", sweeps, trainings, profile="quick")
    md = (tmp_path / "rep" / "report.md").read_text()
    section = md.split("### Latent cost vs distance")[1].split("\n### ")[0]
    assert "No `cost_vs_distance`" not in section and "cost_vs_distance.png" in section
    assert "d = 4–8" in section, section
    assert (tmp_path / "rep" / "cost_vs_distance.png").stat().st_size > 0
    # with no finite cost at all, it says that, not that the block is missing
    trainings["low"].diagnostics["cost_vs_distance"]["cost"] = [float("nan")] * 8
    report.build_report(tmp_path / "rep2", sweeps, trainings, profile="quick")
    section = (tmp_path / "rep2" / "report.md").read_text().split("### Latent cost vs distance")[1].split("\n### ")[0]
    assert "No `cost_vs_distance`" not in section and "no finite cost" in section, section


def _trials_input(root: Path, stage: str, key: str, meta: dict, params: dict):
    from stages.api import InputArtifact

    path = root / key
    path.mkdir()
    (path / "trials.json").write_text(json.dumps({"format": "hwm-maze-trials/1", "meta": meta, "layouts": {},
                                                  "trials": []}))
    return InputArtifact(stage=stage, key=key, path=path, params=params,
                         summary={"source": meta["source"], "split": meta["split"], "trials": 80})


def test_a_report_on_hand_written_trials_says_so_and_names_the_file(tmp_path):
    """`make handwritten` evaluates on docs/trials/handwritten.json; its report must say so."""
    from stages.maze import report as stage

    store_out = write_fake_store(tmp_path, n_trials=4)
    ctx = _context(tmp_path, store_out)
    sha = hashlib.sha256(HANDWRITTEN.read_bytes()).hexdigest()
    test_key = "ab" * 32  # the fake sweep points' trials_key
    ctx.inputs["trials"] = [_trials_input(tmp_path, "trials", test_key, {"source": "file", "split": "test"},
                                          {"file": f"sha256:{sha}", "split": "test"})]
    ctx.inputs["trials_val"] = [_trials_input(tmp_path, "trials_val", "9" * 64,
                                              {"source": "probegen", "split": "validation"}, {"split": "validation"})]
    stage.run(stage.Params(profile="quick"), ctx)
    md = (ctx.out / "report.md").read_text()
    top = md.split("\n## ")[0]  # the opening paragraph, above every table
    assert "hand-written" in top and "docs/trials/handwritten.json" in top and sha[:12] in top, top
    assert "sampled from the probe episodes" in md
    s = json.loads((ctx.out / "summary.json").read_text())
    (hand,) = [t for t in s["provenance"]["trials"] if t["key"] == test_key]
    assert hand["source"] == "file" and hand["file_sha256"] == sha and hand["file"] == "docs/trials/handwritten.json"
    # sampled trials only: the report says where they come from, and nothing about a file
    (tmp_path / "b").mkdir()
    ctx2 = _context(tmp_path / "b", write_fake_store(tmp_path / "b", n_trials=4))
    ctx2.inputs["trials"] = [_trials_input(tmp_path / "b", "trials", test_key, {"source": "probegen", "split": "test"},
                                           {"split": "test"})]
    stage.run(stage.Params(profile="quick"), ctx2)
    top2 = (ctx2.out / "report.md").read_text().split("\n## ")[0]
    assert "hand-written" not in top2 and "sampled from the probe episodes" in top2, top2
