"""Diverse Maze layouts: a seeded generator with the paper's acceptance rules, and BFS distances.

A layout is a list of row strings, top to bottom, `#` wall and `O` free (the `hwm-maze-layouts/1`
and `hwm-maze-trials/1` formats). Cells are (row, col); the border is always wall.

Generation (PLDM's Diverse Maze, see notes/diverse-maze.md):
  1. 8×8 interior, each cell free with p = 0.5, inside a wall border (10×10);
  2. two synchronous passes of a cellular-automaton rule: a free cell with more than 6 free
     8-neighbours becomes a wall (breaks up large open areas);
  3. accept only if 50–80% of the interior is free, the free cells are 4-connected, the longest
     BFS shortest path (diameter) is < 20, and the layout differs from every earlier one.
Test layouts are drawn from the same stream after the training ones, so they exclude them.
"""
from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

WALL, FREE = "#", "O"
LAYOUTS_FORMAT = "hwm-maze-layouts/1"
NEIGHBOURS_4 = ((-1, 0), (1, 0), (0, -1), (0, 1))


@dataclass(frozen=True)
class LayoutRules:
    size: int = 10  # full grid side, border included
    p_free: float = 0.5  # probability an interior cell starts free
    ca_passes: int = 2  # cellular-automaton passes
    ca_max_free_neighbours: int = 6  # a free cell with more free 8-neighbours than this becomes wall
    min_free: float = 0.5  # accepted interior free fraction, inclusive bounds
    max_free: float = 0.8
    max_diameter: int = 20  # the longest BFS shortest path must be strictly below this


# ---- representation ------------------------------------------------------------------------


def to_walls(rows: list[str]) -> np.ndarray:
    """Row strings -> bool array (H, W), True where wall."""
    return np.array([[ch == WALL for ch in row] for row in rows], dtype=bool)


def to_rows(walls: np.ndarray) -> list[str]:
    return ["".join(WALL if w else FREE for w in row) for row in walls]


def to_maze_map(rows: list[str]) -> list[list[int]]:
    """gymnasium-robotics `maze_map`: 1 wall, 0 free."""
    return [[1 if ch == WALL else 0 for ch in row] for row in rows]


def free_cells(rows: list[str]) -> np.ndarray:
    """(N, 2) int array of free (row, col) cells in row-major order."""
    return np.argwhere(~to_walls(rows))


# ---- BFS -----------------------------------------------------------------------------------


def bfs_distances(walls: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """4-connected grid distance from `start` to every cell: (H, W) int, -1 for walls/unreachable."""
    h, w = walls.shape
    dist = np.full((h, w), -1, dtype=np.int64)
    if walls[start]:
        return dist
    dist[start] = 0
    queue = deque([start])
    while queue:
        i, j = queue.popleft()
        for di, dj in NEIGHBOURS_4:
            a, b = i + di, j + dj
            if 0 <= a < h and 0 <= b < w and not walls[a, b] and dist[a, b] < 0:
                dist[a, b] = dist[i, j] + 1
                queue.append((a, b))
    return dist


def all_pairs_distances(walls: np.ndarray) -> np.ndarray:
    """(H, W, H, W) BFS distances from every cell (-1 where either end is wall/unreachable)."""
    h, w = walls.shape
    out = np.full((h, w, h, w), -1, dtype=np.int64)
    for i, j in np.argwhere(~walls):
        out[i, j] = bfs_distances(walls, (int(i), int(j)))
    return out


def diameter(walls: np.ndarray) -> int:
    """Longest BFS shortest path between two free cells."""
    return int(all_pairs_distances(walls).max())


def is_connected(walls: np.ndarray) -> bool:
    """All free cells form one 4-connected component."""
    from scipy.ndimage import label  # C speed: the generator rejects hundreds of candidates per layout

    _, n_components = label(~walls)  # default structure = 4-connectivity
    return n_components == 1


# ---- generator -----------------------------------------------------------------------------


def _automaton_pass(walls: np.ndarray, max_free_neighbours: int) -> np.ndarray:
    """One synchronous pass: free interior cells with too many free 8-neighbours become walls."""
    h, w = walls.shape
    free = ~walls
    padded = np.zeros((h + 2, w + 2), dtype=np.int64)  # outside the grid counts as wall
    padded[1:-1, 1:-1] = free
    n_free = sum(
        padded[1 + di : 1 + di + h, 1 + dj : 1 + dj + w]
        for di in (-1, 0, 1)
        for dj in (-1, 0, 1)
        if (di, dj) != (0, 0)
    )
    out = walls.copy()
    out[free & (n_free > max_free_neighbours)] = True
    return out


def draw_candidate(rng: np.random.Generator, rules: LayoutRules = LayoutRules()) -> np.ndarray:
    n = rules.size - 2
    walls = np.ones((rules.size, rules.size), dtype=bool)
    walls[1:-1, 1:-1] = rng.random((n, n)) >= rules.p_free
    for _ in range(rules.ca_passes):
        walls = _automaton_pass(walls, rules.ca_max_free_neighbours)
        walls[[0, -1], :] = True
        walls[:, [0, -1]] = True
    return walls


def rejection_reason(walls: np.ndarray, rules: LayoutRules = LayoutRules()) -> str | None:
    """None if the layout satisfies every acceptance rule (except novelty), else why not."""
    border = np.concatenate([walls[0], walls[-1], walls[:, 0], walls[:, -1]])
    if walls.shape != (rules.size, rules.size) or not border.all():
        return "bad shape or open border"
    frac = float((~walls[1:-1, 1:-1]).mean())
    if not rules.min_free <= frac <= rules.max_free:
        return f"free fraction {frac:.2f}"
    if not is_connected(walls):
        return "not 4-connected"
    d = diameter(walls)
    if d >= rules.max_diameter:
        return f"diameter {d}"
    return None


def generate_layouts(
    seed: int, n_train: int, n_test: int, rules: LayoutRules = LayoutRules(), max_tries: int = 1_000_000
) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """Accepted, pairwise-distinct layouts: ({"T00": rows, ...}, {"E00": rows, ...})."""
    rng = np.random.default_rng(seed)
    seen: set[tuple[str, ...]] = set()
    accepted: list[list[str]] = []
    tries = 0
    while len(accepted) < n_train + n_test:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"only {len(accepted)} of {n_train + n_test} layouts accepted in {max_tries} draws")
        walls = draw_candidate(rng, rules)
        rows = to_rows(walls)
        if tuple(rows) in seen or rejection_reason(walls, rules) is not None:
            continue
        seen.add(tuple(rows))
        accepted.append(rows)
    train = {f"T{i:02d}": rows for i, rows in enumerate(accepted[:n_train])}
    test = {f"E{i:02d}": rows for i, rows in enumerate(accepted[n_train:])}
    return train, test


def load_layouts(path: str | Path) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """layouts.json (the `layouts` stage's artifact) -> (train, test) {name: rows}."""
    doc = json.loads(Path(path).read_text())
    if doc.get("format") != LAYOUTS_FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r}, expected {LAYOUTS_FORMAT!r}")
    return doc["train"], doc["test"]
