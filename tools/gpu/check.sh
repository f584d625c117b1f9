#!/usr/bin/env bash
# The GPU check of issue 19, in one call on a GPU machine (an H100 or H200
# with CUDA 13 and PyTorch, no Rust and no network), from the repository
# root:
#
#     tools/gpu/check.sh [--dry-run] [--out DIR]
#
# It needs what tools/gpu/prepare.sh builds and downloads here (both
# gitignored, carried to the GPU machine):
#     gpu/bin/gpu_check.xz  crates/distal-nn/examples/gpu_check.rs, built
#                           with the `cuda` feature, stripped, compressed
#     .whl/               wheels for LeRobot's PI05Pytorch (lerobot,
#                         transformers-openpi and the pins they need)
#
# Steps (not yet timed on a GPU; each has its own timeout, gpu_check 290 s
# and LeRobot 150 s, so the whole stays under 8 minutes):
#  1. gpu_check: parity (GPU against CPU and the PyTorch references, f32
#     and bf16, tiny fixtures), full-size pi0.5 sampling latency (bf16,
#     2 cameras at 224², 10 Euler steps, horizons 10 and 50, batch 1 and
#     the CFG batch of 2, p50/p99 of 50 runs), SigLIP embed throughput
#     (batch 64), and the value-net and pi0.5 expert-only step times
#     (batch 32);
#  2. LeRobot's PI05Pytorch, torch eager, on the same card and config
#     (tools/bench/pi05_torch.py);
#  3. nvidia-smi's memory use sampled every 100 ms throughout, and a
#     summary with the ratios and each section's peak memory.
# Figures go to DIR [default: $OUT if set, else gpu_out]: gpu_figures.json,
# lerobot.jsonl, memory.csv, summary.json and the logs.
#
# --dry-run checks the inputs and paths without a GPU and runs the carried
# gpu_check on the CPU at tiny sizes (--device cpu --quick), so the
# program itself is exercised. Without an NVIDIA driver it starts the
# binary against tools/cuda/setup.sh's link stubs (which are never called
# on the CPU device), so run tools/cuda/setup.sh first.
set -uo pipefail
cd "$(dirname "$0")/../.."
dry=0
out="${OUT:-gpu_out}"
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) dry=1 ;;
    --out) out="$2"; shift ;;
    -h|--help) sed -n '2,35p' "$0"; exit 0 ;;
    *) echo "tools/gpu/check.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done
mkdir -p "$out"
log() { echo "check.sh: $*" | tee -a "$out/check.log" >&2; }
fail=0
need() { # path, what
  if [ ! -e "$1" ]; then log "MISSING $1 ($2)"; fail=1; else log "ok $1"; fi
}

packed=gpu/bin/gpu_check.xz
need "$packed" "tools/gpu/prepare.sh builds it"
need crates/distal-nn/tests/fixtures/pi05/lerobot/model.safetensors "pi0.5 parity fixture"
need crates/distal-nn/tests/fixtures/pi05/inputs.safetensors "pi0.5 parity inputs"
need crates/distal-nn/tests/fixtures/pi05/outputs.safetensors "pi0.5 LeRobot outputs"
need crates/distal-nn/tests/fixtures/gemma3/value_model.safetensors "value-net parity fixture"
need crates/distal-nn/tests/fixtures/gemma3/value_io.safetensors "value-net PyTorch outputs"
need tools/bench/pi05_full/config.json "the full-size config"
need tools/bench/pi05_torch.py "the LeRobot timing script"
need tools/gpu/summarise.py "the summary"
wheels=(lerobot transformers_openpi tokenizers huggingface_hub draccus)
for w in "${wheels[@]}"; do
  if ! ls .whl/${w}-*.whl >/dev/null 2>&1; then log "MISSING .whl/${w}-*.whl (tools/gpu/prepare.sh downloads it)"; fail=1; fi
done
[ "$fail" -eq 0 ] || { log "inputs missing; nothing run"; exit 1; }

bin=/tmp/distal_gpu_check
if command -v xz >/dev/null; then
  xz -dc "$packed" > "$bin.tmp"
else
  python3 -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$packed" "$bin.tmp"
fi || { log "cannot unpack $packed"; exit 1; }
chmod +x "$bin.tmp" && mv "$bin.tmp" "$bin"
if command -v readelf >/dev/null; then
  log "gpu_check needs: $(readelf -d "$bin" | sed -n 's/.*Shared library: \[\(.*\)\]/\1/p' | tr '\n' ' ')"
fi

