#!/usr/bin/env bash
# The test suite, exactly as CI runs it: the reference venv, the LIBERO venv (+ headless rendering packages), the
# Robomimic venv (robosuite 1.5),
# formatting, clippy on the `cuda` build (scripts/check_cuda.sh), then every Rust test in release mode (the
# model tests are f32 numerics, far too slow unoptimised). One profile is built: release. Each phase prints
# its wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
phase() { echo "[test.sh] $1: done $(( $(date +%s) - t0 )) s after the start"; }
# The venvs install side by side (mostly downloads and unpacking): the reference venv, the Robomimic venv and the
# CUDA compiler wheels in the background, the LIBERO venv (apt packages too) in front; each background log is
# printed whole once it ends, and a failed one fails the run with its log.
mkdir -p target/setup-logs
declare -A bg=()
bash scripts/setup_test_env.sh > target/setup-logs/ref.log 2>&1 & bg[ref]=$!
bash scripts/setup_robomimic.sh > target/setup-logs/robomimic.log 2>&1 & bg[robomimic]=$!
bash scripts/setup_cuda.sh > /dev/null 2> target/setup-logs/cuda.log & bg[cuda]=$!
bash scripts/setup_libero.sh
for name in ref robomimic cuda; do
  if wait "${bg[$name]}"; then cat "target/setup-logs/$name.log"; else
    cat "target/setup-logs/$name.log"; echo "[test.sh] the $name setup failed (target/setup-logs/$name.log)" >&2; exit 1
  fi
done
phase "venvs"
# Build against the interpreter the LIBERO workers will embed (its libpython, its version).
export PYO3_PYTHON="${PYO3_PYTHON:-${ROBOFFT_LIBERO_VENV:-$PWD/.venv-libero}/bin/python}"
# One candle CPU thread per test: the tests run two at a time on 2 cores, and the tiny model's ops are too
# small to split, so candle's own 2-thread pool only spins (learning tests 518 s → 272 s, same figures).
# Set RAYON_NUM_THREADS yourself to override.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-1}"
# The habits first: formatting (rustfmt.toml), then clippy with every warning an error — run on the GPU build
# (`--features cuda`) by scripts/check_cuda.sh against CUDA 13.4 from PyPI, so one pass both lints the code and
# proves a GPU user's build compiles. robofft's one `cfg(feature = "cuda")` branch is the GPU's free memory
# (`model/src/config.rs::free_memory_gib`); otherwise the feature only switches candle's backend on, so this lints
# the code the CPU build compiles plus that branch. Its check artifacts
# share target/ (build scripts, proc macros) with the release tests below.
cargo fmt --all -- --check
bash scripts/check_cuda.sh
phase "fmt, clippy on the cuda build"
cargo test --release --workspace
phase "cargo test --release"
# The GPU path's own scripts, on the CPU (~10 s; no cuda build): the bundle launcher on a fake bundle, and the
# one GPU script's dry run (every step with the tiny presets, the binary just tested), so neither rots before a
# GPU is lent.
bash scripts/test_launcher.sh
BENCH_OUT=target/bench-gpu-dry bash scripts/bench_gpu.sh --dry-run > target/bench-gpu-dry.log 2>&1 || { tail -30 target/bench-gpu-dry.log; echo "bench_gpu.sh --dry-run failed (target/bench-gpu-dry.log)"; exit 1; }
phase "GPU launcher test, bench_gpu.sh --dry-run"
