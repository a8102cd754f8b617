#!/usr/bin/env bash
# Creates .venv-ref: the Python (numpy only) that runs the independent float64 π0 reference in the tests.
# Idempotent and fast when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv-ref/bin/python ] || ! .venv-ref/bin/python -c "import numpy" 2>/dev/null; then
  echo "[setup] creating .venv-ref with numpy (reference implementation for parity tests)"
  "$PY" -m venv .venv-ref
  .venv-ref/bin/pip install --quiet --disable-pip-version-check "numpy>=1.26,<3"
else
  echo "[setup] .venv-ref is ready"
fi
