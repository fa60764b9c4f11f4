"""Diverse Maze: layouts, BFS, PointMaze dynamics, top-down rendering, trials, datagen stages."""
from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from hwm.maze import layouts as L
from hwm.maze import env as M
from hwm.maze.trials import FORMAT, TrialsError, load_trials, parse_trials, sample_trials

OPEN = ["#" * 10] + ["#" + "O" * 8 + "#"] * 8 + ["#" * 10]
# a wall column at col 5 with a gap in row 8, and one wall cell at (4, 2)
WALLED = ["##########",
          "#OOOO#OOO#",
          "#OOOO#OOO#",
          "#OOOO#OOO#",
          "#O#OO#OOO#",
          "#OOOO#OOO#",
          "#OOOO#OOO#",
          "#OOOO#OOO#",
          "#OOOOOOOO#",
          "##########"]


# ---- layouts -------------------------------------------------------------------------------


def brute_force_distances(walls: np.ndarray) -> dict[tuple, dict[tuple, int]]:
    """Floyd–Warshall over free cells with 4-neighbour edges (independent of the BFS code)."""
    cells = [tuple(c) for c in np.argwhere(~walls)]
    inf = 10**9
    d = {a: {b: (0 if a == b else inf) for b in cells} for a in cells}
    for a in cells:
        for b in cells:
            if abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1:
                d[a][b] = 1
    for k in cells:
        for a in cells:
            for b in cells:
                if d[a][k] + d[k][b] < d[a][b]:
                    d[a][b] = d[a][k] + d[k][b]
    return d


@pytest.fixture(scope="module")
def generated():
    return L.generate_layouts(seed=7, n_train=6, n_test=4)


def test_every_accepted_layout_satisfies_each_rule(generated):
    train, test = generated
    assert len(train) == 6 and len(test) == 4
    for rows in (*train.values(), *test.values()):
        walls = L.to_walls(rows)
        assert walls.shape == (10, 10)
        assert walls[0].all() and walls[-1].all() and walls[:, 0].all() and walls[:, -1].all()
        free_fraction = (~walls[1:-1, 1:-1]).mean()
        assert 0.5 <= free_fraction <= 0.8
        d = brute_force_distances(walls)
        pairs = [v for row in d.values() for v in row.values()]
        assert max(pairs) < 10**9, "free cells not 4-connected"
        assert max(pairs) < 20, "diameter must be below 20"


def test_rules_reject_what_they_should():
    walls = L.to_walls(OPEN)
    assert L.rejection_reason(walls) and "free fraction" in L.rejection_reason(walls)  # 100% free
    split = L.to_walls(["#" * 10] + ["#OOO#OOOO#"] * 8 + ["#" * 10])
    split[1:5, 6:9] = True  # free fraction 0.69, two components
    assert L.rejection_reason(split) == "not 4-connected"
    # a serpentine corridor: connected, 59% free, but a 35-step longest path
    snake = ["##########", "#OOOOOOOO#", "#######OO#", "#OOOOOOOO#", "#OO#######",
             "#OOOOOOOO#", "#######OO#", "#OOOOOOOO#", "#OOOOOOOO#", "##########"]
    assert L.rejection_reason(L.to_walls(snake)).startswith("diameter")


def test_automaton_turns_crowded_free_cells_into_walls():
    walls = L.to_walls(OPEN)
    out = L._automaton_pass(walls, 6)
    # interior cells of an open 8x8 have 8 free neighbours (> 6) -> wall; edge cells have 5 -> stay
    assert out[2:8, 2:8].all()
    assert not out[1, 1:9].any() and not out[1:9, 1].any()


def test_same_seed_same_layouts_and_train_test_disjoint(generated):
    again = L.generate_layouts(seed=7, n_train=6, n_test=4)
    assert again == generated
    other, _ = L.generate_layouts(seed=8, n_train=2, n_test=0)
    assert list(other.values()) != list(generated[0].values())[:2]
    train, test = generated
    all_rows = [tuple(r) for r in (*train.values(), *test.values())]
    assert len(set(all_rows)) == len(all_rows)
    assert not {tuple(r) for r in train.values()} & {tuple(r) for r in test.values()}


def test_bfs_matches_brute_force():
    walls = L.to_walls(WALLED)
    brute = brute_force_distances(walls)
    for a, row in brute.items():
        dist = L.bfs_distances(walls, a)
        for b, d in row.items():
            assert dist[b] == d
        assert (dist[walls] == -1).all()
    assert L.diameter(walls) == max(v for row in brute.values() for v in row.values())


