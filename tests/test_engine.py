"""The pipeline engine: content-addressed jobs, explain, atomic artifacts (a 3-stage toy)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from storage.store import Store
from workers.cli import main as hwm
from workers.engine import plan
from workers.pipeline import PipelineError
from workers.spec import load_pipeline
from workers.scheduler import Scheduler

from tests.test_workers import free_port

TOY_A = '''
from dataclasses import dataclass
from stages.api import JobContext

@dataclass
class Params:
    x: int = 1  # matrix value
    y: int = 10  # matrix value
    seed: int = 0

def run(p: Params, ctx: JobContext):
    (ctx.out / "a.json").write_text(str(p.x * p.y))
    return {"value": p.x * p.y}
'''
TOY_B = '''
from dataclasses import dataclass
from stages.api import JobContext

@dataclass
class Params:
    scale: float = 1.0  # multiplies every upstream value

def run(p: Params, ctx: JobContext):
    vals = [int(a.file("a.json").read_text()) for a in ctx.inputs["a"]]
    (ctx.out / "b.json").write_text(str(sum(vals) * p.scale))
'''
TOY_C = '''
from dataclasses import dataclass
from stages.api import JobContext

@dataclass
class Params:
    note: str = ""  # free text

def run(p: Params, ctx: JobContext):
    (ctx.out / "c.txt").write_text(ctx.one("b").file("b.json").read_text() + p.note)
'''
PIPELINE = '''
version: 1
stages:
  a:
    entry: toystages.a:run
    matrix: {x: [1, 2], y: [10, 20]}
    outs: [a.json]
  b:
    entry: toystages.b:run
    deps: [a]
    outs: [b.json]
  c:
    entry: toystages.c:run
    deps: [b]
    outs: [c.txt]
profiles:
  quick: {b: {params: {scale: 2}}}
  small: {}
'''


@pytest.fixture
def toy(tmp_path, monkeypatch):
    pkg = tmp_path / "toystages"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name, src in {"a": TOY_A, "b": TOY_B, "c": TOY_C}.items():
        (pkg / f"{name}.py").write_text(textwrap.dedent(src))
    (tmp_path / "pipeline.yaml").write_text(PIPELINE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HWM_EXECUTOR", "local")  # engine semantics; tests/test_workers.py covers zenoh
    for m in [m for m in sys.modules if m.startswith("toystages")]:
        del sys.modules[m]
    return tmp_path


def ran(capsys) -> int:
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if " jobs ran, " in ln][-1]
    return int(line.split()[0])


def test_toy_pipeline_caches_and_reruns_only_what_changed(toy, capsys):
    args = ["run", "--store", str(toy / "store"), "--workers", "2"]
    assert hwm(args) == 0
    assert ran(capsys) == 6
    assert (Store(toy / "store").artifact_dir(load_pipeline("pipeline.yaml").jobs()[-1].key) / "c.txt").read_text() == "90.0"

    # a cached run decides from the store alone: no scheduler, no coordinator, no worker (its
    # speed, "< 1 s" in the README, is not asserted here: a loaded machine would fail it)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("workers.execute.Scheduler.for_store", lambda *a, **k: pytest.fail("a cached run scheduled"))
        assert hwm(args) == 0
    assert ran(capsys) == 0

    # one matrix value changes: that job + b + c re-run (3)
    text = (toy / "pipeline.yaml").read_text().replace("y: [10, 20]", "y: [10, 30]")
    (toy / "pipeline.yaml").write_text(text)
    # rewrite the whole matrix value set: x=1,y=30 and x=2,y=30 are new -> 2 a-jobs + b + c
    assert hwm(args) == 0
    assert ran(capsys) == 4

    # editing the code of stage b re-runs b and c only
    (toy / "toystages" / "b.py").write_text((toy / "toystages" / "b.py").read_text() + "\n# tweak\n")
    capsys.readouterr()
    assert hwm(["explain", "--store", str(toy / "store")]) == 0
    out = capsys.readouterr().out
    assert "code changed" in out and out.count("RUN ") == 2
    assert hwm(args) == 0
    assert ran(capsys) == 2


def test_one_sweep_point_param_change_reruns_one_job_plus_dependants(toy, capsys):
    args = ["run", "--store", str(toy / "store")]
    assert hwm(args) == 0
    capsys.readouterr()
    assert hwm(args + ["--set", "b.scale=3"]) == 0
    assert ran(capsys) == 2  # b and c
    store = Store(toy / "store")
    p = load_pipeline("pipeline.yaml", sets=["b.scale=5"])
    reasons = {pj.job.id: pj.reason for pj in plan(p, store)}
    assert reasons["b"] == "params changed" and reasons["c"] == "input changed"
    assert all(reasons[k] == "cached" for k in reasons if k.startswith("a["))


def test_explain_on_fully_cached_run(toy, capsys):
    assert hwm(["run", "--store", str(toy / "store")]) == 0
    capsys.readouterr()
    assert hwm(["explain", "--store", str(toy / "store")]) == 0
    out = capsys.readouterr().out
    assert "all 6 jobs are cached" in out


def test_truncated_artifact_is_detected_and_recomputed(toy, capsys):
    store = Store(toy / "store")
    assert hwm(["run", "--store", str(store.root)]) == 0
    jobs = load_pipeline("pipeline.yaml").jobs()
    a0 = jobs[0]
    path = store.artifact_dir(a0.key) / "a.json"
    path.write_text(path.read_text()[:-1])  # truncate
    capsys.readouterr()
    assert hwm(["run", "--store", str(store.root)]) == 0
    assert ran(capsys) == 1
    assert store.verify(a0.key)

    # same size but flipped content: caught by the hash when b reads it
    b = jobs[4]
    data = bytearray(path.read_bytes())
    data[0] = ord("9") if data[0] != ord("9") else ord("8")
    path.write_bytes(bytes(data))
    import shutil
    shutil.rmtree(store.artifact_dir(b.key))  # force b to read its inputs again
    assert hwm(["run", "--store", str(store.root)]) == 0
    err = capsys.readouterr().err
    assert "corrupt" in err
    assert store.verify(a0.key) and list((store.root / "quarantine").iterdir())


def test_writer_killed_mid_write_leaves_no_artifact(tmp_path):
    store = Store(tmp_path / "store")
    code = textwrap.dedent(f'''
        import os, sys, time
        from storage.store import Store
        s = Store({str(store.root)!r})
        tmp = s.new_tmp()
        with open(tmp / "big.bin", "wb") as f:
            f.write(b"x" * 1000)
            f.flush()
            print("written", flush=True)
            time.sleep(30)
        s.commit("e" * 64, tmp, {{"stage": "t"}})
    ''')
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, cwd=Path(__file__).parent.parent)
    assert proc.stdout.readline().strip() == b"written"
    proc.kill()
    proc.wait()
    assert not store.has("e" * 64)
    assert list(store.keys()) == []


def test_a_stage_that_returns_without_writing_its_outs_fails_with_one_line(toy, capsys):
    """Issue 14's fault list: exit 0 without the declared outs is a failure naming the file and the fix."""
    (toy / "toystages" / "c.py").write_text(TOY_C.replace('(ctx.out / "c.txt").write_text', 'str'))
    assert hwm(["run", "--store", str(toy / "store")]) == 1
    err = capsys.readouterr().err
    assert "did not write its declared outs ['c.txt']" in err and "outs list in pipeline.yaml" in err
    c = next(j for j in load_pipeline("pipeline.yaml").jobs() if j.stage == "c")
    assert not Store(toy / "store").has(c.key)


