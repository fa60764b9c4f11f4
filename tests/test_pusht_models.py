"""The learned Push-T models and their planners, without the engine, on a few tiny episodes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stages.api import InputArtifact
from tests.test_pusht_stages import datagen, make_ctx


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two tiny shards (train, held out), the low level and the high level trained briefly."""
    import stages.pusht.train_hwm as high_stage
    import stages.pusht.train_wm as low_stage

    tmp = tmp_path_factory.mktemp("pusht_models")
    train = [datagen(tmp / f"t{k}", 11, shard=k, n_episodes=8, steps=60, resolution=32) for k in (0, 1)]
    val = [datagen(tmp / "v", 12, n_shards=1, n_episodes=2, steps=60, resolution=32)]
    ctx = make_ctx(tmp, "pusht_train_wm", 1, {"pusht_datagen": train, "pusht_valgen": val})
    low_summary = low_stage.run(low_stage.Params(encoder="pose", keypoints=4, ae_steps=300, restarts=2, restart_steps=100, ae_batch=16, pred_steps=300, pred_batch=64,
                                                 horizon=3, hidden=64, depth=2, ckpt_every=50), ctx)
    low = InputArtifact("pusht_train_wm", "1" * 64, ctx.out, {}, low_summary)
    ctx_h = make_ctx(tmp, "pusht_train_hwm", 2, {"pusht_train_wm": [low], "pusht_datagen": train, "pusht_valgen": val})
    high_summary = high_stage.run(high_stage.Params(max_gap=10, steps=400, batch_size=64, hidden=64, depth=2), ctx_h)
    high = InputArtifact("pusht_train_hwm", "2" * 64, ctx_h.out, {}, high_summary)
    return tmp, low, high


def test_the_low_level_learns_to_redraw_frames_and_to_predict_the_agent(trained):
    _, low, _ = trained
    m = np.load(low.path / "metrics.npz")
    recon = m["recon"]
    assert recon[-10:].mean() < 0.5 * recon[:10].mean()  # the autoencoder's loss falls
    eq = m["eq"]  # the pose encoder (this fixture's): its angle head becomes rotation-equivariant
    assert eq[-10:].mean() < 0.2 * eq[:10].mean()
    diag = json.loads((low.path / "diagnostics.json").read_text())
    pred = diag["prediction"]  # held-out windows: the agent moves as the actions say, "nothing moves" misses it
    assert pred["agent_model"][0] < 0.5 * pred["agent_copy"][0]
    # (the block probe of so tiny a model reads nothing: its R² is negative on 2 held-out episodes, so it
    # is tested on keypoints with a known relation to the block below, not here; the pose encoder's
    # geometry is tests/test_pusht_pose.py's)


def test_the_encoder_goes_on_from_the_restart_with_the_lowest_training_loss(trained):
    _, low, _ = trained
    diag = json.loads((low.path / "diagnostics.json").read_text())["encoder_restarts"]
    assert len(diag["scores"]) == 2 and diag["chosen"] == int(np.argmin(diag["scores"]))
    m = np.load(low.path / "metrics.npz")
    assert len(m["recon"]) == 300  # the chosen candidate's 100 trial steps, then the rest of its schedule


def test_best_of_restarts_resumes_the_best_candidate_and_trains_no_other_further():
    from hwm.restarts import best_of_restarts, loss_score

    calls = []

    def train(model, r, stop):
        calls.append((r, stop))
        return {"recon": [model["loss"]] * (stop or 10), "eq": [0.0] * (stop or 10)}

    model, metrics, best, scores = best_of_restarts(lambda r: {"loss": [0.5, 0.1, 0.3][r]}, train, 3, 4,
                                                    loss_score(("recon", "eq")))
    assert best == 1 and model == {"loss": 0.1} and scores == [0.5, 0.1, 0.3]
    assert calls == [(0, 4), (1, 4), (2, 4), (1, None)] and len(metrics["recon"]) == 10


def test_the_pose_probe_reads_the_block_from_keypoints_that_follow_it():
    """pose_probe: keypoints fixed on the T's body give the block's pose to a fraction of a unit and a
    degree; keypoints that follow nothing give errors of the pose's own spread."""
    import torch

    from hwm.pusht.training import pose_probe

    rng = np.random.default_rng(0)
    q = np.c_[rng.uniform(100, 400, (2, 500, 4)), rng.uniform(0, 2 * np.pi, (2, 500, 1))]  # (E, T, 5)
    body = np.array([[-40.0, 10.0], [40.0, 10.0], [0.0, 90.0]])  # three points on the T, block frame
    c, s = np.cos(q[..., 4:5]), np.sin(q[..., 4:5])
    kp = np.concatenate([np.stack([q[..., 2] + c[..., 0] * bx - s[..., 0] * by, q[..., 3] + s[..., 0] * bx + c[..., 0] * by], -1)
                         for bx, by in body], -1) / 256 - 1  # (E, T, 6) in [-1, 1]
    good = pose_probe(torch.tensor(kp[:1]), q[:1], torch.tensor(kp[1:]), q[1:])
    assert good["block_pos_err"] < 1.0 and good["block_angle_err_deg"] < 1.0
    noise = torch.tensor(rng.normal(size=kp.shape))
    bad = pose_probe(noise[:1], q[:1], noise[1:], q[1:])
    assert bad["block_pos_err"] > 50 and bad["block_angle_err_deg"] > 45


