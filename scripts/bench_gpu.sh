#!/usr/bin/env bash
# The GPU figures in one prepared script, run on the GPU machine (about 5–8 minutes on one H100 with a built
# binary; writes bench_gpu.txt):
#   bash scripts/bench_gpu.sh [BIN]
# BIN is a robofft built with `--features cuda` for that card (CUDA_COMPUTE_CAP=90 for H100/H200). Without
# BIN, the script builds one first when nvcc is there (or after `eval "$(bash scripts/setup_cuda.sh)"`): a cold
# build takes about 20 minutes on 2 cores, minutes on 16. A GPU machine without network cannot fetch crates: build
# on a machine that can (it needs NVIDIA's libraries or link stubs for libcuda/cublas/curand/nvrtc, see
# ../shared/docs/gpu.md) and carry the binary.
# Steps, each stopping the script when it fails:
#   0. the machine: nvidia-smi, the driver's CUDA version, the CUDA libraries the loader sees; whether BIN loads
#   1. device parity: `bench device` — tiny π0 and π0.5, f32, bf16 storage and bf16 compute, CUDA vs CPU, bounds
#      1e-4 (f32, bf16 storage) and 0.05 (bf16 compute)
#   2. real-size π0 sampling latency: `bench model --presets pi0 --batch 1` (LIBERO's two views, the third camera
#      slot masked; 10 ODE steps; anchors: 32.9 ms on an RTX 4090 with hand-written Triton kernels, openpi with
#      torch.compile about 65 ms)
#   3. the update per chunk sample, RoboFFT N_mc = 8 against π_RL Flow-SDE: `bench rl --presets mid,pi0 --batch 8`
#   4. peak GPU memory of steps 2 and 3, polled from nvidia-smi every 0.2 s
# No figure from this script has been measured yet: no GPU was lent to this project so far.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-bench_gpu.txt}
BIN=${1:-target/release/robofft}
exec > >(tee "$OUT") 2>&1

echo "== machine"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || { echo "bench_gpu: nvidia-smi failed: no NVIDIA driver here"; exit 1; }
nvidia-smi | grep -o 'CUDA Version: [0-9.]*' || true
ldconfig -p | grep -E 'libcuda\.|libcudart|libcublas|libcurand|libnvrtc' || echo "(no CUDA runtime libraries in the loader cache)"

if [ ! -x "$BIN" ]; then
  command -v nvcc >/dev/null || { echo "bench_gpu: no $BIN and no nvcc to build one (eval \"\$(bash scripts/setup_cuda.sh)\" or carry a cuda build)"; exit 1; }
  echo "== building $BIN with --features cuda (CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-from the GPU})"
  cargo build --release --features cuda
fi
if ! "$BIN" --version >/dev/null 2>err.txt; then
  echo "bench_gpu: $BIN does not start here: $(head -1 err.txt)"
  exit 1
fi

# Peak GPU memory (MiB) used by any process while "$@" runs.
peak_of() {
  local log
  log=$(mktemp)
  ( while :; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits >> "$log" 2>/dev/null; sleep 0.2; done ) &
  local poller=$!
  local rc=0
  "$@" || rc=$?
  kill "$poller" 2>/dev/null || true
  echo "  peak GPU memory: $(sort -n "$log" | tail -1) MiB (nvidia-smi, every 0.2 s)"
  rm -f "$log"
  return $rc
}

echo "== 1. device parity (CUDA vs CPU)"
"$BIN" bench device --device cuda
echo "== 2. real-size π0 sampling latency, batch 1"
peak_of "$BIN" bench model --presets pi0 --batch 1 --reps 5 --device cuda
echo "== 3. update per chunk sample: RoboFFT N_mc 8 vs Flow-SDE"
peak_of "$BIN" bench rl --presets mid,pi0 --batch 8 --reps 3 --device cuda
echo "== done: $OUT"