def test_stage_failure_is_reported_and_dependants_skipped(toy, capsys):
    (toy / "toystages" / "b.py").write_text(TOY_B.replace("vals = ", "raise ValueError('boom')\n    vals = "))
    assert hwm(["run", "--store", str(toy / "store")]) == 1
    err = capsys.readouterr().err
    assert "boom" in err and "skipped: c" in err
    b = next(j for j in load_pipeline("pipeline.yaml").jobs() if j.stage == "b")
    assert Scheduler.for_store(Store(toy / "store")).job(b.key)["attempt"] == 1  # a raise is not retried


TOY_HANG = '''
import time
from dataclasses import dataclass
from stages.api import JobContext

@dataclass
class Params:
    hang_s: float = 0.0  # sleep this long (a stage that hangs)

def run(p: Params, ctx: JobContext):
    time.sleep(p.hang_s)
    (ctx.out / "h.txt").write_text("done")
'''
HANG_PIPELINE = '''
version: 1
stages:
  h:
    entry: toystages.h:run
    params: {hang_s: 600}
    timeout: 3
    outs: [h.txt]
profiles:
  small: {}
'''


@pytest.mark.parametrize("executor", ["local", "zenoh"])
@pytest.mark.timeout(120)
def test_a_hanging_stage_is_killed_at_its_timeout(toy, capsys, executor):
    """Issue 14's fault list: a stage that hangs ends with a one-line error naming the limit."""
    (toy / "toystages" / "h.py").write_text(TOY_HANG)
    (toy / "pipeline.yaml").write_text(HANG_PIPELINE)
    assert hwm(["run", "--store", str(toy / "store"), "--executor", executor, "--port", str(free_port())]) == 1
    err = capsys.readouterr().err
    sched = Scheduler.for_store(Store(toy / "store"))
    key = load_pipeline("pipeline.yaml").jobs()[0].key
    (att,) = sched.attempts(key)  # one attempt: a timeout is final, not retried
    assert sched.job(key)["attempt"] == 1 and att["outcome"] == "failed"
    # killed near its 3 s limit, not after the 600 s it would sleep: a ratio, safe under load
    assert (att["ended_at"] - att["started_at"]) / 600 < 0.1
    assert "timed out after 3 s" in err and "timeout:" in err
    # --timeout is the default for stages without their own; a stage's own wins
    (toy / "pipeline.yaml").write_text(HANG_PIPELINE.replace("    timeout: 3\n", ""))
    assert load_pipeline("pipeline.yaml", default_timeout_s=7).jobs()[0].timeout_s == 7
    assert load_pipeline("pipeline.yaml").jobs()[0].timeout_s == 0




