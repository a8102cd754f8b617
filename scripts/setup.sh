#!/usr/bin/env bash
# Fresh machine → a built robofft and its main job on the embedded default (the tiny π0 on the built-in task).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v cargo >/dev/null; then
  echo "cargo not found: install Rust (https://rustup.rs) first" >&2
  exit 1
fi
echo "[setup] LIBERO: rendering libraries and the pinned venv"
bash scripts/setup_libero.sh
echo "[setup] building robofft (release)"
cargo build --release
BIN=target/release/robofft
CK=checkpoints/tiny
if [ ! -f "$CK/model.safetensors" ]; then
  echo "[setup] writing the tiny random-weight π0 to $CK"
  "$BIN" init --preset tiny --out "$CK"
fi
"$BIN" info "$CK"
echo "[setup] the main job on the embedded default: BC on the built-in task, then RoboFFT finetuning"
"$BIN" quickstart
