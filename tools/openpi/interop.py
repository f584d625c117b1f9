#!/usr/bin/env python3
"""openpi interop checks and benchmarks for `distal serve` (docs/SERVING.md).

Needs the pinned PyPI packages in requirements.txt (openpi-client, openpi-server):

    python3 -m venv .venv && .venv/bin/pip install -r tools/openpi/requirements.txt

Modes:
  client URL --shape H,D [--bad KIND]
      openpi_client.WebsocketClientPolicy against URL: LIBERO-shaped
      observations (two 224x224x3 uint8 images, 8 float32 state, prompt) must
      give float32 actions of shape (H, D) with server_timing; then a bad
      observation (KIND: malformed-array | missing-state) must raise in the
      client. Prints "ok" lines; exits non-zero on any mismatch.
  reference-server --port P --shape H,D [--cost-ms C]
      openpi_server.WebsocketPolicyServer with a constant policy (zeros
      (H, D) float32; an observation with key "raise" raises), the reference
      that distal's Rust client is checked against.
  latency URL --n N
      p50/p99 round trip of LIBERO observations, one client, milliseconds.
  latency-ab URL_A URL_B --rounds R --n N
      the p50 round trip of both servers in R interleaved rounds of N
      requests from one client process (A, B, B, A, A, B, ...), the ratio
      B/A of each round, and the median of the rounds' ratios.
  throughput URL --clients K --seconds S
      requests per second with K client processes.
"""

import argparse
import multiprocessing as mp
import sys
import time

import numpy as np


def libero_obs(rng):
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8).astype(np.float32),
        "prompt": "pick up the black bowl and place it on the plate",
    }


def shape_arg(s):
    h, d = s.split(",")
    return int(h), int(d)


