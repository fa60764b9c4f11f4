"""YAML read safely and with line numbers: the composed document is walked, bounded, before anything
is constructed, so an alias bomb or a recursive alias is a one-line PipelineError, not a hang."""
from __future__ import annotations

from typing import Any

import yaml

from workers.pipeline import PipelineError

MAX_YAML_NODES = 100_000  # nodes after expanding aliases
MAX_YAML_DEPTH = 32  # nesting levels (a recursive alias is infinitely deep)


def walk_yaml(node: yaml.Node, where):
    """(node, path) for every node of a composed document, aliases expanded, depth first; iterative
    and bounded, so an alias bomb or a recursive alias is a PipelineError (``where(node)`` prefixes
    it), not a hang, an exhausted memory or a RecursionError."""
    stack: list[tuple[yaml.Node, tuple]] = [(node, ())]
    seen = 0
    while stack:
        n, path = stack.pop()
        seen += 1
        if seen > MAX_YAML_NODES or len(path) > MAX_YAML_DEPTH:
            raise PipelineError(f"{where(n)}: more than {MAX_YAML_NODES} YAML nodes or {MAX_YAML_DEPTH} levels "
                                "after expanding aliases (&/*); write the values out")
        yield n, path
        if isinstance(n, yaml.MappingNode):
            stack.extend((v, path + (k.value,)) for k, v in reversed(n.value))
        elif isinstance(n, yaml.SequenceNode):
            stack.extend((v, path + (i,)) for i, v in reversed(list(enumerate(n.value))))


def safe_load(text: str, where, visit=lambda node, path: None) -> Any:
    """``yaml.safe_load``, but the composed document is walked (``visit(node, path)``, bounded: see
    ``walk_yaml``) before anything is constructed. Raises yaml.YAMLError for text that is not YAML."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        for n, path in walk_yaml(node, where) if node is not None else ():
            visit(n, path)
        return loader.construct_document(node) if node is not None else None
    finally:
        loader.dispose()


def load_yaml_with_lines(text: str, filename: str) -> tuple[Any, dict[tuple, int]]:
    """Parse YAML; also return {path tuple: 1-based line} for every mapping key and item."""
    lines: dict[tuple, int] = {}

    def visit(n: yaml.Node, path: tuple) -> None:
        lines.setdefault(path, n.start_mark.line + 1)
        if isinstance(n, yaml.MappingNode):
            for k, _ in n.value:
                lines[path + (k.value,)] = k.start_mark.line + 1
    try:
        return safe_load(text, lambda n: f"{filename}:{n.start_mark.line + 1}", visit), lines
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = mark.line + 1 if mark else 1
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise PipelineError(f"{filename}:{line}: YAML syntax error: {problem}; fix the YAML at that line") from None