def test_the_high_level_predicts_waypoints_better_than_nothing_moves(trained):
    _, _, high = trained
    diag = json.loads((high.path / "diagnostics.json").read_text())
    assert diag["prediction"]["agent_model"][0] < 0.5 * diag["prediction"]["agent_copy"][0]
    assert all(lo < hi for lo, hi in zip(diag["code_low"], diag["code_high"])) and len(diag["code_low"]) == 4


def test_a_layernormed_4d_macro_action_keeps_two_degrees_of_freedom_and_none_keeps_four(trained):
    """A_psi's LayerNorm centres and scales each 4-D code (2 of its 4 degrees of freedom); the Push-T
    option code_norm "none" keeps the MLP's output, whose codes of random chunks span 4 dimensions."""
    import torch

    from hwm.pusht import highlevel as hl
    from hwm.pusht.wm import load_pusht_wm

    _, low_art, high_art = trained
    low, _ = load_pusht_wm(low_art.path / "model.npz")
    chunks, mask = torch.randn(1, 256, 10, 2) * 0.3, torch.ones(1, 256, 10)
    ranks = {}
    for norm in ("layernorm", "none"):
        torch.manual_seed(0)
        model = hl.PushTHWM(hl.PushTHighConfig(low_json=low.cfg.to_json(), max_gap=10, code_norm=norm))
        codes = model.macro_actions(chunks, mask)[0].detach()  # (256, 4)
        ranks[norm] = int((torch.linalg.svdvals(codes) > 1e-3 * torch.linalg.svdvals(codes)[0]).sum())
        if norm == "layernorm":  # on the sphere of zero-mean, unit-variance 4-vectors (up to the affine)
            assert torch.allclose(codes.mean(1), codes.mean(1)[:1].expand(256), atol=1e-4)
    assert ranks == {"layernorm": 3, "none": 4}
    with pytest.raises(ValueError, match="code_norm must be"):
        hl.PushTHWM(hl.PushTHighConfig(low_json=low.cfg.to_json(), code_norm="batch"))
    assert hl.load_pusht_hwm(high_art.path / "model.npz")[0].cfg.code_norm == "layernorm"  # the recipe's default


def test_the_high_levels_errors_by_horizon_stand_beside_the_low_levels(trained):
    """The §5.2 comparison in table units: both levels predict the agent far better than nothing moves."""
    _, _, high = trained
    v = json.loads((high.path / "diagnostics.json").read_text())["vs_low_level"]
    assert v["env_steps"] == [10, 20, 30, 40]
    for level in ("high", "low"):
        assert v[level]["agent_units"][-1] < 0.5 * v["copy"]["agent_units"][-1]
        assert len(v[level]["block_units"]) == len(v[level]["angle_deg"]) == 4


