#!/usr/bin/env bash
# Creates .venv-ref: the Python that runs the independent float64 π0 reference (numpy), the SentencePiece
# reference the tokenizer test compares with (the `sentencepiece` package) and TensorBoard's own event reader
# the run tests read robofft's event files back with (the `tensorboard` package) and FFmpeg's H.264 decoder the video test
# decodes evaluation videos with (PyAV, the `av` package: a manylinux wheel carrying libavcodec; no apt ffmpeg).
# Idempotent and fast when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv-ref/bin/python ] || ! .venv-ref/bin/python -c "import numpy, sentencepiece, tensorboard, av" 2>/dev/null; then
  echo "[setup] creating .venv-ref with numpy, sentencepiece, tensorboard and av (references for the parity, tokenizer, event-file and video tests)"
  [ -x .venv-ref/bin/python ] || "$PY" -m venv .venv-ref
  .venv-ref/bin/pip install --quiet --disable-pip-version-check --only-binary=av "numpy>=1.26,<3" "sentencepiece==0.2.3" "tensorboard==2.22.0" "av==18.1.1"
else
  echo "[setup] .venv-ref is ready"
fi
