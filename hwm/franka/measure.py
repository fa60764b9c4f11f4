"""The Franka scene's measurements, printed (docs/experiments.md, 2026-12-25): frame time and the
cube's pixels at 64 / 128 px, the IK's solve time and tracking error, the experts' steps to
success, and how the end effector's distance to the goal evolves along pick-and-place.

    MUJOCO_GL=egl python -m hwm.franka.measure
"""
from __future__ import annotations

import time

import mujoco
import numpy as np

from hwm.franka import expert
from hwm.franka.env import EnvParams, FrankaEnv, default_qpos
from hwm.franka.scene import CAMERA

# pick-and-place layouts (cube xy, goal xy): the default, and two with the goal behind the home pose
LAYOUTS = (((0.5, 0.15), (0.5, -0.15)), ((0.6, 0.2), (0.35, -0.2)), ((0.35, -0.25), (0.6, 0.1)))


def project(model, data, points, resolution: int) -> np.ndarray:
    """World points (N, 3) -> pixel (u, v) in the fixed camera's frame."""
    cam = model.camera(CAMERA).id
    rot, pos = data.cam_xmat[cam].reshape(3, 3), data.cam_xpos[cam]
    focal = 0.5 * resolution / np.tan(np.radians(model.cam_fovy[cam]) / 2)
    c = (np.asarray(points) - pos) @ rot  # camera frame: x right, y up, looking down −z
    return np.stack([resolution / 2 + focal * c[:, 0] / -c[:, 2], resolution / 2 - focal * c[:, 1] / -c[:, 2]], 1)


def frames(resolution: int, n: int = 100) -> tuple[float, int]:
    """(ms per frame, cube pixels) at the home pose with the drawer half open."""
    with FrankaEnv(EnvParams(resolution=resolution)) as env:
        img = env.reset_to(default_qpos(env.p, drawer=0.1))
        t = time.perf_counter()
        for _ in range(n):
            env.render()
        ms = (time.perf_counter() - t) / n * 1e3
    red = (img[..., 0] > 120) & (img[..., 1] < 70) & (img[..., 2] < 70)
    return ms, int(red.sum())


def ik_tracking(steps: int = 100) -> dict:
    """Random unit-box actions from home: per QP solve time, per step IK time, and the end
    effector's miss of the asked point at the step's end."""
    with FrankaEnv(render=False) as env:
        rng = np.random.default_rng(0)
        miss, ik_ms, qp_ms = [], [], []
        for _ in range(steps):
            a = np.r_[rng.uniform(-1, 1, 3), 0.0]
            want = np.clip(env.ee + env.p.max_step_m * a[:3], env.p.workspace_lo, env.p.workspace_hi)
            t = time.perf_counter()
            env.joint_step(a)
            ik_ms.append((time.perf_counter() - t) * 1e3)
            qp_ms.append(env.ik.problem.solver_stats.solve_time * 1e3)
            _, info = env.step(a, render=False)
            miss.append(np.linalg.norm(info["ee"] - want) * 1e3)
    return {"miss_mm": np.percentile(miss, [50, 90, 100]), "ik_step_ms": np.median(ik_ms), "qp_solver_ms": np.median(qp_ms)}


def experts() -> dict:
    """Steps to the first success of each scripted expert, and the expert's length."""
    out = {}
    for task, start_open, goal_open in (("pick_place", 0.0, 0.0), ("drawer_open", 0.0, 0.16), ("drawer_close", 0.16, 0.0)):
        with FrankaEnv(EnvParams(task=task), render=False) as env:
            start = default_qpos(env.p, drawer=start_open)
            goal = default_qpos(env.p, cube_xy=env.p.scene.pad_xy, drawer=goal_open)
            env.reset_to(start)
            env.set_goal(goal)
            policy = expert.pick_place(start, env.p.scene.pad_xy) if task == "pick_place" else expert.drawer(env, goal_open)
            r = expert.rollout(env, policy, 80)
            out[task] = (r["first_success"], len(r["action"]))
    return out


def non_greedy(resolution: int = 64) -> list[dict]:
    """Per layout: the end effector's pixel distance to the goal cube's place along the expert."""
    rows = []
    for cube, goal in LAYOUTS:
        with FrankaEnv(render=False) as env:
            start = default_qpos(env.p, cube_xy=cube)
            env.reset_to(start)
            env.set_goal(default_qpos(env.p, cube_xy=goal))
            r = expert.rollout(env, expert.pick_place(start, goal), 80)
            goal_pt = np.r_[goal, env.p.scene.cube_half]
            px = project(env.model, env.data, np.vstack([r["ee"], goal_pt]), resolution)
        dist = np.linalg.norm(px[:-1] - px[-1], axis=1)
        rows.append({"cube": cube, "goal": goal, "start_px": dist[0], "max_px": dist.max(), "max_step": int(dist.argmax()),
                     "rise": dist.max() / dist[0] - 1, "first_success": r["first_success"], "curve": dist.round(1)})
    return rows


def main() -> None:
    for res in (64, 128):
        ms, px = frames(res)
        print(f"{res} px: {ms:.2f} ms/frame, cube {px} px")
    ik = ik_tracking()
    print(f"IK: QP solver {ik['qp_solver_ms']:.2f} ms, one step's IK ({EnvParams().ik.iterations} QPs + kinematics) "
          f"{ik['ik_step_ms']:.2f} ms; miss of the asked point (mm) median / p90 / max {np.round(ik['miss_mm'], 1)}")
    for task, (first, n) in experts().items():
        print(f"expert {task}: first success at step {first}, {n} steps in all")
    for row in non_greedy():
        print(f"pick-place {row['cube']} -> {row['goal']}: end effector to goal {row['start_px']:.1f} px at the start, "
              f"{row['max_px']:.1f} px at step {row['max_step']} (+{100 * row['rise']:.0f}%), success at {row['first_success']}; "
              f"curve {row['curve'].tolist()}")


if __name__ == "__main__":
    main()
