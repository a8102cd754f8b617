#!/usr/bin/env bash
# Regenerates BENCHMARKS.md: every figure comes from one robofft run, ratios measured side by side.
#   bash scripts/bench.sh                      # ~30 min on 2 cores (+ the lerobot venv the first time)
#   LEROBOT_SIZES="tiny tiny-pi05 pi0 pi05" bash scripts/bench.sh   # + the real sizes against lerobot (~23 GB RAM, ~15 min each)
#   REAL_SIZE=1 bash scripts/bench.sh          # + the real π0 end to end (f32 and bf16), its update cost and precision figures (~55 min, 21 GB)
#   STUDIES=1 bash scripts/bench.sh            # + the learning-curve, ablation and VLA-settings studies (~52 min)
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
  "$BIN" bench model --presets tiny --reps 15
  "$BIN" bench model --presets mid --reps 1
  echo '```'
  echo
  echo '## RL: policy-update cost per chunk sample (RoboFFT vs π_RL, same model and batch)'
  echo
  echo '```'
  for scope in expert full; do
    "$BIN" bench rl --presets tiny --batch 8 --reps 15 --scope $scope
    "$BIN" bench rl --presets mid --batch 2 --reps 1 --scope $scope
  done
  if [ -n "${REAL_SIZE:-}" ]; then
    "$BIN" bench rl --presets pi0 --batch 1 --reps 1 --fused-only --n-mc 8   # ~15 min, ~16 GB
  fi
  echo '```'
  echo
  if [ -n "${STUDIES:-}" ]; then
    # The learning curves (~15 min), the ablations (~27 min), the VLA settings (~10 min) and the VLA settings
    # across action-expert sizes (~33 min): tables here, plots in results/study_*/curves.png.
    for s in methods ablations vla sizes; do
      "$BIN" study --config configs/study_$s.toml --jobs 2 --threads 1 >/dev/null
      cat results/study_$s/study.md
      echo
    done
  fi
  echo '## Memory: peak RSS of one update per train scope and size; projection for π0 on an 80 GB GPU'
  echo
  echo '```'
  "$BIN" bench memory --presets tiny,mid --batch 4
  echo '```'
  echo
  echo '## Precision: bf16-stored frozen weights against f32'
  echo
  echo '```'
  "$BIN" bench precision --presets tiny,tiny-pi05,mid${REAL_SIZE:+,pi0}
  echo '```'
  echo
  if [ -n "${REAL_SIZE:-}" ]; then
    echo '## Real size end to end on this CPU: LIBERO iteration, checkpoint, resume, export, sample'
    echo
    bash scripts/bench_real_size.sh pi0 2>/dev/null
    echo
    PRECISION=bf16 bash scripts/bench_real_size.sh pi0 2>/dev/null
    echo
  fi
  echo '## Against lerobot 0.6.1 (PyTorch π0 and π0.5): same weights, same noise, same batch and threads'
  echo
  echo '```'
  REPS=1 bash scripts/bench_lerobot.sh ${LEROBOT_SIZES:-tiny tiny-pi05} 2>/dev/null
  echo '```'
  echo
  echo '## LIBERO: env steps/s for 1 and 2 worker processes, bridge overhead'
  echo
  echo '```'
  bash scripts/setup_libero.sh >/dev/null
  "$BIN" bench libero --steps 30 --workers 1,2 2>/dev/null
  "$BIN" bench libero --steps 30 --workers 1,2 --fast-render 2>/dev/null
  echo '```'
  echo
  cat scripts/benchmarks_notes.md
} > "$out.tmp"
mv "$out.tmp" "$out"
echo "wrote $out"
