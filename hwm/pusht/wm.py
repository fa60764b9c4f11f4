"""Push-T latent world model at CPU scale: the block's pose from pixels, the agent's state from
proprioception (DINO-WM conditions its Push-T predictor on the agent's position and velocity too).

    encoder(frame) -> the block's channel b (B, block_dims), table coordinates in [-1, 1], x right,
        y down (as the image rows; the table's y is the image's):
        encoder "pose" (`pusht_train_wm`'s default): the block's learned pose [x, y, cos, sin] (hwm.pusht.pose)
        encoder "keypoints": K soft-argmax keypoints (B, 2K), the autoencoder below
    state z = [b | agent xy (2, /256 - 1) | agent velocity (2, /VEL_SCALE)]       (B, D = block_dims + 4)
    predictor(z, a): a = `frameskip` env actions flattened (B, 2 fs) -> MLP -> z + dz (one planned
        step = fs env steps, DINO-WM's frameskip 5); `predictor_frame: block` (pose encoder) feeds
        the MLP the agent, its velocity and the actions in the block's own frame and turns its
        output back (BlockFramePredictor): a push reads the same wherever the block lies

The encoder is trained first, alone, as a keypoint autoencoder (Jakab et al. 2018; Finn et al.
2016's deep spatial autoencoder for pushing): a decoder redraws the frame at `recon_size`² from
Gaussian blobs at the keypoints and at the agent's known position, so the keypoints must carry
what the agent does not: the block's position and angle. It is then frozen (as DINO-WM freezes
its encoder) and the predictor learns on the encoded latents. No pretrained weights, no pose
labels: pixels, proprioception and actions only.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from hwm.pusht.env import SUCCESS_ANGLE, SUCCESS_POS
from hwm.models.common import autoregressive, load_model, save_model
from hwm.models.keypoints import BlobDecoder, KeypointEncoder, Predictor, residual_mlp, spread_terms
from hwm.pusht.pose import PoseEncoder, SpriteDecoder, pose_distance, rotation, unit

TABLE_HALF = 256.0  # table units -> [-1, 1]: xy / 256 - 1
VEL_SCALE = 250.0  # agent speed in units/s at a demonstrator's pace (25 units per 0.1 s step)


@dataclass
class PushTWMConfig:
    image_size: int = 64  # square input frames
    keypoints: int = 12  # K
    # (out, kernel, stride, pad): 64x64 -> 32x32 heatmaps (a stride-4 trunk, 16x16, read the angle worse)
    trunk_layers: tuple = ((16, 5, 2, 2), (32, 3, 1, 1))
    heat_gain: float = 5.0  # initial softmax gain of the heatmaps (learned)
    recon_size: int = 32  # the decoder redraws the frame at this side
    blob_std: float = 0.08  # Gaussian blob std in [-1, 1] units (0.08 = 1.3 px at 32)
    decoder_channels: tuple = (16, 16)
    decoder_kernel: int = 5
    frameskip: int = 5  # env actions per predictor step
    action_dim: int = 2  # per env action
    hidden: int = 256  # predictor MLP width
    depth: int = 3  # predictor hidden layers
    predictor_frame: str = "table"  # "table": z as it is; "block" (pose only): in the block's frame
    agent_weight: float = 1.0  # weight of the agent's xy in the planning cost, beside the block's channel
    encoder: str = "keypoints"  # the block's channel: "keypoints" or "pose" (hwm.pusht.pose)
    crop_half: float = 0.375  # pose: half-width of the angle head's crop, [-1, 1] units (96 table units: the T fits)
    crop_px: int = 24  # pose: the crop's side in samples (one per 64-px frame pixel)
    template_half: float = 0.375  # pose: half-width of the block's template, [-1, 1] units
    template_px: int = 32
    agent_half: float = 0.08  # pose: half-width of the agent's sprite (its radius is 15 / 256 = 0.06)
    agent_px: int = 12
    kind: str = "pusht_keypoint"

    @property
    def block_dims(self) -> int:  # the entries of z read from pixels
        return 4 if self.encoder == "pose" else 2 * self.keypoints

    @property
    def state_dim(self) -> int:
        return self.block_dims + 4

    @property
    def step_action_dim(self) -> int:  # what the planner samples per planned step
        return self.frameskip * self.action_dim

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "PushTWMConfig":
        d = dict(d)
        for k in ("trunk_layers", "decoder_channels"):
            d[k] = tuple(tuple(v) if isinstance(v, list) else v for v in d[k])
        return cls(**d)


class BlockFramePredictor(nn.Module):
    """The predictor in the block's frame, over the pose latent z = [b xy, u = (cos, sin) | agent
    xy, v]: the MLP reads the agent's offset from the block, its velocity and the step's actions,
    all turned into the block's frame (R(u)^T, hwm.pusht.pose.rotation), beside the block's table
    position (the walls are fixed in the table's frame); it writes the step's change in that frame,
    turned back by R(u). Planar contact does not change when the whole scene turns or moves, so
    a push learned at one pose holds at every other; the table-frame MLP has to see each one (its
    5-step error on the block is ~21 units / 12°, docs/experiments.md). Zero last layer: starts as
    "nothing moves", as Predictor."""

    def __init__(self, cfg, cond_dim: int | None = None):
        """cfg: frameskip, hidden, depth. cond_dim: a condition already in the block's frame (the high
        level's macro-action, hwm.pusht.highlevel) instead of the step's frameskip env actions."""
        super().__init__()
        self.fs, self.cond = cfg.frameskip if cond_dim is None else 0, cond_dim
        d_in = 2 + 2 + (2 * cfg.frameskip if cond_dim is None else cond_dim) + 2  # offset, velocity, actions; block xy
        self.net = residual_mlp(d_in, cfg.hidden, cfg.depth, 8)  # d block xy, d u, d agent xy, d v: in the block's frame

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """z (B, 8), a (B, 2 fs) table-frame actions, or (B, cond_dim) -> z' (B, 8)."""
        b, u, agent, v = z[:, :2], unit(z[:, 2:4]), z[:, 4:6], z[:, 6:8]
        cond = a if self.cond else to_block_frame(u, a.reshape(len(a), self.fs, 2)).flatten(1)
        rel = torch.cat([to_block_frame(u, torch.stack([agent - b, v], 1)).flatten(1), cond, b], 1)
        R = rotation(u)  # (B, 2, 2) block -> table
        d = torch.einsum("bij,bnj->bni", R, self.net(rel).view(-1, 4, 2))  # (B, 4, 2) back in the table frame
        u_new = unit(u + d[:, 1])  # R (e1 + du): the block turned by the step
        return torch.cat([b + d[:, 0], u_new, agent + d[:, 2], v + d[:, 3]], 1)


def to_block_frame(u: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """u (B, 2) the block's (cos, sin), x (B, n, 2) table-frame vectors -> the same in the block's frame."""
    return torch.einsum("bji,bnj->bni", rotation(u), x)


def proprio(qpos: torch.Tensor, qvel: torch.Tensor) -> torch.Tensor:
    """qpos (B, >=2) table units, qvel (B, 2) units/s -> (B, 4) normalised agent xy and velocity."""
    return torch.cat([qpos[:, :2] / TABLE_HALF - 1, qvel[:, :2] / VEL_SCALE], dim=1)


class PushTWM(nn.Module):
    def __init__(self, cfg: PushTWMConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.encoder not in ("keypoints", "pose"):
            raise ValueError(f"encoder must be 'keypoints' or 'pose', got {cfg.encoder!r}")
        pose = cfg.encoder == "pose"
        self.encoder = PoseEncoder(cfg) if pose else KeypointEncoder(cfg)
        self.decoder = SpriteDecoder(cfg) if pose else BlobDecoder(cfg)
        if cfg.predictor_frame not in ("table", "block") or (cfg.predictor_frame == "block" and not pose):
            raise ValueError(f"predictor_frame must be 'table', or 'block' with the pose encoder; got "
                             f"{cfg.predictor_frame!r} with encoder {cfg.encoder!r}")
        self.predictor = BlockFramePredictor(cfg) if cfg.predictor_frame == "block" else Predictor(cfg)
        # weight of the block's channel in the planning cost, per keypoint (1 / the predictor's 1-step
        # error on training windows, set after training: hwm.pusht.training.predictability_weights) or
        # one for the pose; ones = the plain distance, zeros = the agent alone
        self.register_buffer("kp_weight", torch.ones(1 if pose else cfg.keypoints))
        # (2, action_dim): the lowest and highest env action the planners may send it, where its training
        # data has them (set after training: hwm.training.action_box); [-1, 1] = the env's whole box
        self.register_buffer("action_box", torch.tensor([[-1.0] * cfg.action_dim, [1.0] * cfg.action_dim]))

    def encode(self, obs: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> torch.Tensor:
        """obs (B, H, W, 3) uint8, qpos (B, >=2), qvel (B, 2) -> z (B, D)."""
        return torch.cat([self.encoder(obs), proprio(qpos, qvel)], dim=1)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z0 (B, D), actions (B, T, fs * 2) -> z_1..z_T (B, T, D)."""
        return autoregressive(self.predictor, z0, actions)

    def cost(self, states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        """states (M, T, D), z_goal (M, D) -> (M,), summed over the predicted steps (the sooner, the
        cheaper; a final-step cost lets MPC postpone the goal: hwm.pusht.oracles).
        pose: the success test's scaled distance on the learned pose (the simulator row's cost, so
        the two rows differ by the model alone); keypoints: squared keypoint distance, each keypoint
        weighted by `kp_weight`, + the weighted agent-xy distance to the goal."""
        if self.cfg.encoder == "pose":
            return pose_distance(states, z_goal, self.kp_weight[0], self.cfg.agent_weight, TABLE_HALF,
                                 SUCCESS_POS, SUCCESS_ANGLE).sum(1)
        k2 = 2 * self.cfg.keypoints
        err = (states[..., : k2 + 2] - z_goal[:, None, : k2 + 2]) ** 2
        kp = (err[..., :k2].reshape(*err.shape[:-1], -1, 2).sum(-1) * self.kp_weight).sum(-1)
        return (kp + self.cfg.agent_weight * err[..., k2:].sum(-1)).sum(1)


def autoencoder_loss(model: PushTWM, obs: torch.Tensor, qpos: torch.Tensor, std_coeff: float = 0.0,
                     std_target: float = 0.2, sep_coeff: float = 0.0, sep_sigma: float = 0.1,
                     fg_weight: float = 1.0, table_coeff: float = 0.0) -> tuple[torch.Tensor, dict]:
    """obs (B, H, W, 3) uint8, qpos (B, 5) -> (loss, terms).

    recon: MSE of the redrawn frame.
    std:   hinge on each keypoint coordinate's std over the batch (VICReg's variance term): a
           keypoint parked on a static spot (a wall, a corner) varies by nothing, draws nothing
           the decoder's bias could not, and gets no reconstruction gradient; this moves it.
    sep:   keypoints repel within a frame (Gaussian of their distance), so they spread over the
           T's parts instead of all sitting on its centre, which fixes its position but not its angle.
    table: each heatmap's probability mass on the empty (white) table, read from the frame itself
           (no labels): two of three trainings parked most keypoints there, where they jitter and
           follow nothing (docs/experiments.md); this pulls them onto drawn bodies (the block, the
           agent, the walls; the std hinge moves them off the static walls).
    """
    S = model.cfg.recon_size
    target = F.interpolate(obs.permute(0, 3, 1, 2).float() / 255.0, size=(S, S), mode="area")
    p, logits = model.encoder(obs, with_logits=True)
    # pixels off the white table weigh fg_weight: the T covers 2% of the frame, and its angle
    # moves a fraction of those, too little of a plain MSE to be learned in minutes (measured)
    weight = 1 + (fg_weight - 1) * (target.min(dim=1, keepdim=True).values < 0.95).float()
    recon = (weight * (model.decoder(p, qpos[:, :2] / TABLE_HALF - 1) - target) ** 2).mean()
    std, sep = spread_terms(p, std_target, sep_sigma)
    s = logits.shape[-1]
    empty = (F.interpolate(obs.permute(0, 3, 1, 2).float() / 255.0, size=(s, s), mode="area").min(dim=1).values > 0.95)
    prob = torch.softmax(logits.flatten(2), dim=2)  # (B, K, s*s)
    table = (prob * empty.flatten(1)[:, None].float()).sum(-1).mean()
    loss = recon + std_coeff * std + sep_coeff * sep + table_coeff * table
    return loss, {"recon": recon.detach(), "std": std.detach(), "sep": sep.detach(), "table": table.detach()}


def rollout_loss(model: PushTWM, z: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """z (B, T+1, D) encoded (frozen encoder), actions (B, T, fs * 2) -> rollout MSE from z_0, and
    the same MSE of "nothing moves" (the copy baseline the predictor must beat)."""
    z_hat = model.rollout(z[:, 0], actions)
    k2 = model.cfg.block_dims
    err = (z_hat - z[:, 1:]) ** 2
    loss = err.mean()
    copy = ((z[:, :1] - z[:, 1:]) ** 2)
    return loss, {"block": err[..., :k2].mean().detach(), "proprio": err[..., k2:].mean().detach(),
                  "copy_block": copy[..., :k2].mean().detach()}


def save_pusht_wm(path, model: PushTWM, meta: dict | None = None) -> None:
    save_model(path, model, meta)


def load_pusht_wm(path) -> tuple[PushTWM, dict]:
    return load_model(path, lambda d: PushTWM(PushTWMConfig.from_dict(d)))