# ---- environment ---------------------------------------------------------------------------


def test_conversions_round_trip():
    rc = np.array([[0.0, 0.0], [1.5, 1.5], [9.99, 3.25]])
    xy = M.cell_to_world(rc)
    assert np.allclose(xy[1], [-3.5, 3.5])  # x = col - 5, y = 5 - row
    assert np.allclose(M.world_to_cell(xy), rc)
    assert (M.world_to_cell_index(xy) == np.floor(rc)).all()
    assert np.allclose(M.world_to_pixel(M.cell_to_world([5.0, 2.5]), 64), [32.0, 16.0])


def test_unit_action_changes_velocity_by_095_per_step_up_to_clip():
    with M.MazeEnv(OPEN, render=None) as env:
        env.reset_to(M.cell_to_world([5.5, 1.5]), (0.0, 0.0))
        vx = [0.0]
        for _ in range(9):
            _, info = env.step([1.0, 0.0], render=None)
            vx.append(info["vel"][0])
            assert info["vel"][1] == 0.0
        dv = np.diff(vx)
        assert np.allclose(dv[:4], 0.95, atol=0.03)  # ≈ 0.95 per environment step
        # velocity is clipped to 5 before each physics step: it saturates just above 5
        assert 5.0 <= vx[-1] < 5.3 and abs(vx[-1] - vx[-2]) < 1e-9


def test_agent_cannot_pass_through_a_wall():
    walls = L.to_walls(WALLED)
    with M.MazeEnv(WALLED, render=None) as env:
        env.reset_to(M.cell_to_world([3.5, 3.5]), (0.0, 0.0))
        for _ in range(60):  # push right, into the wall column at col 5
            _, info = env.step([1.0, 0.1], render=None)
            i, j = M.world_to_cell_index(info["xy"])
            assert not walls[i, j]
            assert M.world_to_cell(info["xy"])[1] <= 5.0 - M.PHYSICS_RADIUS + 0.05  # soft contact: a few mm
        assert M.world_to_cell(info["xy"])[1] > 4.8  # it did reach the wall


def test_success_is_distance_below_half():
    with M.MazeEnv(OPEN, render=None) as env:
        env.reset_to(M.cell_to_world([4.5, 4.5]))
        env.set_goal(M.cell_to_world([4.5, 4.5]) + [0.49, 0.0])
        assert env.step([0.0, 0.0], render=None)[1]["success"]
        env.set_goal(M.cell_to_world([4.5, 4.5]) + [0.51, 0.0])
        assert not env.step([0.0, 0.0], render=None)[1]["success"]


@pytest.fixture(scope="module")
def env64():
    env = M.MazeEnv(WALLED, render=M.RenderSpec(resolution=64))
    yield env
    env.close()


def test_agent_pixel_position_matches_state(env64):
    rng = np.random.default_rng(0)
    site = env64.model.site("particle_site").id
    for _ in range(8):
        rc = np.array([rng.uniform(1.3, 8.7), rng.uniform(1.3, 4.7)])
        if L.to_walls(WALLED)[tuple(np.floor(rc).astype(int))]:
            continue
        img = env64.reset_to(M.cell_to_world(rc)).astype(float)
        env64.model.site_rgba[site, 3] = 0.0  # the same scene without the agent
        background = env64.render().astype(float)
        env64.model.site_rgba[site, 3] = 1.0
        diff = np.abs(img - background).sum(-1)  # (H, W)
        r, c = np.nonzero(diff)
        w = diff[r, c]
        centroid = np.array([(r + 0.5) @ w / w.sum(), (c + 0.5) @ w / w.sum()])
        expected = M.world_to_pixel(M.cell_to_world(rc), 64)
        assert np.abs(centroid - expected).max() < 0.5, (rc, centroid, expected)


def test_walls_drawn_where_layout_has_walls(env64):
    img = env64.reset_to(M.cell_to_world([8.5, 8.5])).astype(int)
    walls = L.to_walls(WALLED)
    for i, j in itertools.product(range(10), range(10)):
        if (i, j) == (8, 8):
            continue
        pr, pc = M.world_to_pixel(M.cell_to_world([i + 0.5, j + 0.5]), 64).astype(int)
        r, g, b = img[pr, pc]
        if walls[i, j]:
            assert r > b + 60, (i, j, img[pr, pc])  # wall boxes are tan
        else:
            assert b > r, (i, j, img[pr, pc])  # the floor is blue-grey


