"""HWM high-level world model: macro-action encoder A_psi and high-level predictor F^(2).

Both live in the frozen low-level model's state space z = [obs latent (C), velocity planes (P)].
A_psi: a chunk of `chunk_len` normalised primitive actions (flattened) -> MLP (ReLU) -> first
`macro_dim` outputs -> LayerNorm; deterministic. F^(2): macro-action -> MLP -> broadcast planes,
concatenated with the state, five 5x5 convs (GN+ReLU between), residual; autoregressive over
the waypoints.

`paper` config: 115,770 live parameters = 112,402 (convs + GN) + 1,096 (macro-action MLP in
F^(2)) + 2,272 (A_psi). The paper's "182k" adds a LayerNorm over (18, 43, 43) = 66,564 that the
released model declares but never calls; it is not built here.

Ablations (params of the config): `action_mode = "concat"` feeds the flattened primitive chunk
straight to F^(2) (no A_psi); `variable_spacing` zero-pads shorter chunks to `chunk_len` and
appends a validity mask to A_psi's input (waypoint spacing random, as for Push-T / Franka).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn as nn

from hwm.models.common import MacroActionEncoder, autoregressive, load_state_arrays, state_arrays
from hwm.maze.pldm import PLDMConfig


@dataclass
class HWMConfig:
    state_channels: int = 18  # C + P of the low-level state (16 + 2 in the paper config)
    obs_channels: int = 16  # C: channels the loss / planning cost compare
    action_dim: int = 2  # primitive action dimension
    chunk_len: int = 10  # primitive actions per macro-action (the waypoint stride; the max if variable)
    macro_dim: int = 8  # macro-action dimension
    action_mode: str = "macro"  # "macro" (learned A_psi) or "concat" (flattened primitive actions)
    variable_spacing: bool = False  # A_psi also sees a (chunk_len,) validity mask of padded chunks
    encoder_hidden: tuple = (32, 32)  # A_psi hidden widths
    encoder_out: int = 16  # A_psi MLP output; the first macro_dim are kept (released code)
    macro_mlp_hidden: int = 64  # F^(2)'s macro-action MLP hidden width
    macro_planes: int = 8  # macro-action planes broadcast into F^(2)
    conv_channels: tuple = (32, 32, 32, 32)  # hidden convs of F^(2); the last conv maps to state
    kernel: int = 5
    channels_per_group: int = 4  # GroupNorm(C / 4)
    zero_init: bool = False  # zero-init the last conv: F^(2) starts as "the latent stays the same"
    # "conv" (the paper's, over a spatial latent) or "keypoint" (an MLP over the keypoint state of
    # hwm.maze.keypoint; `keypoint_json` is that low level's config)
    predictor: str = "conv"
    keypoint_json: str = ""
    glimpse_span: float = 2.5  # keypoint predictor: map glimpse half-width (a macro-step moves <= 2 cells)
    glimpse: int = 11  # keypoint predictor: glimpse grid side (0.5-cell spacing over +-2.5 cells: walls are 1 cell)
    hidden: int = 256  # keypoint predictor: MLP width
    depth: int = 3  # keypoint predictor: MLP hidden layers
    dp_scale: float = 2.5  # keypoint predictor: scale of the position output
    substeps: int = 1  # keypoint predictor: the macro-step's move integrated in this many map-aware pieces

    @property
    def chunk_input_dim(self) -> int:
        return self.chunk_len * self.action_dim + (self.chunk_len if self.variable_spacing else 0)

    @property
    def code_dim(self) -> int:  # what F^(2) is conditioned on (and the planner samples)
        return self.macro_dim if self.action_mode == "macro" else self.chunk_len * self.action_dim

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "HWMConfig":
        d = {"substeps": 1, **d}  # older models: one step
        d["encoder_hidden"] = tuple(d["encoder_hidden"])
        d["conv_channels"] = tuple(d["conv_channels"])
        return cls(**d)


def config_for(low: PLDMConfig, **overrides) -> HWMConfig:
    """High-level config over a given low-level state space (paper: 18 = 16 + 2 channels)."""
    return HWMConfig(state_channels=low.state_channels, obs_channels=low.latent_channels,
                     action_dim=low.action_dim, **overrides)


def keypoint_config(low, **overrides) -> HWMConfig:
    """Over the keypoint low level (hwm.maze.keypoint): an MLP predictor with a wider glimpse."""
    return HWMConfig(state_channels=low.state_dim, obs_channels=low.latent_channels, action_dim=low.action_dim,
                     predictor="keypoint", keypoint_json=low.to_json(), **overrides)


def paper_config(**overrides) -> HWMConfig:
    return HWMConfig(**overrides)


def cpu_config(low: PLDMConfig, **overrides) -> HWMConfig:
    """Over the CPU low-level state (8 + 2 channels at 16x16): 3x3 convs of width 32 (a 5x5 conv
    at 16x16 sees a third of the maze per layer already; 3x3 keeps it ~3x cheaper) and a
    zero-initialised last conv, as the CPU low-level predictor."""
    overrides.setdefault("kernel", 3)
    overrides.setdefault("zero_init", True)
    return config_for(low, **overrides)



class HighLevelPredictor(nn.Module):
    """F^(2): z (B, C+P, h, w), code (B, code_dim) -> z_next (B, C+P, h, w)."""

    def __init__(self, cfg: HWMConfig):
        super().__init__()
        self.macro_mlp = nn.Sequential(
            nn.Linear(cfg.code_dim, cfg.macro_mlp_hidden), nn.ReLU(), nn.Linear(cfg.macro_mlp_hidden, cfg.macro_planes)
        )
        layers: list[nn.Module] = []
        c_in = cfg.state_channels + cfg.macro_planes
        for c_out in cfg.conv_channels:
            layers += [nn.Conv2d(c_in, c_out, cfg.kernel, 1, cfg.kernel // 2),
                       nn.GroupNorm(max(1, c_out // cfg.channels_per_group), c_out), nn.ReLU()]
            c_in = c_out
        layers.append(nn.Conv2d(c_in, cfg.state_channels, cfg.kernel, 1, cfg.kernel // 2))
        self.net = nn.Sequential(*layers)
        if cfg.zero_init:
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

    def forward(self, z: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        B, _, h, w = z.shape
        planes = self.macro_mlp(code)[:, :, None, None].expand(B, -1, h, w)  # (B, macro_planes, h, w)
        return z + self.net(torch.cat([z, planes], dim=1))


class HWM(nn.Module):
    def __init__(self, cfg: HWMConfig):
        super().__init__()
        self.cfg = cfg
        self.action_encoder = MacroActionEncoder(cfg.chunk_input_dim, cfg.encoder_hidden, cfg.encoder_out, cfg.macro_dim) if cfg.action_mode == "macro" else None
        if cfg.predictor == "keypoint":
            from hwm.maze.keypoint import KeypointConfig, KeypointPredictor

            low = KeypointConfig.from_dict(json.loads(cfg.keypoint_json))
            self.predictor = KeypointPredictor(low, cond_dim=cfg.code_dim, dp_scale=cfg.dp_scale,
                                               glimpse_span=cfg.glimpse_span, glimpse_side=cfg.glimpse,
                                               hidden=cfg.hidden, depth=cfg.depth, substeps=cfg.substeps)
        else:
            self.predictor = HighLevelPredictor(cfg)
        # per-dimension 2nd-98th percentile of training codes (set after training)
        self.register_buffer("code_low", torch.full((cfg.code_dim,), -float("inf")))
        self.register_buffer("code_high", torch.full((cfg.code_dim,), float("inf")))

    def macro_actions(self, chunks: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """chunks (B, N, chunk_len, A) normalised (zero-padded), mask (B, N, chunk_len) -> (B, N, code_dim)."""
        B, N = chunks.shape[:2]
        flat = chunks.reshape(B * N, -1)  # (B*N, chunk_len*A)
        if self.action_encoder is None:
            return flat.reshape(B, N, -1)
        if self.cfg.variable_spacing:
            if mask is None:
                mask = torch.ones(B, N, self.cfg.chunk_len, device=chunks.device)
            flat = torch.cat([flat, mask.reshape(B * N, -1).to(flat.dtype)], dim=1)
        return self.action_encoder(flat).reshape(B, N, -1)

    def predict(self, z: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """z (B, C+P, h, w), code (B, code_dim) -> next waypoint state."""
        return self.predictor(z, code)

    def rollout(self, z0: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """z0 (B, *S), codes (B, N, code_dim) -> (B, N, *S); S = (C+P, h, w) or the keypoint state."""
        return autoregressive(self.predict, z0, codes)


def waypoint_batch(batch: dict, low, n_waypoints: int, stride: int, spacing, device) -> tuple:
    """Training examples of the high level from one window batch of the low level's data.

    batch: obs (B, L, H, W, 3) uint8, qvel (B, L, 2), action (B, L-1, A) raw; spacing (B, N) env
    steps between waypoints (None: every `stride`). Returns the frozen low level's latents of the
    waypoints z (B, N+1, C+P, h, w), the action chunks between them (B, N, stride, A), normalised
    and zero-padded, and their mask (B, N, stride)."""
    B = batch["obs"].shape[0]
    if spacing is None:
        spacing = np.full((B, n_waypoints), stride)
    idx = np.concatenate([np.zeros((B, 1), int), np.cumsum(spacing, axis=1)], axis=1)  # (B, N+1)
    rows = np.arange(B)[:, None]
    obs = torch.from_numpy(batch["obs"][rows, idx]).to(device)  # (B, N+1, H, W, 3)
    vel = torch.from_numpy(batch["qvel"][rows, idx]).to(device)
    act = low.normalize_action(torch.from_numpy(batch["action"]).to(device))  # (B, L-1, A)
    if (spacing == stride).all():
        chunks = act[:, : n_waypoints * stride].reshape(B, n_waypoints, stride, -1)
        mask = torch.ones(B, n_waypoints, stride, device=device)
    else:
        chunks = torch.zeros(B, n_waypoints, stride, act.shape[-1], device=device)
        mask = torch.zeros(B, n_waypoints, stride, device=device)
        for i in range(B):  # chunk n holds actions idx[n] .. idx[n+1]-1, zero-padded
            for n in range(n_waypoints):
                s, e = idx[i, n], idx[i, n + 1]
                chunks[i, n, : e - s] = act[i, s:e]
                mask[i, n, : e - s] = 1
    with torch.no_grad():
        z = low.encode(low.normalize_obs(obs.flatten(0, 1)), low.normalize_vel(vel.flatten(0, 1)))
    return z.unflatten(0, (B, n_waypoints + 1)), chunks, mask


def save_hwm(path, model: HWM, meta: dict | None = None) -> None:
    arrays = state_arrays(model, "w/")
    arrays["config_json"] = np.array(model.cfg.to_json())
    arrays["meta_json"] = np.array(json.dumps(meta or {}, sort_keys=True))
    arrays["macro_low"] = model.code_low.cpu().numpy()  # duplicated at top level for planners
    arrays["macro_high"] = model.code_high.cpu().numpy()
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load_hwm(path, map_location: str = "cpu") -> tuple[HWM, dict]:
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    model = HWM(HWMConfig.from_dict(json.loads(str(arrays["config_json"]))))
    load_state_arrays(model, arrays, "w/")
    return model.to(map_location).eval(), json.loads(str(arrays["meta_json"]))
