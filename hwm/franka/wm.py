"""The Franka low-level world model from pixels and end-effector proprioception (paper §4.1's
VJEPA2-AC, at CPU scale): the Push-T keypoint recipe (hwm.models.keypoints) on the arm's camera.

    encoder(frame 64², uint8) -> K soft-argmax keypoints (B, 2K), image coordinates in [-1, 1]
    proprio p = [end effector xyz (3, (x - centre) / 0.3) | finger opening (1, / 0.08) | gripper command (1)]
    state z = [keypoints | p]                                                  (B, D = 2K + 5)
    predictor(z, a): a = `frameskip` measured end-effector deltas + gripper commands (B, 4 fs)
        -> MLP -> z + dz

The encoder is trained first as an autoencoder: a decoder redraws the frame at `recon_size`²
from Gaussian blobs at the keypoints and at the hand's known image position (the end effector
projected through the fixed camera), so the keypoints must carry what proprioception does not:
the cube and the drawer. It is then frozen and the predictor learns on the encoded latents.
No pretrained weights and no object labels: pixels, the arm's own state and actions only.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import mujoco
import numpy as np
import torch
import torch.nn as nn

from hwm.franka.env import EnvParams
from hwm.franka.scene import CAMERA, EE_SITE, build_model
from hwm.models.common import autoregressive, load_model, save_model
from hwm.models.keypoints import BlobDecoder, KeypointEncoder, Predictor

EE_CENTRE = (0.45, 0.0, 0.2)  # metres: the middle of the workspace
EE_SCALE = 0.3  # metres -> about [-1, 1]
FINGER_SCALE = 0.08  # the fingers' full opening (two 4 cm joints)
PROPRIO_DIM = 5


@dataclass
class FrankaWMConfig:
    image_size: int = 64
    keypoints: int = 12  # K
    trunk_layers: tuple = ((16, 5, 2, 2), (32, 3, 1, 1))  # 64² -> 32² heatmaps
    heat_gain: float = 5.0
    recon_size: int = 32
    blob_std: float = 0.06
    decoder_channels: tuple = (16, 16)
    decoder_kernel: int = 5
    frameskip: int = 1  # env actions per predictor step (the paper's Franka low level: one)
    action_dim: int = 4  # the measured end-effector change (dx, dy, dz) / max_step_m, the gripper command's change
    hidden: int = 256
    depth: int = 3
    proprio_weight: float = 1.0  # weight of the arm's own state in the planning cost, beside the keypoints
    kind: str = "franka_keypoint"

    @property
    def state_dim(self) -> int:
        return 2 * self.keypoints + PROPRIO_DIM

    @property
    def step_action_dim(self) -> int:
        return self.frameskip * self.action_dim

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "FrankaWMConfig":
        d = dict(d)
        for k in ("trunk_layers", "decoder_channels"):
            d[k] = tuple(tuple(v) if isinstance(v, list) else v for v in d[k])
        return cls(**d)


class Proprioception:
    """What the arm knows of itself: qpos (n, 18) -> p (n, 5), and its hand's image position
    (n, 2) through the fixed camera (x right, y down, in [-1, 1]); forward kinematics only."""

    def __init__(self, p: EnvParams = EnvParams()):
        self.model = build_model(p.scene)
        self.data = mujoco.MjData(self.model)
        self.site = self.model.site(EE_SITE).id
        self.cam = self.model.camera(CAMERA).id
        self.focal = 1.0 / np.tan(np.deg2rad(self.model.cam_fovy[self.cam]) / 2)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)  # the camera is fixed: its pose once
        self.cam_pos = self.data.cam_xpos[self.cam].copy()
        self.cam_rot = self.data.cam_xmat[self.cam].reshape(3, 3).copy()  # columns: its axes in the world

    def __call__(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = np.atleast_2d(np.asarray(qpos, np.float64))
        ee = np.empty((len(qpos), 3))
        for i, q in enumerate(qpos):
            self.data.qpos[:] = q[:-1]
            mujoco.mj_kinematics(self.model, self.data)
            ee[i] = self.data.site_xpos[self.site]
        prop = np.c_[(ee - EE_CENTRE) / EE_SCALE, (qpos[:, 7] + qpos[:, 8]) / FINGER_SCALE, qpos[:, 17]]
        return prop.astype(np.float32), self.project(ee).astype(np.float32)

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """World points (n, 3) -> image coordinates (n, 2): MuJoCo's camera looks along its -z."""
        c = (np.atleast_2d(xyz) - self.cam_pos) @ self.cam_rot
        depth = np.maximum(-c[:, 2], 1e-6)
        return np.c_[self.focal * c[:, 0] / depth, -self.focal * c[:, 1] / depth]


class FrankaWM(nn.Module):
    def __init__(self, cfg: FrankaWMConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = KeypointEncoder(cfg)
        self.decoder = BlobDecoder(cfg)
        self.predictor = Predictor(cfg)
        # (2, action_dim): where the training data has actions (the planners' box; see hwm.pusht's)
        self.register_buffer("action_box", torch.tensor([[-1.0] * cfg.action_dim, [1.0] * cfg.action_dim]))

    def encode(self, obs: torch.Tensor, prop: torch.Tensor) -> torch.Tensor:
        """obs (B, S, S, 3) uint8, prop (B, 5) -> z (B, D)."""
        return torch.cat([self.encoder(obs), prop], dim=1)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """z0 (B, D), actions (B, T, 4 fs) -> z_1..z_T (B, T, D)."""
        return autoregressive(self.predictor, z0, actions)

    def cost(self, states: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
        """states (M, T, D), z_goal (M, D) -> (M,): squared keypoint distance + the weighted
        proprioceptive one, summed over the predicted steps (the sooner, the cheaper)."""
        k2 = 2 * self.cfg.keypoints
        err = (states - z_goal[:, None]) ** 2
        return (err[..., :k2].sum(-1) + self.cfg.proprio_weight * err[..., k2:].sum(-1)).sum(1)


def save_franka_wm(path, model: FrankaWM, meta: dict | None = None) -> None:
    save_model(path, model, meta)


def load_franka_wm(path) -> tuple[FrankaWM, dict]:
    return load_model(path, lambda d: FrankaWM(FrankaWMConfig.from_dict(d)))