def test_goal_marker_not_drawn_and_render_at_restores_state(env64):
    env64.reset_to(M.cell_to_world([2.5, 2.5]), (1.0, -1.0))
    before = env64.render()
    target = env64.model.site("target").id
    env64.set_goal(M.cell_to_world([2.5, 3.5]))
    assert np.allclose(env64.model.site_pos[target, :2], M.cell_to_world([2.5, 3.5]))
    assert np.array_equal(env64.render(), before)
    goal_obs = env64.render_at(M.cell_to_world([2.5, 3.5]))
    assert not np.array_equal(goal_obs, before)
    assert np.allclose(env64.qpos, M.cell_to_world([2.5, 2.5])) and np.allclose(env64.qvel, [1.0, -1.0])
    assert np.array_equal(env64.render(), before)


# ---- trials --------------------------------------------------------------------------------


def write(tmp_path: Path, doc) -> Path:
    p = tmp_path / "trials.json"
    p.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return p


GOOD = {"format": FORMAT, "layouts": {"L0": WALLED},
        "trials": [{"layout": "L0", "band": [5, 8], "start": [1.5, 1.5], "goal": [8.5, 6.5]}]}


def test_hand_written_trials_file_loads(tmp_path):
    t = load_trials(write(tmp_path, GOOD))
    (trial,) = t.trials
    assert trial.band == (5, 8) and trial.start == (1.5, 1.5)
    assert np.allclose(trial.start_xy(), [-3.5, 3.5]) and np.allclose(trial.goal_xy(), [1.5, -3.5])
    assert trial.distance == int(L.bfs_distances(L.to_walls(WALLED), (1, 1))[8, 6])
    no_band = json.loads(json.dumps(GOOD))
    del no_band["trials"][0]["band"]
    assert load_trials(write(tmp_path, no_band)).trials[0].band == (trial.distance, trial.distance)


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(format="hwm-maze-trials/9"), "unknown format"),
    (lambda d: d["trials"][0].update(start=[4.5, 2.5]), "start [4.5, 2.5] is inside a wall"),
    (lambda d: d["trials"][0].update(goal=[10.2, 3.0]), "goal [10.2, 3.0] is outside the 10x10 maze"),
    (lambda d: d["trials"][0].update(goal=[0.5, 0.5]), "goal [0.5, 0.5] is inside a wall"),
    (lambda d: d["trials"][0].update(layout="L9"), "unknown layout 'L9'"),
    (lambda d: d["layouts"].update(L0=["#x#"] * 3), "unknown cell characters ['x']"),
    (lambda d: d["layouts"].update(L0=OPEN[:-1] + ["#OOOOOOOO#"]), "border must be all wall"),
])
def test_bad_trials_file_is_a_one_line_error(tmp_path, change, words):
    doc = json.loads(json.dumps(GOOD))
    change(doc)
    path = write(tmp_path, doc)
    with pytest.raises(TrialsError) as e:
        load_trials(path)
    msg = str(e.value)
    assert "\n" not in msg and words in msg and str(path) in msg


def test_not_json_is_a_one_line_error(tmp_path):
    with pytest.raises(TrialsError, match="not JSON"):
        load_trials(write(tmp_path, '{"format": '))


def test_sampled_trials_respect_bands_and_margins():
    train, test = L.generate_layouts(seed=3, n_train=0, n_test=3)
    rng = np.random.default_rng(0)
    starts = {n: np.argwhere(~L.to_walls(r)) + rng.uniform(0.1, 0.9, size=(1, 2)) for n, r in test.items()}
    trials = sample_trials(np.random.default_rng(1), test, starts, trials_per_band=6)
    assert len(trials.trials) == 18
    assert [t.layout for t in trials.by_band((9, 12))] == sorted(test) * 2  # cyclic
    for t in trials.trials:
        walls = L.to_walls(test[t.layout])
        s_cell = tuple(int(v) for v in np.floor(t.start))
        g_cell = tuple(int(v) for v in np.floor(t.goal))
        dist = L.bfs_distances(walls, s_cell)
        assert any(np.allclose(t.start, s) for s in starts[t.layout])
        assert dist[g_cell] == t.distance
        if ((dist >= t.band[0]) & (dist <= t.band[1])).any():
            assert t.band[0] <= t.distance <= t.band[1]
        else:
            assert t.distance == dist.max()  # fallback: the farthest cell
        frac = np.asarray(t.goal) - np.floor(t.goal)
        assert ((frac >= 0.25) & (frac <= 0.75)).all()
    again = parse_trials(json.loads(json.dumps(trials.to_json())))
    assert again.trials == trials.trials
