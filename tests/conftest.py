import os

# Headless rendering everywhere (EGL ships with Mesa on the project's machines).
os.environ.setdefault("MUJOCO_GL", "egl")
# Tests share 2 cores: one thread per torch process unless a test asks for more.
os.environ.setdefault("OMP_NUM_THREADS", "1")
