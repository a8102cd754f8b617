#!/usr/bin/env bash
# Regenerates BENCHMARKS.md: every figure comes from one robofft run, ratios measured side by side.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q
BIN=target/release/robofft
out=BENCHMARKS.md
{
  echo "# Benchmarks"
  echo
  echo "Produced by \`bash scripts/bench.sh\` on $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //'))."
  echo "Read the ratios; absolute times depend on the machine. f32 on CPU."
  echo
  echo '## Model: sampling with/without the prefix cache, flow-matching loss for N_mc copies'
  echo
  echo '```'
  "$BIN" bench model --presets tiny,mid --reps 3
  echo '```'
  echo
  echo '## RL: policy-update cost per chunk sample (RoboFFT vs π_RL, same model and batch)'
  echo
  echo '```'
  "$BIN" bench rl --presets tiny,mid --batch 8 --reps 3
  echo '```'
  echo
  echo '## LIBERO: env steps/s for 1 and 2 worker processes, bridge overhead'
  echo
  echo '```'
  bash scripts/setup_libero.sh >/dev/null
  "$BIN" bench libero --steps 30 --workers 1,2 2>/dev/null
  "$BIN" bench libero --steps 30 --workers 1,2 --fast-render 2>/dev/null
  echo '```'
} > "$out.tmp"
mv "$out.tmp" "$out"
echo "wrote $out"
