"""Stage `pusht_train_hwm`: the HWM high level for Push-T (hwm.pusht.highlevel) over the
frozen low level's latent: a macro-action encoder A_psi (dimension 4, the paper's) and the
high-level predictor F2, trained on random segments of N waypoints.

deps: `pusht_train_wm` (frozen encoder: the state space), `pusht_datagen` (training shards),
`pusht_valgen` (held-out episodes for the diagnostics).
outs: `model.npz` (hwm.pusht.highlevel.load_pusht_hwm; `code_low` / `code_high` hold the
per-dimension 2nd-98th percentile of training macro-actions, the planner's box), `metrics.npz`,
`diagnostics.json` (held-out waypoint error after 1..N-1 macro-steps beside "nothing moves").
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from stages.api import JobContext


@dataclass
class Params:
    waypoints: int = 5  # N per training segment (paper: 5)
    min_gap: int = 5  # env steps between waypoints, at least
    max_gap: int = 17  # ... at most (segments of up to 4 x 17 = 68 steps; paper: 25-70)
    macro_dim: int = 4  # paper: 4
    hidden: int = 512
    depth: int = 3
    steps: int = 4000
    batch_size: int = 256
    lr: float = 0.001
    weight_decay: float = 1e-6
    bounds_percentiles: tuple = (2.0, 98.0)
    ckpt_every: int = 200


def run(p: Params, ctx: JobContext) -> dict:
    import json
    import time

    import numpy as np
    import torch

    from hwm.pusht import highlevel as hl
    from hwm.models.common import count_params
    from hwm.pusht.wm import load_pusht_wm
    from hwm.pusht.training import encode_episodes, load_episodes, rollout_vs_copy
    from hwm.training import OptimConfig, seed_everything, train_loop

    torch.set_num_threads(max(1, ctx.threads))
    seed_everything(ctx.seed)
    low, _ = load_pusht_wm(ctx.one("pusht_train_wm").file("model.npz"))
    low.requires_grad_(False)
    cfg = hl.PushTHighConfig(low_json=low.cfg.to_json(), waypoints=p.waypoints, min_gap=p.min_gap, max_gap=p.max_gap,
                             macro_dim=p.macro_dim, hidden=p.hidden, depth=p.depth)
    model = hl.PushTHWM(cfg)
    train = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_datagen"]])
    val = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_valgen"]])
    z, action = encode_episodes(low, train["obs"], train["qpos"], train["qvel"]), torch.from_numpy(train["action"])
    ctx.log.info("Push-T high level: A_psi %d + F2 %d params over %d encoded frames",
                 count_params(model.action_encoder), count_params(model.predictor), z.shape[0] * z.shape[1])

    def step_loss(step: int):
        rng = np.random.default_rng([ctx.seed % 2**63, 3, step])
        return hl.high_level_loss(model, *hl.waypoint_windows(z, action, cfg, p.batch_size, rng))

    t0 = time.perf_counter()
    metrics = train_loop(step_loss, {"model": model}, list(model.parameters()),
                         OptimConfig(lr=p.lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.steps),
                         ckpt_path=ctx.scratch / "checkpoint.npz", ckpt_every=p.ckpt_every,
                         progress=lambda f, m="": ctx.progress(0.95 * f, m), log=ctx.log.info)
    train_s = time.perf_counter() - t0
    model.eval()
    with torch.no_grad():  # the planner's box: where training macro-actions lie
        codes = torch.cat([model.macro_actions(*hl.waypoint_windows(z, action, cfg, 1024,
                                                                    np.random.default_rng([ctx.seed % 2**63, 4, i]))[1:])
                           for i in range(8)]).reshape(-1, p.macro_dim).numpy()
        lo, hi = np.percentile(codes, p.bounds_percentiles, axis=0)
        model.code_low.copy_(torch.as_tensor(lo, dtype=torch.float32))
        model.code_high.copy_(torch.as_tensor(hi, dtype=torch.float32))
        z_val = encode_episodes(low, val["obs"], val["qpos"], val["qvel"])
        zw, chunks, mask = hl.waypoint_windows(z_val, torch.from_numpy(val["action"]), cfg, 512, np.random.default_rng(0))
        prediction = rollout_vs_copy(model.rollout(zw[:, 0], model.macro_actions(chunks, mask)), zw,
                                     low.cfg.block_dims)
    with open(ctx.out / "metrics.npz", "wb") as f:
        np.savez(f, **metrics)
    report = {"prediction": prediction,
              "code_low": lo.tolist(), "code_high": hi.tolist(), "train_seconds": train_s,
              "threads": torch.get_num_threads(), "config": json.loads(cfg.to_json()),
              "params": {"action_encoder": count_params(model.action_encoder), "predictor": count_params(model.predictor)}}
    (ctx.out / "diagnostics.json").write_text(json.dumps(report, indent=1))
    hl.save_pusht_hwm(ctx.out / "model.npz", model, {"stage": ctx.stage, "key": ctx.key, "params": asdict(p)})
    ctx.progress(1.0, "done")
    return {"pred_vs_copy": round(report["prediction"]["ratio"], 4), "train_seconds": round(train_s, 1)}
