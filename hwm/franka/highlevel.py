"""The HWM high level for the Franka (paper §4.1), over the frozen learned low level's state
(hwm.franka.wm): a 4-D macro-action encoder over the measured end-effector and gripper changes
between two waypoints, and a predictor of the next waypoint's latent, trained on segments of
N = 3 waypoints with a random middle one (the paper's Franka recipe). The model is the families'
shared one (hwm.models.macro.MacroWM); this file holds its Franka config.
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

    @property
    def low(self) -> FrankaWMConfig:
        return FrankaWMConfig.from_dict(json.loads(self.low_json))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "FrankaHighConfig":
        return cls(**{**d, "encoder_hidden": tuple(d["encoder_hidden"])})


class FrankaHWM(MacroWM):
    def __init__(self, cfg: FrankaHighConfig):
        low = cfg.low
        super().__init__(cfg, low.state_dim, low.action_dim)


def save_franka_hwm(path, model: FrankaHWM, meta: dict | None = None) -> None:
    save_model(path, model, meta)


def load_franka_hwm(path) -> tuple[FrankaHWM, dict]:
    return load_model(path, lambda d: FrankaHWM(FrankaHighConfig.from_dict(d)))
