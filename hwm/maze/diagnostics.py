"""Checks that a learned latent is usable for planning, before any sweep is spent on it.

All costs are the planner's: per-step MSE on the observation channels z[:, :C].
- `position_prober`: small conv net latent -> (x, y), trained on probe frames with the encoder
  frozen; test error in cells (world units = cells with maze_size_scaling 1).
- `cost_vs_distance`: mean latent cost between frames whose cells are d BFS steps apart,
  d = 1..d_max, next to the cost between random frames of the same layout.
- `one_step_ratio`: one-step latent change / random-position change (a latent that hashes
  sub-pixel positions has a ratio near 1).
- `prediction_error_vs_horizon`: rollout error by horizon against "the latent stays the same".
- `is_plannable`: the cost curve rises with d (the check the training stage reports).
- `highlevel_vs_lowlevel`: m high-level steps vs m*stride low-level steps to the same frame.
"""
from __future__ import annotations

import numpy as np
import torch


@torch.no_grad()
def encode_frames(model, obs_uint8: np.ndarray, vel: np.ndarray, batch: int = 256, device: str = "cpu") -> torch.Tensor:
    """obs (N, H, W, 3) uint8, vel (N, 2) raw -> z (N, C+P, h, w) float32 on cpu."""
    out = []
    for i in range(0, len(obs_uint8), batch):
        o = model.normalize_obs(torch.from_numpy(obs_uint8[i:i + batch]).to(device))
        v = model.normalize_vel(torch.from_numpy(np.asarray(vel[i:i + batch], np.float32)).to(device))
        out.append(model.encode(o, v).float().cpu())
    return torch.cat(out)


