"""Malformed pipeline.yaml and bad command lines: one line naming file:line and key, exit 2, store untouched."""
from __future__ import annotations

import textwrap

import pytest

from tests.test_engine import PIPELINE, toy  # noqa: F401  (fixture)
from workers.cli import main as hwm

GOOD = PIPELINE


def variant(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


CASES = {
    # name: (pipeline text, expected substrings in the error)
    "empty file": ("", ["empty file"]),
    "only a comment": ("# nothing\n", ["empty file"]),
    "yaml syntax": (variant("deps: [a]", "deps: [a"), ["YAML syntax error"]),
    "tab indentation": (variant("    entry: toystages.b:run", "\tentry: toystages.b:run"), ["YAML syntax error"]),
    "not a mapping": ("- a\n- b\n", ["must be a mapping"]),
    "missing version": (GOOD.replace("version: 1\n", ""), ["version"]),
    "wrong version": (variant("version: 1", "version: 2"), ["pipeline.yaml:2", "version"]),
    "unknown top key": (GOOD + "stagez: {}\n", ["unknown key 'stagez'"]),
    "unknown stage key": (variant("    outs: [b.json]", "    outz: [b.json]"), [":11:", "stages.b.outz", "unknown key 'outz'"]),
    "missing entry": (variant("    entry: toystages.c:run\n", ""), ["stages.c", "'entry' is a required property"]),
    "bad entry syntax": (variant("toystages.c:run", "toystages.c"), ["stages.c.entry", "does not match"]),
    "entry module missing": (variant("toystages.c:run", "toystages.nope:run"), ["stages.c.entry", "cannot import"]),
    "entry function missing": (variant("toystages.c:run", "toystages.c:go"), ["stages.c.entry", "no function 'go'"]),
    "missing dep": (variant("deps: [b]", "deps: [bee]"), [":14:", "stages.c.deps.0", "unknown stage 'bee'"]),
    "cycle": (variant("    entry: toystages.a:run", "    entry: toystages.a:run\n    deps: [c]"), ["dependency cycle"]),
    "deps wrong type": (variant("deps: [b]", "deps: b"), ["stages.c.deps", "not of type 'array'"]),
    "unknown param": (variant("    outs: [a.json]", "    outs: [a.json]\n    params: {z: 1}"), ["stages.a.params.z", "unknown param 'z'"]),
    "param wrong type": (variant("    outs: [b.json]", "    outs: [b.json]\n    params: {scale: fast}"), ["stages.b.params.scale", "expected a number"]),
    "matrix unknown param": (variant("matrix: {x: [1, 2]", "matrix: {w: [1, 2]"), ["stages.a.matrix.w", "unknown param 'w'"]),
    "matrix wrong type": (variant("x: [1, 2]", "x: [1, two]"), ["stages.a.matrix.x", "expected an integer"]),
    "matrix empty list": (variant("x: [1, 2]", "x: []"), ["stages.a.matrix.x"]),
    "profile unknown stage": (variant("small: {}", "small: {zz: {params: {}}}"), ["profiles.small.zz", "unknown stage 'zz'"]),
    "profile unknown param": (variant("small: {}", "small: {b: {params: {scal: 1}}}"), ["profiles.small.b.params.scal", "unknown param"]),
    "profile bad key": (variant("small: {}", "small: {b: {parms: {}}}"), ["profiles.small.b.parms", "unknown key"]),
    "bad stage name": (variant("  c:\n", "  C-stage:\n"), ["stages"]),
    "partial_inputs not a bool": (variant("    outs: [c.txt]", "    outs: [c.txt]\n    partial_inputs: maybe"),
                                 ["stages.c.partial_inputs", "is not of type 'boolean'"]),
    "resources bad": (variant("    outs: [c.txt]", "    outs: [c.txt]\n    resources: {cpu: 0}"), ["stages.c.resources.cpu"]),
    "profile resources bad": (variant("small: {}", "small: {c: {resources: {cpu: 0}}}"), ["profiles.small.c.resources.cpu"]),
    # inputs that would exhaust memory or time while parsing or expanding (issue 14), and non-finite numbers
    "yaml alias bomb": ("x0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"x{i}: &a{i} [*a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}]\n"
        for i in range(1, 12)) + GOOD, ["after expanding aliases"]),
    "recursive alias": ("loop: &l [*l]\n" + GOOD, ["after expanding aliases"]),
    "yaml tag": (variant("matrix: {x: [1, 2]", "matrix: !!python/object:os.system {x: [1, 2]"),
                 ["pipeline.yaml:6:", "could not determine a constructor"]),
    "matrix range too long": (variant("x: [1, 2]", "x: {range: 1000000000000}"), ["stages.a.matrix.x.range"]),
    "matrix product too big": (variant("matrix: {x: [1, 2], y: [10, 20]}", "matrix: {x: {range: 5000}, y: {range: 5000}}"),
                               ["more than 10000 jobs"]),
    "param not finite": (variant("    outs: [b.json]", "    outs: [b.json]\n    params: {scale: .nan}"),
                         ["stages.b.params.scale", "expected a finite number"]),
    "param infinite": (variant("    outs: [b.json]", "    outs: [b.json]\n    params: {scale: -.inf}"),
                       ["expected a finite number"]),
    "family unknown stage": (GOOD + "families: {toy: {stages: [cc]}}\n", ["families.toy.stages.0", "unknown stage 'cc'"]),
    "family without stages": (GOOD + "families: {toy: {}}\n", ["families.toy", "'stages' is a required property"]),
    "int too big": (variant("x: [1, 2]", "x: [1, 123456789012345678901234567890]"), ["expected a 64-bit integer"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_malformed_pipeline_is_one_line_error(toy, capsys, name):  # noqa: F811
    text, expected = CASES[name]
    (toy / "pipeline.yaml").write_text(textwrap.dedent(text))
    store = toy / "store"
    rc = hwm(["run", "--store", str(store)])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: pipeline.yaml"), err
    for s in expected:
        assert s in err, (s, err)
    assert not store.exists(), "a rejected pipeline must not touch the store"


CLI_CASES = {
    "unknown profile": (["--profile", "huge"], ["unknown profile 'huge'", "known profiles: quick, small"]),
    "bad --set syntax": (["--set", "scale=3"], ["expected STAGE.PARAM=VALUE"]),
    "--set unknown stage": (["--set", "zz.scale=3"], ["unknown stage 'zz'"]),
    "--set unknown param": (["--set", "b.scal=3"], ["unknown param 'scal'"]),
    "--set wrong type": (["--set", "b.scale=fast"], ["expected a number"]),
    "missing pipeline file": (["--pipeline", "nope.yaml"], ["nope.yaml: no such file"]),
    "--set not finite": (["--set", "b.scale=.inf"], ["expected a finite number"]),
    "--set recursive alias": (["--set", "b.scale=&l [*l]"], ["after expanding aliases"]),
    "unknown family": (["--family", "franka"], ["--family franka: unknown family", "families: none"]),
    "--set yaml tag": (["--set", "b.scale=!!python/name:os.system"], ["expected a number"]),
}


@pytest.mark.parametrize("name", list(CLI_CASES))
def test_bad_command_line_is_one_line_error(toy, capsys, name):  # noqa: F811
    extra, expected = CLI_CASES[name]
    store = toy / "store"
    rc = hwm(["run", "--store", str(store), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    for s in expected:
        assert s in err, (s, err)
    assert not store.exists()