def test_a_matrix_axis_two_stages_share_pairs_their_jobs(toy):
    """b with the axis x of a's matrix: b[x=1] reads a's x = 1 points only (a training seed's model
    planned by that seed's jobs); c, without the axis, reads every b."""
    text = (toy / "pipeline.yaml").read_text()
    (toy / "pipeline.yaml").write_text(text.replace("    deps: [a]\n", "    deps: [a]\n    matrix: {x: [1, 2]}\n"))
    b_src = (toy / "toystages" / "b.py").read_text()
    (toy / "toystages" / "b.py").write_text(b_src.replace("    scale: float = 1.0", "    x: int = 0  # the shared axis\n    scale: float = 1.0"))
    jobs = load_pipeline("pipeline.yaml").jobs()
    a = {(j.matrix["x"], j.matrix["y"]): j.key for j in jobs if j.stage == "a"}
    b = {j.matrix["x"]: j for j in jobs if j.stage == "b"}
    assert sorted(b[1].inputs["a"]) == sorted([a[1, 10], a[1, 20]]) and sorted(b[2].inputs["a"]) == sorted([a[2, 10], a[2, 20]])
    assert set(b[1].deps) == set(b[1].inputs["a"]) and b[1].key != b[2].key
    (c,) = [j for j in jobs if j.stage == "c"]
    assert sorted(c.inputs["b"]) == sorted([b[1].key, b[2].key])


def test_a_profile_extends_another_and_replaces_what_it_names(toy):
    text = (toy / "pipeline.yaml").read_text().replace("  small: {}\n", (
        "  small: {a: {params: {seed: 3}, matrix: {x: [1, 2], y: [10]}}}\n"
        "  seeds: {extends: small, a: {params: {y: 20}}, b: {params: {scale: 4}}}\n"
        "  loop: {extends: loop2}\n  loop2: {extends: loop}\n  orphan: {extends: nowhere}\n"))
    (toy / "pipeline.yaml").write_text(text)
    seeds = load_pipeline("pipeline.yaml", "seeds")
    assert seeds.stages["a"].params["seed"] == 3 and seeds.stages["a"].params["y"] == 20  # params merge
    assert [j.matrix for j in seeds.jobs() if j.stage == "a"] == [{"x": 1, "y": 10}, {"x": 2, "y": 10}]  # small's matrix
    assert seeds.stages["b"].params["scale"] == 4
    with pytest.raises(PipelineError, match="extend each other in a circle"):
        load_pipeline("pipeline.yaml", "loop")
    with pytest.raises(PipelineError, match="extends unknown profile 'nowhere'"):
        load_pipeline("pipeline.yaml", "orphan")


def test_a_param_given_at_its_default_is_the_job_that_does_not_name_it(toy):
    """`replicate: 0` in the seeds profile must reuse small's models: a value equal to the stage's default
    leaves the key as it is (the default itself is in the code digest)."""
    plain = {j.stage: j.key for j in load_pipeline("pipeline.yaml").jobs()}
    same = {j.stage: j.key for j in load_pipeline("pipeline.yaml", sets=["b.scale=1.0", "c.note="]).jobs()}
    other = {j.stage: j.key for j in load_pipeline("pipeline.yaml", sets=["b.scale=2.0"]).jobs()}
    assert same == plain and other["b"] != plain["b"] and other["c"] != plain["c"]
