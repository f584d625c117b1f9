#!/usr/bin/env python3
"""LeRobot's PI05Pytorch.sample_actions latency at the sizes of a
`distal policy bench` config directory (config.json, and sizes.json for
non-standard sizes), with random weights: the anchor of
docs/PERFORMANCE.md's pi0.5 sections, on the CPU (torch threads) or a GPU
(torch eager, as LeRobot runs it).

With a sizes.json, LeRobot's sizes are patched exactly as
tools/fixtures/gen_pi05.py does (get_gemma_config, the PaliGemma vision
config, the vocabularies); without one, LeRobot's own gemma_2b /
gemma_300m / SigLIP So400m sizes are used (the full-size model,
tools/bench/pi05_full).

Prints one JSON line per horizon: the median (and, with --detail, p50/p99/mean/min)
milliseconds of `--runs` samples after `--warmup` warm-ups, batch 1 and
batch 2 (the CFG batch; LeRobot has no CFG, so this is the same sampler on
two observations), and on a GPU the peak memory torch allocated.

Pinned: lerobot==0.4.4, transformers-openpi==4.53.3, torch==2.10.0 (the
GPU machines have torch 2.11; the script has not run there yet).

Run:  .venv/lerobot/bin/python tools/bench/pi05_torch.py tools/bench/pi05_medium --threads 2
GPU:  python3 tools/bench/pi05_torch.py tools/bench/pi05_full --device cuda --dtype bfloat16 \\
          --horizon 10,50 --runs 50 --warmup 3 --views 2 --detail
"""

import argparse
import importlib.machinery
import json
import pathlib
import statistics
import sys
import time
import types


class _Inert:
    """Any attribute, any call: stands in for PyAV's objects."""

    def __getattr__(self, name):
        return _Inert()

    def __call__(self, *args, **kwargs):
        return _Inert()


class _NoPyAV(types.ModuleType):
    FFmpegError = type("FFmpegError", (Exception,), {})
    AVError = FFmpegError

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Inert()


try:
    import av  # noqa: F401
except ImportError:
    # lerobot.datasets.video_utils (imported on the way to modeling_pi05
    # through lerobot.policies) and torchvision.io touch PyAV at import
    # time (`av.logging.WARNING` as a default argument, `av.logging.set_level`);
    # the policy never decodes video, and PyAV's 35 MB wheel is not worth
    # carrying to a GPU machine whose image lacks it.
    # (transformers asks importlib.util.find_spec("av"), which needs a spec.)
    _av = _NoPyAV("av")
    _av.__spec__ = importlib.machinery.ModuleSpec("av", None)
    sys.modules["av"] = _av

import lerobot.utils.import_utils as _iu

_iu._transformers_available = True

import torch  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi05 import modeling_pi05  # noqa: E402
from lerobot.policies.pi05.configuration_pi05 import PI05Config  # noqa: E402


