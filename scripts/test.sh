#!/usr/bin/env bash
# The test suite, exactly as CI runs it: the reference venv, the LIBERO venv (+ headless rendering packages),
# then every Rust test in release mode
# (the model tests are f32 numerics, far too slow unoptimised). One profile is built: release.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_test_env.sh
bash scripts/setup_libero.sh
# Build against the interpreter the LIBERO workers will embed (its libpython, its version).
export PYO3_PYTHON="${PYO3_PYTHON:-${ROBOFFT_LIBERO_VENV:-$PWD/.venv-libero}/bin/python}"
cargo test --release --workspace
