"""Franka stages without the engine: the trials file, the simulator's rows on a non-greedy and a
greedy task, and the report that reads them."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from stages.api import InputArtifact  # noqa: E402
from tests.test_pusht_stages import make_ctx  # noqa: E402

BUDGET = {"samples": 32, "iterations": 3, "horizon": 2}


def trials_artifact(tmp_path, tasks: list[str], split: str = "test", seed: int = 3) -> InputArtifact:
    import stages.franka.trials as stage

    ctx = make_ctx(tmp_path, f"trials-{split}-{seed}", seed, {})
    stage.run(stage.Params(per_config=1, tasks=tasks, split=split), ctx)
    return InputArtifact("franka_trials", f"{seed:064d}", ctx.out, {})


def sweep(tmp_path, trials: InputArtifact, method: str, family: str, **kw) -> dict:
    import stages.franka.sweep as stage

    ctx = make_ctx(tmp_path, f"sweep-{method}-{family}-{kw.get('max_steps', 0)}", 5, {"franka_trials": [trials]})
    stage.run(stage.Params(method=method, family=family, **{**BUDGET, **kw}), ctx)
    return json.loads((ctx.out / "results.json").read_text())


def test_a_play_shard_is_seeded_and_its_mcap_holds_the_npz_arrays(tmp_path):
    import stages.franka.datagen as stage
    from storage.mcap_codec import EpisodeSchema, read_episodes

    def shard(seed):
        ctx = make_ctx(tmp_path, f"datagen-{seed}-{len(list(tmp_path.iterdir()))}", seed, {})
        summary = stage.run(stage.Params(n_shards=2, n_episodes=4, steps=12, resolution=32), ctx)
        return ctx.out, summary

    (a, summary), (b, _), (c, _) = shard(3), shard(3), shard(4)
    za, zb, zc = (np.load(x / "episodes.npz", allow_pickle=False) for x in (a, b, c))
    assert za["obs"].shape == (2, 13, 32, 32, 3) and za["qpos"].shape == (2, 13, 18) and za["action"].shape == (2, 12, 4)
    assert za["qpos"].tobytes() == zb["qpos"].tobytes() and za["qpos"].tobytes() != zc["qpos"].tobytes()
    data, meta = read_episodes(a / "episodes.mcap", EpisodeSchema(stage.EPISODE_FORMAT, **stage.EPISODE_FIELDS))
    for k in ("obs", "qpos", "qvel", "action", "command"):
        assert np.array_equal(data[k], za[k]), k
    assert summary["episodes"] == 2 and 0 < summary["coverage"]["cube_xy_cells"] <= 1


def test_a_trials_file_round_trips_and_a_foreign_or_broken_one_is_refused_in_one_line(tmp_path):
    from hwm.franka.tasks import FrankaTrialsError, load_trials

    art = trials_artifact(tmp_path, ["drawer_0", "drawer_3"], split="validation")
    trials, meta = load_trials(art.file("trials.json"))
    assert [t.task for t in trials] == ["drawer_0", "drawer_3"] and meta["split"] == "validation"
    assert all(t.seed % 2 == 0 and t.expert_success for t in trials)  # validation seeds are even
    assert len(trials[0].via_qpos) == 0 and len(trials[1].via_qpos) == 3  # from home: above the handle, at it, gripped
    doc = json.loads(art.file("trials.json").read_text())
    for broken, words in (({**doc, "format": "hwm-pusht-trials/1"}, "format"),
                          ({**doc, "trials": [{**doc["trials"][0], "task": "open_the_fridge"}]}, "open_the_fridge"),
                          ({**doc, "trials": [{**doc["trials"][0], "start_qpos": [0.0] * 5}]}, "start_qpos")):
        path = tmp_path / "broken.json"
        path.write_text(json.dumps(broken))
        with pytest.raises(FrankaTrialsError) as e:
            load_trials(path)
        assert words in str(e.value) and "\n" not in str(e.value)


def test_the_flat_simulator_leaves_the_cube_on_pick_and_place_and_manual_subgoals_place_it(tmp_path):
    """The task is non-greedy by measurement: CEM on the true physics toward the goal state moves
    the gripper and never picks the cube up; the same planner through the expert's subgoals places it."""
    import stages.franka.report as report

    art = trials_artifact(tmp_path, ["pick_place_1"])
    start = np.array(json.loads(art.file("trials.json").read_text())["trials"][0]["start_qpos"])
    flat = sweep(tmp_path, art, "oracle", "pick_place", max_steps=20)
    cube = np.array(flat["trials"][0]["final_cube_xyz"])
    assert not flat["trials"][0]["success"] and np.linalg.norm(cube[:2] - start[9:11]) < 0.02 and cube[2] < 0.03
    ceiling = sweep(tmp_path, art, "oracle_subgoals", "pick_place", max_steps=60)
    assert ceiling["trials"][0]["success"] and ceiling["trials"][0]["steps"] <= 60

    ctx = make_ctx(tmp_path, "franka_report", 1, {"franka_sweep": [
        InputArtifact("franka_sweep", f"{i:064d}", d, {}) for i, d in enumerate([_dump(tmp_path, flat, "f"), _dump(tmp_path, ceiling, "c")])]})
    report.run(report.Params(profile="test"), ctx)
    md = (ctx.out / "report.md").read_text()
    assert "| simulator, flat | 0/1" in md and "| simulator + manual subgoals (ceiling) | 1/1" in md
    assert "simulator + manual subgoals (ceiling) vs simulator, flat, paired on 1 trials: 1 solved by the first only, 0 by the second only" in md


