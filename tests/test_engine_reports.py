"""The engine's outputs beyond one stage: encoded arrays checked, keys that follow a file param's content, hanging stages killed, hwm report from what is stored, published stages, the profile that last ran, bad state files."""
from __future__ import annotations

import json

import pytest

from storage.store import Store
from workers.cli import main as hwm
from workers.spec import load_pipeline

from tests.test_workers import free_port
from tests.test_engine import PIPELINE, ran, toy  # noqa: F401 - toy: the fixture


TOY_ARRAYS = '''
from dataclasses import dataclass
from stages.api import JobContext

@dataclass
class Params:
    n: int = 2000  # array length
    finish_mcap: bool = True  # False: a writer that dies before finish()

def run(p: Params, ctx: JobContext):
    import numpy as np
    from mcap.writer import Writer
    rng = np.random.default_rng(ctx.seed)
    with open(ctx.out / "x.npz", "wb") as f:
        np.savez(f, x=rng.normal(size=p.n))
    with open(ctx.out / "log.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="raw", encoding="", data=b"")
        cid = w.register_channel(topic="/x", message_encoding="raw", schema_id=sid)
        for i in range(50):
            w.add_message(channel_id=cid, log_time=i, publish_time=i, data=bytes(100))
        if p.finish_mcap:
            w.finish()
'''


ARRAYS_PIPELINE = '''
version: 1
stages:
  arrays:
    entry: toystages.arrays:run
    outs: [x.npz, log.mcap]
  use:
    entry: toystages.c:run
    deps: [arrays]
profiles: {small: {}}
'''


@pytest.fixture
def arrays_toy(toy):
    (toy / "toystages" / "arrays.py").write_text(TOY_ARRAYS)
    (toy / "toystages" / "c.py").write_text(TOY_USE)
    (toy / "pipeline.yaml").write_text(ARRAYS_PIPELINE)
    return toy


@pytest.mark.parametrize("victim", ["x.npz", "log.mcap"])
def test_truncated_npz_and_mcap_are_detected_and_recomputed(arrays_toy, capsys, victim):
    store = Store(arrays_toy / "store")
    assert hwm(["run", "--store", str(store.root)]) == 0
    arrays, use = load_pipeline("pipeline.yaml").jobs()
    original = store.manifest(arrays.key)["files"][victim]["sha256"]
    path = store.artifact_dir(arrays.key) / victim
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert not store.has(arrays.key)
    capsys.readouterr()
    assert hwm(["run", "--store", str(store.root)]) == 0
    assert ran(capsys) == 1  # only the damaged artifact; its consumer is still valid
    assert store.verify(arrays.key)["files"][victim]["sha256"] == original  # deterministic from the key


def test_half_written_mcap_is_never_committed(arrays_toy, capsys):
    assert hwm(["run", "--store", str(arrays_toy / "store"), "--set", "arrays.finish_mcap=false"]) == 1
    err = capsys.readouterr().err
    assert "log.mcap: MCAP without a valid footer" in err
    assert list(Store(arrays_toy / "store").keys()) == []


def test_same_key_gives_same_artifact_hash_in_two_stores(arrays_toy, capsys):
    for s in ("s1", "s2"):
        assert hwm(["run", "--store", str(arrays_toy / s)]) == 0
    arrays = load_pipeline("pipeline.yaml").jobs()[0]
    m1, m2 = (Store(arrays_toy / s).manifest(arrays.key)["files"] for s in ("s1", "s2"))
    assert m1 == m2


def test_only_runs_the_target_and_its_upstream(toy, capsys):
    assert hwm(["run", "--store", str(toy / "store"), "--only", "b"]) == 0
    assert ran(capsys) == 5  # 4 a-jobs + b, not c
    assert hwm(["explain", "--store", str(toy / "store")]) == 0
    out = capsys.readouterr().out
    assert "1 of 6 jobs will run" in out
    assert hwm(["run", "--store", str(toy / "store"), "--only", "zz"]) == 2
    assert "unknown stage" in capsys.readouterr().err


