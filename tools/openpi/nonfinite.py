#!/usr/bin/env python3
"""Non-finite and out-of-range observations sent to `distal serve` by PyPI's
openpi-client (the packages of tools/openpi/requirements.txt).

Each bad request must raise RuntimeError in the client with a message that
names the key, and the same connection must then serve a good request.

    python nonfinite.py inputs URL    # bad states and float images
    python nonfinite.py actions URL   # a policy whose actions are not finite

Prints one `ok ...` line per check; exits non-zero on the first failure.
"""

import sys

import numpy as np
from openpi_client import websocket_client_policy as wcp


def obs(state=None, image=None):
    o = {
        "observation/image": np.full((224, 224, 3), 7, np.uint8),
        "observation/wrist_image": np.full((224, 224, 3), 99, np.uint8),
        "observation/state": np.linspace(-0.5, 0.5, 8).astype(np.float32),
        "prompt": "pick up the black bowl and place it on the plate",
    }
    if state is not None:
        o["observation/state"] = state
    if image is not None:
        o["observation/image"] = image
    return o


def client(url):
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    return wcp.WebsocketClientPolicy(host=host, port=int(port))


def expect_ok(c, what):
    a = c.infer(obs())["actions"]
    assert a.shape == (10, 7) and np.isfinite(a).all(), (what, a)
    print(f"ok {what}: finite actions {a.shape}")


def expect_rejected(c, o, what, *needles):
    try:
        c.infer(o)
    except RuntimeError as e:
        msg = str(e)
        missing = [n for n in needles if n not in msg]
        if missing:
            sys.exit(f"FAIL {what}: {missing} not in {msg!r}")
        print(f"ok {what} rejected: {msg.strip().splitlines()[-1]}")
        return
    sys.exit(f"FAIL {what}: no error raised")


def inputs(url):
    a, b = client(url), client(url)
    expect_ok(a, "first request")
    nan = np.zeros(8, np.float32)
    nan[2] = np.nan
    expect_rejected(a, obs(state=nan), "NaN state", "observation/state", "element 2", "NaN")
    expect_ok(a, "same connection after a NaN state")
    inf = np.zeros(8, np.float32)
    inf[0] = -np.inf
    expect_rejected(a, obs(state=inf), "inf state", "observation/state", "element 0", "inf")
    big = np.zeros(8, np.float32)
    big[5] = 1e38
    expect_rejected(a, obs(state=big), "1e38 state", "observation/state", "[5]", "out of range")
    expect_rejected(
        a, obs(state=np.full(8, np.nan, np.float64)), "NaN float64 state", "observation/state"
    )
    img = np.random.default_rng(0).random((224, 224, 3), dtype=np.float32)
    img[10, 20, 1] = np.nan
    expect_rejected(a, obs(image=img), "NaN float image", "observation/image", "NaN")
    expect_rejected(
        a, obs(image=np.full((224, 224, 3), 255.0, np.float32)), "float image in [0, 255]",
        "observation/image", "outside [0, 1]",
    )
    # The other client was never disturbed, and the first one still works.
    expect_ok(b, "other client")
    expect_ok(a, "same connection after every rejection")
    a2 = b.infer(obs(image=np.full((224, 224, 3), 0.5, np.float32)))["actions"]
    assert np.isfinite(a2).all()
    print("ok a finite float image is served")


def actions(url):
    c = client(url)
    for i in range(2):
        expect_rejected(c, obs(), f"non-finite action chunk {i}", "not finite", "step")


if __name__ == "__main__":
    {"inputs": inputs, "actions": actions}[sys.argv[1]](sys.argv[2])
