"""The Franka world models' training recipes, typed: every value's one default, in one visible
place (CleanRL). Torch-free, so that reading pipeline.yaml does not import torch."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LowLevelTraining:
    """`franka_train_wm`'s params: the low level's recipe (hwm.franka.train_lowlevel)."""
    keypoints: int = 12  # K soft-argmax keypoints (the cube, the drawer, the arm's links)
    blob_std: float = 0.06  # decoder's Gaussian blob std in [-1, 1] image units (1 px at 32²)
    heat_gain: float = 5.0
    std_coeff: float = 1.0  # keypoint-variance hinge (revives keypoints parked on static spots)
    sep_coeff: float = 0.1  # keypoint separation
    fg_weight: float = 20.0  # weight of pixels that differ from the data's median frame (what moves)
    ae_steps: int = 2000  # phase 1: autoencoder steps
    ae_restarts: int = 1  # encoder initialisations tried; the best cube read-out after restart_steps goes on
    restart_steps: int = 400
    ae_batch: int = 64
    ae_lr: float = 0.003
    pred_steps: int = 3000  # phase 2: predictor steps on the frozen latents
    pred_batch: int = 256
    pred_lr: float = 0.001
    horizon: int = 4  # planned steps per training rollout
    frameskip: int = 1  # env actions per planned step (0.2 s each)
    hidden: int = 256
    depth: int = 3
    proprio_weight: float = 1.0  # the planning cost's weight of the arm's own state beside the keypoints
    weight_decay: float = 1e-6
    action_quantile: float = 0.995  # the planners' action box: each dimension's data quantiles (hwm.training.action_box)
    ckpt_every: int = 200


@dataclass
class HighLevelTraining:
    """`franka_train_hwm`'s params: the high level's recipe (hwm.franka.train_highlevel)."""
    waypoints: int = 3  # paper §4.1: N = 3, a random middle one
    min_gap: int = 4
    max_gap: int = 12
    macro_dim: int = 4  # paper: 4
    action_mode: str = "macro"  # "macro" (learned macro-actions) or "delta" (the summed delta pose: the paper's baseline)
    hidden: int = 256
    depth: int = 3
    steps: int = 3000
    batch_size: int = 256
    lr: float = 0.001
    weight_decay: float = 1e-6
    bounds_percentiles: tuple = (2.0, 98.0)
    ckpt_every: int = 200
