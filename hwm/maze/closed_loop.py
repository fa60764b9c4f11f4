"""The maze's adapters to the evaluator (hwm.eval): a PLDM-style model's encode and action
functions, its NHWC rollout, and the linear position prober that decodes subgoal latents for
pictures."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from hwm.eval import ActionFn, EncodeFn, ProberFn


def pldm_encode_fn(model, device: str | torch.device = "cpu") -> EncodeFn:
    """encode_fn for a PLDM-style model: uint8 frames + world velocity -> normalised -> z."""
    device = torch.device(device)

    @torch.no_grad()
    def encode(obs: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, rows=None) -> torch.Tensor:
        frames = model.normalize_obs(torch.as_tensor(obs, device=device))  # (b, 3, H, W)
        vel = model.normalize_vel(torch.as_tensor(qvel, dtype=torch.float32, device=device))
        return model.encode(frames, vel)

    return encode


def pldm_action_fn(model) -> ActionFn:
    """Planned normalised actions -> raw env actions, clipped to the control range [-1, 1]."""

    def to_env(actions: torch.Tensor) -> np.ndarray:
        return model.denormalize_action(actions).clamp(-1.0, 1.0).detach().cpu().numpy()

    return to_env


def fit_render_prober(
    model,
    layouts: dict[str, list[str]],
    render,  # hwm.maze.env.RenderSpec of the frames the model was trained on
    n_frames: int = 400,
    seed: int = 0,
    device: str | torch.device = "cpu",
    ridge: float = 1e-2,
) -> ProberFn:
    """A linear position prober for decoding subgoal latents: ridge regression from the
    observation channels to world xy, fitted on renders of random free positions (zero velocity)
    of the given layouts. Used only for pictures, never by the planner."""
    from hwm.maze.layouts import free_cells
    from hwm.maze.env import MazeEnv, cell_to_world

    rng = np.random.default_rng(seed % (2**63))
    names = sorted(layouts)
    frames, xys = [], []
    for n, name in enumerate(names):
        cells = free_cells(layouts[name])
        count = n_frames // len(names) + (n < n_frames % len(names))
        with MazeEnv(layouts[name], render=render) as env:
            for _ in range(count):
                rc = cells[rng.integers(len(cells))] + rng.uniform(0.15, 0.85, size=2)
                xy = cell_to_world(rc)
                frames.append(env.render_at(xy))
                xys.append(xy)
    encode = pldm_encode_fn(model, device)
    C = model.obs_channels
    with torch.no_grad():
        feats = torch.cat([encode(np.stack(frames[i:i + 256]), np.stack(xys[i:i + 256]), np.zeros((len(xys[i:i + 256]), 2)))
                           for i in range(0, len(frames), 256)])[:, :C].flatten(1).double()  # (n, C*h*w)
    target = torch.as_tensor(np.stack(xys), dtype=torch.float64, device=feats.device)  # (n, 2)
    mean = feats.mean(0)
    X = torch.cat([feats - mean, torch.ones(len(feats), 1, dtype=feats.dtype, device=feats.device)], dim=1)
    # dual form: (X X^T + ridge I)^-1 y, cheap when frames << features
    alpha = torch.linalg.solve(X @ X.T + ridge * torch.eye(len(X), dtype=X.dtype, device=X.device), target)
    weight = (X.T @ alpha).float()  # (D + 1, 2)
    mean = mean.float()

    def prober(z: torch.Tensor) -> torch.Tensor:
        f = z[:, :C].flatten(1).float() - mean
        return f @ weight[:-1] + weight[-1]

    return prober


def channels_last_rollout(model) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """``model.rollout`` in the NHWC conv layout (the model's weights converted in place). On this
    CPU it is no faster than NCHW at 64-256-row batches (what MPPI's chunks feed it) and ~1.2x at
    1024 rows (interleaved A/B, bench/bench_planning.py); may help elsewhere."""
    model.to(memory_format=torch.channels_last)

    def rollout(z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        if z0.dim() != 4:  # a flat (keypoint) state has no conv layout
            return model.rollout(z0, actions)
        return model.rollout(z0.contiguous(memory_format=torch.channels_last), actions)

    return rollout