def test_the_flat_simulator_opens_the_drawer_from_the_handle_where_chance_does_not(tmp_path):
    art = trials_artifact(tmp_path, ["drawer_0"])
    assert sweep(tmp_path, art, "oracle", "drawer", max_steps=24)["trials"][0]["success"]
    assert not sweep(tmp_path, art, "random", "drawer", max_steps=24)["trials"][0]["success"]


def _dump(tmp_path, doc: dict, name: str):
    d = tmp_path / f"results-{name}"
    d.mkdir()
    (d / "results.json").write_text(json.dumps(doc))
    return d


def _doc(method, split, budget, outcomes, config="pick_place", final_distance=0.2, **params):
    trials = [{"task": f"{config}_{i}", "config": config, "trial_seed": 2 * i + (split == "test"), "success": ok,
               "final_cube_xyz": [0.5, 0.01 * i, 0.0225], "final_distance": final_distance,
               "success_any_step": ok, "planning_time_s": 1.0 + budget["samples"] / 10} for i, ok in enumerate(outcomes)]
    return {"format": "hwm-franka-results/1", "method": method, "split": split, "budget": budget,
            "params": {"family": "pick_place" if config == "pick_place" else "drawer", **params}, "trials": trials}


def test_the_report_scores_on_test_trials_the_budget_chosen_on_validation(tmp_path):
    from hwm.analysis.selection import SelectionError
    from hwm.franka.report import build_franka_report

    small, big = {"samples": 8}, {"samples": 32}
    docs = [_doc("oracle_subgoals", "validation", small, [True, False, False]),
            _doc("oracle_subgoals", "validation", big, [True, True, False]),
            _doc("oracle_subgoals", "test", small, [True, True, True, True]),  # better on test, not chosen
            _doc("oracle_subgoals", "test", big, [True, False, False, False]),
            _doc("random", "test", small, [False] * 4), _doc("random", "test", small, [False, False], "drawer_from_home")]
    encoder = {"probe": {"cube_m": 0.045, "cube_mean_m": 0.169, "drawer_m": 0.013, "drawer_mean_m": 0.1},
               "encoder_restarts": {"chosen": 1, "scores_cube_m": [0.135, 0.042]}}
    summary = build_franka_report(tmp_path, docs, "test", {"commit": "x"}, encoder=encoder)
    assert summary["rows"]["oracle_subgoals"]["pick_place"] == 0.25  # the budget validation chose
    assert summary["rows"]["random"]["drawer_from_home"] == 0.0
    md = (tmp_path / "report.md").read_text()
    assert "| simulator + manual subgoals (ceiling) | 1/4 (25%" in md and (tmp_path / "pareto_pick_place.png").exists()
    assert "4.5 cm off on held-out play (predicting the mean: 16.9 cm)" in md and "13.5 cm, 4.2 cm; candidate 1 went on" in md
    with pytest.raises(SelectionError):  # two test configurations and no validation point for one of them
        build_franka_report(tmp_path, docs[2:], "test", {})


