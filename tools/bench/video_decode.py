#!/usr/bin/env python3
"""Decoded frames/s: distal's two video decoders vs LeRobot's own, same file, same threads.

Makes two test videos with LeRobot's own encoder (lerobot.datasets.video_utils
.encode_video_frames: libsvtav1 and h264, yuv420p, g=2, crf=30, as LeRobot
records datasets), 480x640, 300 frames of moving smooth content with noise,
then decodes every frame of each file:

  - LeRobot: `decode_video_frames(path, timestamps, 1e-4, backend)` with all
    of the file's timestamps in one call, for the default backend of
    lerobot 0.4.4 (torchcodec; its VideoDecoder runs 1 FFmpeg thread) and
    for "pyav"; torch.set_num_threads(1). A fresh decoder cache each run, so
    opening the file is timed, as on distal's side.
  - torchcodec alone (uint8, no conversion to float), for reference.
  - distal: `distal dataset bench-decode FILE --decoder-threads 1 --repeat 1
    --decoder native|ffmpeg` (decode + conversion to RGB8; it times itself,
    excluding process start): "native" is the default build's pure-Rust path
    (re_mp4, rav1d without assembly, OpenH264), run from $DISTAL_NATIVE (a
    copy of the default build's binary: the feature build leaves native AV1
    out), "ffmpeg" the `ffmpeg` feature's (the system FFmpeg), run from
    target/release/distal built with `--features ffmpeg`.

Runs are interleaved (distal, lerobot, distal, ...) ROUNDS times and the best
of each is reported, to damp noise from other processes on the machine.

Pins: lerobot==0.4.4, torchcodec==0.10.0, av==15.1.0, torch==2.10.0.
Run from the repository root:
    python3 -m venv .venv/lerobot
    .venv/lerobot/bin/pip install lerobot==0.4.4 torch==2.10.0 torchcodec==0.10.0 av==15.1.0
    cargo build --release && cp target/release/distal /tmp/distal-native
    cargo build --release --features ffmpeg
    DISTAL_NATIVE=/tmp/distal-native .venv/lerobot/bin/python tools/bench/video_decode.py [ROUNDS]
"""

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from importlib.metadata import version

os.environ.setdefault("HF_HUB_OFFLINE", "1")
for pkg, want in {"lerobot": "0.4.4", "torchcodec": "0.10.0", "av": "15.1.0", "torch": "2.10.0"}.items():
    have = version(pkg).split("+")[0]
    if have != want:
        sys.exit(f"need {pkg}=={want}, have {have}")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402
from lerobot.datasets import video_utils as vu  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[2]
# The `ffmpeg` column: a distal built with `--features ffmpeg`; the
# `native` one: the default build (DISTAL_NATIVE; the feature build leaves
# the native AV1 decoder out).
DISTAL = REPO / "target" / "release" / "distal"
DISTAL_NATIVE = pathlib.Path(os.environ.get("DISTAL_NATIVE", DISTAL))
H, W, N, FPS = 480, 640, 300, 30


def make_videos(dir_: pathlib.Path) -> dict:
    imgs = dir_ / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    for i in range(N):
        r = 128 + 90 * np.sin((x + 4 * i) / 40.0) * np.cos(y / 55.0)
        g = 128 + 90 * np.cos((y - 3 * i) / 35.0)
        b = 100 + 60 * np.sin((x + y + 5 * i) / 70.0)
        img = np.stack([r, g, b], -1) + rng.normal(0, 6, (H, W, 3))
        Image.fromarray(img.clip(0, 255).astype(np.uint8)).save(imgs / f"frame-{i:06d}.png")
    out = {}
    for codec in ("libsvtav1", "h264"):
        p = dir_ / f"{codec}.mp4"
        vu.encode_video_frames(imgs, p, FPS, vcodec=codec, overwrite=True)
        out[codec] = p
    return out


def lerobot_fps(path: pathlib.Path, backend: str) -> float:
    ts = [i / FPS for i in range(N)]
    cache = vu.VideoDecoderCache()
    t = time.perf_counter()
    if backend == "torchcodec":
        frames = vu.decode_video_frames_torchcodec(path, ts, 1e-4, decoder_cache=cache)
    else:
        frames = vu.decode_video_frames(path, ts, 1e-4, backend=backend)
    dt = time.perf_counter() - t
    cache.clear()
    assert tuple(frames.shape) == (N, 3, H, W), frames.shape
    return N / dt


def torchcodec_raw_fps(path: pathlib.Path) -> float:
    """torchcodec alone (the decoder under LeRobot's default backend), uint8
    frames, no float conversion: decode + RGB only, as distal's side."""
    from torchcodec.decoders import VideoDecoder

    t = time.perf_counter()
    dec = VideoDecoder(str(path), num_ffmpeg_threads=1, seek_mode="approximate")
    frames = dec.get_frames_at(indices=list(range(N))).data
    dt = time.perf_counter() - t
    assert tuple(frames.shape) == (N, 3, H, W) and frames.dtype == torch.uint8, frames.shape
    return N / dt


def distal_fps(path: pathlib.Path, decoder: str) -> float:
    exe = DISTAL_NATIVE if decoder == "native" else DISTAL
    r = subprocess.run(
        [str(exe), "dataset", "bench-decode", str(path), "--decoder-threads", "1", "--repeat", "1",
         "--decoder", decoder],
        check=True, capture_output=True, text=True)
    v = json.loads(r.stdout.strip().splitlines()[-1])
    assert v["frames"] == N and v["decoder"] == decoder, v
    return v["fps"]


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    torch.set_num_threads(1)
    assert vu.get_safe_default_codec() == "torchcodec"
    with tempfile.TemporaryDirectory() as d:
        vids = make_videos(pathlib.Path(d))
        rows = []
        for codec, p in vids.items():
            best = {"native": 0.0, "ffmpeg": 0.0, "torchcodec": 0.0, "pyav": 0.0, "raw": 0.0}
            lerobot_fps(p, "torchcodec")  # warm-up (page cache, library init)
            distal_fps(p, "native")
            distal_fps(p, "ffmpeg")
            for _ in range(rounds):
                best["native"] = max(best["native"], distal_fps(p, "native"))
                best["ffmpeg"] = max(best["ffmpeg"], distal_fps(p, "ffmpeg"))
                best["torchcodec"] = max(best["torchcodec"], lerobot_fps(p, "torchcodec"))
                best["pyav"] = max(best["pyav"], lerobot_fps(p, "pyav"))
                best["raw"] = max(best["raw"], torchcodec_raw_fps(p))
            rows.append((codec, p.stat().st_size, best))
    print(f"{W}x{H}, {N} frames, 1 decoder thread, best of {rounds} interleaved rounds")
    print("frames/s:")
    print(f"{'codec':<10} {'MB':>6} {'native':>8} {'ffmpeg':>8} {'lerobot(torchcodec)':>20} {'lerobot(pyav)':>14} "
          f"{'torchcodec uint8':>17} {'native/lerobot':>15} {'native/pyav':>12} {'ffmpeg/lerobot':>15}")
    for codec, size, b in rows:
        print(f"{codec:<10} {size / 1e6:6.2f} {b['native']:8.1f} {b['ffmpeg']:8.1f} {b['torchcodec']:20.1f} "
              f"{b['pyav']:14.1f} {b['raw']:17.1f} {b['native'] / b['torchcodec']:14.2f}x "
              f"{b['native'] / b['pyav']:11.2f}x {b['ffmpeg'] / b['torchcodec']:14.2f}x")


if __name__ == "__main__":
    main()