def cmd_client(a):
    from openpi_client import websocket_client_policy

    policy = websocket_client_policy.WebsocketClientPolicy(a.url, api_key=a.api_key)
    meta = policy.get_server_metadata()
    assert isinstance(meta, dict), f"metadata {meta!r} is not a dict"
    print(f"ok metadata {meta}")
    rng = np.random.default_rng(0)
    for i in range(a.n):
        out = policy.infer(libero_obs(rng))
        act = out["actions"]
        assert isinstance(act, np.ndarray), f"actions is {type(act)}"
        assert act.shape == a.shape, f"actions shape {act.shape}, expected {a.shape}"
        assert act.dtype == np.float32, f"actions dtype {act.dtype}"
        assert np.all(np.isfinite(act)), "actions not finite"
        st = out["server_timing"]
        assert "infer_ms" in st, f"server_timing {st}"
        if i > 0:
            assert "prev_total_ms" in st, f"server_timing {st}"
    print(f"ok {a.n} LIBERO observations -> actions {a.shape} float32")
    if a.bad:
        obs = libero_obs(rng)
        if a.bad == "malformed-array":
            obs["observation/state"] = {b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4", b"shape": [5]}
        elif a.bad == "missing-state":
            del obs["observation/state"]
        else:
            sys.exit(f"unknown --bad {a.bad}")
        try:
            policy.infer(obs)
        except RuntimeError as e:
            msg = str(e)
            assert "Error in inference server" in msg, msg
            print(f"ok server error raised in the client: {msg.splitlines()[1] if len(msg.splitlines()) > 1 else msg}")
        else:
            sys.exit("FAIL: a bad observation did not raise")


class ConstantPolicy:
    def __init__(self, shape, cost_ms):
        self.shape = shape
        self.cost = cost_ms / 1000.0

    def infer(self, obs):
        if "raise" in obs:
            raise ValueError("asked to raise")
        if self.cost:
            time.sleep(self.cost)
        return {"actions": np.zeros(self.shape, dtype=np.float32)}

    def reset(self):
        pass


def cmd_reference_server(a):
    from openpi_server import WebsocketPolicyServer

    print(f"reference server on 127.0.0.1:{a.port}", flush=True)
    WebsocketPolicyServer(ConstantPolicy(a.shape, a.cost_ms), host="127.0.0.1", port=a.port).serve_forever()


def cmd_latency(a):
    from openpi_client import websocket_client_policy

    policy = websocket_client_policy.WebsocketClientPolicy(a.url)
    rng = np.random.default_rng(0)
    obs = libero_obs(rng)
    for _ in range(50):
        policy.infer(obs)
    t = []
    for _ in range(a.n):
        t0 = time.perf_counter()
        policy.infer(obs)
        t.append((time.perf_counter() - t0) * 1e3)
    t = np.array(t)
    print(f"latency n={a.n} p50_ms={np.percentile(t, 50):.3f} p99_ms={np.percentile(t, 99):.3f}")


def cmd_latency_ab(a):
    from openpi_client import websocket_client_policy

    pol = [websocket_client_policy.WebsocketClientPolicy(u) for u in (a.url_a, a.url_b)]
    obs = libero_obs(np.random.default_rng(0))
    for p in pol:
        for _ in range(50):
            p.infer(obs)

    def p50(p):
        t = np.empty(a.n)
        for i in range(a.n):
            t0 = time.perf_counter()
            p.infer(obs)
            t[i] = (time.perf_counter() - t0) * 1e3
        return float(np.percentile(t, 50))

    ratios = []
    for r in range(a.rounds):
        # Alternate which server goes first, so neither always runs warm.
        order = (0, 1) if r % 2 == 0 else (1, 0)
        ms = [0.0, 0.0]
        for i in order:
            ms[i] = p50(pol[i])
        ratios.append(ms[1] / ms[0])
        print(f"round {r + 1} p50_ms A={ms[0]:.3f} B={ms[1]:.3f} B/A={ratios[-1]:.3f}")
    print(f"latency-ab rounds={a.rounds} n={a.n} median_ratio={np.median(ratios):.3f} min={min(ratios):.3f} max={max(ratios):.3f}")


def _worker(url, seconds, start, q):
    from openpi_client import websocket_client_policy

    policy = websocket_client_policy.WebsocketClientPolicy(url)
    obs = libero_obs(np.random.default_rng(1))
    policy.infer(obs)
    start.wait()
    n, t_end = 0, time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        policy.infer(obs)
        n += 1
    q.put(n)


def cmd_throughput(a):
    ctx = mp.get_context("spawn")
    start, q = ctx.Barrier(a.clients + 1), ctx.Queue()
    ps = [ctx.Process(target=_worker, args=(a.url, a.seconds, start, q)) for _ in range(a.clients)]
    for p in ps:
        p.start()
    start.wait()
    total = sum(q.get() for _ in ps)
    for p in ps:
        p.join()
    print(f"throughput clients={a.clients} seconds={a.seconds} requests={total} req_per_s={total / a.seconds:.1f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    c = sub.add_parser("client")
    c.add_argument("url")
    c.add_argument("--shape", type=shape_arg, required=True)
    c.add_argument("--n", type=int, default=5)
    c.add_argument("--bad", choices=["malformed-array", "missing-state"])
    c.add_argument("--api-key")
    r = sub.add_parser("reference-server")
    r.add_argument("--port", type=int, required=True)
    r.add_argument("--shape", type=shape_arg, required=True)
    r.add_argument("--cost-ms", type=float, default=0.0)
    lat = sub.add_parser("latency")
    lat.add_argument("url")
    lat.add_argument("--n", type=int, default=2000)
    ab = sub.add_parser("latency-ab")
    ab.add_argument("url_a")
    ab.add_argument("url_b")
    ab.add_argument("--rounds", type=int, default=10)
    ab.add_argument("--n", type=int, default=1000)
    th = sub.add_parser("throughput")
    th.add_argument("url")
    th.add_argument("--clients", type=int, default=8)
    th.add_argument("--seconds", type=float, default=10.0)
    a = ap.parse_args()
    {"client": cmd_client, "reference-server": cmd_reference_server, "latency": cmd_latency, "latency-ab": cmd_latency_ab, "throughput": cmd_throughput}[a.mode](a)


if __name__ == "__main__":
    main()
