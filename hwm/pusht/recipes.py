"""Push-T's training recipes, typed: every value's one default, in one visible place (CleanRL).

Torch-free, so that reading pipeline.yaml (which types each stage's params from these) does not
import torch; `stages/pusht/train_wm.py` and `train_hwm.py` take them as their ``Params``.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LowLevelTraining:
    """`pusht_train_wm`'s params: the low level's recipe (hwm.pusht.train_lowlevel)."""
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
    predictor_frame: str = "block"  # pose: the predictor reads and writes in the block's frame (hwm.pusht.wm.BlockFramePredictor); "table": as z is
    weight_decay: float = 1e-6
    # the planners' action box: each action dimension's [1 - q, q] quantile of the training actions (0: the
    # env's [-1, 1]); CEM searched up to |a| 0.64 (p90) where the scripted data stays under 0.36 (p99) and the
    # model's errors there steered it (docs/experiments.md, 2026-12-25: 6 -> 12-15 of 20 through subgoals)
    action_quantile: float = 0.995
    ckpt_every: int = 200
    # a training seed's index (the `seeds` profile's matrix axis): read by nothing but the job key, so each
    # value trains from its own seed; the planning jobs with the same value plan this model (engine: shared axes)
    replicate: int = 0


@dataclass
class HighLevelTraining:
    """`pusht_train_hwm`'s params: the high level's recipe (hwm.pusht.train_highlevel)."""
    waypoints: int = 5  # N per training segment (paper: 5)
    min_gap: int = 5  # env steps between waypoints, at least
    max_gap: int = 17  # ... at most (segments of up to 4 x 17 = 68 steps; paper: 25-70)
    macro_dim: int = 4  # paper: 4
    # A_psi's output: "layernorm" (the released code's), which leaves a 4-D code 2 degrees of freedom, or "none":
    # at small's scale "none" took the high level's block error at 1 / 2 / 3 / 4 s from 10.3 / 15.4 / 20.7 / 26.0
    # to 8.4 / 12.1 / 16.8 / 21.1 units (the low level's rollout: 7.7 / 13.3 / 20.5 / 30.1) and validation d = 75
    # from 12 to 15 of 40; in the tests' 400-step training it predicted the agent worse: not the default until
    # a full run measures it on test trials (docs/experiments.md, stop 37)
    code_norm: str = "layernorm"
    hidden: int = 512
    depth: int = 3
    frame: str = "table"  # pose: "block" reads macro-actions and predicts in the block's frame (hwm.pusht.highlevel)
    steps: int = 4000
    batch_size: int = 256
    lr: float = 0.001
    weight_decay: float = 1e-6
    bounds_percentiles: tuple = (2.0, 98.0)
    ckpt_every: int = 200
    replicate: int = 0  # the low level's training seed this high level is trained on (see LowLevelTraining)