def test_hwm_report_verifies_a_cached_report_before_copying_it(tmp_path, monkeypatch):
    """Issue 14, case 6: a flipped byte in the stored report never reaches reports/."""
    from workers.spec import load_pipeline
    from workers.reporting import build_report_from_store

    spec = tmp_path / "pipeline.yaml"
    spec.write_text("version: 1\nstages:\n  report:\n    entry: tests.toy_stages:run\n    params: {x: 3}\n"
                    "    outs: [out.json]\n    publish: reports\nprofiles: {small: {}}\n")
    monkeypatch.chdir(tmp_path)
    pipeline, store = load_pipeline(spec), Store(tmp_path / "store")
    assert build_report_from_store(pipeline, store) == 0
    good = (tmp_path / "reports" / "out.json").read_bytes()
    key = pipeline.jobs()[0].key
    stored = store.artifact_dir(key) / "out.json"
    stored.write_bytes(good.replace(b'"x": 3', b'"x": 4'))  # same size, other bytes
    assert build_report_from_store(pipeline, store) == 0
    assert (tmp_path / "reports" / "out.json").read_bytes() == good
    store.verify(key)  # rebuilt, sealed again


def test_hwm_report_builds_a_partial_report_from_what_is_stored(tmp_path, monkeypatch, capsys):
    """`hwm report` before every upstream point exists: a partial report of what is there, named
    as such, with its own key (the worker-side key check must not refuse it)."""
    from workers.spec import load_pipeline
    from workers.reporting import build_report_from_store
    from workers.runner import execute_job

    spec = tmp_path / "pipeline.yaml"
    spec.write_text("version: 1\nstages:\n  a:\n    entry: tests.toy_stages:run\n    matrix: {x: [1, 2]}\n"
                    "    outs: [out.json]\n  report:\n    entry: tests.toy_stages:run\n    deps: [a]\n"
                    "    outs: [out.json]\n    partial_inputs: true\nprofiles: {small: {}}\n")
    monkeypatch.chdir(tmp_path)
    pipeline, store = load_pipeline(spec), Store(tmp_path / "store")
    first = next(j for j in pipeline.jobs() if j.stage == "a")
    execute_job(first.to_dict(), store)
    assert build_report_from_store(pipeline, store) == 0
    assert "1 upstream artifacts are not in the store yet" in capsys.readouterr().err
    out = json.loads((tmp_path / "reports" / "out.json").read_text())
    assert out["total"] == 1  # built from the one stored point (x=1), not both (1 + 2)


TOY_USE = '''
from dataclasses import dataclass
from stages.api import JobContext

@dataclass
class Params:
    note: str = ""

def run(p: Params, ctx: JobContext):
    import numpy as np
    x = np.load(ctx.one("arrays").file("x.npz"), allow_pickle=False)["x"]
    (ctx.out / "sum.txt").write_text(str(float(x.sum())))
'''


TOY_PARTIAL = '''
import json
from dataclasses import dataclass, field
from stages.api import JobContext

@dataclass
class Params:
    expected_inputs: dict = field(default_factory=dict)  # filled by hwm report (partial_inputs)

def run(p: Params, ctx: JobContext):
    seen = {"have": {s: len(arts) for s, arts in ctx.inputs.items()}, "expected": p.expected_inputs}
    (ctx.out / "seen.json").write_text(json.dumps(seen))
'''


def test_hwm_report_builds_the_stages_that_declare_it_whatever_their_name(toy, capsys):
    """Issue 15: the engine knows no stage names: `hwm report` builds the stages that declare
    publish:, from partial inputs only where they declare partial_inputs:, and tells such a stage
    every planned upstream point (expected_inputs) so it can list the missing ones."""
    (toy / "toystages" / "partial.py").write_text(TOY_PARTIAL)
    text = PIPELINE.replace("  c:\n", "  tally:\n    entry: toystages.partial:run\n    deps: [a]\n    publish: out\n"
                            "    partial_inputs: true\n  c:\n")
    (toy / "pipeline.yaml").write_text(text)
    store = Store(toy / "store")
    assert hwm(["run", "--store", str(store.root), "--only", "a"]) == 0
    a_jobs = [j for j in load_pipeline("pipeline.yaml").jobs() if j.stage == "a"]
    import shutil
    shutil.rmtree(store.artifact_dir(a_jobs[0].key))
    capsys.readouterr()
    assert hwm(["report", "--store", str(store.root)]) == 0
    assert "1 upstream artifacts are not in the store yet" in capsys.readouterr().err
    seen = json.loads((toy / "out" / "seen.json").read_text())
    assert seen == {"have": {"a": 3}, "expected": {"a": [j.matrix for j in a_jobs]}}
    assert not (toy / "reports").exists()  # c declares neither publish nor partial_inputs: not built
    # without partial_inputs, a stage with missing inputs is refused, not built from a part of them
    (toy / "pipeline.yaml").write_text(text.replace("    partial_inputs: true\n", ""))
    assert hwm(["report", "--store", str(store.root)]) == 1
    assert "1 upstream artifacts are not in the store" in capsys.readouterr().err


