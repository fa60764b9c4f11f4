"""Push-T stages without the engine: data shards, trials, the simulator's planning ceiling."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from stages.api import InputArtifact, JobContext


def make_ctx(tmp_path: Path, stage: str, seed: int, inputs: dict) -> JobContext:
    out, scratch = tmp_path / f"{stage}-{seed}-out", tmp_path / f"{stage}-{seed}-scratch"
    out.mkdir(parents=True)
    scratch.mkdir(parents=True)
    return JobContext(key=f"{seed:064d}", stage=stage, seed=seed, out=out, scratch=scratch, inputs=inputs,
                      log=logging.getLogger("test"))


def datagen(tmp_path, seed, **kw):
    import stages.pusht.datagen as stage

    p = stage.Params(**{"n_shards": 2, "n_episodes": 4, "steps": 40, "resolution": 16, **kw})
    ctx = make_ctx(tmp_path, "pusht_datagen", seed, {})
    summary = stage.run(p, ctx)
    return InputArtifact("pusht_valgen", f"{seed:064d}", ctx.out, {"shard": p.shard}, summary)


def test_training_shards_load_in_order_and_shards_of_another_resolution_are_refused(tmp_path):
    from hwm.pusht.training import load_episodes

    a, b = datagen(tmp_path / "a", 3), datagen(tmp_path / "b", 4, shard=1)
    both = load_episodes([a.path / "episodes.npz", b.path / "episodes.npz"])
    for k in ("obs", "qpos", "qvel", "action"):
        parts = [np.load(x.path / "episodes.npz", allow_pickle=False)[k] for x in (a, b)]
        assert both[k].dtype == parts[0].dtype and np.array_equal(both[k], np.concatenate(parts))
    other = datagen(tmp_path / "c", 5, resolution=24)
    with pytest.raises(ValueError, match="different episode lengths or resolutions"):
        load_episodes([a.path / "episodes.npz", other.path / "episodes.npz"])


def test_a_data_shard_is_seeded_and_its_mcap_holds_the_npz_arrays(tmp_path):
    from hwm.pusht.env import EPISODE_FIELDS, EPISODE_FORMAT
    from storage.mcap_codec import EpisodeSchema, read_episodes

    a, b, c = datagen(tmp_path / "a", 3), datagen(tmp_path / "b", 3), datagen(tmp_path / "c", 4)
    za, zb, zc = (np.load(x.path / "episodes.npz", allow_pickle=False) for x in (a, b, c))
    assert za["obs"].shape == (2, 41, 16, 16, 3) and za["qpos"].shape == (2, 41, 5) and za["action"].shape == (2, 40, 2)
    assert za["qpos"].tobytes() == zb["qpos"].tobytes() and za["qpos"].tobytes() != zc["qpos"].tobytes()
    data, meta = read_episodes(a.path / "episodes.mcap", EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS))
    for k in ("obs", "qpos", "qvel", "action"):
        assert np.array_equal(data[k], za[k]), k
    assert json.loads(meta["params"])["n_episodes"] == 4
    moved = np.linalg.norm(za["qpos"][:, -1, 2:4] - za["qpos"][:, 0, 2:4], axis=1)
    assert a.summary["coverage"]["block_moved_steps"] > 0.1 and moved.max() > 10  # the script pushes the block


def test_trials_pair_states_d_steps_apart_on_held_out_episodes(tmp_path):
    import stages.pusht.trials as stage
    from hwm.pusht.trials import load_trials

    shards = [datagen(tmp_path / f"s{k}", 5, shard=k) for k in (0, 1)]
    ctx = make_ctx(tmp_path, "pusht_trials", 1, {"pusht_valgen": shards})
    stage.run(stage.Params(per_distance=3, distances=[10, 25], via_every=10), ctx)
    trials = load_trials(ctx.out / "trials.json")
    qpos = np.concatenate([np.load(s.path / "episodes.npz")["qpos"] for s in shards]).astype(np.float64)
    assert sorted(t.d for t in trials) == [10, 10, 10, 25, 25, 25]
    for t in trials:  # the goal is the state of the same episode d steps after the start
        e, s = np.argwhere(np.abs(qpos - np.array(t.start_qpos)).max(-1) < 1e-6)[0]
        assert np.allclose(qpos[e, s + t.d], t.goal_qpos, atol=1e-6)
        # and the demonstration's subgoals are its states every 10 steps in between (none for d = 10)
        assert t.via_every == 10 and np.allclose(np.reshape(t.via_qpos, (-1, 5)), qpos[e, s + 10: s + t.d: 10], atol=1e-6)


def test_validation_and_test_trials_come_from_disjoint_episodes(tmp_path):
    import stages.pusht.trials as stage
    from hwm.pusht.trials import load_trials, read_split

    shards = [datagen(tmp_path / f"s{k}", 5 + k, shard=k, n_episodes=6) for k in (0, 1)]
    qpos = np.concatenate([np.load(s.path / "episodes.npz")["qpos"] for s in shards]).astype(np.float64)
    used = {}
    for split in ("validation", "test"):
        ctx = make_ctx(tmp_path, f"trials-{split}", 1, {"pusht_valgen": shards})
        stage.run(stage.Params(per_distance=6, distances=[10], split=split), ctx)
        assert read_split(ctx.out / "trials.json") == split
        used[split] = {int(np.argwhere(np.abs(qpos - np.array(t.start_qpos)).max(-1) < 1e-6)[0][0])
                       for t in load_trials(ctx.out / "trials.json")}
    assert used["validation"] and used["test"] and not used["validation"] & used["test"]


def test_cem_with_the_simulator_reaches_a_near_goal_that_chance_misses(tmp_path):
    """The ceiling row's planner: CEM on the true physics with the state cost, closed loop."""
    import stages.pusht.sweep as stage
    from hwm.pusht.results import PushTSweepResults
    from hwm.pusht.trials import PushTTrial, save_trials

    start = (150.0, 315.0, 256.0, 300.0, 0.0)  # agent level with the T's bar, left of it
    goal = (190.0, 315.0, 276.0, 300.0, 0.0)  # block pushed 20 units right, agent behind it
    via = ((170.0, 315.0, 266.0, 300.0, 0.0),)  # a demonstration's state halfway
    save_trials(tmp_path / "trials.json", [PushTTrial(10, start, (0.0, 0.0), goal, id=0, via_every=5, via_qpos=via)],
                meta={"split": "test"})
    trials = InputArtifact("pusht_trials", "7" * 64, tmp_path, {})
    out = {}
    for method in ("oracle", "random", "oracle_subgoals"):
        ctx = make_ctx(tmp_path, f"sweep-{method}", 2, {"pusht_trials": [trials]})
        out[method] = stage.run(stage.Params(method=method, d=10, samples=48, iterations=3, horizon=3, elites=8,
                                             budget_mult=3.0), ctx)
        res = PushTSweepResults.from_json((ctx.out / "results.json").read_text())
        assert res.trials[0].success == (out[method]["successes"] == 1) and res.split == "test"
    assert out["oracle"]["successes"] == 1 and out["random"]["successes"] == 0
    assert out["oracle_subgoals"]["successes"] == 1  # through the halfway state, then to the goal


