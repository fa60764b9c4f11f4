"""A pose autoencoder for Push-T: the block's position and angle from pixels, without labels.

Why: the keypoint autoencoder (hwm.pusht.wm) read the block to 11-20 units and 11-23° on
held-out frames, about the success test's 20 units and 20°, and its keypoints jittered on the
empty table; the same predictor trained on the simulator's state plans the block well (flat
83% at d = 25 against 63% for moving the agent alone, docs/experiments.md 2026-12-18 late). So
the latent here is the pose itself, learned from frames:

    position  c = soft-argmax of one heatmap over trunk features        (B, 2), [-1, 1], x right, y down
    angle     u = CNN(crop of the frame around c) / |.|                 (B, 2) = (cos, sin)
    pose      [c | u]                                                   (B, 4)

    decoder(pose, agent xy) = a learned RGBA template of the block, drawn at c turned by u
        (grid_sample: rigid), over a learned background, beside a learned agent sprite at the
        agent's known position -> the frame at recon_size²

Two self-supervised terms train it (hwm.pusht.pose.pose_loss): the frame's reconstruction
(it fixes what c and u mean: the template must land on the block) and rotation equivariance of
the angle head: the crop turned by φ must read u turned back by φ. Without the second, the angle
head and a round template can settle into "no angle" (a disc rotated is a disc); with it, no
constant answer fits and the head must measure the crop's orientation. The only prior is the
scene's: one rigid body besides the agent, whose position is proprioception.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from hwm.models.common import soft_argmax


def _conv(c_in: int, c_out: int, k: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, k, stride, k // 2), nn.GroupNorm(max(1, c_out // 4), c_out), nn.ReLU()]


def rotation(u: torch.Tensor) -> torch.Tensor:
    """u (B, 2) = (cos, sin) -> R (B, 2, 2), block frame -> table frame."""
    c, s = u[:, 0], u[:, 1]
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def pixel_grid(n: int, half: float, device=None) -> torch.Tensor:
    """Pixel centres of an n × n grid spanning [-half, half]² -> (n, n, 2), x right, y down."""
    g = ((torch.arange(n, device=device) + 0.5) / n * 2 - 1) * half
    gy, gx = torch.meshgrid(g, g, indexing="ij")
    return torch.stack([gx, gy], -1)


class PoseEncoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.crop_half, self.crop_px = cfg.crop_half, cfg.crop_px
        self.trunk = nn.Sequential(*_conv(3, 16, 5, 2), *_conv(16, 32, 3, 1))  # 64² -> 32²
        self.heat = nn.Conv2d(32, 1, 1)
        self.heat_gain = nn.Parameter(torch.tensor(float(cfg.heat_gain)))
        side = cfg.crop_px // 4
        self.angle = nn.Sequential(*_conv(3, 16, 3, 1), *_conv(16, 32, 3, 2), *_conv(32, 32, 3, 2), nn.Flatten(),
                                   nn.Linear(32 * side * side, 64), nn.ReLU(), nn.Linear(64, 2))

    def crop(self, x: torch.Tensor, centre: torch.Tensor, turn: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, 3, S, S), centre (B, 2) in [-1, 1] -> (B, 3, crop_px, crop_px); turn (B, 2) unit
        turns the crop's axes (its content then shows the block turned by -turn)."""
        p = pixel_grid(self.crop_px, self.crop_half, x.device)[None].expand(len(x), -1, -1, -1)
        if turn is not None:
            p = torch.einsum("bij,bhwj->bhwi", rotation(turn), p)
        return F.grid_sample(x, p + centre[:, None, None], align_corners=False, padding_mode="border")

    def forward(self, obs: torch.Tensor, with_frame: bool = False):
        """obs (B, S, S, 3) uint8 -> pose (B, 4) = [x, y in [-1, 1] (x right, y down) | cos, sin]
        [, the normalised frame (B, 3, S, S)]."""
        x = obs.permute(0, 3, 1, 2).float() / 255.0 - 0.5
        p, _ = soft_argmax(self.heat_gain * self.heat(self.trunk(x)), 1.0)  # y up
        c = p[:, 0] * torch.tensor([1.0, -1.0], device=p.device)
        pose = torch.cat([c, unit(self.angle(self.crop(x, c.detach())))], dim=1)
        return (pose, x) if with_frame else pose


