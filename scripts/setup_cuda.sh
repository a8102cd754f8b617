#!/usr/bin/env bash
# NVIDIA's CUDA compiler and headers from PyPI wheels into a venv: what `cargo build --features cuda` needs on a
# machine without a system CUDA toolkit (no GPU needed to build). CUDA 12's wheels ship no nvcc; cudarc 0.19
# supports CUDA 13.0–13.4, hence the pins (../shared/docs/gpu.md has what was tried).
# Prints the environment to use:   eval "$(bash scripts/setup_cuda.sh)"
#
# ROBOFFT_CUDA_VERSION picks the toolkit (default 13.4: CI's type check). For a binary that will RUN somewhere,
# choose it from that machine's driver: the "CUDA Version" nvidia-smi prints must be >= this version, because
# candle embeds PTX and a driver refuses PTX from a newer nvcc ("unsupported PTX version"). Driver 580.x = CUDA
# 13.0, hence scripts/build_gpu_bundle.sh uses 13.0. Each set of pins is one cuda-toolkit release's
# `Requires-Dist` (read with `pip download --no-deps cuda-toolkit==X`): cuda-toolkit 13.0.2 and 13.4.3.
set -euo pipefail
cd "$(dirname "$0")/.."
CUDA_VERSION=${ROBOFFT_CUDA_VERSION:-13.4}
case "$CUDA_VERSION" in
  13.0) PINS="nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-runtime==13.0.96 nvidia-cuda-crt==13.0.88 nvidia-cuda-cccl==13.0.85" ;;
  13.4) PINS="nvidia-cuda-nvcc==13.4.92 nvidia-nvvm==13.4.92 nvidia-cuda-runtime==13.4.92 nvidia-cuda-crt==13.4.92 nvidia-cuda-cccl==13.3.4.3.1" ;;
  *) echo "setup_cuda: ROBOFFT_CUDA_VERSION=$CUDA_VERSION has no pins here (13.0 or 13.4; add a line from cuda-toolkit's metadata)" >&2; exit 1 ;;
esac
VENV=${ROBOFFT_CUDA_VENV:-.venv-cuda}
stamp=$(echo "$PINS" | sha256sum | cut -d' ' -f1)
if [ "$(cat "$VENV/.pins-sha256" 2>/dev/null)" != "$stamp" ]; then
  echo "[setup_cuda] installing the CUDA $CUDA_VERSION compiler wheels into $VENV (~100 MB download)" >&2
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