TOY_FILE = '''
from dataclasses import dataclass, field
from pathlib import Path
from stages.api import JobContext

@dataclass
class Params:
    table: str = field(default="", metadata={"file": True})  # a file-valued param

def run(p: Params, ctx: JobContext):
    (ctx.out / "f.txt").write_text(Path(p.table).read_text().upper())
'''


FILE_PIPELINE = '''
version: 1
stages:
  f:
    entry: toystages.f:run
    outs: [f.txt]
profiles:
  small: {}
'''


def test_file_param_key_follows_content_and_code(toy, capsys):
    """A file-valued param enters the key by content, and the stage's code digest still does
    (it was overwritten by the file's hash: editing the stage served the stale result)."""
    (toy / "toystages" / "f.py").write_text(TOY_FILE)
    (toy / "pipeline.yaml").write_text(FILE_PIPELINE)
    (toy / "t1.txt").write_text("abc")
    (toy / "copy.txt").write_text("abc")

    def key(path: str) -> str:
        (job,) = load_pipeline("pipeline.yaml", sets=[f"f.table={path}"]).jobs()
        return job.key

    k1 = key("t1.txt")
    assert key("copy.txt") == k1  # same content under another name: same key
    (toy / "t1.txt").write_text("abd")
    assert key("t1.txt") != k1  # new content: new key
    (toy / "t1.txt").write_text("abc")
    (toy / "toystages" / "f.py").write_text(TOY_FILE + "\n# edited\n")
    assert key("t1.txt") != k1  # new code: new key
    store = toy / "store"
    assert hwm(["run", "--store", str(store), "--set", "f.table=t1.txt"]) == 0
    assert (Store(store).artifact_dir(key("t1.txt")) / "f.txt").read_text() == "ABC"


def test_run_publishes_stages_that_ask_for_it(toy, capsys):
    """A stage writes only its artifact; `publish:` makes the CLI copy it out (engine issue)."""
    (toy / "pipeline.yaml").write_text(PIPELINE.replace("    outs: [c.txt]\n", "    outs: [c.txt]\n    publish: out\n")
                                       .replace("    outs: [b.json]\n", "    outs: [b.json]\n    publish: out/b\n"))
    assert hwm(["run", "--store", str(toy / "store")]) == 0
    (c,) = [j for j in load_pipeline("pipeline.yaml").jobs() if j.stage == "c"]
    assert (toy / "out" / "c.txt").read_text() == (Store(toy / "store").artifact_dir(c.key) / "c.txt").read_text()
    assert (toy / "out" / "b" / "b.json").exists() and not (toy / "reports").exists()
    # --publish-dir takes the place of the first directory: two publishing stages stay apart
    # (before, both were copied into the one directory, the second over the first)
    assert hwm(["run", "--store", str(toy / "store"), "--publish-dir", str(toy / "elsewhere")]) == 0
    assert (toy / "elsewhere" / "c.txt").exists() and (toy / "elsewhere" / "b" / "b.json").exists()
    assert not (toy / "elsewhere" / "b.json").exists()


def test_explain_and_report_default_to_the_profile_that_last_ran(toy, capsys):
    """`make report` after `make all PROFILE=quick` must show the quick results, not an empty small report."""
    store = str(toy / "store")
    assert hwm(["run", "--store", store, "--profile", "quick"]) == 0
    capsys.readouterr()
    assert hwm(["explain", "--store", store]) == 0
    assert "all 6 jobs are cached" in capsys.readouterr().out  # quick's jobs
    assert hwm(["explain", "--store", store, "--profile", "small"]) == 0
    assert "2 of 6 jobs will run" in capsys.readouterr().out  # small's b and c differ


@pytest.mark.parametrize("case", ["empty auth", "bad auth line", "corrupt scheduler db"])
def test_bad_run_state_and_auth_files_are_one_line_errors(toy, capsys, case):
    """Issue 14's fault list: an empty or malformed auth file, a corrupt scheduler.sqlite."""
    store = toy / "store"
    args = ["run", "--store", str(store), "--executor", "zenoh", "--port", str(free_port())]
    if case == "corrupt scheduler db":
        (store / "state").mkdir(parents=True)
        (store / "state" / "scheduler.sqlite").write_bytes(b"this is not a database" * 100)
        words = "unreadable"
    else:
        auth = toy / "users"
        auth.write_text("" if case == "empty auth" else "hwm-without-password\n")
        args += ["--auth-dictionary", str(auth)]
        words = "is empty" if case == "empty auth" else "line 1: expected user:password"
    assert hwm(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0] and err[0].startswith("error:")

