"""Stage `pusht_train_wm`: the Push-T low-level world model (hwm.pusht.wm) from pixels.

Phase 1 trains the encoder alone as an autoencoder (frames and the agent's position in, the frame
redrawn): `encoder: pose` reads the block's pose with a rigid-template decoder and a rotation-
equivariance term (hwm.pusht.pose), `encoder: keypoints` K soft-argmax keypoints with a
blob decoder (hwm.pusht.wm; it read the block to 11-20 units and 11-23°, the pose to
about 4 units and 3°: docs/experiments.md); phase 2 freezes it (DINO-WM freezes its encoder), encodes every training
frame once and trains the predictor on rollouts of `horizon` planned steps of `frameskip` env
actions. Both phases checkpoint into ctx.scratch and resume after a kill.

deps: `pusht_datagen` (training shards), `pusht_valgen` (held-out episodes for the diagnostics).
outs: `model.npz` (hwm.pusht.wm.load_pusht_wm), `metrics.npz` (per-step losses, phase 2's
prefixed `predictor/`), `diagnostics.json`:
- `probe`: how much of the block's pose an affine map reads from the block's channel on held-out
  frames (R² of block x, y, cos and sin of the angle; mean position and angle errors);
- `prediction`: the predictor's keypoint error after 1..horizon planned steps on held-out
  windows, beside "nothing moves" (copy).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from stages.api import JobContext


@dataclass
class Params:
    # the block's channel: "pose" (hwm.pusht.pose: the block's position and angle, read to about 2 units
    # and 2° once its heatmap finds the block) or "keypoints" (hwm.pusht.wm: 11-20 units, 11-23°)
    encoder: str = "pose"
    eq_coeff: float = 1.0  # pose: weight of the angle head's rotation equivariance
    search: int = 24  # pose: angles of the rotational search that aligns the template (0: none)
    pull_coeff: float = 1.0  # pose: pull of the heatmap toward the frame's drawn pixels (it finds the block)
    pull_steps: int = 600  # pose: ... annealed linearly to 0 over these steps
    restarts: int = 1  # pose: initialisations tried; the lowest training loss after restart_steps goes on
    restart_steps: int = 400
    keypoints: int = 12  # K soft-argmax keypoints (the probe read the angle to 23-44° with 8, 16° with 12: docs/experiments.md)
    blob_std: float = 0.06  # decoder's Gaussian blob std in [-1, 1] units
    heat_gain: float = 5.0  # initial heatmap softmax gain
    std_coeff: float = 1.0  # keypoint-variance hinge (revives keypoints parked on static spots)
    sep_coeff: float = 0.1  # keypoint separation (spreads them over the T's parts)
    fg_weight: float = 20.0  # weight of pixels off the white table in the reconstruction
    table_coeff: float = 0.0  # heatmap mass on the empty table; 1.0 emptied it but read the block worse (17 -> 21 units, 21 -> 31 deg: docs/experiments.md)
    ae_steps: int = 3000  # phase 1: autoencoder steps
    ae_batch: int = 64  # frames per autoencoder step
    ae_lr: float = 0.003
    pred_steps: int = 4000  # phase 2: predictor steps
    pred_batch: int = 256  # windows per predictor step
    pred_lr: float = 0.001
    horizon: int = 4  # planned steps per training rollout
    frameskip: int = 5  # env actions per planned step (DINO-WM: 5)
    hidden: int = 256  # predictor MLP width
    depth: int = 3  # predictor hidden layers
    weight_decay: float = 1e-6
    ckpt_every: int = 200


def run(p: Params, ctx: JobContext) -> dict:
    import json
    import time

    import numpy as np
    import torch

    from hwm.pusht import wm
    from hwm.models.common import count_params
    from hwm.pusht.training import (encode_episodes, load_episodes, pose_probe, predictability_weights,
                                    prediction_error, predictor_batches)
    from hwm.training import OptimConfig, seed_everything, train_loop

    torch.set_num_threads(max(1, ctx.threads))
    seed_everything(ctx.seed)
    train = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_datagen"]])
    val = load_episodes([a.file("episodes.npz") for a in ctx.inputs["pusht_valgen"]])
    S = train["obs"].shape[2]
    cfg = wm.PushTWMConfig(image_size=S, recon_size=min(32, S), keypoints=p.keypoints, blob_std=p.blob_std, heat_gain=p.heat_gain,
                           frameskip=p.frameskip, hidden=p.hidden, depth=p.depth, encoder=p.encoder)
    frames = torch.from_numpy(train["obs"].reshape(-1, S, S, 3))
    qpos = torch.from_numpy(train["qpos"].reshape(-1, 5))
    t0 = time.perf_counter()
    model, metrics, chosen, scores = _train_autoencoder(p, ctx, cfg, frames, qpos)
    ctx.log.info("Push-T WM: encoder %d + decoder %d + predictor %d params, %d training frames; restart %d of %s",
                 count_params(model.encoder), count_params(model.decoder), count_params(model.predictor),
                 len(frames), chosen, [round(v, 4) for v in scores])
    total = p.ae_steps + p.pred_steps
    model.encoder.requires_grad_(False)
    model.eval()
    z = encode_episodes(model, train["obs"], train["qpos"], train["qvel"])  # (E, T+1, D)
    action = torch.from_numpy(train["action"])
    batches = predictor_batches(z, action, p.horizon, p.frameskip, p.pred_batch, ctx.seed)
    pred_metrics = train_loop(lambda s: wm.rollout_loss(model, *batches(s)), {"model": model},
                              list(model.predictor.parameters()),
                              OptimConfig(lr=p.pred_lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.pred_steps),
                              ckpt_path=ctx.scratch / "predictor.npz", ckpt_every=p.ckpt_every,
                              progress=lambda f, m="": ctx.progress(0.9 * (p.ae_steps + f * p.pred_steps) / total,
                                                                    "predictor " + m),
                              log=ctx.log.info)
    if p.encoder == "keypoints":  # the planning cost's weights (the pose's single weight stays 1)
        model.kp_weight.copy_(predictability_weights(model, z, action, p.frameskip))
    train_s = time.perf_counter() - t0
    metrics.update({f"predictor/{k}": v for k, v in pred_metrics.items()})
    with open(ctx.out / "metrics.npz", "wb") as f:
        np.savez(f, **metrics)

    ctx.progress(0.9, "diagnostics")
    z_val = encode_episodes(model, val["obs"], val["qpos"], val["qvel"])
    report = {
        "probe": pose_probe(z[..., : cfg.block_dims], train["qpos"], z_val[..., : cfg.block_dims], val["qpos"]),
        "prediction": prediction_error(model, z_val, torch.from_numpy(val["action"]), p.horizon, p.frameskip),
        "keypoint_weights": [round(float(w), 4) for w in model.kp_weight],
        "encoder_restarts": {"chosen": chosen, "scores": [round(v, 6) for v in scores]},
        "params": {"encoder": count_params(model.encoder), "decoder": count_params(model.decoder),
                   "predictor": count_params(model.predictor)},
        "config": json.loads(cfg.to_json()),
        "train_seconds": train_s,
        "threads": torch.get_num_threads(),
        "final": {k: float(np.mean(v[-max(1, len(v) // 20):])) for k, v in metrics.items()
                  if k.split("/")[-1] not in ("step", "lr", "step_s")},
    }
    (ctx.out / "diagnostics.json").write_text(json.dumps(report, indent=1))
    wm.save_pusht_wm(ctx.out / "model.npz", model, {"stage": ctx.stage, "key": ctx.key, "params": asdict(p)})
    ctx.progress(1.0, "done")
    probe = report["probe"]
    return {"block_pos_err": probe["block_pos_err"], "block_angle_err_deg": probe["block_angle_err_deg"],
            "pred_vs_copy": report["prediction"]["ratio"], "train_seconds": round(train_s, 1)}


def _train_autoencoder(p: Params, ctx: JobContext, cfg, frames, qpos):
    """Phase 1: the encoder and decoder on frames; the pose encoder as the best of `restarts`
    initialisations after `restart_steps` (hwm.pusht.training.best_of_restarts). Every candidate
    checkpoints into ctx.scratch and resumes after a kill. -> (model, metrics, chosen, scores)."""
    import numpy as np
    import torch

    from hwm.pusht import wm
    from hwm.pusht.pose import pose_loss
    from hwm.pusht.training import best_of_restarts
    from hwm.training import OptimConfig, train_loop

    total = p.ae_steps + p.pred_steps
    restarts = p.restarts if p.encoder == "pose" else 1

    def make_model(r: int):
        torch.manual_seed((ctx.seed + 7919 * r) % 2**63)  # each candidate its own initialisation
        return wm.PushTWM(cfg)

    def loss(model, step: int):
        rng = np.random.default_rng([ctx.seed % 2**63, 1, step])
        i = torch.from_numpy(rng.integers(0, len(frames), p.ae_batch))
        if p.encoder == "pose":
            turn = torch.from_numpy(rng.uniform(0, 2 * np.pi, p.ae_batch)).float()
            pull = p.pull_coeff * max(0.0, 1.0 - step / max(1, p.pull_steps))
            return pose_loss(model, frames[i], qpos[i].float(), turn, fg_weight=p.fg_weight, eq_coeff=p.eq_coeff,
                             search=p.search, pull_coeff=pull)
        return wm.autoencoder_loss(model, frames[i], qpos[i], std_coeff=p.std_coeff, sep_coeff=p.sep_coeff,
                                   fg_weight=p.fg_weight, table_coeff=p.table_coeff)

    def train(model, r: int, stop):
        return train_loop(lambda step: loss(model, step), {"model": model},
                          list(model.encoder.parameters()) + list(model.decoder.parameters()),
                          OptimConfig(lr=p.ae_lr, weight_decay=p.weight_decay, warmup_frac=0.05, steps=p.ae_steps),
                          ckpt_path=ctx.scratch / f"autoencoder_{r}.npz", ckpt_every=p.ckpt_every, stop=stop,
                          progress=lambda f, m="": ctx.progress(0.9 * f * p.ae_steps / total, f"encoder {r} {m}"),
                          log=ctx.log.info)

    return best_of_restarts(make_model, train, restarts, min(p.restart_steps, p.ae_steps))
