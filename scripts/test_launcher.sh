#!/usr/bin/env bash
# The GPU bundle's launcher (scripts/robofft-gpu) on a fake bundle, in well under a second (scripts/test.sh runs
# it; no cuda build needed): with the CUDA libraries nowhere it prints ONE line naming each missing one and
# where it looked, rc 127; with them in a python3's site-packages/nvidia/*/lib and on LD_LIBRARY_PATH it puts
# their folders on the library path and execs the binary with the arguments; one library missing is named alone.
# When a built gpu-bundle/ exists, its launcher is also run as it is: on a machine without a driver it must
# print the one line.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
fail() { echo "test_launcher: FAIL: $*" >&2; exit 1; }
mkdir -p "$tmp/bundle/bin" "$tmp/bundle/lib" "$tmp/pybin" "$tmp/site/nvidia/cu13/lib" "$tmp/driver"
cp scripts/robofft-gpu "$tmp/bundle/robofft-gpu"
echo "libcuda.so.1 libcublas.so.13 libcublasLt.so.13 libcurand.so.10 libnvrtc.so.13 libpython3.11.so.1.0" > "$tmp/bundle/NEEDED"
touch "$tmp/bundle/lib/libpython3.11.so.1.0"
cat > "$tmp/bundle/bin/robofft" <<'EOF'
#!/usr/bin/env bash
echo "ran: $* | LD_LIBRARY_PATH=$LD_LIBRARY_PATH"
EOF
chmod +x "$tmp/bundle/bin/robofft"
# A python3 whose site-packages hold NVIDIA's wheels (the GPU machine's layout).
cat > "$tmp/pybin/python3" <<EOF
#!/usr/bin/env bash
echo "$tmp/site"
EOF
chmod +x "$tmp/pybin/python3"
launch() { env -i HOME="$HOME" PATH="$1" LD_LIBRARY_PATH="${2:-}" "$tmp/bundle/robofft-gpu" "${@:3}"; }

# 1. Nothing there (only the system's folders and this fake python3, whose site-packages are still empty).
set +e
out=$(launch "$tmp/pybin:/usr/bin:/bin" "" --version 2>&1); rc=$?
set -e
[ "$rc" = 127 ] || fail "no libraries: rc $rc, want 127: $out"
[ "$(printf '%s\n' "$out" | wc -l)" = 1 ] || fail "no libraries: not one line: $out"
for want in "missing libcuda.so.1 (the NVIDIA driver)" libcublasLt.so.13 libnvrtc.so.13 "ldconfig -p" "/usr/local/cuda*/lib64" "nvidia/*/lib of $tmp/pybin/python3"; do
  case "$out" in *"$want"*) ;; *) fail "no libraries: '$want' not in: $out" ;; esac
done
case "$out" in *libpython*) fail "the bundled libpython counted as missing: $out" ;; esac

# 2. The driver on LD_LIBRARY_PATH, the rest in the wheels: runs the binary with both folders on the path.
touch "$tmp/driver/libcuda.so.1" "$tmp/site/nvidia/cu13/lib/"{libcublas.so.13,libcublasLt.so.13,libcurand.so.10,libnvrtc.so.13}
out=$(launch "$tmp/pybin:/usr/bin:/bin" "$tmp/driver" bench device --device cuda 2>&1) || fail "all libraries: rc $?: $out"
case "$out" in "ran: bench device --device cuda | LD_LIBRARY_PATH="*"$tmp/driver"*"$tmp/site/nvidia/cu13/lib"*"$tmp/bundle/lib"*) ;; *) fail "all libraries: $out" ;; esac
out=$(launch "$tmp/pybin:/usr/bin:/bin" "$tmp/driver" --gpu-libs 2>&1) || fail "--gpu-libs: $out"
case "$out" in *"libnvrtc.so.13=$tmp/site/nvidia/cu13/lib"*"libpython3.11.so.1.0=$tmp/bundle/lib"*) ;; *) fail "--gpu-libs: $out" ;; esac

# 3. One library missing: named alone.
rm "$tmp/site/nvidia/cu13/lib/libcublasLt.so.13"
set +e
out=$(launch "$tmp/pybin:/usr/bin:/bin" "$tmp/driver" --version 2>&1); rc=$?
set -e
[ "$rc" = 127 ] && [ "$(printf '%s\n' "$out" | wc -l)" = 1 ] || fail "cuBLASLt missing: rc $rc: $out"
case "$out" in "robofft-gpu: missing libcublasLt.so.13; looked in "*) ;; *) fail "cuBLASLt missing: $out" ;; esac

# 4. A bundle linked against a newer glibc than this machine's: one line, before any library search.
echo 9.99 > "$tmp/bundle/GLIBC"
set +e
out=$(launch "$tmp/pybin:/usr/bin:/bin" "$tmp/driver" --version 2>&1); rc=$?
set -e
[ "$rc" = 127 ] || fail "new glibc: rc $rc: $out"
case "$out" in "robofft-gpu: this machine's glibc "*" is older than the 9.99 the bundle was linked against"*) ;; *) fail "new glibc: $out" ;; esac
echo 2.17 > "$tmp/bundle/GLIBC"
touch "$tmp/site/nvidia/cu13/lib/libcublasLt.so.13"
out=$(launch "$tmp/pybin:/usr/bin:/bin" "$tmp/driver" --version 2>&1) || fail "old glibc requirement: $out"

# 5. The real bundle, when built, on this machine (no driver here): the one line, not a loader trace.
if [ -x gpu-bundle/robofft-gpu ] && ! [ -e /dev/nvidia0 ]; then
  set +e
  out=$(gpu-bundle/robofft-gpu --version 2>&1); rc=$?
  set -e
  [ "$rc" = 127 ] && [ "$(printf '%s\n' "$out" | wc -l)" = 1 ] || fail "gpu-bundle here: rc $rc: $out"
  case "$out" in "robofft-gpu: missing libcuda.so.1 (the NVIDIA driver)"*) ;; *) fail "gpu-bundle here: $out" ;; esac
  echo "[test_launcher] gpu-bundle/robofft-gpu here: $out"
fi
echo "[test_launcher] ok"
