"""The HWM high level for Push-T, over the frozen low level's state (hwm.pusht.wm).

Paper (appendix, Push-T): training segments of 25-70 steps, N = 5 waypoints each, macro-actions
of dimension 4 from an action encoder over the primitive chunk between two waypoints. Here:

    A_psi: chunk (B, max_gap, 2) zero-padded + validity mask (B, max_gap) -> MLP -> LayerNorm -> (B, 4)
    F2:    z (B, D), macro-action (B, 4) -> z + MLP(z, l)   (the low level's predictor shape, wider)
    (hwm.models.macro.MacroWM, the families' shared high level; its training: train_macro)

Waypoint gaps are drawn uniformly in [min_gap, max_gap] env steps (4 gaps of 5-17: segments of
20-68 steps, the paper's 25-70).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from hwm.models.common import load_model, save_model
from hwm.models.macro import MacroWM
from hwm.pusht.wm import PushTWMConfig


@dataclass
class PushTHighConfig:
    low_json: str  # the low level's PushTWMConfig (the state space)
    waypoints: int = 5  # N waypoints per training segment (N - 1 macro-steps)
    min_gap: int = 5  # env steps between waypoints, at least
    max_gap: int = 17  # ... at most (A_psi's chunk length)
    macro_dim: int = 4  # the paper's Push-T macro-action dimension
    encoder_hidden: tuple = (128, 128)
    hidden: int = 512  # F2's MLP width (the paper scales the low level's ViT 25M -> 75M)
    depth: int = 3

    @property
    def low(self) -> PushTWMConfig:
        return PushTWMConfig.from_dict(json.loads(self.low_json))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "PushTHighConfig":
        return cls(**{**d, "encoder_hidden": tuple(d["encoder_hidden"])})


class PushTHWM(MacroWM):
    def __init__(self, cfg: PushTHighConfig):
        low = cfg.low
        super().__init__(cfg, low.state_dim, low.action_dim)


def save_pusht_hwm(path, model: PushTHWM, meta: dict | None = None) -> None:
    save_model(path, model, meta)  # code_low / code_high are buffers: saved with the weights


def load_pusht_hwm(path) -> tuple[PushTHWM, dict]:
    return load_model(path, lambda d: PushTHWM(PushTHighConfig.from_dict(d)))
