"""The maze's data stages on small real data: shards, datagen determinism and its MCAP, probe / stats / trials stages, a hand-written trials file, frames rendered two ways refused."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hwm.maze import env as M
from hwm.maze.trials import load_trials
from stages.api import InputArtifact, JobContext

from tests.test_maze import GOOD, write


def make_ctx(tmp_path: Path, stage: str, seed: int, inputs: dict) -> JobContext:
    out, scratch = tmp_path / f"{stage}-{seed}-out", tmp_path / f"{stage}-{seed}-scratch"
    out.mkdir(parents=True)
    scratch.mkdir(parents=True)
    return JobContext(key="0" * 64, stage=stage, seed=seed, out=out, scratch=scratch, inputs=inputs)


@pytest.fixture(scope="module")
def layouts_artifact(tmp_path_factory):
    import stages.maze.layouts as stage

    ctx = make_ctx(tmp_path_factory.mktemp("layouts"), "layouts", 5, {})
    summary = stage.run(stage.Params(n_train=2, n_test=2), ctx)
    assert summary["n_train"] == 2 and summary["max_diameter"] < 20
    return InputArtifact(stage="layouts", key="1" * 64, path=ctx.out, params={})


def run_datagen(tmp_path, layouts_artifact, seed, **kw):
    import stages.maze.datagen as stage

    p = stage.Params(**{"n_shards": 2, "episodes_per_layout": 2, "steps": 6, "resolution": 24, **kw})
    ctx = make_ctx(tmp_path, "datagen", seed, {"layouts": [layouts_artifact]})
    seen = []
    ctx.progress = lambda f, m="": seen.append(f)
    summary = stage.run(p, ctx)
    assert seen and seen[-1] == 1.0
    return ctx.out, summary


def test_shard_ranges_cover_all_episodes_once():
    from stages.episodes import shard_range

    parts = [list(shard_range(103, s, 7)) for s in range(7)]
    assert sum(parts, []) == list(range(103))


def test_datagen_shard_is_deterministic_and_mcap_matches_npz(tmp_path, layouts_artifact):
    from storage.mcap_codec import read_episodes

    out_a, summary = run_datagen(tmp_path / "a", layouts_artifact, seed=11, shard=1)
    out_b, _ = run_datagen(tmp_path / "b", layouts_artifact, seed=11, shard=1)
    out_c, _ = run_datagen(tmp_path / "c", layouts_artifact, seed=12, shard=1)
    a, b, c = (np.load(o / "episodes.npz", allow_pickle=False) for o in (out_a, out_b, out_c))
    assert summary["episodes"] == 2 and a["obs"].shape == (2, 7, 24, 24, 3) and a["action"].shape == (2, 6, 2)
    assert list(a["layout"]) == [1, 1] and list(a["layout_names"]) == ["T00", "T01"]  # shard 1 of 2
    for k in ("obs", "qpos", "qvel", "action", "layout"):
        assert a[k].tobytes() == b[k].tobytes(), k
    assert (out_a / "episodes.mcap").read_bytes() == (out_b / "episodes.mcap").read_bytes()
    assert a["qpos"].tobytes() != c["qpos"].tobytes()
    assert np.abs(a["action"]).max() <= 1.0 and np.linalg.norm(a["action"], axis=-1).max() <= 1.0
    from hwm.maze.env import EPISODE_FIELDS, EPISODE_FORMAT
    from storage.mcap_codec import EpisodeSchema

    data, meta = read_episodes(out_a / "episodes.mcap", EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS))
    for k in ("obs", "qpos", "qvel", "action", "layout"):
        assert np.array_equal(data[k], a[k]), k
    assert json.loads(meta["params"])["shard"] == 1


def test_probe_stats_and_trials_stages(tmp_path, layouts_artifact):
    import stages.maze.stats as stats_stage
    import stages.maze.trials as trials_stage

    out, summary = run_datagen(tmp_path / "p", layouts_artifact, seed=3, split="probe", shard=0, n_shards=1)
    probe = InputArtifact(stage="probegen", key="2" * 64, path=out, params={"shard": 0}, summary=summary)
    z = np.load(out / "episodes.npz", allow_pickle=False)
    assert list(z["layout_names"]) == ["E00", "E01"]

    ctx = make_ctx(tmp_path, "stats", 1, {"datagen": [probe]})
    stats_stage.run(stats_stage.Params(), ctx)
    stats = json.loads((ctx.out / "stats.json").read_text())
    pixels = z["obs"].reshape(-1, 3).astype(np.float64)
    assert np.allclose(stats["obs_mean"], pixels.mean(0)) and np.allclose(stats["obs_std"], pixels.std(0))
    assert np.allclose(stats["vel_std"], z["qvel"].reshape(-1, 2).std(0), rtol=1e-5)
    assert np.allclose(stats["action_mean"], z["action"].reshape(-1, 2).mean(0), rtol=1e-5)
    assert stats["render"] == {"resolution": 24, "agent_radius": 0.2, "render_samples": 4}

    ctx = make_ctx(tmp_path, "trials", 1, {"layouts": [layouts_artifact], "probegen": [probe]})
    summary = trials_stage.run(trials_stage.Params(trials_per_band=4, bands=[[1, 3], [4, 6]]), ctx)
    trials = load_trials(ctx.out / "trials.json")
    assert summary["trials"] == 8 and sorted(trials.layouts) == ["E00", "E01"]
    recorded = M.world_to_cell(z["qpos"].reshape(-1, 2).astype(np.float64))
    for t in trials.trials:
        assert np.abs(recorded - np.asarray(t.start)).sum(-1).min() < 1e-9


def test_trials_stage_takes_a_hand_written_file(tmp_path):
    """`--set trials.file=F`: the file's trials, validated, become the artifact (no sampling)."""
    import stages.maze.trials as trials_stage

    doc = json.loads(json.dumps(GOOD))
    doc["trials"].append({"layout": "L0", "band": [1, 4], "start": [1.5, 1.5], "goal": [2.5, 3.5]})
    path = write(tmp_path, doc)
    assert trials_stage.validate({"file": str(path)}, []) is None
    ctx = make_ctx(tmp_path, "trials", 1, {})  # no layouts or probe input needed
    summary = trials_stage.run(trials_stage.Params(file=str(path)), ctx)
    stored = load_trials(ctx.out / "trials.json")
    assert [t.to_json() for t in stored.trials] == [t.to_json() for t in load_trials(path).trials]
    assert summary["bands"] == [[1, 4], [5, 8]] and summary["source"] == "file"
    doc["trials"][0]["start"] = [4.5, 2.5]  # inside the wall cell (4, 2)
    problem = trials_stage.validate({"file": str(write(tmp_path, doc))}, [])
    assert "inside a wall" in problem and "\n" not in problem


