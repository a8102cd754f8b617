#!/usr/bin/env bash
# Fresh machine → everything installed, robofft built, and its main job on the embedded default: the tiny π0
# behaviour-cloned and then RoboFFT-finetuned on the built-in task, with a before/after table and an export.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v cargo >/dev/null; then
  echo "cargo not found: install Rust (https://rustup.rs) first" >&2
  exit 1
fi
echo "[setup] LIBERO: rendering libraries and the pinned venv"
bash scripts/setup_libero.sh
# Build against the interpreter the LIBERO workers will embed (its libpython, its version).
export PYO3_PYTHON="${PYO3_PYTHON:-${ROBOFFT_LIBERO_VENV:-$PWD/.venv-libero}/bin/python}"
echo "[setup] building robofft (release)"
cargo build --release
BIN=target/release/robofft
echo "[setup] the main job on the embedded default: robofft quickstart"
# --force: a second setup replaces the checkpoint the first one exported (robofft's own, nothing else).
"$BIN" quickstart --force
"$BIN" info checkpoints/quickstart