def _results_dir(tmp_path, name, method, split, budget, wins, n=4, lenient=0, cost="predictability", replicate=None):
    """A results.json of `n` trials, the first `wins` solved (strict), the next `lenient` only mid-chunk."""
    from hwm.pusht.results import PushTSweepResults, PushTTrialRecord

    q = (150.0, 315.0, 256.0, 300.0, 0.0)
    trials = [PushTTrialRecord(j, 50, q, q, q, j < wins, j < wins + lenient, 5 if j < wins else None, 10, 3.0,
                               0.5 + budget["samples"] / 100, j, [(256.0, 300.0), (258.0, 301.0)]) for j in range(n)]
    params = {"keypoint_cost": cost, **({} if replicate is None else {"replicate": replicate})}
    res = PushTSweepResults(method, "cem", 50, budget, params, {"cpu": "Fake CPU", "threads": 1, "device": "cpu"},
                            "t" * 64, split, name * 64, 100, 1.0, trials)
    d = tmp_path / name
    d.mkdir()
    (d / "results.json").write_text(res.to_json())
    return InputArtifact("pusht_plan", name * 64, d, {})


def test_the_report_scores_on_test_trials_the_configuration_chosen_on_validation(tmp_path):
    """Two flat budgets: the small one wins on validation, the large one on test; the table shows the
    small one's test figure (a choice is never made on the trials it is scored on)."""
    import stages.pusht.report as stage

    small, large = {"samples": 32, "iterations": 3, "horizon": 5}, {"samples": 64, "iterations": 3, "horizon": 5}
    plan = [_results_dir(tmp_path, "a", "flat", "validation", small, 3), _results_dir(tmp_path, "b", "flat", "validation", large, 1),
            _results_dir(tmp_path, "c", "flat", "test", small, 1, lenient=2), _results_dir(tmp_path, "d", "flat", "test", large, 4),
            _results_dir(tmp_path, "e", "flat", "test", small, 2, cost="agent_only")]
    sweep = [_results_dir(tmp_path, "f", "random", "test", small, 0), _results_dir(tmp_path, "1", "oracle", "test", small, 3)]
    ctx = make_ctx(tmp_path, "pusht_report", 1, {"pusht_plan": plan, "pusht_sweep": sweep})
    assert stage.run(stage.Params(profile="test"), ctx) == {"points": 7}
    md = (ctx.out / "report.md").read_text()
    strict, lenient = md.split("## Lenient")[0], md.split("## Lenient")[1].split("## Paired")[0]
    assert "| flat (learned) | 25% [0.6, 80.6] (0.82 s, n=4) |" in strict  # validation's pick, not test's 100%
    assert "| flat (learned) | 75% [19.4, 99.4] (0.82 s, n=4) |" in lenient  # its two mid-chunk passes count there only
    assert "d = 50 (100 env steps)" in strict and "chance (CEM, goal-blind cost) | 0% [0.0, 60.2]" in strict
    assert "| simulator + state cost (ceiling) | 75%" in strict and "hierarchical (DINO-WM features, GPU) | 78%" in strict
    # the paired comparison of flat with the agent-only baseline on the 4 shared test trials: 1 vs 2 solved
    assert "| flat (learned) | baseline: flat (learned), the agent's goal position only | 50 | 4 | 25% | 50% | 0 | 1 | 1 |" in md
    assert md.count("| flat (learned) | 50 | test |") == 2  # every configuration's test point is listed
    assert (ctx.out / "pusht_pareto_d50.png").stat().st_size > 1000 and (ctx.out / "pusht_plans_flat_d50.png").exists()


