"""The HWM high level for the Franka (paper §4.1), over the frozen learned low level's state
(hwm.franka.wm): a 4-D macro-action encoder over the measured end-effector and gripper changes
between two waypoints, and a predictor of the next waypoint's latent, trained on segments of
N = 3 waypoints with a random middle one (the paper's Franka recipe). The model is the families'
shared one (hwm.models.macro.MacroWM); this file holds its Franka config.

`action_mode: delta` is the paper's delta-pose baseline: the high-level action is the chunk's
summed end-effector displacement and gripper change (4-D, no encoder to learn), the predictor the same.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from hwm.franka.wm import FrankaWMConfig
from hwm.models.common import load_model, save_model
from hwm.models.macro import MacroWM


@dataclass
class FrankaHighConfig:
    low_json: str  # the low level's FrankaWMConfig (the state space)
    waypoints: int = 3  # N: the segment's ends and a random middle one
    min_gap: int = 4  # actions between waypoints, at least (0.8 s)
    max_gap: int = 12  # ... at most (2.4 s: a segment spans up to 24 actions, a grasp or a carry)
    macro_dim: int = 4  # the paper's
    encoder_hidden: tuple = (128, 128)
    hidden: int = 256
    depth: int = 3
    action_mode: str = "macro"  # "macro" (a learned A_psi) or "delta" (the summed delta pose: the paper's baseline)

    @property
    def low(self) -> FrankaWMConfig:
        return FrankaWMConfig.from_dict(json.loads(self.low_json))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "FrankaHighConfig":
        return cls(**{**d, "encoder_hidden": tuple(d["encoder_hidden"])})


ACTION_MODES = ("macro", "delta")


class FrankaHWM(MacroWM):
    def __init__(self, cfg: FrankaHighConfig):
        if cfg.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {cfg.action_mode!r}")
        if cfg.action_mode == "delta" and cfg.macro_dim != 4:
            raise ValueError(f"the delta pose has 4 dimensions (dx, dy, dz, gripper), not macro_dim = {cfg.macro_dim}")
        low = cfg.low
        super().__init__(cfg, low.state_dim, low.action_dim)

    def macro_actions(self, chunks, mask, starts=None):
        """chunks (B, N, max_gap, 4) zero-padded -> (B, N, 4): the learned A_psi, or the delta pose (the
        chunk's summed actions, / max_gap so that a full-speed chunk reads about 1)."""
        if self.cfg.action_mode == "delta":
            return chunks.sum(dim=2) / self.cfg.max_gap
        return super().macro_actions(chunks, mask)


def save_franka_hwm(path, model: FrankaHWM, meta: dict | None = None) -> None:
    save_model(path, model, meta)


def load_franka_hwm(path) -> tuple[FrankaHWM, dict]:
    return load_model(path, lambda d: FrankaHWM(FrankaHighConfig.from_dict(d)))
