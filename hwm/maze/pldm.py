"""PLDM low-level latent world model (Sobal et al. 2025), as used by HWM for Diverse Maze.

Encoder: a small conv stack maps a normalised RGB frame to a spatial latent (C, h, w); the
normalised velocity is broadcast to P constant planes and concatenated, so the *state* is
(C + P, h, w). Predictor: the normalised action is broadcast to A planes, concatenated with the
state, three 3x3 convs, residual. Planning cost uses only the first C (observation) channels.

`paper` config = the released Diverse Maze model (98x98 input, latent 16x43x43):
encoder 33,296 and predictor 20,370 parameters. `cpu` config = 64x64 input, latent 8x16x16
(see `cpu_config` for the parameter count and why).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hwm.models.common import autoregressive, load_state_arrays, state_arrays
from hwm.maze.normalization import Normalization, default_stats


@dataclass
class PLDMConfig:
    image_size: int = 98  # square input frames (H = W)
    in_channels: int = 3  # RGB
    # encoder conv stack, one (out_channels, kernel, stride, padding) per layer; GroupNorm+ReLU
    # after every layer but the last, whose out_channels is the latent channel count C
    encoder_layers: tuple = ((16, 5, 1, 0), (32, 5, 2, 0), (32, 3, 1, 0), (32, 3, 1, 1), (16, 1, 1, 0))
    proprio_dim: int = 2  # velocity (vx, vy), broadcast to this many planes
    action_dim: int = 2  # primitive action, broadcast to this many planes
    predictor_hidden: int = 32  # channels of the predictor's hidden convs
    predictor_depth: int = 3  # number of 3x3 convs in the predictor
    predictor_kernel: int = 3
    channels_per_group: int = 4  # GroupNorm(C / 4) as in the released code
    # fixed (not learned) Gaussian blur of the encoder output, std in latent pixels; 0 = off
    # (paper). Spreads the agent's features so the latent cost keeps rising with distance.
    latent_blur: float = 0.0
    # zero-init the predictor's last conv so it starts as "the latent stays the same" and only
    # learns the change (the paper's code uses the default init: False)
    predictor_zero_init: bool = False

    @property
    def latent_channels(self) -> int:  # C: observation channels of the state
        return self.encoder_layers[-1][0]

    @property
    def state_channels(self) -> int:  # C + P: observation + velocity planes
        return self.latent_channels + self.proprio_dim

    @property
    def latent_size(self) -> int:  # h = w
        s = self.image_size
        for _, k, stride, pad in self.encoder_layers:
            s = (s + 2 * pad - k) // stride + 1
        return s

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "PLDMConfig":
        d = dict(d)
        d["encoder_layers"] = tuple(tuple(int(v) for v in layer) for layer in d["encoder_layers"])
        return cls(**d)


def paper_config() -> PLDMConfig:
    """98x98 -> 16x43x43 (+2 velocity planes): encoder 33,296 + predictor 20,370 parameters."""
    return PLDMConfig()


def cpu_config() -> PLDMConfig:
    """64x64 -> 8x16x16 (+2 velocity planes), for the 2-core CPU profiles.

    Two stride-2 layers bring 64 px to 16 latent pixels (1.6 per maze cell); 8 channels keep
    the predictor ~60x cheaper per step than the paper's. Encoder 15,528 and predictor 15,754
    parameters (tests/test_pldm.py). Two changes make the small latent plannable (measured, see
    the train_pldm diagnostics): a fixed Gaussian blur (std 3 latent px ~ 1.9 cells) at the
    encoder output, so the planning cost keeps rising with grid distance instead of saturating
    after ~1 cell, and a zero-initialised predictor output, so short training starts from
    "the latent stays the same".
    """
    return PLDMConfig(
        image_size=64,
        encoder_layers=((16, 5, 2, 2), (32, 3, 2, 1), (32, 3, 1, 1), (8, 1, 1, 0)),
        latent_blur=3.0,
        predictor_zero_init=True,
    )


CONFIGS = {"paper": paper_config, "cpu": cpu_config}


def _group_norm(channels: int, per_group: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // per_group), channels)


class Encoder(nn.Module):
    def __init__(self, cfg: PLDMConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = cfg.in_channels
        for i, (c_out, k, stride, pad) in enumerate(cfg.encoder_layers):
            layers.append(nn.Conv2d(c_in, c_out, k, stride, pad))
            if i < len(cfg.encoder_layers) - 1:
                layers += [_group_norm(c_out, cfg.channels_per_group), nn.ReLU()]
            c_in = c_out
        self.net = nn.Sequential(*layers)
        self.blur_sigma = cfg.latent_blur
        if cfg.latent_blur > 0:  # separable Gaussian taps, a buffer (not a parameter, not saved)
            r = int(math.ceil(3 * cfg.latent_blur))
            x = torch.arange(-r, r + 1, dtype=torch.float32)
            taps = torch.exp(-(x**2) / (2 * cfg.latent_blur**2))
            self.register_buffer("blur_taps", taps / taps.sum(), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z = self.net(obs)  # (B, 3, H, W) -> (B, C, h, w)
        if self.blur_sigma > 0:
            C, r = z.shape[1], self.blur_taps.numel() // 2
            k = self.blur_taps.to(z.dtype)
            z = F.conv2d(z, k.view(1, 1, 1, -1).expand(C, 1, 1, -1), padding=(0, r), groups=C)  # along w
            z = F.conv2d(z, k.view(1, 1, -1, 1).expand(C, 1, -1, 1), padding=(r, 0), groups=C)  # along h
        return z


class Predictor(nn.Module):
    def __init__(self, cfg: PLDMConfig):
        super().__init__()
        k, hid = cfg.predictor_kernel, cfg.predictor_hidden
        layers: list[nn.Module] = []
        c_in = cfg.state_channels + cfg.action_dim
        for i in range(cfg.predictor_depth):
            last = i == cfg.predictor_depth - 1
            c_out = cfg.state_channels if last else hid
            layers.append(nn.Conv2d(c_in, c_out, k, 1, k // 2))
            if not last:
                layers += [_group_norm(c_out, cfg.channels_per_group), nn.ReLU()]
            c_in = c_out
        self.net = nn.Sequential(*layers)
        if cfg.predictor_zero_init:
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        B, _, h, w = state.shape  # (B, C+P, h, w)
        action_planes = action[:, :, None, None].expand(B, action.shape[1], h, w)  # (B, A, h, w)
        return state + self.net(torch.cat([state, action_planes], dim=1))  # residual



class PLDM(nn.Module, Normalization):
    """encode / predict / rollout over the state z = [encoder(obs), velocity planes]."""

    def __init__(self, cfg: PLDMConfig, stats: dict | None = None):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.predictor = Predictor(cfg)
        # normalisation stats (0-255 scale for obs), travel with the checkpoint
        self.stats = {k: [float(v) for v in vals] for k, vals in (stats or default_stats()).items()}

    @property
    def obs_channels(self) -> int:  # the planning cost uses z[:, :obs_channels]
        return self.cfg.latent_channels

    def encode(self, obs: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """obs (B, 3, H, W) normalised, proprio (B, P) normalised -> z (B, C+P, h, w)."""
        latent = self.encoder(obs)  # (B, C, h, w)
        B, _, h, w = latent.shape
        planes = proprio[:, :, None, None].expand(B, proprio.shape[1], h, w)  # (B, P, h, w)
        return torch.cat([latent, planes.to(latent.dtype)], dim=1)

    def predict(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """z (B, C+P, h, w), action (B, A) normalised -> z_next (B, C+P, h, w)."""
        return self.predictor(z, action)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z0 (B, C+P, h, w), actions (B, T, A) -> predicted z_1..z_T (B, T, C+P, h, w)."""
        return autoregressive(self.predict, z0, actions)