def test_frames_rendered_two_ways_are_refused_where_they_meet(tmp_path, layouts_artifact):
    """The render spec has one owner (datagen): shards that disagree, probe data rendered unlike the
    training data, and data from before the spec was recorded are one-line errors, not silent
    fallbacks (before: evaluation rendered with MSAA whatever the data used, and a missing
    agent radius fell back to 0.4)."""
    import stages.maze.stats as stats_stage
    import stages.maze.train_pldm as train_stage

    arts = []
    for shard, samples in ((0, 4), (1, 0)):
        out, summary = run_datagen(tmp_path / f"s{shard}", layouts_artifact, seed=3, shard=shard, render_samples=samples)
        arts.append(InputArtifact(stage="datagen", key=f"{shard + 3}" * 64, path=out, params={"shard": shard},
                                  summary=summary))
    with pytest.raises(ValueError, match="disagree on the render spec"):
        stats_stage.run(stats_stage.Params(), make_ctx(tmp_path, "stats", 1, {"datagen": arts}))
    with pytest.raises(ValueError, match="records no render spec"):
        stats_stage.run(stats_stage.Params(), make_ctx(tmp_path, "stats", 2, {"datagen": [
            InputArtifact(stage="datagen", key="5" * 64, path=arts[0].path, params={"shard": 0})]}))
    ctx = make_ctx(tmp_path, "stats", 3, {"datagen": arts[:1]})
    stats_stage.run(stats_stage.Params(), ctx)
    stats = InputArtifact(stage="stats", key="6" * 64, path=ctx.out, params={})
    ctx = make_ctx(tmp_path, "train_pldm", 4, {"datagen": arts[:1], "stats": [stats], "probegen": arts[1:]})
    with pytest.raises(ValueError, match="the probe data was rendered with .*render_samples=0"):
        train_stage.run(train_stage.Params(arch="keypoint", steps=1), ctx)

