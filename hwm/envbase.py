"""What every family's env shares above its own `reset_to`, `render`, `qpos` and `qvel`
(hwm.eval.Env is the interface): rendering a given state with the current one put back, and
closing as a context manager. Gymnasium-Robotics keeps such pieces in shared bases too."""
from __future__ import annotations

import numpy as np


class EnvBase:
    def render_at(self, qpos, qvel=None) -> np.ndarray:
        """Render a given state (e.g. the goal observation) and restore the current one."""
        q0, v0 = self.qpos, self.qvel
        self.reset_to(qpos) if qvel is None else self.reset_to(qpos, qvel)
        img = self.render()
        self.reset_to(q0, v0)
        return img

    def close(self) -> None:  # an env that holds a renderer releases it
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
