"""The maze's data normalisation: uint8 frames and raw velocities / actions in, normalised
tensors out, with statistics that travel with the checkpoint."""
from __future__ import annotations

import torch


class Normalization:
    """Datasets store uint8 frames and raw velocities / actions; models see them normalised with
    the training data's statistics (``self.stats``, 0-255 scale for frames), which travel with the
    checkpoint."""

    stats: dict

    def _stat(self, name: str, ref: torch.Tensor) -> torch.Tensor:
        return torch.tensor(self.stats[name], device=ref.device)

    def normalize_obs(self, obs_uint8: torch.Tensor) -> torch.Tensor:
        """(..., H, W, 3) uint8 -> (..., 3, H, W) float normalised per channel."""
        x = obs_uint8.float()
        return ((x - self._stat("obs_mean", x)) / self._stat("obs_std", x)).movedim(-1, -3)

    def normalize_vel(self, vel: torch.Tensor) -> torch.Tensor:
        return (vel - self._stat("vel_mean", vel)) / self._stat("vel_std", vel)

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self._stat("action_mean", action)) / self._stat("action_std", action)

    def denormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return action * self._stat("action_std", action) + self._stat("action_mean", action)


def default_stats() -> dict:
    """The original renders' statistics (notes); a trained model stores its data's own."""
    return {
        "obs_mean": [146.57, 120.05, 93.40],
        "obs_std": [84.98, 45.37, 10.40],
        "action_mean": [0.0004, -0.0022],
        "action_std": [0.4095, 0.4082],
        "vel_mean": [-0.029, -0.046],
        "vel_std": [1.408, 1.410],
    }