class SpriteDecoder(nn.Module):
    """(pose (B, 4), agent xy (B, 2) in [-1, 1]) -> the frame (B, 3, n, n) in [0, 1], n = recon_size."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        n, m = cfg.template_px, cfg.agent_px
        r2 = (pixel_grid(n, 1.0) ** 2).sum(-1)
        self.template = nn.Parameter(torch.cat([torch.zeros(3, n, n), (2.0 - 8 * r2)[None]]))  # RGB, alpha logit: a disc
        self.agent = nn.Parameter(torch.cat([torch.zeros(3, m, m), (3.0 - 6 * (pixel_grid(m, 1.0) ** 2).sum(-1))[None]]))
        self.background = nn.Parameter(torch.full((3, 16, 16), 2.0))  # sigmoid(2) ~ the white table

    @staticmethod
    def _paint(canvas, sprite, local):
        """Composite `sprite` (4, h, w) sampled at `local` (B, n, n, 2) sprite coordinates over canvas."""
        s = F.grid_sample(sprite[None].expand(len(local), -1, -1, -1), local, align_corners=False)
        a = torch.sigmoid(s[:, 3:]) * (local.abs().amax(-1) < 1)[:, None]
        return a * torch.sigmoid(s[:, :3]) + (1 - a) * canvas

    def forward(self, pose: torch.Tensor, agent_xy: torch.Tensor) -> torch.Tensor:
        B, n = len(pose), self.cfg.recon_size
        P = pixel_grid(n, 1.0, pose.device)[None].expand(B, -1, -1, -1)  # output pixels in table [-1, 1]
        bg = F.interpolate(self.background[None], size=(n, n), mode="bilinear", align_corners=False)
        out = torch.sigmoid(bg).expand(B, -1, -1, -1)
        out = self._paint(out, self.agent, (P - agent_xy[:, None, None]) / self.cfg.agent_half)
        local = torch.einsum("bji,bhwj->bhwi", rotation(pose[:, 2:4]), P - pose[:, None, None, :2])  # R^T (P - c)
        return self._paint(out, self.template, local / self.cfg.template_half)  # the block is drawn over the agent


def pose_loss(model, obs: torch.Tensor, qpos: torch.Tensor, turn_angle: torch.Tensor, fg_weight: float = 20.0,
              eq_coeff: float = 1.0, search: int = 24, pull_coeff: float = 1.0) -> tuple[torch.Tensor, dict]:
    """obs (B, S, S, 3) uint8, qpos (B, 5), turn_angle (B,) radians (drawn by the caller, so a
    training step is a function of its seed) -> (loss, terms).

    recon:  MSE of the redrawn frame, pixels off the white table weighted fg_weight (the T covers
            2% of the frame; the keypoint model's measured reason, hwm.pusht.wm).
    search: rotational search, as cryo-EM aligns images to a class average: the template is drawn
            at `search` angles around the block's position, the angle that redraws the frame best
            draws the reconstruction and is the angle head's target (squared distance of unit
            vectors). Regressing the angle through the reconstruction alone settled, for two of
            three training seeds, on a reading the template could not use (R of the angle error
            0.23-0.31: docs/experiments.md); the search starts any asymmetry of the template on
            its way and the template sharpens around it. 0: the head's own angle draws it.
    eq:     the angle read from the crop turned by φ, turned back by φ, against the angle read
            from the plain crop: the head measures the crop's orientation, whatever the frame.
    pull:   squared distance of the heatmap's position to the centroid of the frame's drawn
            pixels off the agent and the walls (drawn_centroid). Without it the heatmap of some
            initialisations never found the block (recon stuck at 0.043, 194 units off: then no
            angle redraws the frame); with it 2 of 2 such seeds found it by step 100
            (docs/experiments.md). The caller anneals it to 0 so the template places the pose."""
    enc, dec = model.encoder, model.decoder
    S = model.cfg.recon_size
    pose, x = enc(obs, with_frame=True)
    target = F.interpolate(obs.permute(0, 3, 1, 2).float() / 255.0, size=(S, S), mode="area")
    weight = 1 + (fg_weight - 1) * (target.min(dim=1, keepdim=True).values < 0.95).float()
    agent = qpos[:, :2] / 256.0 - 1
    terms = {}
    if search:
        best = best_angle(dec, pose[:, :2].detach(), agent, target, weight, search)  # (B, 2)
        terms["search"] = ((pose[:, 2:4] - best) ** 2).sum(1).mean()
        drawn = torch.cat([pose[:, :2], best], dim=1)
    else:
        drawn = pose
    terms["recon"] = (weight * (dec(drawn, agent) - target) ** 2).mean()
    turn = torch.stack([torch.cos(turn_angle), torch.sin(turn_angle)], dim=1).to(x.dtype)
    turned = unit(enc.angle(enc.crop(x, pose[:, :2].detach(), turn)))
    terms["eq"] = ((torch.einsum("bij,bj->bi", rotation(turn), turned) - pose[:, 2:4]) ** 2).sum(1).mean()
    loss = terms["recon"] + eq_coeff * terms["eq"] + terms.get("search", 0.0)
    if pull_coeff:
        terms["pull"] = ((pose[:, :2] - drawn_centroid(target, agent)) ** 2).sum(1).mean()
        loss = loss + pull_coeff * terms["pull"]
    return loss, {k: v.detach() for k, v in terms.items()}


@torch.no_grad()
def drawn_centroid(target: torch.Tensor, agent: torch.Tensor, agent_half: float = 0.12, border_px: int = 2) -> torch.Tensor:
    """The centroid (B, 2) in [-1, 1] of the pixels of `target` (B, 3, S, S) that are not table
    white, leaving out a disc of radius agent_half around the agent (B, 2) and the walls'
    border_px-wide frame: where the block is, up to the parts the agent covers."""
    S = target.shape[-1]
    P = pixel_grid(S, 1.0, target.device)  # (S, S, 2)
    drawn = (target.min(dim=1).values < 0.95).float()  # (B, S, S)
    inside = (P.abs().amax(-1) < 1 - 2 * border_px / S).float()
    off_agent = ((P[None] - agent[:, None, None]).norm(dim=-1) > agent_half).float()
    m = drawn * inside * off_agent
    total = m.sum((1, 2)).clamp_min(1.0)[:, None]
    return torch.einsum("bhw,hwi->bi", m, P) / total


@torch.no_grad()
def best_angle(dec: SpriteDecoder, centre: torch.Tensor, agent: torch.Tensor, target: torch.Tensor,
               weight: torch.Tensor, k: int) -> torch.Tensor:
    """The unit vector of the k evenly spaced angles whose drawing of the frame at `centre` is
    closest to `target` (B, 3, S, S), weighted as the reconstruction -> (B, 2)."""
    B = len(centre)
    a = torch.arange(k, device=centre.device, dtype=centre.dtype) * (2 * torch.pi / k)
    u = torch.stack([torch.cos(a), torch.sin(a)], dim=1)  # (k, 2)
    cand = torch.cat([centre[:, None].expand(-1, k, -1), u[None].expand(B, -1, -1)], dim=2).reshape(B * k, 4)
    img = dec(cand, agent.repeat_interleave(k, 0)).view(B, k, *target.shape[1:])
    err = (weight[:, None] * (img - target[:, None]) ** 2).flatten(2).mean(2)  # (B, k)
    return u[err.argmin(dim=1)]


def pose_distance(states: torch.Tensor, z_goal: torch.Tensor, block_weight: torch.Tensor | float,
                  agent_weight: float, table_half: float, pos_scale: float, angle_scale: float) -> torch.Tensor:
    """states (M, T, D), z_goal (M, D) over [block x, y, cos, sin | agent x, y | ...] -> (M, T):
    the success test's distance (hwm.pusht.oracles.scaled_distance) read from the learned
    pose: position error (agent and block, one norm, in table units) / pos_scale + the angle
    error / angle_scale. block_weight 0 leaves the agent's distance alone (the agent-only row)."""
    d = states[..., :6] - z_goal[:, None, :6]
    pos = (block_weight * d[..., :2].pow(2).sum(-1) + agent_weight * d[..., 4:6].pow(2).sum(-1)).sqrt()
    u, g = states[..., 2:4], z_goal[:, None, 2:4]
    angle = torch.atan2(u[..., 1] * g[..., 0] - u[..., 0] * g[..., 1], (u * g).sum(-1)).abs()
    return pos * table_half / pos_scale + block_weight * angle / angle_scale