def test_a_subgoal_rows_time_per_subgoal_is_a_configuration_chosen_on_validation(tmp_path):
    from hwm.franka.report import build_franka_report

    b = {"samples": 128}
    docs = [_doc("subgoals", "validation", b, [True, True, False], subgoal_steps=10),
            _doc("subgoals", "validation", b, [False, False, False], subgoal_steps=25),
            _doc("subgoals", "test", b, [True, False, False, False], subgoal_steps=10),
            _doc("subgoals", "test", b, [True, True, True, False], subgoal_steps=25),  # better on test, not chosen
            _doc("flat", "validation", b, [False] * 3), _doc("flat", "test", b, [False] * 4)]
    from hwm.franka.env import default_qpos
    from hwm.franka.tasks import FrankaTrial

    q = tuple(default_qpos())
    trials = [FrankaTrial(task=f"pick_place_{i}", split="test", seed=2 * i + 1, start_qpos=q, start_qvel=(0.0,) * 16,
                          goal_qpos=q, goal_qvel=(0.0,) * 16, expert_steps=30, expert_success=True, via_qpos=(q,))
              for i in range(4)]
    summary = build_franka_report(tmp_path, docs, "test", {"commit": "x"}, trials)
    assert summary["rows"]["subgoals"]["pick_place"] == 0.25
    md = (tmp_path / "report.md").read_text()
    assert "learned low level + manual subgoals vs learned low level, flat, paired on 4 trials: 1 solved" in md
    assert "(outcomes_pick_place.png)" in md and (tmp_path / "outcomes_pick_place.png").stat().st_size > 10_000


def test_action_alignment_scores_a_plan_that_heads_for_the_grasp_point_above_one_that_heads_for_the_goal(tmp_path):
    from hwm.franka.alignment import alignment, summarise
    from hwm.franka.report import build_franka_report

    grasp = np.array([0.0, 0.2, -0.2])  # the expert's delta pose to the cube: sideways and down
    toward_cube, toward_goal = alignment(np.array([0.0, 0.05, -0.05]), grasp), alignment(np.array([0.1, -0.05, 0.0]), grasp)
    assert toward_cube[0] == pytest.approx(1.0) and toward_goal[0] < 0
    assert toward_cube[1] == pytest.approx(0.3) and toward_goal[1] > toward_cube[1]
    s = summarise({"hierarchical": [{"cos": 1.0, "l1": 0.3}, {"cos": 0.5, "l1": 0.5}]})["hierarchical"]
    assert (s["n"], s["cos"], s["l1"]) == (2, 0.75, 0.4) and s["cos_se"] == pytest.approx(0.25)
    docs = [_doc("flat", "test", {"samples": 8}, [False, False])]
    build_franka_report(tmp_path, docs, "test", {}, aligned={"hierarchical": s})
    assert "| hierarchical, learned macro-actions (HWM) | 0.75 ± 0.25 | 0.400 ± 0.100 | 2 | 0.88 ± 0.03" in (tmp_path / "report.md").read_text()


def test_the_report_counts_cubes_left_inside_the_radius_but_not_placed(tmp_path):
    from hwm.franka.env import EnvParams
    from hwm.franka.report import PLACE_RADIUS_M, build_franka_report

    assert PLACE_RADIUS_M == EnvParams().place_radius
    b = {"samples": 8}
    docs = [_doc("subgoals", "test", b, [False, False], final_distance=0.016), _doc("flat", "test", b, [False, False]),
            _doc("random", "test", b, [False, False])]
    build_franka_report(tmp_path, docs, "test", {})
    md = (tmp_path / "report.md").read_text()
    assert "2 pick-and-place trials ended with the cube within 3 cm of the goal but not placed (1.6, 1.6 cm" in md
    assert md.count("within 3 cm of the goal but not placed") == 1  # the flat row's cubes ended 20 cm off
