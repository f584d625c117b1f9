#!/usr/bin/env bash
# distal serve against openpi-server (PyPI), both driven by openpi-client, in
# one run: p50 round trip of a LIBERO observation with a constant policy, and
# throughput with 8 client processes and a policy costing 5 ms per call
# (+0.5 ms per extra batched item for distal, which batches; openpi-server
# calls the policy once per request). docs/PERFORMANCE.md has the results.
#
#   tools/openpi/bench.sh [PYTHON]     (default: .venv/bin/python)
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${1:-.venv/bin/python}
DISTAL=target/release/distal
N=${N:-2000}
SECONDS_EACH=${SECONDS_EACH:-10}
[ -x "$DISTAL" ] || cargo build --release -p distal
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
start_distal() { # PORT ARGS...
  local port=$1; shift
  "$DISTAL" serve --policy constant:10,7 --port "$port" "$@" >/dev/null 2>&1 & pids+=($!)
}
start_ref() { # PORT ARGS...
  local port=$1; shift
  "$PY" tools/openpi/interop.py reference-server --port "$port" --shape 10,7 "$@" >/dev/null 2>&1 & pids+=($!)
}
wait_up() { for _ in $(seq 100); do curl -sf "http://127.0.0.1:$1/healthz" >/dev/null && return; sleep 0.1; done; echo "no server on $1"; exit 1; }

start_distal 18201
start_ref 18202
start_distal 18203 --constant-cost-ms 5 --constant-cost-per-item-ms 0.5 --max-batch 16
start_ref 18204 --cost-ms 5
for p in 18201 18202 18203 18204; do wait_up $p; done
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), load $(cut -d' ' -f1-3 /proc/loadavg)"
for round in 1 2; do
  echo "-- round $round"
  echo "openpi-server constant: $("$PY" tools/openpi/interop.py latency ws://127.0.0.1:18202 --n "$N")"
  echo "distal serve constant:  $("$PY" tools/openpi/interop.py latency ws://127.0.0.1:18201 --n "$N")"
  echo "openpi-server 5 ms:     $("$PY" tools/openpi/interop.py throughput ws://127.0.0.1:18204 --clients 8 --seconds "$SECONDS_EACH")"
  echo "distal serve 5 ms:      $("$PY" tools/openpi/interop.py throughput ws://127.0.0.1:18203 --clients 8 --seconds "$SECONDS_EACH")"
done
