#!/usr/bin/env bash
# Installs what the Robomimic simulator (libero_bridge/python/robomimic_sim.py) needs, idempotently:
# .venv-robomimic, a venv with robosuite 1.5.2 + MuJoCo 3.3.7 + numpy 1.26 + h5py + Ray core, from
# libero_bridge/robomimic-requirements.lock. Its own venv because LIBERO's (robosuite 1.4) cannot build these tasks
# on its MuJoCo. State-only tasks need no GL, so no Debian rendering packages are installed here.
# The interpreter must be a shared-libpython CPython: robofft's worker processes embed it through pyo3, so the
# venv must be made from the very interpreter robofft links (CPython 3.11 here).
# Override the location with ROBOFFT_ROBOMIMIC_VENV, the base interpreter with ROBOFFT_PYTHON.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${ROBOFFT_ROBOMIMIC_VENV:-$PWD/.venv-robomimic}
PY=${ROBOFFT_PYTHON:-python3}
LOCK=libero_bridge/robomimic-requirements.lock
start=$(date +%s)

say() { echo "[setup-robomimic] $*"; }

"$PY" -c 'import sys, sysconfig; sys.exit(0 if sysconfig.get_config_var("Py_ENABLE_SHARED") else 1)' || {
  echo "[setup-robomimic] error: $PY has no shared libpython, which embedding needs; set ROBOFFT_PYTHON to one that has (pyenv builds do with PYTHON_CONFIGURE_OPTS=--enable-shared)" >&2
  exit 1
}

# A stamp holds the lock file's hash: a changed lock reinstalls, an unchanged one is a no-op.
want=$(sha256sum "$LOCK" | cut -d' ' -f1)
stamp="$VENV/.robofft-lock-sha256"
if [ -x "$VENV/bin/python" ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ]; then
  say "$VENV is ready"
else
  say "creating $VENV from $LOCK (about 3 min and 1.6 GB on a fresh 2-core machine; evdev compiles from source)"
  rm -f "$stamp"
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check -r "$LOCK"
  echo "$want" > "$stamp"
fi

# A smoke check: robosuite imports, builds a Lift env with no GL at all and steps it, without asking anything
# (stdin closed). MUJOCO_GL is unset so that nothing tries to open a GL context.
smoke='
import robosuite
from robosuite.controllers import load_composite_controller_config
env = robosuite.make("Lift", robots="Panda", controller_configs=load_composite_controller_config(robot="Panda"),
                     has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False, seed=0)
obs = env.reset()
assert obs["object-state"].shape == (10,), obs["object-state"].shape
for _ in range(2):  # the first steps compile robosuite numba kernels into a cache in the venv (~20 s, once)
    env.step([0.0] * 7)
env.close()
'
env -u MUJOCO_GL "$VENV/bin/python" -c "$smoke" </dev/null >/dev/null 2>&1 \
  || { echo "[setup-robomimic] error: robosuite cannot build a headless Lift env from $VENV; remove it and rerun this script" >&2; exit 1; }
say "robosuite $("$VENV/bin/python" -c 'import robosuite; print(robosuite.__version__)' 2>/dev/null) builds a headless Lift env from $VENV"
say "took $(( $(date +%s) - start )) s; venv size $(du -sh "$VENV" | cut -f1)"
