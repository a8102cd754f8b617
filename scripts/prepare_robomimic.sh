#!/usr/bin/env bash
# Makes what a Robomimic finetuning config starts from, deterministically: scripted demonstrations of TASK with
# the imperfection dial (robomimic_demos.py; both layouts, DPPO's npz and robomimic's HDF5, under
# data/robomimic/<task>/) and the behaviour-cloned flow MLP bundle checkpoints/robomimic_<task>_bc
# (`robofft pretrain --robomimic`), or with FAMILY=diffusion DPPO's diffusion MLP checkpoints/robomimic_<task>_diffusion_bc
# from the same demonstrations. The processed Robomimic datasets cannot be downloaded here; with your own,
# run `robofft pretrain --robomimic TASK --dataset <dir or .hdf5> --out checkpoints/robomimic_<task>_bc` instead.
#   bash scripts/prepare_robomimic.sh lift        (~4 min of demonstrations + ~8 min of BC on 2 cores)
# Dials (environment): DEMOS (100), P_BAD (0.8: four in five demonstrations grasp off or drop; Lift's BC then
# starts at 58 % held-out, inside the paper's 40–70 %), SIGMA (0), SEED (1),
# BC_STEPS (2000), FAMILY (flow | diffusion), DATA (data/robomimic/<task>: where the demonstrations are recorded or
# found), FORCE=1 to replace an earlier bundle robofft wrote. Can's diffusion start (configs/study_robomimic_can_diffusion.toml):
#   FAMILY=diffusion P_BAD=0.4 BC_STEPS=8000 DATA=data/robomimic/can_p04 bash scripts/prepare_robomimic.sh can
set -euo pipefail
cd "$(dirname "$0")/.."
task=${1:?usage: prepare_robomimic.sh lift|can|square|transport}
DEMOS=${DEMOS:-100} P_BAD=${P_BAD:-0.8} SIGMA=${SIGMA:-0} SEED=${SEED:-1} BC_STEPS=${BC_STEPS:-2000} FAMILY=${FAMILY:-flow}
case "$FAMILY" in
  flow) out="checkpoints/robomimic_${task}_bc" ;;
  diffusion) out="checkpoints/robomimic_${task}_diffusion_bc" ;;
  *) echo "FAMILY=$FAMILY: flow or diffusion" >&2; exit 2 ;;
esac
bash scripts/setup_robomimic.sh
exe=target/release/robofft
[ -x "$exe" ] || cargo build --release -p robofft
data=${DATA:-data/robomimic/$task}
if [ -f "$data/train.npz" ] && [ -f "$data/low_dim.hdf5" ]; then
  echo "[prepare-robomimic] $data exists: kept (remove it to record again)"
else
  echo "[prepare-robomimic] recording $DEMOS scripted $task demonstrations (seed $SEED, p_bad $P_BAD, sigma $SIGMA) → $data"
  # robosuite's warnings go to a temporary log; on failure its last lines (the recorder's error) are shown.
  log=$(mktemp -t robofft-demos.XXXXXX.log)
  if ! .venv-robomimic/bin/python libero_bridge/python/robomimic_demos.py "$task" "$DEMOS" "$data" --seed "$SEED" --p-bad "$P_BAD" --sigma "$SIGMA" 2>"$log" | tail -1; then
    tail -5 "$log" >&2; exit 1
  fi
  rm -f "$log"
fi
force=(); [ "${FORCE:-0}" = 1 ] && force=(--force)
"$exe" pretrain --robomimic "$task" --family "$FAMILY" --dataset "$data" --out "$out" --steps "$BC_STEPS" --seed 0 "${force[@]}"