def position_prober(z_train: torch.Tensor, xy_train: np.ndarray, z_test: torch.Tensor, xy_test: np.ndarray,
                    steps: int = 600, lr: float = 3e-3, batch: int = 256, seed: int = 0) -> dict:
    """The paper's prober (visualisation appendix): two conv + max-pool stages and a linear
    layer, latent (C, h, w) -> (x, y); Adam on MSE, encoder frozen (latents are inputs)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)  # layer init
    dims = (0,) if z_train.dim() == 2 else (0, 2, 3)  # a flat latent (keypoints) or (C, h, w)
    mu = z_train.mean(dim=dims, keepdim=True)
    sd = z_train.std(dim=dims, keepdim=True) + 1e-3
    xtr, xte = (z_train - mu) / sd, (z_test - mu) / sd  # per-channel standardised
    ytr, yte = torch.as_tensor(xy_train, dtype=torch.float32), torch.as_tensor(xy_test, dtype=torch.float32)
    if xtr.dim() == 2:  # flat latent: a small MLP in place of the conv stages
        prober = torch.nn.Sequential(torch.nn.Linear(xtr.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 2))
    else:
        C, h, w = xtr.shape[1:]
        flat = 16 * (h // 4) * (w // 4)
        prober = torch.nn.Sequential(
            torch.nn.Conv2d(C, 16, 3, 1, 1), torch.nn.ReLU(), torch.nn.MaxPool2d(2),
            torch.nn.Conv2d(16, 16, 3, 1, 1), torch.nn.ReLU(), torch.nn.MaxPool2d(2),
            torch.nn.Flatten(), torch.nn.Linear(flat, 2),
        )
    opt = torch.optim.Adam(prober.parameters(), lr=lr)
    with torch.enable_grad():
        for i in range(steps):
            idx = torch.randint(0, len(xtr), (min(batch, len(xtr)),), generator=gen)
            loss = ((prober(xtr[idx]) - ytr[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    @torch.no_grad()
    def err(x, y):
        return torch.cat([(prober(x[i:i + 1024]) - y[i:i + 1024]).norm(dim=1) for i in range(0, len(x), 1024)]).mean().item()

    return {"train_err_cells": err(xtr, ytr), "test_err_cells": err(xte, yte),
            "mean_baseline_err_cells": (ytr.mean(0) - yte).norm(dim=1).mean().item()}


def _cost(za: torch.Tensor, zb: torch.Tensor, C: int) -> torch.Tensor:
    return ((za[:, :C] - zb[:, :C]) ** 2).flatten(1).mean(1)  # (N,)


def infer_walls(cells: np.ndarray, shape=(10, 10)) -> np.ndarray:
    """Walls = cells never visited by any frame of a layout (random-action probe episodes cover
    the free space; used when the layout strings are not an input)."""
    walls = np.ones(shape, dtype=bool)
    walls[cells[:, 0], cells[:, 1]] = False
    return walls


def cost_vs_distance(z: torch.Tensor, cells: np.ndarray, layout: np.ndarray, C: int, d_max: int = 8,
                     pairs_per_d: int = 400, walls_by_layout: dict | None = None, seed: int = 0) -> dict:
    """z (N, C+P, h, w) of frames with integer cells (N, 2) and layout ids (N,).

    Returns mean cost for d = 1..d_max (grid BFS distance between the frames' cells), the
    random-pair cost, and the number of pairs per d.
    """
    from hwm.maze.layouts import bfs_distances

    rng = np.random.default_rng(seed)
    by_d: dict[int, list[tuple[int, int]]] = {d: [] for d in range(d_max + 1)}
    random_pairs: list[tuple[int, int]] = []
    for lay in np.unique(layout):
        idx = np.flatnonzero(layout == lay)
        c = cells[idx]
        walls = walls_by_layout[int(lay)] if walls_by_layout else infer_walls(c)
        W = walls.shape[1]
        flat = c[:, 0] * W + c[:, 1]
        dist = np.full((walls.size, walls.size), -1, dtype=np.int64)  # cell -> cell BFS distance
        for cell in np.unique(flat):
            dist[cell] = bfs_distances(walls, (int(cell // W), int(cell % W))).ravel()
        # sample candidate pairs and bucket them by distance
        n_cand = min(200_000, len(idx) ** 2)
        a = rng.integers(0, len(idx), n_cand)
        b = rng.integers(0, len(idx), n_cand)
        d_ab = dist[flat[a], flat[b]]
        for d in range(d_max + 1):
            sel = np.flatnonzero(d_ab == d)[: pairs_per_d]
            by_d[d] += list(zip(idx[a[sel]], idx[b[sel]]))
        random_pairs += list(zip(idx[a[:pairs_per_d]], idx[b[:pairs_per_d]]))

    def mean_cost(pairs):
        if not pairs:
            return float("nan")
        pa, pb = np.array(pairs).T
        return _cost(z[pa], z[pb], C).mean().item()

    curve = [mean_cost(by_d[d]) for d in range(1, d_max + 1)]
    return {
        "d": list(range(1, d_max + 1)),
        "cost": curve,
        "cost_same_cell": mean_cost(by_d[0]),
        "cost_random": mean_cost(random_pairs),
        "pairs": [len(by_d[d]) for d in range(1, d_max + 1)],
    }


def is_plannable(curve: list[float], d_max: int | None = None, min_rise: float = 1.5) -> bool:
    """True when the cost rises with distance: strictly increasing over d = 1..d_max and
    cost(d_max) >= min_rise * cost(1) (a plateau means the planner is blind beyond it)."""
    c = np.asarray(curve[:d_max] if d_max else curve, dtype=np.float64)
    if len(c) < 2 or not np.all(np.isfinite(c)):
        return False
    return bool(np.all(c[1:] > c[:-1]) and c[-1] >= min_rise * c[0])


def one_step_ratio(z_episodes: torch.Tensor, episode_layout: np.ndarray, C: int, seed: int = 0) -> dict:
    """z_episodes (E, T+1, C+P, h, w), episode_layout (E,): mean one-step cost / mean cost
    between random frames of the same layout."""
    E, T1 = z_episodes.shape[:2]
    step = _cost(z_episodes[:, 1:].flatten(0, 1), z_episodes[:, :-1].flatten(0, 1), C).mean().item()
    rng = np.random.default_rng(seed)
    ea = rng.integers(0, E, 2000)
    same = [np.flatnonzero(episode_layout == episode_layout[e]) for e in ea]
    eb = np.array([rng.choice(s) for s in same])
    ta, tb = rng.integers(0, T1, 2000), rng.integers(0, T1, 2000)
    rand = _cost(z_episodes[ea, ta], z_episodes[eb, tb], C).mean().item()
    return {"one_step_cost": step, "random_cost": rand, "ratio": step / max(rand, 1e-12)}


@torch.no_grad()
def prediction_error_vs_horizon(model, z_episodes: torch.Tensor, actions_norm: torch.Tensor, horizon: int,
                                n_starts: int = 256, seed: int = 0) -> dict:
    """z_episodes (E, T+1, C+P, h, w) encoded, actions_norm (E, T, A). Rollouts of `horizon`
    steps from random starts: error by horizon vs the copy-the-start baseline."""
    E, T1 = z_episodes.shape[:2]
    C = model.obs_channels
    rng = np.random.default_rng(seed)
    ep = rng.integers(0, E, n_starts)
    t0 = rng.integers(0, T1 - horizon, n_starts)
    z0 = z_episodes[ep, t0]
    acts = torch.stack([actions_norm[e, t:t + horizon] for e, t in zip(ep, t0)])  # (N, H, A)
    z_hat = model.rollout(z0, acts)  # (N, H, C+P, h, w)
    err, base = [], []
    for h in range(horizon):
        target = z_episodes[ep, t0 + h + 1]
        err.append(_cost(z_hat[:, h], target, C).mean().item())
        base.append(_cost(z0, target, C).mean().item())
    beats = [h + 1 for h in range(horizon) if err[h] < base[h]]
    better_until = 0
    for h in range(horizon):
        if err[h] < base[h]:
            better_until = h + 1
        else:
            break
    return {"horizon": list(range(1, horizon + 1)), "model_err": err, "copy_err": base,
            "beats_copy_until": better_until, "beats_copy_at": beats}


@torch.no_grad()
def action_discrimination(model, z_episodes: torch.Tensor, actions_norm: torch.Tensor, horizons=(8, 24),
                          n_starts: int = 64, n_random: int = 63, seed: int = 0) -> dict:
    """Does the model's planning cost prefer the actions that really reached a frame?

    From a recorded state, the recorded action sequence of length H (which led to the frame
    H steps later, the "goal") competes with `n_random` random sequences (unit-norm bounded,
    the planner's sampling); the score is the fraction of random sequences whose predicted
    final latent is closer to the goal latent (ties count half): 0 = the model sees which
    actions reach the goal, 0.5 = blind, as a predictor that ignores its actions is.
    A planner can only be as good as this. z_episodes (E, T+1, C+P, h, w), actions (E, T, A).
    """
    E, T1 = z_episodes.shape[:2]
    C = model.obs_channels
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = {}
    for H in horizons:
        if H >= T1:
            continue
        ep, t0 = rng.integers(0, E, n_starts), rng.integers(0, T1 - H, n_starts)
        scores = []
        for e, t in zip(ep, t0):
            noise = torch.randn(n_random, H, actions_norm.shape[-1], generator=g) * 2.0
            noise = noise / noise.norm(dim=-1, keepdim=True).clamp_min(1.0)
            acts = torch.cat([actions_norm[e, t:t + H][None].to(noise.dtype), noise])  # (1 + R, H, A)
            z0 = z_episodes[e, t][None].expand(n_random + 1, *z_episodes.shape[2:]).contiguous()
            final = model.rollout(z0, acts)[:, -1]
            c = _cost(final, z_episodes[e, t + H][None], C)
            scores.append(((c[1:] < c[0]).float().mean() + 0.5 * (c[1:] == c[0]).float().mean()).item())
        out[str(H)] = float(np.mean(scores))
    return {"horizons": [int(h) for h in horizons if h < T1], "random_better_fraction": out}


@torch.no_grad()
def highlevel_vs_lowlevel(low, high, z_episodes: torch.Tensor, actions_norm: torch.Tensor, stride: int,
                          n_waypoints: int, n_starts: int = 128, seed: int = 0) -> dict:
    """Error to the frame m*stride ahead: m high-level steps (macro-actions from the true
    chunks) vs m*stride low-level autoregressive steps. Crossover = the first horizon where the
    high level is more accurate (None when never)."""
    E, T1 = z_episodes.shape[:2]
    C = low.obs_channels
    span = stride * n_waypoints
    rng = np.random.default_rng(seed)
    ep = rng.integers(0, E, n_starts)
    t0 = rng.integers(0, T1 - span, n_starts)
    z0 = z_episodes[ep, t0]
    acts = torch.stack([actions_norm[e, t:t + span] for e, t in zip(ep, t0)])  # (N, span, A)
    chunks = acts.reshape(n_starts, n_waypoints, stride, -1)  # (N, M, stride, A)
    if high.cfg.chunk_len != stride:  # zero-pad to the encoder's chunk length
        pad = torch.zeros(n_starts, n_waypoints, high.cfg.chunk_len - stride, acts.shape[-1])
        mask = torch.cat([torch.ones(n_starts, n_waypoints, stride), pad[..., 0]], dim=2)
        chunks = torch.cat([chunks, pad], dim=2)
    else:
        mask = None
    z_high = high.rollout(z0, high.macro_actions(chunks, mask))  # (N, M, C+P, h, w)
    z_low = low.rollout(z0, acts)  # (N, span, C+P, h, w)
    hl, ll, copy = [], [], []
    for m in range(n_waypoints):
        target = z_episodes[ep, t0 + (m + 1) * stride]
        hl.append(_cost(z_high[:, m], target, C).mean().item())
        ll.append(_cost(z_low[:, (m + 1) * stride - 1], target, C).mean().item())
        copy.append(_cost(z0, target, C).mean().item())
    horizons = [(m + 1) * stride for m in range(n_waypoints)]
    crossover = next((h for h, a, b in zip(horizons, hl, ll) if a < b), None)
    return {"horizon": horizons, "highlevel_err": hl, "lowlevel_err": ll, "copy_err": copy,
            "crossover_horizon": crossover}


def closed_loop_check(model, layouts: dict[str, list[str]], start_states: dict[str, np.ndarray], n_trials: int = 10,
                      band: tuple[int, int] = (1, 4), steps: int = 150, samples: int = 64, horizon: int = 32,
                      *, render, seed: int = 0) -> dict:
    """What the plannable verdict rests on: closed-loop success of flat MPPI with the model on
    `n_trials` goals `band` cells away, next to chance (a goal-blind cost) and the ceiling (the
    simulator as the world model, Euclidean cost), on the same trials. `render` is the
    hwm.maze.env.RenderSpec of the model's training frames. Seconds for a keypoint
    model; the conv PLDM takes minutes."""
    from hwm.maze.env import MazeEnv, cell_to_world
    from hwm.maze.trials import sample_trials
    from hwm.eval import EvalTrial, evaluate
    from hwm.maze.closed_loop import pldm_action_fn, pldm_encode_fn
    from hwm.planners.costs import make_cost
    from hwm.planners.hierarchical import FlatPlanner
    from hwm.planners.mppi import MPPI, MPPIConfig
    from hwm.planners.costs import RandomCost
    from hwm.maze.oracles import TrueDynamics

    trials = sample_trials(np.random.default_rng(seed), layouts, start_states, n_trials, (tuple(band),)).trials
    rows = [layouts[t.layout] for t in trials]
    ev = [EvalTrial(cell_to_world(np.array(t.start)), np.zeros(2), cell_to_world(np.array(t.goal)), seed=seed + i,
                    env_key=r) for i, (t, r) in enumerate(zip(trials, rows))]
    cfg = MPPIConfig(samples=samples, horizon=horizon, noise_var=5.0, lam=0.0025, max_norm=1.0)
    make_env = lambda tr: MazeEnv(tr.env_key, render=render)  # noqa: E731
    act, enc = pldm_action_fn(model), pldm_encode_fn(model)
    sim = TrueDynamics(rows, act)
    runs = {
        "learned": (enc, MPPI(model.rollout, make_cost("mse", model.obs_channels), cfg), True),
        "random": (enc, MPPI(model.rollout, RandomCost(seed), cfg), True),
        "oracle": (lambda o, q, v, r: sim.state(q, v, np.asarray(r)), MPPI(sim.rollout, make_cost("mse", 2), cfg), False),
    }
    out = {"band": list(band), "n": len(ev), "steps": steps, "samples": samples, "horizon": horizon}
    for name, (encode, mppi, needs_frames) in runs.items():
        res = evaluate(ev, make_env, encode, act, FlatPlanner(mppi, max_steps=steps), k=4, render=needs_frames)
        out[name] = float(np.mean([r["success"] for r in res.records]))
    sim.close()
    out["share_of_ceiling"] = out["learned"] / max(out["oracle"], 1e-9)
    return out


def lowlevel_diagnostics(model, probe_shards, p, walls_by_name, seed: int, render) -> dict:
    """Prober, cost curve, one-step ratio, prediction error, action discrimination and the
    closed-loop check on (a subset of) the probe episodes, and the plannable verdict.

    p: the recipe (hwm.maze.recipes.LowLevelTraining: probe_episodes, prober_steps, d_max, min_rise,
    pred_horizon, max_random_better, closed_loop_trials, closed_loop_steps, min_share); render:
    the hwm.maze.env.RenderSpec of the training frames."""
    from hwm.maze.env import world_to_cell, world_to_cell_index

    keys = ("obs", "qpos", "qvel", "action", "layout")
    data, names = {k: [] for k in keys}, []
    for s in probe_shards:
        offset = len(names)
        names += [str(n) for n in s["layout_names"]]
        for k in keys:
            data[k].append(s[k] + offset if k == "layout" else s[k])
    data = {k: np.concatenate(v) for k, v in data.items()}
    rng = np.random.default_rng([seed % (2**63), 7])
    sel = np.sort(rng.permutation(len(data["action"]))[: p.probe_episodes])
    data = {k: v[sel] for k, v in data.items()}
    E, T1 = data["qpos"].shape[:2]
    C = model.obs_channels

    z = encode_frames(model, data["obs"].reshape(E * T1, *data["obs"].shape[2:]), data["qvel"].reshape(E * T1, 2))
    z_ep = z.unflatten(0, (E, T1))  # (E, T+1, C+P, h, w)
    xy = data["qpos"].reshape(E * T1, 2)
    cells = world_to_cell_index(xy)
    layout = np.repeat(data["layout"], T1)

    # prober: train on a random 80% of the episodes (all layouts), test on the other 20%
    test_ep = np.zeros(E, bool)
    test_ep[rng.permutation(E)[: max(1, E // 5)]] = True
    test_frame = np.repeat(test_ep, T1)
    tr, te = np.flatnonzero(~test_frame), np.flatnonzero(test_frame)
    prober = position_prober(z[tr, :C], xy[tr], z[te, :C], xy[te], steps=p.prober_steps, seed=seed % (2**31))
    walls = None
    if walls_by_name is not None:
        walls = {i: walls_by_name[n] for i, n in enumerate(names) if n in walls_by_name}
        if len(walls) != len(names):
            walls = None
    curve = cost_vs_distance(z, cells, layout, C, d_max=p.d_max, walls_by_layout=walls, seed=seed % (2**31))
    actions = model.normalize_action(torch.from_numpy(data["action"]))
    horizon = min(p.pred_horizon, T1 - 1)
    pred = prediction_error_vs_horizon(model, z_ep, actions, horizon, seed=seed % (2**31))
    discrimination = action_discrimination(model, z_ep, actions, horizons=sorted({min(8, T1 - 2), min(24, T1 - 2)}),
                                                seed=seed % (2**31))
    sees_actions = all(v <= p.max_random_better for v in discrimination["random_better_fraction"].values())
    proxy = is_plannable(curve["cost"], min_rise=p.min_rise) and sees_actions
    closed_loop = None
    if p.closed_loop_trials > 0:
        rows = {n: [str(r) for r in rr] for s in probe_shards for n, rr in zip(s["layout_names"], s["layout_rows"])}
        starts = {n: np.concatenate([world_to_cell(data["qpos"][e]) for e in np.flatnonzero(data["layout"] == i)])
                  for i, n in enumerate(names) if np.any(data["layout"] == i)}
        closed_loop = closed_loop_check(model, {n: rows[n] for n in starts}, starts, p.closed_loop_trials,
                                             steps=p.closed_loop_steps, render=render, seed=seed % (2**31))
    plannable = proxy if closed_loop is None else bool(
        closed_loop["learned"] >= p.min_share * closed_loop["oracle"] and closed_loop["learned"] > closed_loop["random"])
    return {
        "probe_episodes": int(E),
        "prober": prober,
        "cost_vs_distance": curve,
        "cost_rises": is_plannable(curve["cost"], min_rise=p.min_rise),
        "one_step": one_step_ratio(z_ep, data["layout"], C, seed=seed % (2**31)),
        "prediction": pred,
        "action_discrimination": discrimination,
        "sees_actions": sees_actions,
        "proxy_plannable": proxy,
        "closed_loop": closed_loop,
        "plannable": plannable,
    }
