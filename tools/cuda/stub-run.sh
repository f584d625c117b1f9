#!/usr/bin/env bash
# Runs a `cuda` build of a distal program on a machine without an NVIDIA
# driver, for CPU-only checks (`--device cpu`): the dynamic loader finds
# tools/cuda/setup.sh's link stubs under the real sonames (libcuda.so.1,
# libcublas.so.13, …) and the real cudart. The stubs' functions do
# nothing, so the program must not open a GPU; one that asks for
# `--device cuda` under this script gets garbage from the driver API.
#
#     tools/cuda/stub-run.sh target/release/examples/gpu_check --device cpu --quick
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
stubs="${DISTAL_CUDA_VENV:-$root/.venv/cuda}/toolkit/lib"
[ -e "$stubs/libcuda.so" ] || { echo "stub-run.sh: no link stubs in $stubs (run tools/cuda/setup.sh)" >&2; exit 1; }
rt="$(mktemp -d /tmp/distal-stub-runtime.XXXXXX)"
trap 'rm -rf "$rt"' EXIT
for pair in cuda:libcuda.so.1 cublas:libcublas.so.13 cublasLt:libcublasLt.so.13 \
            curand:libcurand.so.10 nvrtc:libnvrtc.so.13 cudart:libcudart.so.13; do
  ln -s "$(readlink -f "$stubs/lib${pair%%:*}.so")" "$rt/${pair#*:}"
done
LD_LIBRARY_PATH="$rt${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" "$@"
