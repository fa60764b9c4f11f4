"""End-effector delta actions to joint targets: a differential-IK quadratic program in cvxpy.

Per control step (0.2 s) the end effector is asked to move by (dx, dy, dz) while keeping a fixed
orientation (pointing down, fingers closing along world x). With J_p, J_r the site's position and
rotation Jacobians at the measured joints q, the QP finds the joint change dq:

    minimise  w_p ‖J_p dq − e_p‖² + w_r ‖J_r dq − e_r‖² + λ ‖dq‖² + w_n ‖dq − (q_home − q)‖²
    s.t.      q_min + margin ≤ q + dq ≤ q_max − margin         (joint limits)
              |dq| ≤ v_max · ramp_s / 1.5                       (Franka velocity limits)

e_p is the asked displacement, e_r the rotation vector from the current to the wanted
orientation. The last term (small) pulls the redundant seventh degree of freedom toward the home
posture, so repeated motions do not drift the elbow into a joint limit. The joint targets are then
ramped to q + dq along a smoothstep over ``ramp_s`` (its peak rate is 1.5 × the mean, hence the
1.5 in the velocity bound), so the reference never asks for more than the Franka's joint speed.

The problem is built once with cvxpy Parameters (DPP), and each solve only refills them.
"""
from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import mujoco
import numpy as np

# Franka Emika Panda joint velocity limits (rad/s), frankaemika.github.io control parameters
FRANKA_VMAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
# the wanted end-effector orientation: the site's z (approach) axis down, its y (finger) axis along world x
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
SMOOTHSTEP_PEAK = 1.5  # max of d/ds (3 s² − 2 s³)


@dataclass(frozen=True)
class IKParams:
    w_pos: float = 1.0
    w_rot: float = 0.1  # rad² weighed against m²: 1 cm of position ~ 0.03 rad of tilt
    damping: float = 1e-4  # λ: keeps dq small where the Jacobian is near singular
    w_posture: float = 1e-4  # pull toward the home posture, in the null space in effect
    joint_margin: float = 0.05  # rad kept from each joint limit
    ramp_s: float = 0.16  # the joint targets reach q + dq after this much of the 0.2 s step; the rest settles
    iterations: int = 2  # Gauss-Newton: one linearisation missed a 5 cm move by 4 mm (median), 14 mm (max)
    solver: str = "CLARABEL"  # interior point: the same answer whatever was solved before (OSQP warm-starts);
    # "active_set": the same QP solved exactly in numpy (`box_qp`), 20x faster than cvxpy's round trip,
    # checked against its KKT conditions and handed to cvxpy when they fail: the planners' simulator


def rotation_error(r_current: np.ndarray, r_target: np.ndarray) -> np.ndarray:
    """The world-frame rotation vector taking r_current to r_target."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (r_target @ r_current.T).reshape(-1))
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


class DiffIK:
    """One QP per control step; `solve(q, jac_pos, jac_rot, e_pos, e_rot) -> dq`."""

    def __init__(self, q_min: np.ndarray, q_max: np.ndarray, q_home: np.ndarray, p: IKParams = IKParams()):
        self.p = p
        self.q_min, self.q_max, self.q_home = (np.asarray(v, float) for v in (q_min, q_max, q_home))
        self.step_max = FRANKA_VMAX * p.ramp_s / SMOOTHSTEP_PEAK
        n = len(self.q_home)
        self.dq = cp.Variable(n)
        self.jac_pos, self.jac_rot = cp.Parameter((3, n)), cp.Parameter((3, n))
        self.e_pos, self.e_rot = cp.Parameter(3), cp.Parameter(3)
        self.to_home = cp.Parameter(n)
        self.lower, self.upper = cp.Parameter(n), cp.Parameter(n)
        cost = (p.w_pos * cp.sum_squares(self.jac_pos @ self.dq - self.e_pos)
                + p.w_rot * cp.sum_squares(self.jac_rot @ self.dq - self.e_rot)
                + p.damping * cp.sum_squares(self.dq) + p.w_posture * cp.sum_squares(self.dq - self.to_home))
        self.problem = cp.Problem(cp.Minimize(cost), [self.dq >= self.lower, self.dq <= self.upper])
        assert self.problem.is_dpp()

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box on dq: joint limits (with margin) intersected with the per-step velocity bound."""
        m = self.p.joint_margin
        lower = np.maximum(self.q_min + m - q, -self.step_max)
        upper = np.minimum(self.q_max - m - q, self.step_max)
        return np.minimum(lower, 0.0), np.maximum(upper, 0.0)  # a joint already past its margin may stay

    def solve(self, q, jac_pos, jac_rot, e_pos, e_rot, dq_so_far=None) -> np.ndarray:
        """The increment to `dq_so_far` (the earlier iterations' change from q, linearised at
        q + dq_so_far), inside the box that `bounds(q)` puts on the total."""
        q = np.asarray(q, float)
        done = np.zeros_like(q) if dq_so_far is None else np.asarray(dq_so_far, float)
        self.jac_pos.value, self.jac_rot.value = jac_pos, jac_rot
        self.e_pos.value, self.e_rot.value = e_pos, e_rot
        self.to_home.value = self.q_home - q - done
        lower, upper = self.bounds(q)
        self.lower.value, self.upper.value = lower - done, upper - done
        if self.p.solver == "active_set":
            x = box_qp(*self._quadratic(q, jac_pos, jac_rot, e_pos, e_rot, done), lower - done, upper - done)
            if x is not None:
                return x
        self.problem.solve(solver="CLARABEL" if self.p.solver == "active_set" else self.p.solver)
        if self.dq.value is None:
            raise RuntimeError(f"differential IK failed: {self.problem.status}")
        return np.clip(self.dq.value, self.lower.value, self.upper.value)  # the solver's tolerance off


    def _quadratic(self, q, jac_pos, jac_rot, e_pos, e_rot, done) -> tuple[np.ndarray, np.ndarray]:
        """The cost as ½ xᵀPx + cᵀx (+ const) in the increment x: the cvxpy problem's objective."""
        p = self.p
        P = 2 * (p.w_pos * jac_pos.T @ jac_pos + p.w_rot * jac_rot.T @ jac_rot + (p.damping + p.w_posture) * np.eye(len(q)))
        c = -2 * (p.w_pos * jac_pos.T @ e_pos + p.w_rot * jac_rot.T @ e_rot + p.w_posture * (self.q_home - q - done))
        return P, c


def box_qp(P: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, iterations: int = 30,
           tol: float = 1e-9) -> np.ndarray | None:
    """argmin ½ xᵀPx + cᵀx subject to lo ≤ x ≤ hi, P positive definite: an active-set iteration
    (solve for the free coordinates with the others at their bounds, move bounds in and out by
    the gradient's sign); None if it has not met the KKT conditions within `iterations`."""
    x = np.clip(np.linalg.solve(P, -c), lo, hi)
    for _ in range(iterations):
        g = P @ x + c
        at_lo, at_hi = x <= lo + tol, x >= hi - tol
        fixed = (at_lo & (g > 0)) | (at_hi & (g < 0))  # bounds that hold the minimum back
        free = ~fixed
        if np.all(np.abs(g[free]) <= 1e-7 * (1 + np.abs(c).max())):
            return x
        y = x.copy()
        y[free] = np.linalg.solve(P[np.ix_(free, free)], -(c[free] + P[np.ix_(free, fixed)] @ x[fixed]))
        x = np.clip(y, lo, hi)
    return None


def smoothstep(s: np.ndarray | float) -> np.ndarray:
    """0 → 1 with zero rate at both ends (the ramp's shape)."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)