def save_pldm(path, model: PLDM, meta: dict | None = None, extra: dict[str, np.ndarray] | None = None) -> None:
    """Weights under 'w/...', config/stats/meta as JSON strings. np.savez (not compressed) keeps
    float32 bits exactly."""
    arrays = state_arrays(model, "w/")
    arrays["config_json"] = np.array(model.cfg.to_json())
    arrays["stats_json"] = np.array(json.dumps(model.stats, sort_keys=True))
    arrays["meta_json"] = np.array(json.dumps(meta or {}, sort_keys=True))
    arrays.update(extra or {})
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load_pldm(path, map_location: str = "cpu"):
    """-> (low-level model in eval mode, meta dict): a PLDM, or the keypoint variant
    (hwm.maze.keypoint) when the checkpoint's config says ``kind: keypoint``."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    raw = json.loads(str(arrays["config_json"]))
    if raw.get("kind") == "keypoint":
        from hwm.maze.keypoint import keypoint_from_arrays

        model, meta = keypoint_from_arrays(arrays)
        return model.to(map_location).eval(), meta
    cfg = PLDMConfig.from_dict(raw)
    model = PLDM(cfg, stats=json.loads(str(arrays["stats_json"])))
    load_state_arrays(model, arrays, "w/")
    return model.to(map_location).eval(), json.loads(str(arrays["meta_json"]))
