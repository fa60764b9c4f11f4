"""The maze's training recipes, typed: every value's one default, in one visible place (CleanRL).

Torch-free, so that reading pipeline.yaml (which types each stage's params from these) does not
import torch; `stages/maze/train_pldm.py` and `train_hwm.py` take them as their ``Params``.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LowLevelTraining:
    """`train_pldm`'s params: the low level's recipe (hwm.maze.train_lowlevel) and its diagnostics."""
    arch: str = "keypoint"  # "paper" (98x98 -> 16x43x43), "cpu" (64x64 -> 8x16x16), hwm.maze.pldm.CONFIGS,
    # or "keypoint" (64x64 -> keypoint + layout map, hwm.maze.keypoint: the CPU default, the one that plans)
    latent_channels: int = 0  # override the latent channel count C (0 = the arch's)
    latent_blur: float = -1.0  # fixed Gaussian blur of the latent, std in latent px (-1 = the arch's)
    pred_hidden: int = 0  # keypoint arch: the predictor MLP's width (0 = the arch's 128; the size analysis sweeps it)
    pred_depth: int = 0  # keypoint arch: its hidden layers (0 = the arch's 2)
    steps: int = 1000  # optimiser steps (~10 min at batch 32 on one core for the cpu arch)
    batch_size: int = 32  # windows per step (paper: 128)
    window: int = 15  # frames per window (14 actions; rollout from frame 1)
    lr: float = 0.0088  # peak learning rate (the released code's batch-scaled value)
    weight_decay: float = 1e-6
    warmup_frac: float = 0.1  # linear warm-up fraction, then cosine
    final_lr_frac: float = 0.001  # cosine floor as a fraction of the peak
    # the PLDM objective's coefficients (the keypoint arch has its own, hwm.maze.keypoint.keypoint_loss)
    gamma_roll: float = 1.0  # rollout prediction weight
    gamma_tf: float = 0.0  # teacher-forcing weight
    std_coeff: float = 29.41  # VICReg std (alpha)
    cov_coeff: float = 17.87  # VICReg covariance (beta)
    std_time_coeff: float = 2.92  # temporal std (lambda)
    idm_coeff: float = 4.81  # fixed-head inverse dynamics (omega)
    proprio_coeff: float = 2.42  # velocity-plane prediction
    distance: str = "mse"  # "mse" (code) or "l1" (paper text)
    predictor_steps: int = 300  # phase 2: predictor-only steps on the frozen encoder, loss relative to copy (0 = off, as the paper)
    predictor_lr: float = 0.003  # phase 2 peak learning rate (warm-up + cosine)
    shards_in_memory: int = 4  # training shards held in RAM at once
    ckpt_every: int = 100  # checkpoint into ctx.scratch every N steps
    channels_last: bool = True  # NHWC conv layout (faster on CPU for these convs)
    probe_episodes: int = 100  # probe episodes used by the diagnostics (memory bound)
    prober_steps: int = 600  # Adam steps (batch 256) of the conv position prober
    d_max: int = 8  # cost-vs-distance curve for d = 1..d_max grid cells
    min_rise: float = 1.5  # plannable iff the curve strictly rises and cost(d_max) >= min_rise * cost(1)
    pred_horizon: int = 30  # horizon of the prediction-error-vs-horizon diagnostic
    max_random_better: float = 0.2  # "sees actions" (reported, no longer the gate): at most this fraction of random
    # action sequences ranked closer to where the recorded ones led (hwm.maze.diagnostics.action_discrimination; 0.5 = blind)
    # the plannable verdict (hwm.maze.diagnostics.closed_loop_check): flat MPPI with the model on `closed_loop_trials` goals
    # 1-4 cells away on the probe layouts must reach `min_share` of what the simulator as world model reaches, and
    # more than chance (0 trials = the old proxy: the cost rises with distance and the model sees its actions)
    closed_loop_trials: int = 10
    closed_loop_steps: int = 150
    min_share: float = 0.75
    require_plannable: bool = False  # fail the job when the latent is not plannable
    # keypoint arch only (hwm.maze.keypoint.keypoint_loss): heatmap-spread weight, ramped in
    # linearly over `spread_ramp` steps from step `spread_start` (after the idm term found the body)
    spread_coeff: float = 0.05
    spread_start: int = 100
    spread_ramp: int = 100
    # ... and scaled by (1 - idm / spread_idm_found)+: off until the keypoint follows the body (0: no gate)
    spread_idm_found: float = 0.5


@dataclass
class HighLevelTraining:
    """`train_hwm`'s params: the high level's recipe (hwm.maze.train_highlevel)."""
    stride: int = 10  # primitive steps between waypoints (the paper's 10; the stride ablation sweeps it)
    n_waypoints: int = 6  # high-level steps per training window (window = stride * n + 1 frames)
    action_mode: str = "macro"  # "macro" (learned A_psi) or "concat" (primitive chunk, ablation)
    variable_spacing: bool = False  # random waypoint spacing in [min_stride, stride] (Push-T/Franka style)
    min_stride: int = 4  # smallest spacing when variable_spacing
    macro_dim: int = 8  # macro-action dimension
    substeps: int = 1  # keypoint high level: map-aware pieces per macro-step (hwm.maze.keypoint)
    glimpse: int = 11  # keypoint high level: glimpse grid side
    glimpse_span: float = 2.5  # keypoint high level: glimpse half-width in cells
    kernel: int = 0  # F^(2) conv kernel (0 = 5 over the paper latent, 3 over the CPU latent)
    steps: int = 600  # optimiser steps (~3-5 min at batch 32 on one core over the cpu latent)
    batch_size: int = 32  # windows per step (paper: 128)
    lr: float = 0.0088  # peak learning rate
    weight_decay: float = 1e-6
    warmup_frac: float = 0.1
    final_lr_frac: float = 0.001
    obs_coeff: float = 2.42  # observation-channel MSE weight
    proprio_coeff: float = 2.42  # velocity-plane MSE weight
    bounds_batches: int = 20  # batches of training codes for the percentile bounds
    bounds_percentiles: tuple = (2.0, 98.0)  # per-dimension macro-action range kept for planning
    shards_in_memory: int = 4
    ckpt_every: int = 100
    diag_starts: int = 128  # windows for the high- vs low-level prediction comparison