def percentile(sorted_ms, p):
    i = round((len(sorted_ms) - 1) * p)
    return sorted_ms[min(i, len(sorted_ms) - 1)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--horizon", default=None, help="action horizons, comma-separated (one JSON line each) [default: config's chunk_size]")
    ap.add_argument("--detail", action="store_true", help="p50/p99/mean/min besides the median")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    d = pathlib.Path(a.dir)
    c = json.load(open(d / "config.json"))
    sizes_path = d / "sizes.json"
    s = json.load(open(sizes_path)) if sizes_path.is_file() else None
    vocab = s["vocab_size"] if s else 257152

    if s is not None:

        def gemma(variant):
            key = {"gemma_2b": "paligemma", "gemma_300m": "action_expert"}[variant]
            return modeling_pi05.GemmaConfig(**s[key])

        real_pg, real_g = modeling_pi05.PaliGemmaForConditionalGeneration, modeling_pi05.GemmaForCausalLM

        def pg(config):
            for k in ["hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "patch_size"]:
                setattr(config.vision_config, k, s["vision"][k])
            config.vision_config.projection_dim = s["paligemma"]["width"]
            config.text_config.vocab_size = s["vocab_size"]
            config._vocab_size = s["vocab_size"]
            return real_pg(config=config)

        def g(config):
            config.vocab_size = s["vocab_size"]
            return real_g(config=config)

        modeling_pi05.get_gemma_config = gemma
        modeling_pi05.PaliGemmaForConditionalGeneration = pg
        modeling_pi05.GemmaForCausalLM = g

    horizons = [int(h) for h in a.horizon.split(",")] if a.horizon else [c["chunk_size"]]
    horizon = max(horizons)
    res = c["image_resolution"][0]
    feats = {k: PolicyFeature(type=FeatureType(v["type"]), shape=tuple(v["shape"])) for k, v in c["input_features"].items()}
    cfg = PI05Config(
        chunk_size=horizon,
        n_action_steps=horizon,
        max_state_dim=c["max_state_dim"],
        max_action_dim=c["max_action_dim"],
        image_resolution=(res, res),
        tokenizer_max_length=c["tokenizer_max_length"],
        input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=tuple(c["output_features"]["action"]["shape"]))},
        device=a.device,
        dtype=a.dtype,
        push_to_hub=False,
    )
    torch.manual_seed(0)
    dev = torch.device(a.device)
    model = modeling_pi05.PI05Policy(cfg).model.to(dev).eval()
    slots = [k for k, v in c["input_features"].items() if v["type"] == "VISUAL"]
    views = a.views if a.views is not None else len(slots)
    L = c["tokenizer_max_length"]
    cuda = dev.type == "cuda"

    def sync():
        if cuda:
            torch.cuda.synchronize()

    def obs(b):
        images = [(torch.rand(b, 3, res, res) * 2 - 1).to(dev) for _ in slots]
        masks = [torch.full((b,), i < views).to(dev) for i in range(len(slots))]
        tokens = (torch.arange(L) * 7 + 2).remainder(vocab).expand(b, L).clone().to(dev)
        tmask = (torch.arange(L) < L // 2).expand(b, L).clone().to(dev)
        return images, masks, tokens, tmask

    for h in horizons:
        # The sampler reads the horizon from the noise and the config.
        model.config.chunk_size = h
        print(json.dumps(run(a, model, obs, sync, cuda, dev, h, views, c)), flush=True)


def run(a, model, obs, sync, cuda, dev, horizon, views, c):
    out = {
        "threads": a.threads,
        "steps": a.steps,
        "runs": a.runs,
        "device": torch.cuda.get_device_name(dev) if cuda else "cpu",
        "dtype": a.dtype,
        "horizon": horizon,
        "views": views,
        "torch": torch.__version__,
    }
    for b, name in [(1, "batch1"), (2, "cfg_batch2")]:
        images, masks, tokens, tmask = obs(b)
        noise = torch.randn(b, horizon, c["max_action_dim"]).to(dev)
        ms = []
        if cuda:
            torch.cuda.reset_peak_memory_stats(dev)
        with torch.no_grad():
            for r in range(a.warmup + a.runs):
                sync()
                t0 = time.perf_counter()
                model.sample_actions(images, masks, tokens, tmask, noise=noise, num_steps=a.steps)
                sync()
                if r >= a.warmup:
                    ms.append((time.perf_counter() - t0) * 1e3)
        out[f"median_ms_{name}"] = statistics.median(ms)
        if a.detail:
            ms.sort()
            out[name] = {
                "p50_ms": percentile(ms, 0.5),
                "p99_ms": percentile(ms, 0.99),
                "mean_ms": sum(ms) / len(ms),
                "min_ms": ms[0],
            }
        if cuda:
            out[f"peak_allocated_gib_{name}"] = torch.cuda.max_memory_allocated(dev) / 2**30
    return out

if __name__ == "__main__":
    main()
