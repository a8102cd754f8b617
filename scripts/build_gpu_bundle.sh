#!/usr/bin/env bash
# Builds the GPU bundle on a machine WITHOUT a GPU or CUDA toolkit, for a GPU machine WITHOUT network or Rust:
#   bash scripts/build_gpu_bundle.sh            # -> gpu-bundle/ (git-ignored), its size printed, must be <= 64 MiB
# Then on the GPU machine, from the repo root with gpu-bundle/ carried along:
#   gpu-bundle/robofft-gpu --version            # the launcher: finds the CUDA libraries there, runs the binary
#   bash scripts/bench_gpu.sh                   # the one GPU script (uses gpu-bundle/robofft-gpu when present)
# What it does (../shared/docs/gpu.md has the background):
#   1. CUDA compiler wheels from PyPI into their own venv (scripts/setup_cuda.sh), version ROBOFFT_CUDA_VERSION;
#   2. link-only stubs for the libraries no wheel here ships (libcuda.so.1 is the driver's; cuBLAS, cuBLASLt,
#      cuRAND, NVRTC), generated from the function names cudarc's `sys` modules declare. The binary records only
#      their sonames; on the GPU machine the launcher puts the real ones on the library path;
#   3. `cargo build --release -p robofft --features cuda` into target/gpu-bundle (its own target dir: the CPU
#      build in target/release is left alone). candle-kernels' libmoe.a (mixture-of-experts and GGUF kernels π0
#      never calls; 13 of the 20 minutes of a cold build on 2 cores) is replaced by one object whose functions
#      abort, through an nvcc wrapper as in scripts/check_cuda.sh. ROBOFFT_GPU_FULL_KERNELS=1 compiles them;
#   4. gpu-bundle/: the stripped binary, the libpython it was linked against (stripped; the binary needs it to
#      load, though no bench command starts Python) and the launcher.
# Cold build: about 20 minutes of one core. On a shared machine run it as
#   nice -n 19 env CARGO_BUILD_JOBS=1 CUDAFORGE_THREADS=1 bash scripts/build_gpu_bundle.sh > build_gpu.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."

# THE CUDA version of the compiler, the one setting that decides where the binary runs. candle embeds PTX that
# the driver compiles at load time, and a driver refuses PTX from a newer nvcc ("unsupported PTX version"):
# choose a version <= the "CUDA Version" that `nvidia-smi` prints on the target machine. The lent machines
# run driver 580.x = CUDA 13.0. scripts/setup_cuda.sh holds the wheel pins per version (13.0 and 13.4).
CUDA_VERSION=${ROBOFFT_CUDA_VERSION:-13.0}
# The card: 90 = H100/H200 (candle-kernels makes it sm_90a, which runs on Hopper only); 80 A100, 89 RTX 4090.
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
TARGET_DIR=${ROBOFFT_GPU_TARGET_DIR:-target/gpu-bundle}
BUNDLE=${ROBOFFT_GPU_BUNDLE:-gpu-bundle}
LIMIT_MIB=64
export PYO3_PYTHON=${PYO3_PYTHON:-$(command -v python3)}
log() { echo "[build_gpu_bundle] $*" >&2; }

eval "$(ROBOFFT_CUDA_VERSION=$CUDA_VERSION ROBOFFT_CUDA_VENV=.venv-cuda${CUDA_VERSION//./} bash scripts/setup_cuda.sh)"
got=$(nvcc --version | grep -o 'release [0-9.]*' | cut -d' ' -f2)
[ "$got" = "$CUDA_VERSION" ] || { echo "build_gpu_bundle: nvcc is $got, wanted $CUDA_VERSION" >&2; exit 1; }

# --- 2. link stubs (before the first cargo command: cudarc's build script adds lib/stubs only if it exists).
cargo fetch --locked -q
cudarc_ver=$(grep -A1 '^name = "cudarc"$' Cargo.lock | sed -n 's/^version = "\(.*\)"/\1/p')
cudarc=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/"cudarc-$cudarc_ver" | head -1)
kernels_ver=$(grep -A1 '^name = "candle-kernels"$' Cargo.lock | sed -n 's/^version = "\(.*\)"/\1/p')
kernels=$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/"candle-kernels-$kernels_ver" | head -1)
stubs=$CUDA_HOME/lib/stubs
mkdir -p "$stubs" "$TARGET_DIR"
# soname : cudarc sys module : -l name
for spec in libcuda.so.1:driver:cuda libcublas.so.13:cublas:cublas libcublasLt.so.13:cublaslt:cublasLt \
            libcurand.so.10:curand:curand libnvrtc.so.13:nvrtc:nvrtc; do
  IFS=: read -r soname module lname <<< "$spec"
  src=$TARGET_DIR/stub-$lname.c
  # Every `pub unsafe fn NAME(` of the module is an extern "C" symbol under cudarc's dynamic-linking feature;
  # a stub returning a nonzero status is all the linker needs (it never runs: the real library replaces it).
  grep -oP '^pub unsafe fn \K[A-Za-z0-9_]+' "$cudarc/src/$module/sys/mod.rs" | sort -u | sed 's/.*/int &(void) { return 999; }/' > "$src"
  [ -s "$src" ] || { echo "build_gpu_bundle: no functions found in $cudarc/src/$module/sys/mod.rs" >&2; exit 1; }
  gcc -shared -fPIC -Wl,-soname,"$soname" -o "$stubs/$soname" "$src"
  ln -sf "$soname" "$stubs/lib$lname.so"
done
ln -sf libcudart.so.13 "$CUDA_HOME/lib/libcudart.so"
log "link stubs in $stubs ($(ls "$stubs" | tr '\n' ' '))"

