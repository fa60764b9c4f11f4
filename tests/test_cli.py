"""The hwm command line: --help everywhere, gc asks before deleting."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_engine import toy  # noqa: F401  (fixture)
from workers.cli import main as hwm

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("cmd", [[], ["run"], ["explain"], ["status"], ["report"], ["worker"], ["gc"], ["verify"]])
def test_help_everywhere(cmd):
    out = subprocess.run([sys.executable, "-m", "workers.cli", *cmd, "--help"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "usage: hwm" in out.stdout and "--" in out.stdout


def test_explain_real_pipeline_quick_profile(capsys):
    assert hwm(["explain", "--pipeline", str(ROOT / "pipeline.yaml"), "--profile", "quick", "--store", "/nonexistent-hwm-store"]) == 0
    out = capsys.readouterr().out
    assert "layouts" in out and "new" in out


def test_a_family_of_the_pipeline_file_selects_its_stages_and_what_they_need(capsys):
    """--family reads pipeline.yaml's families: (the Makefile's FAMILY= passes it on)."""
    args = ["explain", "--pipeline", str(ROOT / "pipeline.yaml"), "--profile", "quick", "--store", "/nonexistent-hwm-store"]
    assert hwm([*args, "--family", "pusht"]) == 0
    stages = {ln.split("[")[0].split()[0] for ln in capsys.readouterr().out.splitlines() if ln and not ln[0].isdigit()}
    assert "pusht_report" in stages and "pusht_train_wm" in stages and not {"report", "layouts", "train_pldm"} & stages
    assert hwm([*args, "--family", "cube"]) == 2
    assert "unknown family; families: analyses, franka, maze, pusht" in capsys.readouterr().err


def test_a_plain_run_leaves_out_the_optional_family_and_naming_it_runs_it(capsys):
    """The analyses (families: analyses, optional) run only when named: `make all` does not train their models."""
    args = ["explain", "--pipeline", str(ROOT / "pipeline.yaml"), "--profile", "quick", "--store", "/nonexistent-hwm-store"]
    stages = lambda: {ln.split("[")[0].split()[0] for ln in capsys.readouterr().out.splitlines() if ln and not ln[0].isdigit()}  # noqa: E731
    assert hwm(args) == 0
    plain = stages()
    assert {"report", "pusht_report", "franka_report", "train_hwm"} <= plain
    assert not {"maze_analyses", "analysis_train_hwm", "analysis_sweep_hl"} & plain
    assert hwm([*args, "--family", "analyses"]) == 0
    assert {"maze_analyses", "analysis_train_hwm", "analysis_sweep_size", "train_hwm", "sweep"} <= stages()


def test_gc_keeps_referenced_and_asks_before_deleting(toy, capsys):  # noqa: F811
    from storage.store import Store
    store = Store(toy / "store")
    assert hwm(["run", "--store", str(store.root)]) == 0
    tmp = store.new_tmp()
    (tmp / "f").write_text("orphan")
    store.commit("f" * 64, tmp, {"stage": "orphan"})
    n = len(list(store.keys()))
    assert hwm(["gc", "--store", str(store.root)]) == 0  # no terminal: asks, deletes nothing
    assert len(list(store.keys())) == n
    assert hwm(["gc", "--store", str(store.root), "--yes"]) == 0
    assert "f" * 64 not in set(store.keys()) and len(list(store.keys())) == n - 1


def test_run_ends_with_the_warnings_of_the_stages_summaries(toy, capsys):  # noqa: F811
    """Issue 15: the CLI knows no stage's summary fields; every stored job's summary["warnings"]
    ends the run as one line each, also when the job was cached."""
    from workers.spec import load_pipeline
    c = toy / "toystages" / "c.py"
    c.write_text(c.read_text().replace("    (ctx.out / \"c.txt\")", "    return_value = {\"warnings\": [\"model not "
                                       "plannable\", \"second\"]}\n    (ctx.out / \"c.txt\")") + "    return return_value\n")
    key = next(j.key for j in load_pipeline("pipeline.yaml").jobs() if j.stage == "c")
    for _ in range(2):  # ran, then cached
        assert hwm(["run", "--store", str(toy / "store")]) == 0
        err = capsys.readouterr().err
        assert f"warning: c ({key[:12]}): model not plannable\n" in err and f"warning: c ({key[:12]}): second" in err
    c.write_text(c.read_text().replace("\"model not plannable\", \"second\"", ""))
    assert hwm(["run", "--store", str(toy / "store")]) == 0
    assert "warning:" not in capsys.readouterr().err


def test_hand_written_trials_file_enters_the_real_pipeline(tmp_path, capsys):
    """The README's `--set trials.file=F`: accepted, keyed by content; a bad file is refused
    with one line before anything runs."""
    from tests.test_maze import GOOD, write

    path = write(tmp_path, GOOD)
    args = ["explain", "--pipeline", str(ROOT / "pipeline.yaml"), "--profile", "quick", "--store", str(tmp_path / "s")]
    assert hwm(args + ["--set", f"trials.file={path}"]) == 0
    capsys.readouterr()
    bad = dict(GOOD, format="hwm-maze-trials/0")
    assert hwm(args + ["--set", f"trials.file={write(tmp_path, bad)}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown format" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("case, words", [
    ("nan", "NaN is not a number"),
    ("infinity", "Infinity is not a number"),
    ("bool band", "band: expected numbers"),
    ("string start", "start: expected [row, col] numbers"),
    ("not utf-8", "not UTF-8 text"),
    ("12x12 layout", "is 12x12; evaluation supports 10x10"),
])
def test_malformed_trials_file_is_one_line_error_before_anything_runs(tmp_path, capsys, case, words):
    """Issue 14: every malformed value of a hand-written trials file is one line from the CLI
    (non-finite numbers, wrong types, non-UTF-8, a maze size evaluation does not support)."""
    import json as _json

    from tests.test_maze import GOOD

    text = _json.dumps(GOOD)
    path = tmp_path / "trials.json"
    if case == "nan":
        text = text.replace('"start": [1.5, 1.5]', '"start": [NaN, 1.5]')
    elif case == "infinity":
        text = text.replace('"goal": [8.5, 6.5]', '"goal": [8.5, -Infinity]')
    elif case == "bool band":
        text = text.replace('"band": [5, 8]', '"band": [true, 8]')
    elif case == "string start":
        text = text.replace('"start": [1.5, 1.5]', '"start": ["1.5", 1.5]')
    elif case == "12x12 layout":
        doc = _json.loads(text)
        doc["layouts"]["L0"] = ["#" * 12] + ["#" + "O" * 10 + "#"] * 10 + ["#" * 12]
        text = _json.dumps(doc)
    assert text != _json.dumps(GOOD) or case == "not utf-8"
    path.write_bytes(text.encode() if case != "not utf-8" else b"\xff\xfe" + text.encode("utf-16-le"))
    args = ["explain", "--pipeline", str(ROOT / "pipeline.yaml"), "--profile", "quick", "--store", str(tmp_path / "s"),
            "--set", f"trials.file={path}"]
    assert hwm(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err and "trials" in err, err
    assert not (tmp_path / "s").exists()


def test_gc_refuses_while_a_run_holds_the_store(toy, capsys):  # noqa: F811
    """Issue 14's fault list: gc during a run would delete the running jobs' temporary work."""
    from storage.store import Store
    from workers.cli import store_lock
    store = Store(toy / "store")
    assert hwm(["run", "--store", str(store.root)]) == 0
    work = store.new_tmp()  # what a running job is writing
    (work / "partial.npz").write_bytes(b"...")
    running = store_lock(store, exclusive=False)  # as `hwm run` holds it
    try:
        assert hwm(["gc", "--store", str(store.root), "--yes"]) == 1
        assert "run gc after it ends" in capsys.readouterr().err and work.exists()
    finally:
        running.close()
    assert hwm(["gc", "--store", str(store.root), "--yes"]) == 0 and not work.exists()


def test_verify_quarantines_a_flipped_byte_and_the_next_run_recomputes_it(toy, capsys):  # noqa: F811
    """Issue 14: `hwm verify` re-hashes the store; a corrupt artifact is named, moved aside, and only
    it reruns."""
    from storage.store import Store
    store = Store(toy / "store")
    assert hwm(["run", "--store", str(store.root)]) == 0
    keys = list(store.keys())
    assert hwm(["verify", "--store", str(store.root)]) == 0
    assert f"{len(keys)} of {len(keys)} artifacts verified" in capsys.readouterr().out
    victim = keys[0]
    f = next(p for p in store.artifact_dir(victim).iterdir() if p.name != "manifest.json")
    data = bytearray(f.read_bytes())
    data[-1] ^= 1  # same size: `has` still believes it, only the hash can tell
    f.write_bytes(bytes(data))
    assert store.has(victim)
    assert hwm(["verify", "--store", str(store.root)]) == 1
    cap = capsys.readouterr()
    assert "corrupt:" in cap.err and victim[:12] in cap.err and "1 quarantined" in cap.out
    assert not store.has(victim) and any((store.root / "quarantine").iterdir())
    assert hwm(["verify", "--store", str(store.root)]) == 0
    assert hwm(["explain", "--store", str(store.root)]) == 0
    assert "1 of" in capsys.readouterr().out.splitlines()[-1]  # only the quarantined job will run


def test_a_second_run_on_a_store_in_use_is_refused_with_one_line(toy, capsys):  # noqa: F811
    """Two runs on one store shared its scheduler database, and each coordinator handed the other
    run's jobs to its own workers (measured: a Push-T run's worker took two maze datagen shards)."""
    from storage.store import Store
    from workers.cli import SCHEDULER_LOCK, store_lock
    store = Store(toy / "store")
    store.state_dir().mkdir(parents=True, exist_ok=True)
    other = store_lock(store, exclusive=True, name=SCHEDULER_LOCK)  # as a running `hwm run` holds it
    other.write("pid 4242, started earlier\n")
    other.flush()
    try:
        assert hwm(["run", "--store", str(store.root)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "another hwm run (pid 4242, started earlier)" in err and "--store" in err
        assert not list(store.keys())  # nothing ran
    finally:
        other.close()
    assert hwm(["run", "--store", str(store.root)]) == 0 and list(store.keys())


def test_worker_help_shows_the_connect_default():
    out = subprocess.run([sys.executable, "-m", "workers.cli", "worker", "--help"], cwd=ROOT, capture_output=True,
                         text=True)
    assert "(default: tcp/127.0.0.1:7447)" in " ".join(out.stdout.split())


def test_the_worker_retry_line_names_no_path_inside_the_zenoh_library(tmp_path):
    """It printed "... at /root/.cargo/git/c" (zenoh's source path, cut at 80 characters)."""
    import threading

    from storage.store import Store
    from tests.test_workers import free_port, wait_for
    from workers.worker import Worker

    lines: list[str] = []
    w = Worker(f"tcp/127.0.0.1:{free_port()}", token=b"k" * 32, store=Store(tmp_path / "w"), log=lines.append)
    t = threading.Thread(target=w.run, daemon=True)
    t.start()
    try:
        line = wait_for(lambda: next((ln for ln in lines if "retrying" in ln), None), 30, "the retry line")
    finally:
        w.shutdown()
        t.join(10)
    assert "Unable to connect" in line and ".cargo" not in line and " at /" not in line, line


def test_a_set_run_publishes_apart_and_gc_names_the_variant_before_deleting(toy, capsys):  # noqa: F811
    """`hwm run --set` overwrote reports/ with the variant's report, and `hwm gc` then deleted the
    variant's results (make handwritten's) without naming them."""
    from storage.store import Store
    from workers.variants import variant_publish_dir
    (toy / "pipeline.yaml").write_text((toy / "pipeline.yaml").read_text().replace(
        "    outs: [c.txt]\n", "    outs: [c.txt]\n    publish: out\n"))
    store = Store(toy / "store")
    assert hwm(["run", "--store", str(store.root)]) == 0
    assert (toy / "out" / "c.txt").read_text() == "90.0"
    capsys.readouterr()
    assert hwm(["run", "--store", str(store.root), "--set", "c.note=+variant"]) == 0
    where = variant_publish_dir(["c.note=+variant"])
    assert f"publishes under {where}/" in capsys.readouterr().err
    assert (toy / where / "c.txt").read_text() == "90.0+variant"
    assert (toy / "out" / "c.txt").read_text() == "90.0"  # the main report is left alone
    n = len(list(store.keys()))
    assert hwm(["gc", "--store", str(store.root)]) == 0  # no terminal: lists, asks, deletes nothing
    out = capsys.readouterr().out
    assert "1 unreferenced artifacts" in out and len(list(store.keys())) == n
    (line,) = [ln for ln in out.splitlines() if ln.startswith("  c: ")]
    assert line == f"  c: 1 (c) [variant --set c.note=+variant, published to {where}/]", line
    assert hwm(["gc", "--store", str(store.root), "--yes"]) == 0
    assert len(list(store.keys())) == n - 1 and "deleted" in capsys.readouterr().out


def test_hwm_report_skips_a_family_with_nothing_stored(tmp_path, monkeypatch, capsys):
    """`make report` after `make all FAMILY=maze`: the Push-T report has none of its inputs, which
    used to end the command with the stage's traceback before the maze report was copied out."""
    from storage.store import Store
    from workers.reporting import build_report_from_store
    from workers.runner import execute_job
    from workers.spec import load_pipeline

    spec = tmp_path / "pipeline.yaml"
    stage = "    entry: tests.toy_stages:run\n    outs: [out.json]\n"
    spec.write_text("version: 1\nstages:\n  a:\n" + stage + "  b:\n" + stage
                    + "  report_b:\n" + stage + "    deps: [b]\n    publish: reports/b\n    partial_inputs: true\n"
                    + "  report_a:\n" + stage + "    deps: [a]\n    publish: reports\n    partial_inputs: true\n"
                    + "profiles: {small: {}}\n")
    monkeypatch.chdir(tmp_path)
    pipeline, store = load_pipeline(spec), Store(tmp_path / "store")
    execute_job(next(j for j in pipeline.jobs() if j.stage == "a").to_dict(), store)
    assert build_report_from_store(pipeline, store) == 0
    err = capsys.readouterr().err
    assert "stage 'report_b': none of its 1 upstream artifacts is stored yet; not built" in err
    assert "Traceback" not in err and (tmp_path / "reports" / "out.json").exists()
    assert not (tmp_path / "reports" / "b").exists()
    assert build_report_from_store(pipeline, store, stage="report_b") == 1  # asked for by name: an error
    assert "error: stage 'report_b'" in capsys.readouterr().err
