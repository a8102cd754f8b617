#!/usr/bin/env bash
# The GPU build, linted and type-checked on every CI run (scripts/test.sh calls this): `cargo clippy
# --features cuda -- -D warnings` of the whole workspace against CUDA 13.4 from PyPI (scripts/setup_cuda.sh).
# This is a check of the crates, not a link (no libcuda here): the Rust code and candle's PTX kernels compile
# with the real nvcc; the 15 objects of candle-kernels' libmoe.a (mixture-of-experts and GGUF kernels π0 does
# not use; 13 of the 24 minutes a cold check takes on 2 cores) are replaced by empty objects through an nvcc
# wrapper, in this check only. A user's `cargo build --release --features cuda` compiles all of them as usual.
# It shares target/ with the CPU build: check artifacts of another feature set sit beside the release ones.
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(bash scripts/setup_cuda.sh)"
wrapper_dir=target/cuda-check/nvcc-wrapper
mkdir -p "$wrapper_dir"
cat > "$wrapper_dir/nvcc" <<WRAP
#!/usr/bin/env bash
# Compiles everything with the real nvcc except candle-kernels' libmoe objects, which get an empty object.
last="\${@: -1}"
case "\$last" in
  *src/moe/*.cu|*src/mmq_gguf/*.cu|*src/mmvq_gguf.cu)
    out=""; prev=""
    for a in "\$@"; do [ "\$prev" = "-o" ] && out="\$a"; prev="\$a"; done
    exec cc -x c -c /dev/null -o "\$out" ;;
esac
exec "$CUDA_HOME/bin/nvcc" "\$@"
WRAP
chmod +x "$wrapper_dir/nvcc"
export NVCC="$PWD/$wrapper_dir/nvcc" CUDAFORGE_THREADS=${CUDAFORGE_THREADS:-2}
t0=$(date +%s)
cargo clippy --release --workspace --all-targets --features robofft/cuda -- -D warnings
echo "[check_cuda] cargo clippy --features cuda: ok in $(( $(date +%s) - t0 )) s (CUDA $(nvcc --version | grep -o 'release [0-9.]*'), compute cap $CUDA_COMPUTE_CAP)"