def test_a_row_with_several_configurations_and_no_validation_is_not_chosen(tmp_path):
    import stages.pusht.report as stage

    plan = [_results_dir(tmp_path, "a", "hierarchical", "test", {"samples": 32, "iterations": 3, "horizon": 5}, 1),
            _results_dir(tmp_path, "b", "hierarchical", "test", {"samples": 64, "iterations": 3, "horizon": 5}, 4)]
    ctx = make_ctx(tmp_path, "pusht_report", 1, {"pusht_plan": plan})
    stage.run(stage.Params(profile="test"), ctx)
    md = (ctx.out / "report.md").read_text()
    assert "| hierarchical (learned) | not chosen: " in md and "100%" not in md.split("## Lenient")[0]


def test_the_report_shows_each_training_seed_and_keeps_the_first_in_its_main_table(tmp_path):
    """The `seeds` profile: flat and hierarchical planned on the models of seeds 0 and 1; the main table is
    seed 0's, the per-seed table pairs each seed's hierarchical row with its flat row."""
    import stages.pusht.report as stage

    b = {"samples": 32, "iterations": 3, "horizon": 5}
    plan = [_results_dir(tmp_path, "a", "flat", "test", b, 1, replicate=0), _results_dir(tmp_path, "b", "hierarchical", "test", b, 3, replicate=0),
            _results_dir(tmp_path, "c", "flat", "test", b, 2, replicate=1), _results_dir(tmp_path, "d", "hierarchical", "test", b, 1, replicate=1)]
    ctx = make_ctx(tmp_path, "pusht_report", 1, {"pusht_plan": plan})
    stage.run(stage.Params(profile="seeds"), ctx)
    md = (ctx.out / "report.md").read_text()
    strict = md.split("## Lenient")[0]
    assert "| flat (learned) | 25% [0.6, 80.6]" in strict and "| hierarchical (learned) | 75% [19.4, 99.4]" in strict  # seed 0's
    seeds = md.split("## Per training seed")[1].split("## ")[0]
    assert "| 0 | 50 | 25% [0.6, 80.6] | 75% [19.4, 99.4] | 2 / 0 of 4 (p = 0.5) — hierarchical ahead |" in seeds
    assert "| 1 | 50 | 50% [6.8, 93.2] | 25% [0.6, 80.6] | 0 / 1 of 4 (p = 1) |" in seeds


def test_the_report_sets_each_seeds_high_level_beside_its_low_level_by_horizon(tmp_path):
    import stages.pusht.report as stage

    b = {"samples": 32, "iterations": 3, "horizon": 5}
    plan = [_results_dir(tmp_path, "a", "flat", "test", b, 1)]
    errs = lambda x: {"block_units": [x, 2 * x], "angle_deg": [x / 2, x], "agent_units": [x / 4, x / 2]}  # noqa: E731
    train = []
    for seed, high in ((0, 12.0), (1, 6.0)):
        d = tmp_path / f"hwm{seed}"
        d.mkdir()
        (d / "diagnostics.json").write_text(json.dumps({"vs_low_level": {
            "env_steps": [10, 20], "high": errs(high), "low": errs(8.0), "copy": errs(20.0)}}))
        train.append(InputArtifact("pusht_train_hwm", str(seed) * 64, d, {"replicate": seed}))
    ctx = make_ctx(tmp_path, "pusht_report", 1, {"pusht_plan": plan, "pusht_train_hwm": train})
    stage.run(stage.Params(profile="seeds"), ctx)
    table = (ctx.out / "report.md").read_text().split("## Prediction error by horizon")[1].split("## ")[0]
    assert "| 0 | 20 (2 s) | 24.0 / 12.0° / 6.0 | 16.0 / 8.0° / 4.0 | 40.0 / 20.0° / 10.0 |" in table
    assert "| 1 | 10 (1 s) | 6.0 / 3.0° / 1.5 | 8.0 / 4.0° / 2.0 |" in table
