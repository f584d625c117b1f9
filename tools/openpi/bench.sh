#!/usr/bin/env bash
# distal serve against openpi-server (PyPI), both driven by openpi-client, in
# one run: p50 round trip of a LIBERO observation with a constant policy, and
# throughput with 8 client processes and a policy costing 5 ms per call
# (+0.5 ms per extra batched item for distal, which batches; openpi-server
# calls the policy once per request), and the ceiling that the clients' own
# turnaround puts on that throughput; then the same throughput under 8 Rust
# clients. docs/PERFORMANCE.md has the results.
#
#   tools/openpi/bench.sh [PYTHON]     (default: .venv/bin/python)
#   N=1000 ROUNDS=10 SECONDS_EACH=10 tools/openpi/bench.sh   (the defaults)
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${1:-.venv/bin/python}
DISTAL=target/release/distal
N=${N:-1000}
ROUNDS=${ROUNDS:-10}
SECONDS_EACH=${SECONDS_EACH:-10}
LOAD=target/release/examples/load
# Both are rebuilt if stale (a no-op when they are current).
cargo build --release -q -p distal
cargo build --release -q -p distal-serve --example load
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
# Round trip: one client process, both servers in interleaved rounds; the
# ratio is distal / openpi-server per round, and its median.
echo "-- round trip, constant policy (A = openpi-server, B = distal serve)"
"$PY" tools/openpi/interop.py latency-ab ws://127.0.0.1:18202 ws://127.0.0.1:18201 --rounds "$ROUNDS" --n "$N"
for round in 1 2; do
  echo "-- throughput round $round"
  echo "openpi-server 5 ms:     $("$PY" tools/openpi/interop.py throughput ws://127.0.0.1:18204 --clients 8 --seconds "$SECONDS_EACH")"
  echo "distal serve 5 ms:      $("$PY" tools/openpi/interop.py throughput ws://127.0.0.1:18203 --clients 8 --seconds "$SECONDS_EACH")"
  # The clients' own ceiling: the same 8 clients against a free policy. A
  # batch of 8 then costs 5 + 7 * 0.5 = 8.5 ms on top of one such turnaround.
  free=$("$PY" tools/openpi/interop.py throughput ws://127.0.0.1:18201 --clients 8 --seconds "$SECONDS_EACH")
  echo "distal serve free:      $free"
  echo "$free" | awk '{for(i=1;i<=NF;i++) if($i ~ /^req_per_s=/){split($i,a,"="); t=8000/a[2]; printf "client turnaround %.2f ms per 8 requests -> ceiling with full batches of 8: %.1f req/s\n", t, 8000/(8.5+t)}}'
done
# The same two 5 ms servers under 8 Rust openpi-protocol clients (the load
# example), whose turnaround costs far less CPU than the Python client's.
echo "-- throughput, 8 Rust clients x 500 requests"
echo "openpi-server 5 ms:     $("$LOAD" ws://127.0.0.1:18204 8 500 libero | tail -1)"
echo "distal serve 5 ms:      $("$LOAD" ws://127.0.0.1:18203 8 500 libero | tail -1)"
