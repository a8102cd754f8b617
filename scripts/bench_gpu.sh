#!/usr/bin/env bash
# GPU figures for the real π0 sizes with random weights (f32): chunk sampling with/without the prefix cache,
# the flow-matching loss for N_mc copies, and the RL update cost per chunk sample (RoboFFT vs π_RL).
# Needs an NVIDIA GPU with about 40 GB free and the CUDA toolkit (nvcc) for candle's kernels:
#   bash scripts/bench_gpu.sh            (writes bench_gpu.txt)
set -euo pipefail
cd "$(dirname "$0")/.."
command -v nvcc >/dev/null || { echo "nvcc not found: candle's CUDA backend needs the CUDA toolkit" >&2; exit 1; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
cargo build --release --features cuda
{
  target/release/robofft bench model --presets tiny,mid,pi0 --device cuda --reps 3
  target/release/robofft bench rl --presets tiny,mid,pi0 --device cuda --batch 8 --reps 3
} | tee bench_gpu.txt
