"""The tree's import rules (ARCHITECTURE.md): the science (`hwm/`) imports nothing of the
orchestration; its shared core imports no family; a family imports no other family; no import
circle inside `hwm/`. Read from the source (imports inside functions count), never by importing."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORE = ("models", "planners", "analysis")  # hwm's shared folders; every other folder under hwm/ is a family
FAMILIES = tuple(sorted(d.name for d in (ROOT / "hwm").iterdir() if (d / "__init__.py").exists() and d.name not in CORE))
ORCHESTRATION = ("workers", "stages", "storage")


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def _graph() -> dict[str, set[str]]:
    modules = {_module(p): p for p in (ROOT / "hwm").rglob("*.py")}
    return {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}, modules


def _family(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in FAMILIES else None


def test_the_science_imports_nothing_of_the_orchestration():
    _, modules = _graph()
    bad = {m: sorted(i for i in _imports(p) if i.split(".")[0] in ORCHESTRATION) for m, p in modules.items()}
    assert not {m: v for m, v in bad.items() if v}


def test_the_core_imports_no_family_and_no_family_imports_another():
    graph, _ = _graph()
    bad = [(m, i) for m, deps in graph.items() for i in deps
           if _family(i) is not None and _family(i) != _family(m)]
    assert not bad, "core or family modules importing another family: " + ", ".join(f"{m} -> {i}" for m, i in bad)


def test_no_import_circle_inside_the_science():
    graph, _ = _graph()
    state: dict[str, int] = {}
    circle: list[str] = []

    def visit(m: str, path: list[str]) -> bool:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                circle.extend(path[path.index(d):] + [m, d] if d in path else [m, d])
                return True
            if d not in state and visit(d, path + [m]):
                return True
        state[m] = 2
        return False

    assert not any(visit(m, []) for m in sorted(graph) if m not in state), " -> ".join(circle)


def test_the_families_are_the_folders_beside_the_core():
    assert {"maze", "pusht"} <= set(FAMILIES)


def test_the_rules_see_an_import_that_breaks_them(tmp_path):
    """The reader itself: a function-level import of a family from a core module is found."""
    f = tmp_path / "m.py"
    f.write_text("def run():\n    from hwm.maze.env import MazeEnv\n")
    assert "hwm.maze.env" in _imports(f)
