#!/usr/bin/env bash
# Installs the CUDA toolkit that distal's `cuda` feature builds with, from
# PyPI, into a local virtual environment, and prints the environment the
# build needs as `export` lines:
#
#     eval "$(tools/cuda/setup.sh)"
#     cargo build --release --features cuda
#
# Pinned: CUDA 13.0, what the target GPU machines' driver 580 supports (PTX
# from a newer nvcc does not load on an older driver):
#     nvidia-cuda-nvcc==13.0.88      nvcc, ptxas (compiles candle's kernels)
#     nvidia-cuda-crt==13.0.88       nvcc's device runtime headers
#     nvidia-cuda-cccl==13.0.85      CUB/Thrust/libcu++ headers
#     nvidia-cuda-runtime==13.0.96   cudart headers and libcudart.so.13
#     nvidia-nvvm==13.0.88           NVVM (cicc, libdevice): must match nvcc, or
#                                    ptxas rejects the PTX version it writes
#
# cudarc (candle's CUDA binding) links the driver, cuBLAS, cuBLASLt, cuRAND
# and NVRTC by name. The driver comes with the GPU, and the other four take
# about 900 MB installed that a build never executes, so, like the CUDA
# toolkit's own `lib64/stubs`, this script compiles link stubs for them: shared
# libraries with the real sonames (libcuda.so.1, libcublas.so.13,
# libcublasLt.so.13, libcurand.so.10, libnvrtc.so.13) that define every
# symbol cudarc declares. At run time the real libraries are loaded: the
# driver's, and on the GPU machines those of PyTorch's CUDA 13 wheels
# (tools/gpu/check.sh sets LD_LIBRARY_PATH to them). Never put the stubs
# on LD_LIBRARY_PATH.
#
# Options (environment):
#     DISTAL_CUDA_VENV   where to install [default: .venv/cuda]
#     CUDA_COMPUTE_CAP   the GPU architecture the kernels are built for
#                        [default: 90: sm_90a, the H100/H200]
# Needs python3 (venv, pip) and a C compiler (cc); cargo needs neither.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
venv="${DISTAL_CUDA_VENV:-$root/.venv/cuda}"
cap="${CUDA_COMPUTE_CAP:-90}"
log() { echo "tools/cuda/setup.sh: $*" >&2; }

pins=(
  nvidia-cuda-nvcc==13.0.88
  nvidia-cuda-crt==13.0.88
  nvidia-cuda-cccl==13.0.85
  nvidia-cuda-runtime==13.0.96
  nvidia-nvvm==13.0.88
)
if [ ! -x "$venv/bin/python" ]; then
  log "creating $venv"
  python3 -m venv "$venv" >&2
fi
log "installing ${pins[*]}"
"$venv/bin/pip" install -q --disable-pip-version-check "${pins[@]}" >&2

site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
cu="$site/nvidia/cu13"
for f in bin/nvcc include/cuda_runtime.h lib/libcudart.so.13; do
  [ -e "$cu/$f" ] || { log "ERROR: $cu/$f is missing after the install"; exit 1; }
done

# The toolkit root cudarc searches (CUDA_ROOT/lib): the real cudart under
# its link name, and the stubs.
tk="$venv/toolkit"
mkdir -p "$tk/lib"
ln -sfn "$cu/include" "$tk/include"
ln -sfn "$cu/lib/libcudart.so.13" "$tk/lib/libcudart.so"

# cudarc's declarations, from the version cargo resolved.
cudarc="$(cargo metadata --format-version 1 --features distal/cuda --manifest-path "$root/Cargo.toml" \
  | "$venv/bin/python" -c 'import json, sys; print(next((p["manifest_path"] for p in json.load(sys.stdin)["packages"] if p["name"] == "cudarc"), ""))')"
if [ -z "$cudarc" ]; then
  log "ERROR: cargo metadata names no cudarc package (is the workspace's \`cuda\` feature declared?)"
  exit 1
fi
cudarc="$(dirname "$cudarc")"
log "link stubs from $cudarc"
"$venv/bin/python" - "$cudarc/src" "$tk/lib" <<'EOF'
import pathlib, re, subprocess, sys, tempfile

src, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
# (sys module, symbol prefix, link name, soname)
libs = [
    ("driver", r"cu[A-Z]\w*", "cuda", "libcuda.so.1"),
    ("cublas", r"cublas(?!Lt)\w*", "cublas", "libcublas.so.13"),
    ("cublaslt", r"cublasLt\w*", "cublasLt", "libcublasLt.so.13"),
    ("curand", r"curand\w*", "curand", "libcurand.so.10"),
    ("nvrtc", r"nvrtc\w*", "nvrtc", "libnvrtc.so.13"),
]
for module, prefix, name, soname in libs:
    text = (src / module / "sys" / "mod.rs").read_text()
    syms = sorted(set(re.findall(rf"\bfn\s+({prefix})\s*\(", text)))
    if not syms:
        sys.exit(f"no symbols found in {src / module / 'sys' / 'mod.rs'}")
    with tempfile.TemporaryDirectory() as d:
        c = pathlib.Path(d) / f"{name}.c"
        c.write_text("".join(f"void {s}(void) {{}}\n" for s in syms))
        lib = out / f"lib{name}.so"
        subprocess.run(
            ["cc", "-shared", "-fPIC", "-o", str(lib) + ".tmp", f"-Wl,-soname,{soname}", str(c)],
            check=True,
        )
        pathlib.Path(str(lib) + ".tmp").rename(lib)
    print(f"  lib{name}.so ({soname}): {len(syms)} symbols", file=sys.stderr)
EOF

echo "export PATH=\"$cu/bin:\$PATH\""
echo "export CUDA_ROOT=\"$tk\""
echo "export CUDA_PATH=\"$tk\""
echo "export CUDA_COMPUTE_CAP=$cap"
echo "export CUDARC_CUDA_VERSION=13000"
# candle-kernels' build runs one nvcc per core this way (cudaforge's
# default is half the cores); its GGUF/MoE kernels take about a minute each.
echo "export CUDAFORGE_THREADS=$(nproc 2>/dev/null || echo 2)"
log "ready: nvcc $("$cu/bin/nvcc" --version | sed -n 's/.*release \([0-9.]*\).*/\1/p'), kernels for sm_$cap"