if [ "$dry" -eq 1 ]; then
  env_run=()
  if ! "$bin" --help >/dev/null 2>&1; then
    # No NVIDIA driver here: start it against the link stubs; the CPU
    # device never calls them.
    env_run=(tools/cuda/stub-run.sh)
    log "dry run: no NVIDIA driver; starting gpu_check against the link stubs (tools/cuda/stub-run.sh)"
  fi
  log "dry run: gpu_check --device cpu --quick --runs 2"
  if "${env_run[@]}" "$bin" --device cpu --quick --runs 2 --out "$out/gpu_figures_dry.json" 2>>"$out/gpu_check.log"; then
    log "dry run: gpu_check ran every section on the CPU ($out/gpu_figures_dry.json)"
  else
    log "dry run: gpu_check FAILED (see $out/gpu_check.log)"; exit 1
  fi
  python3 tools/gpu/summarise.py "$out" "$out/gpu_figures_dry.json" > "$out/summary_dry.json" 2>>"$out/check.log" \
    || { log "dry run: summarise.py failed"; exit 1; }
  log "dry run done: the inputs are in place and the program runs"
  exit 0
fi

# -------------------------------------------------------------- the GPU run
command -v nvidia-smi >/dev/null || { log "no nvidia-smi: not a GPU machine"; exit 1; }
nvidia-smi > "$out/nvidia-smi.txt" 2>&1
log "GPU: $(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader)"
# The CUDA 13 libraries of the machine's PyTorch (cuBLAS, cuBLASLt,
# cuRAND, NVRTC, cudart) and the driver's libcuda.
py=python3
libs="$($py - <<'EOF'
import pathlib, site, sys
roots = [pathlib.Path(p) for p in site.getsitepackages() + [site.getusersitepackages()]]
dirs = set()
for r in roots:
    for f in r.glob("nvidia/**/libcublas.so.*"):
        dirs.add(str(f.parent))
    for f in r.glob("nvidia/**/libcudart.so.*"):
        dirs.add(str(f.parent))
    for f in r.glob("nvidia/**/libnvrtc.so.*"):
        dirs.add(str(f.parent))
    for f in r.glob("nvidia/**/libcurand.so.*"):
        dirs.add(str(f.parent))
print(":".join(sorted(dirs)))
EOF
)"
export LD_LIBRARY_PATH="${libs}:/usr/local/nvidia/lib64:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}"
log "LD_LIBRARY_PATH=$LD_LIBRARY_PATH"
ldd "$bin" > "$out/ldd.txt" 2>&1 || true
if grep -q "not found" "$out/ldd.txt"; then log "unresolved libraries:"; grep "not found" "$out/ldd.txt" | tee -a "$out/check.log" >&2; fi

nvidia-smi --query-gpu=timestamp,memory.used --format=csv,noheader,nounits -lms 100 > "$out/memory.csv" 2>/dev/null &
mem_pid=$!
now_ms() { date +%s%3N; }

t0=$(now_ms)
log "1/2 gpu_check"
timeout 290 "$bin" --device cuda:0 --out "$out/gpu_figures.json" 2> >(tee -a "$out/gpu_check.log" >&2)
rc=$?
log "gpu_check exit $rc after $(( ($(now_ms) - t0) / 1000 )) s"

t1=$(now_ms)
log "2/2 LeRobot PI05Pytorch (torch eager, bf16)"
if $py -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl >"$out/pip.log" 2>&1; then
  export PYTHONPATH=/tmp/site
  echo "{\"section\": \"lerobot\", \"start_unix_ms\": $t1}" > "$out/lerobot_phase.json"
  timeout 150 $py tools/bench/pi05_torch.py tools/bench/pi05_full --device cuda --dtype bfloat16 \
    --horizon 10,50 --runs 50 --warmup 3 --views 2 --detail > "$out/lerobot.jsonl" 2> "$out/lerobot.log"
  log "LeRobot exit $? after $(( ($(now_ms) - t1) / 1000 )) s"
  echo "{\"section\": \"lerobot\", \"start_unix_ms\": $t1, \"end_unix_ms\": $(now_ms)}" > "$out/lerobot_phase.json"
else
  log "pip could not install the carried wheels (see $out/pip.log)"
fi
kill "$mem_pid" 2>/dev/null
wait "$mem_pid" 2>/dev/null

$py tools/gpu/summarise.py "$out" > "$out/summary.json" 2> "$out/summarise.log" \
  && cat "$out/summary.json" || log "summary failed (see $out/summarise.log)"
log "done in $(( ($(now_ms) - t0) / 1000 )) s; figures in $out"
exit "$rc"
