#!/usr/bin/env bash
# The real-size policy end to end on this CPU, outside the tests: `robofft init --preset pi0` (random weights,
# f32) → one RoboFFT iteration on real LIBERO (1 env, expert scope) → checkpoint → resume for one more →
# export (lerobot layout) → `robofft sample` on the export and on the run's own checkpoint (the same actions).
# Prints each phase's wall time and peak RSS (/usr/bin/time), and the save's own peak as `finetune` reports it.
#   bash scripts/bench_real_size.sh [pi0|pi05] [WORKDIR]     (pi0 on 2 cores: about 15 minutes, 21 GB of memory, 35 GB of disk)
#   PRECISION=bf16 bash scripts/bench_real_size.sh              (frozen weights kept in bf16: policy.precision)
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET=${1:-pi0}
W=${2:-${TMPDIR:-/tmp}/robofft-real-$PRESET}
BIN=${BIN:-$PWD/target/release/robofft}
[ -x "$BIN" ] || { echo "build first: cargo build --release" >&2; exit 1; }
[ -x .venv-ref/bin/python ] || bash scripts/setup_test_env.sh >/dev/null
report_only=${REPORT_ONLY:-0}   # REPORT_ONLY=1: print the table of an earlier run in WORKDIR
FROM=${FROM:-init}              # FROM=resume (…): continue an interrupted run in WORKDIR from that phase
[ "$report_only" = 1 ] || [ "$FROM" != init ] || { rm -rf "$W" && mkdir -p "$W"; }
started=0

phase() { # name, command…: runs it, keeps its log, records "seconds peak_kB"
  local name=$1; shift
  [ "$name" = "$FROM" ] && started=1
  [ "$started" = 1 ] || return 0
  echo "[real-size] $name: $*" >&2
  if ! /usr/bin/time -f "%e %M" -o "$W/time.$name" "$@" >"$W/log.$name" 2>&1; then
    tail -30 "$W/log.$name" >&2
    echo "[real-size] $name failed (log: $W/log.$name)" >&2
    exit 1
  fi
}

if [ "$report_only" != 1 ]; then
phase init "$BIN" init --preset "$PRESET" --out "$W/init"
# LIBERO's smoke settings with the real model: 1 env in 1 worker, 10-step episodes, N_mc 2, one minibatch.
PRECISION=${PRECISION:-f32}
SETS=(--set policy.precision="$PRECISION" --set policy.checkpoint="$W/init" --set env.tasks=[0] --set env.num_workers=1 --set rl.rollout.num_envs=1
      --set eval.every=0 --set eval.videos=0 --set rl.ppo.minibatch_size=2 --set rl.ppo.micro_batch_size=1)
phase finetune "$BIN" finetune --config configs/libero_smoke.toml --run-dir "$W/run" --set rl.iterations=1 "${SETS[@]}"
phase resume "$BIN" finetune --resume "$W/run" --set rl.iterations=2
phase export "$BIN" export --run "$W/run" --out "$W/export" --layout lerobot
# Inputs for `sample`: the model's own shapes, numpy only (safetensors written by hand).
[ -f "$W/inputs.safetensors" ] || .venv-ref/bin/python - "$W/export" "$W/inputs.safetensors" <<'PY'
import json, os, sys
import numpy as np
ck, out = sys.argv[1], sys.argv[2]
cfg = json.load(open(os.path.join(ck, "config.json")))
s, L, S, H, A = cfg["image_resolution"][0], cfg["tokenizer_max_length"], cfg["max_state_dim"], cfg["chunk_size"], cfg["max_action_dim"]
g = np.random.default_rng(0)
x = {
    "images": np.tanh(g.standard_normal((1, 3, 3, s, s))).astype(np.float32),
    "image_masks": np.array([[1, 1, 0]], dtype=np.uint8),
    "tokens": g.integers(3, 257152, (1, L)).astype(np.int64),
    "token_masks": np.array([[1] * 12 + [0] * (L - 12)], dtype=np.uint8),
    "state": g.standard_normal((1, S)).astype(np.float32),
    "noise": g.standard_normal((1, H, A)).astype(np.float32),
}
names = {np.float32: "F32", np.int64: "I64", np.uint8: "U8"}
header, off, blobs = {}, 0, []
for k, v in x.items():
    b = np.ascontiguousarray(v).tobytes()
    header[k] = {"dtype": names[v.dtype.type], "shape": list(v.shape), "data_offsets": [off, off + len(b)]}
    off += len(b)
    blobs.append(b)
h = json.dumps(header).encode()
h += b" " * (-(8 + len(h)) % 8)
with open(out, "wb") as f:
    f.write(len(h).to_bytes(8, "little") + h + b"".join(blobs))
PY
phase sample_export "$BIN" sample --precision "$PRECISION" --checkpoint "$W/export" --inputs "$W/inputs.safetensors" --out "$W/out_export.safetensors"
phase sample_run "$BIN" sample --precision "$PRECISION" --checkpoint "$W/run/checkpoints/last/pretrained_model" --inputs "$W/inputs.safetensors" --out "$W/out_run.safetensors"
[ "$started" = 1 ] || { echo "FROM=$FROM is not a phase" >&2; exit 1; }
fi
cmp -s "$W/out_export.safetensors" "$W/out_run.safetensors" && same="identical" || same="DIFFERENT"

echo "precision $PRECISION"
echo "| phase | wall s | peak RSS GB | notes |"
echo "|---|---:|---:|---|"
for p in init finetune resume export sample_export sample_run; do
  read -r secs kb < "$W/time.$p"
  note=""
  case $p in
    finetune|resume) note=$(grep -o "saved .* in the iterations\? before.*" "$W/log.$p" | tail -1 | sed 's/^saved [^ ]* (\([0-9.]* MB\))/checkpoint \1,/' || true) ;;
    export) note="$(du -sb "$W/export/model.safetensors" | awk '{printf "%.2f GB written", $1/1e9}')" ;;
    sample_run) note="the run's checkpoint (base + trained): actions $same to the export's" ;;
  esac
  gb=$(echo "$kb" | awk '{print $1/1e6}')
  # finetune resets its peak RSS around each save (to report the save's own), which also resets what
  # /usr/bin/time sees: the phase's peak is the largest of the figures finetune printed.
  if [ "$p" = finetune ] || [ "$p" = resume ]; then
    gb=$( { echo "$gb"; grep -o "peak [0-9.]* GB" "$W/log.$p" | awk '{print $2}'; } | sort -g | tail -1)
  fi
  printf "| %s | %.0f | %.2f | %s |\n" "$p" "$secs" "$gb" "$note"
done
du -sb "$W/run/checkpoints/000001" "$W/init/model.safetensors" | awk '{printf "%s: %.2f GB\n", $2, $1/1e9}'
