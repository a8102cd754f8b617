#!/usr/bin/env bash
# The test suite, exactly as CI runs it: the reference venv, the LIBERO venv (+ headless rendering packages),
# then every Rust test in release mode, then the `cuda` feature checked (scripts/check_cuda.sh)
# (the model tests are f32 numerics, far too slow unoptimised). One profile is built: release.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_test_env.sh
bash scripts/setup_libero.sh
# Build against the interpreter the LIBERO workers will embed (its libpython, its version).
export PYO3_PYTHON="${PYO3_PYTHON:-${ROBOFFT_LIBERO_VENV:-$PWD/.venv-libero}/bin/python}"
# One candle CPU thread per test: the tests run two at a time on 2 cores, and the tiny model's ops are too
# small to split, so candle's own 2-thread pool only spins (learning tests 518 s → 272 s, same figures).
# Set RAYON_NUM_THREADS yourself to override.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-1}"
# The habits first: formatting (rustfmt.toml) and clippy with every warning an error (release profile: it
# shares the dependencies' build with the tests below).
cargo fmt --all -- --check
cargo clippy --release --workspace --all-targets -- -D warnings
cargo test --release --workspace
# The GPU build (`--features cuda`) checked against CUDA 13.4 from PyPI, so a GPU user's build is never broken.
bash scripts/check_cuda.sh
