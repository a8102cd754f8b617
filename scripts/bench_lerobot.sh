#!/usr/bin/env bash
# robofft against lerobot 0.6.1's PyTorch π0 on the same weights (robofft exports them in lerobot's layout,
# lerobot loads them strictly): parity of the actions for the same noise, chunk-sampling time, one expert-only
# loss forward+backward, peak RSS — same batch, same thread count, f32 CPU.
#   bash scripts/bench_lerobot.sh            # tiny (a few minutes, most of it the venv)
#   bash scripts/bench_lerobot.sh tiny-pi05  # π0.5 against lerobot's PI05Policy
#   bash scripts/bench_lerobot.sh tiny pi0   # + the real π0 size with random weights (~22 GB RAM, ~20 min); pi05 likewise
# Installs lerobot into .venv-lerobot (Python 3.12 from pyenv, pinned by scripts/lerobot-requirements.lock,
# ~5 GB: PyPI's torch wheel brings CUDA libraries). Not part of CI.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-lerobot
LOCK=scripts/lerobot-requirements.lock
THREADS=${THREADS:-2}
REPS=${REPS:-3}   # timed repetitions after a warm-up (REPS=1 for the real size)
stamp=$(sha256sum "$LOCK" | cut -d' ' -f1)
if [ "$(cat "$VENV/.lock-sha256" 2>/dev/null)" != "$stamp" ]; then
  py=$(ls -d "$HOME"/.pyenv/versions/3.12*/bin/python 2>/dev/null | tail -1 || true)
  [ -n "$py" ] || py=$(command -v python3.12 || true)
  [ -n "$py" ] || { echo "bench_lerobot: lerobot 0.6.1 needs Python 3.12 (pyenv install 3.12)" >&2; exit 1; }
  rm -rf "$VENV"
  "$py" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
  "$VENV/bin/pip" install -q -r "$LOCK"
  echo "$stamp" > "$VENV/.lock-sha256"
fi
cargo build --release -q
BIN=target/release/robofft
PY="$VENV/bin/python scripts/bench_lerobot.py"
export RAYON_NUM_THREADS=$THREADS HF_HUB_OFFLINE=1
for size in "${@:-tiny}"; do
  d=target/bench_lerobot/$size
  [ -f "$d/model.safetensors" ] || "$BIN" init --preset "$size" --layout lerobot --out "$d" --force >/dev/null
  $PY inputs --checkpoint "$d" --out "$d/inputs.safetensors"
  "$BIN" sample --checkpoint "$d" --inputs "$d/inputs.safetensors" --out "$d/robofft_out.safetensors" --force >/dev/null
  $PY run --checkpoint "$d" --inputs "$d/inputs.safetensors" --out "$d/lerobot_out.safetensors" --threads "$THREADS" --batch 1 --reps "$REPS" > "$d/lerobot.json"
  "$BIN" bench checkpoint --checkpoint "$d" --batch 1 --reps "$REPS" > "$d/robofft.json"
  $PY compare --dir "$d"
done
