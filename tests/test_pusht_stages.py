"""Push-T stages without the engine: data shards, trials, the simulator's planning ceiling."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from stages.api import InputArtifact, JobContext


def make_ctx(tmp_path: Path, stage: str, seed: int, inputs: dict) -> JobContext:
    out, scratch = tmp_path / f"{stage}-{seed}-out", tmp_path / f"{stage}-{seed}-scratch"
    out.mkdir(parents=True)
    scratch.mkdir(parents=True)
    return JobContext(key=f"{seed:064d}", stage=stage, seed=seed, out=out, scratch=scratch, inputs=inputs,
                      log=logging.getLogger("test"))


def datagen(tmp_path, seed, **kw):
    import stages.pusht_datagen as stage

    p = stage.Params(**{"n_shards": 2, "n_episodes": 4, "steps": 40, "resolution": 16, **kw})
    ctx = make_ctx(tmp_path, "pusht_datagen", seed, {})
    summary = stage.run(p, ctx)
    return InputArtifact("pusht_valgen", f"{seed:064d}", ctx.out, {"shard": p.shard}, summary)


def test_a_data_shard_is_seeded_and_its_mcap_holds_the_npz_arrays(tmp_path):
    from hwm.envs.pusht import EPISODE_FIELDS, EPISODE_FORMAT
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
    import stages.pusht_trials as stage
    from hwm.envs.pusht_trials import load_trials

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


def test_cem_with_the_simulator_reaches_a_near_goal_that_chance_misses(tmp_path):
    """The ceiling row's planner: CEM on the true physics with the state cost, closed loop."""
    import stages.pusht_sweep as stage
    from hwm.analysis.pusht_results import PushTSweepResults
    from hwm.envs.pusht_trials import PushTTrial, save_trials

    start = (150.0, 315.0, 256.0, 300.0, 0.0)  # agent level with the T's bar, left of it
    goal = (190.0, 315.0, 276.0, 300.0, 0.0)  # block pushed 20 units right, agent behind it
    via = ((170.0, 315.0, 266.0, 300.0, 0.0),)  # a demonstration's state halfway
    save_trials(tmp_path / "trials.json", [PushTTrial(10, start, (0.0, 0.0), goal, id=0, via_every=5, via_qpos=via)])
    trials = InputArtifact("pusht_trials", "7" * 64, tmp_path, {})
    out = {}
    for method in ("oracle", "random", "oracle_subgoals"):
        ctx = make_ctx(tmp_path, f"sweep-{method}", 2, {"pusht_trials": [trials]})
        out[method] = stage.run(stage.Params(method=method, d=10, samples=48, iterations=3, horizon=3, elites=8,
                                             budget_mult=3.0), ctx)
        res = PushTSweepResults.from_json((ctx.out / "results.json").read_text())
        assert res.trials[0].success == (out[method]["successes"] == 1)
    assert out["oracle"]["successes"] == 1 and out["random"]["successes"] == 0
    assert out["oracle_subgoals"]["successes"] == 1  # through the halfway state, then to the goal


def test_the_report_tables_every_point_beside_chance_and_the_paper(tmp_path):
    import stages.pusht_report as stage
    from hwm.analysis.pusht_results import PushTSweepResults, PushTTrialRecord

    arts = []
    for i, (method, wins) in enumerate((("oracle", 3), ("random", 0), ("oracle", 2))):
        q = (150.0, 315.0, 256.0, 300.0, 0.0)
        trials = [PushTTrialRecord(j, 50, q, q, q, j < wins, 5 if j < wins else None, 10, 3.0, 0.5 + i, j,
                                   [(256.0, 300.0), (258.0, 301.0)]) for j in range(4)]
        res = PushTSweepResults(method, "cem", 50, {"samples": 32 * (i + 1), "iterations": 3, "horizon": 5}, {},
                                {"cpu": "Fake CPU", "threads": 1, "device": "cpu"}, "t" * 64, f"{i}" * 64, 100, 1.0, trials)
        d = tmp_path / f"r{i}"
        d.mkdir()
        (d / "results.json").write_text(res.to_json())
        arts.append(InputArtifact("pusht_sweep", f"{i}" * 64, d, {}))
    ctx = make_ctx(tmp_path, "pusht_report", 1, {"pusht_sweep": arts})
    assert stage.run(stage.Params(profile="test"), ctx) == {"points": 3}
    md = (ctx.out / "report.md").read_text()
    assert "simulator + state cost (ceiling) | 75% [19.4, 99.4] (0.5 s, n=4)" in md  # its best budget
    assert "chance (CEM, goal-blind cost) | 0% [0.0, 60.2]" in md and "hierarchical (DINO-WM features, GPU) | 78%" in md
    assert md.count("| simulator + state cost (ceiling) | 50 |") == 2  # every budget in the points table
    assert (ctx.out / "pusht_pareto_d50.png").stat().st_size > 1000 and (ctx.out / "pusht_plans_oracle_d50.png").exists()