@pytest.mark.parametrize("method", ["flat", "hierarchical", "subgoals", "agent_only"])
def test_learned_planners_run_closed_loop_and_the_agent_only_row_takes_the_agent_to_its_goal(trained, method):
    """Every learned method plans closed loop through the tiny trained models and writes the results
    schema; flat CEM on the agent's channel takes the agent 40 units to its goal (a goal that needs the
    block moved, through a learned model that pushes: tests/test_pusht_push.py). The block stays put: so tiny a model does not push (whether the `small` models
    do is what the pipeline's closed-loop rows measure); the simulator's push test is in test_pusht_stages."""
    import stages.pusht.plan as stage
    from hwm.pusht.report import row_of
    from hwm.pusht.results import PushTSweepResults
    from hwm.pusht.trials import PushTTrial, save_trials

    tmp, low, high = trained
    start = (100.0, 100.0, 350.0, 350.0, 0.0)
    goal = (140.0, 100.0, 350.0, 350.0, 0.0)  # only the agent moves: 40 units right
    (tmp / f"tr-{method}").mkdir()
    via = ((120.0, 100.0, 350.0, 350.0, 0.0),)  # the demonstration's state halfway (the subgoals row)
    save_trials(tmp / f"tr-{method}" / "trials.json", [PushTTrial(10, start, (0.0, 0.0), goal, id=0, via_every=5,
                                                                  via_qpos=via)])
    trials = InputArtifact("pusht_trials", "7" * 64, tmp / f"tr-{method}", {})
    ctx = make_ctx(tmp, f"plan-{method}", 3, {"pusht_trials": [trials], "pusht_train_wm": [low],
                                               "pusht_train_hwm": [high]})
    budget = {"samples": 32, "iterations": 3, "horizon": 3}
    if method == "hierarchical":
        budget.update(hl_samples=32, hl_iterations=3, hl_horizon=2)
    cost = "agent_only" if method == "agent_only" else "predictability"  # the baseline: flat, no block in the cost
    method = "flat" if method == "agent_only" else method
    # 50 env steps: inside its data's action box (|a| <= 0.32, a target <= 32 units ahead) the agent walks slower than with
    # the env's whole box, which reached the goal inside 30
    summary = stage.run(stage.Params(method=method, d=10, budget=budget, budget_mult=5.0, elites=8, keypoint_cost=cost), ctx)
    res = PushTSweepResults.from_json((ctx.out / "results.json").read_text())
    assert res.method == method and len(res.trials) == 1 and summary["n"] == 1
    assert row_of(res) == ("flat_agent_only" if cost == "agent_only" else method)
    t = res.trials[0]
    assert t.steps > 0 and len(t.block_xy) == t.steps + 1
    # the learned predictor moves the agent as the actions say: flat CEM on the agent's channel through it takes
    # the agent to the goal, judged where a chunk ends (the strict rule). With the block's channel in the cost
    # too, so tiny a pose encoder's block reading follows the agent's pixels and pulls the plan off the goal
    # (measured 2026-12-25: 46 units off), so the other rows check the closed loop and the schema only.
    if cost == "agent_only":
        assert t.success and t.steps < 50


def test_keypoints_that_jitter_weigh_less_in_the_planning_cost():
    """predictability_weights: 1 / each keypoint's 1-step prediction error; a jittering keypoint
    must count less than one the predictor follows, and the cost must use the weights."""
    import torch

    from hwm.pusht.wm import PushTWM, PushTWMConfig
    from hwm.pusht.training import predictability_weights

    model = PushTWM(PushTWMConfig(keypoints=2, hidden=8, depth=1))
    model.rollout = lambda z0, a: z0[:, None].expand(-1, a.shape[1], -1)  # "nothing moves" as the predictor
    g = torch.Generator().manual_seed(0)
    z = torch.zeros(4, 31, 8)
    z[..., 0:2] = 0.01 * torch.randn(4, 31, 2, generator=g)  # keypoint 0: still, barely any noise
    z[..., 2:4] = 0.3 * torch.randn(4, 31, 2, generator=g)  # keypoint 1: jitters from frame to frame
    w = predictability_weights(model, z, torch.zeros(4, 30, 2), frameskip=5)
    assert w.shape == (2,) and abs(float(w.mean()) - 1) < 1e-5 and w[0] > 100 * w[1]
    model.kp_weight.copy_(w)
    goal = torch.zeros(1, 8)
    off0, off1 = torch.zeros(1, 1, 8), torch.zeros(1, 1, 8)
    off0[..., 0], off1[..., 2] = 0.5, 0.5  # the same error, on keypoint 0 or on keypoint 1
    assert model.cost(off0, goal) > 100 * model.cost(off1, goal)


def test_the_planners_keep_a_learned_models_actions_where_its_data_had_them():
    """CEM searched actions the scripted data never holds (|a| up to 0.64 against 0.36) and the model's
    errors there steered it; a learned model carries its data's box and the low level plans inside it."""
    import torch

    from hwm.planners.spec import SamplerSpec
    from hwm.pusht.planning import low_level_cem
    from hwm.training import action_box

    data = np.random.default_rng(0).uniform(-0.3, 0.25, (10, 50, 2))
    box = action_box(data, 0.995)
    assert torch.allclose(box, torch.tensor([[-0.3, -0.3], [0.25, 0.25]]), atol=0.01)
    assert torch.equal(action_box(data, 0.0), torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    # a world model in which bigger actions always pay: the plan goes to the box's edge, not the env's
    rollout = lambda z0, a: z0[:, None] + a.cumsum(1)  # noqa: E731
    cost = lambda states, goal: -states.sum(dim=(1, 2))  # noqa: E731
    spec = SamplerSpec(planner="cem", samples=32, horizon=2, iterations=3, std=0.5, elites=4)
    plans = {}
    for name, b in (("data", box.tolist()), ("env", None)):
        cem = low_level_cem(spec, rollout, cost, 10, b)  # 5 env actions of 2 per planned step
        cem.reset([0])
        plans[name] = cem.plan(torch.zeros(1, 10), torch.zeros(1, 10), torch.tensor([0]))
    assert 0.2 < plans["data"].max() <= float(box[1].max()) + 1e-6 and plans["data"].min() >= float(box[0].min()) - 1e-6
    assert plans["env"].max() > 0.5  # without the box the same search goes past the data
