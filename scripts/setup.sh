#!/usr/bin/env bash
# Create .venv and install the pinned project; check (and where we are root, install) what
# headless MuJoCo rendering needs. Idempotent: the Makefile calls it when pyproject.toml changes.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  for cand in python3.11 python3; do
    if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY="$cand"; break; fi
  done
fi
[ -n "$PY" ] || { echo "setup: Python 3.11 not found; install it or pass PYTHON=/path/to/python3.11" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .

# Headless rendering: EGL (Mesa) first, OSMesa as the fallback.
render_ok() {
  MUJOCO_GL="$1" .venv/bin/python - <<'PYEOF' 2>/dev/null
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="sphere" size=".1"/></worldbody></mujoco>')
d = mujoco.MjData(m); r = mujoco.Renderer(m, 8, 8); mujoco.mj_forward(m, d); r.update_scene(d)
assert r.render().shape == (8, 8, 3)
PYEOF
}
if render_ok egl; then echo "setup: MuJoCo renders headless with EGL"; exit 0; fi
if render_ok osmesa; then echo "setup: MuJoCo renders headless with OSMesa (set MUJOCO_GL=osmesa)"; exit 0; fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "setup: installing Mesa EGL/OSMesa for headless MuJoCo rendering (apt-get)"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 libgl1-mesa-dri libosmesa6 >/dev/null
  render_ok egl && { echo "setup: EGL rendering works"; exit 0; }
  render_ok osmesa && { echo "setup: OSMesa rendering works (set MUJOCO_GL=osmesa)"; exit 0; }
fi
echo "setup: MuJoCo cannot render headless; install Debian's libegl1 libgl1-mesa-dri (or libosmesa6) and rerun" >&2
exit 1