# --- 3. the nvcc wrapper that leaves out libmoe (see the header), then the build.
if [ "${ROBOFFT_GPU_FULL_KERNELS:-0}" != 1 ]; then
  grep -oP '^\s*pub fn \K[A-Za-z0-9_]+' "$kernels/src/ffi.rs" | sort -u \
    | sed 's/.*/void &(void) { fprintf(stderr, "robofft gpu bundle: candle kernel & left out of this build\\n"); abort(); }/' \
    | { echo '#include <stdio.h>'; echo '#include <stdlib.h>'; cat; } > "$TARGET_DIR/moe_stub.c"
  wrapper_dir=$PWD/$TARGET_DIR/nvcc-wrapper
  mkdir -p "$wrapper_dir"
  cat > "$wrapper_dir/nvcc" <<WRAP
#!/usr/bin/env bash
# Real nvcc for everything but candle-kernels' libmoe sources: the first one becomes the abort stubs of every
# function in its ffi.rs, the others empty objects (one definition per symbol in the archive).
last="\${@: -1}"
case "\$last" in
  *src/moe/*.cu|*src/mmq_gguf/*.cu|*src/mmvq_gguf.cu)
    out=""; prev=""
    for a in "\$@"; do [ "\$prev" = "-o" ] && out="\$a"; prev="\$a"; done
    case "\$last" in
      *src/moe/moe_gguf.cu) exec cc -fPIC -c "$PWD/$TARGET_DIR/moe_stub.c" -o "\$out" ;;
      *) exec cc -x c -c /dev/null -o "\$out" ;;
    esac ;;
esac
exec "$CUDA_HOME/bin/nvcc" "\$@"
WRAP
  chmod +x "$wrapper_dir/nvcc"
  export NVCC=$wrapper_dir/nvcc
fi
export CUDAFORGE_THREADS=${CUDAFORGE_THREADS:-1}
t0=$(date +%s)
log "cargo build --release -p robofft --features cuda (CUDA $CUDA_VERSION, compute cap $CUDA_COMPUTE_CAP, target dir $TARGET_DIR)"
CARGO_TARGET_DIR=$TARGET_DIR cargo build --release --locked -p robofft --features cuda
log "built in $(( $(date +%s) - t0 )) s"

# --- 4. the bundle.
bin=$TARGET_DIR/release/robofft
rm -rf "$BUNDLE"
mkdir -p "$BUNDLE/bin" "$BUNDLE/lib"
strip -o "$BUNDLE/bin/robofft" "$bin"
# pyo3 links the interpreter's libpython (LIBERO's workers embed it); the GPU machine's Python may be another
# version or static, so the bundle carries it (no bench command starts the interpreter).
if readelf -d "$bin" | grep -q 'NEEDED.*libpython'; then
  libpy=$(LD_LIBRARY_PATH=$stubs ldd "$bin" | awk '/libpython/ {print $3}')
  [ -f "$libpy" ] || { echo "build_gpu_bundle: cannot find the libpython $bin links (PYO3_PYTHON=$PYO3_PYTHON)" >&2; exit 1; }
  strip --strip-unneeded -o "$BUNDLE/lib/$(basename "$libpy")" "$libpy"
fi
cp scripts/robofft-gpu "$BUNDLE/robofft-gpu"
chmod +x "$BUNDLE/robofft-gpu"
needed=$(readelf -d "$bin" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p' | tr '\n' ' ')
# What the launcher must find on the GPU machine: every shared library the binary needs but the C runtime's.
echo "$needed" | tr ' ' '\n' | grep -vE '^(libc|libm|libgcc_s|libstdc\+\+|libdl|libpthread|librt|ld-linux.*)\.so' | grep . | tr '\n' ' ' > "$BUNDLE/NEEDED"
echo >> "$BUNDLE/NEEDED"
{
  echo "robofft $(git rev-parse --short HEAD 2>/dev/null || echo '?')$(git diff --quiet HEAD 2>/dev/null || echo '+dirty'), built $(date -u +%FT%TZ)"
  echo "CUDA $CUDA_VERSION (nvcc $(nvcc --version | grep -o 'V[0-9][0-9.]*')), CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP, libmoe $([ "${ROBOFFT_GPU_FULL_KERNELS:-0}" = 1 ] && echo compiled || echo 'left out (abort stubs)')"
  echo "needed: $needed"
} > "$BUNDLE/BUILD_INFO"
# The newest glibc symbol version the binary and the bundled libpython need: the launcher checks it first.
{ objdump -T "$BUNDLE/bin/robofft"; for f in "$BUNDLE"/lib/*; do [ -f "$f" ] && objdump -T "$f"; done; } | grep -o 'GLIBC_[0-9.]*' | sed 's/GLIBC_//' | sort -uV | tail -1 > "$BUNDLE/GLIBC"
echo "needs glibc >= $(cat "$BUNDLE/GLIBC")" >> "$BUNDLE/BUILD_INFO"
cat "$BUNDLE/BUILD_INFO" >&2
size=$(du -sb "$BUNDLE" | cut -f1)
mib=$(awk -v s="$size" 'BEGIN { printf "%.1f", s / 1048576 }')
echo "[build_gpu_bundle] $BUNDLE: $mib MiB ($size bytes; limit $LIMIT_MIB MiB)"
[ "$size" -le $((LIMIT_MIB * 1048576)) ] || { echo "build_gpu_bundle: $BUNDLE is $mib MiB, over $LIMIT_MIB MiB" >&2; exit 1; }
