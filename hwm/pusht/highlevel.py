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
from types import SimpleNamespace
from dataclasses import asdict, dataclass

from hwm.models.common import load_model, save_model
from hwm.models.macro import MacroWM
from hwm.pusht.wm import BlockFramePredictor, PushTWMConfig, to_block_frame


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
    code_norm: str = "layernorm"  # A_psi's output: "layernorm" (the released code's) or "none" (hwm.models.macro)
    frame: str = "table"  # "block": A_psi reads each chunk in the block's frame at its start and F2 predicts in
    # the block's frame (the low level's pose latent only: hwm.pusht.wm.BlockFramePredictor)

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
        if cfg.frame not in ("table", "block") or (cfg.frame == "block" and low.encoder != "pose"):
            raise ValueError(f"the high level's frame must be 'table', or 'block' over the pose encoder; got "
                             f"{cfg.frame!r} over {low.encoder!r}")
        if cfg.frame == "block":
            self.predictor = BlockFramePredictor(SimpleNamespace(frameskip=0, hidden=cfg.hidden, depth=cfg.depth),
                                                 cond_dim=cfg.macro_dim)

    def macro_actions(self, chunks, mask, starts=None):
        """chunks (B, N, max_gap, 2) table-frame env actions; block frame: turned into the block's frame
        of each chunk's start state (B, N, D), so a macro-action means the same push at every pose."""
        if self.cfg.frame == "block":
            if starts is None:
                raise ValueError("a block-frame high level reads its chunks from their start states; pass starts")
            B, N, G, A = chunks.shape
            u = starts[..., 2:4].reshape(B * N, 2)
            chunks = to_block_frame(u, chunks.reshape(B * N, G, A)).view(B, N, G, A)
        return super().macro_actions(chunks, mask)


def save_pusht_hwm(path, model: PushTHWM, meta: dict | None = None) -> None:
    save_model(path, model, meta)  # code_low / code_high are buffers: saved with the weights


def load_pusht_hwm(path) -> tuple[PushTHWM, dict]:
    return load_model(path, lambda d: PushTHWM(PushTHighConfig.from_dict(d)))
