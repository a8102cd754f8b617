#!/usr/bin/env bash
# NVIDIA's CUDA 13.4 compiler and headers from PyPI wheels into .venv-cuda: what `cargo build --features cuda`
# needs on a machine without a system CUDA toolkit (no GPU needed to build). CUDA 12's wheels ship no nvcc;
# cudarc 0.19 supports CUDA 13.0–13.4, hence the pins (../shared/docs/gpu.md has what was tried).
# Prints the environment to use:   eval "$(bash scripts/setup_cuda.sh)"
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${ROBOFFT_CUDA_VENV:-.venv-cuda}
PINS="nvidia-cuda-nvcc==13.4.92 nvidia-nvvm==13.4.92 nvidia-cuda-runtime==13.4.92 nvidia-cuda-crt==13.4.92 nvidia-cuda-cccl==13.3.4.3.1"
stamp=$(echo "$PINS" | sha256sum | cut -d' ' -f1)
if [ "$(cat "$VENV/.pins-sha256" 2>/dev/null)" != "$stamp" ]; then
  echo "[setup_cuda] installing the CUDA 13.4 compiler wheels into $VENV (~100 MB download)" >&2
  rm -rf "$VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip >&2
  # shellcheck disable=SC2086
  "$VENV/bin/pip" install -q $PINS >&2
  echo "$stamp" > "$VENV/.pins-sha256"
fi
cuda_home=$(ls -d "$PWD/$VENV"/lib/python3*/site-packages/nvidia/cu13 | head -1)
[ -x "$cuda_home/bin/nvcc" ] || { echo "setup_cuda: no nvcc under $cuda_home" >&2; exit 1; }
echo "export CUDA_HOME='$cuda_home' PATH='$cuda_home/bin':\"\$PATH\" CUDA_COMPUTE_CAP=\"\${CUDA_COMPUTE_CAP:-90}\""
