#!/usr/bin/env bash
# The test suite, exactly as CI runs it: the reference venv, then every Rust test in release mode
# (the model tests are f32 numerics, far too slow unoptimised). One profile is built: release.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_test_env.sh
cargo test --release --workspace
