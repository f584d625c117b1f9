#!/usr/bin/env python3
"""LeRobot's PI05Pytorch.sample_actions latency on CPU at the sizes of a
`distal policy bench` config directory (config.json + sizes.json), with
random weights: the anchor of docs/PERFORMANCE.md's pi0.5 section.

Patches LeRobot's sizes exactly as tools/fixtures/gen_pi05.py does
(get_gemma_config, the PaliGemma vision config, the vocabularies). Prints
one JSON line: the median milliseconds of `--runs` samples after a warm-up,
batch 1 and batch 2 (the CFG batch; LeRobot has no CFG, so this is the same
sampler on two observations).

Pinned: lerobot==0.4.4, transformers-openpi==4.53.3, torch==2.10.0.

Run:  .venv/lerobot/bin/python tools/bench/pi05_torch.py tools/bench/pi05_medium --threads 2
"""

import argparse
import json
import pathlib
import statistics
import time

import lerobot.utils.import_utils as _iu

_iu._transformers_available = True

import torch  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi05 import modeling_pi05  # noqa: E402
from lerobot.policies.pi05.configuration_pi05 import PI05Config  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--views", type=int, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    d = pathlib.Path(a.dir)
    c = json.load(open(d / "config.json"))
    s = json.load(open(d / "sizes.json"))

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

    res = c["image_resolution"][0]
    feats = {k: PolicyFeature(type=FeatureType(v["type"]), shape=tuple(v["shape"])) for k, v in c["input_features"].items()}
    cfg = PI05Config(
        chunk_size=c["chunk_size"],
        n_action_steps=c["chunk_size"],
        max_state_dim=c["max_state_dim"],
        max_action_dim=c["max_action_dim"],
        image_resolution=(res, res),
        tokenizer_max_length=c["tokenizer_max_length"],
        input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=tuple(c["output_features"]["action"]["shape"]))},
        device="cpu",
        dtype="float32",
        push_to_hub=False,
    )
    torch.manual_seed(0)
    model = modeling_pi05.PI05Policy(cfg).model.eval()
    slots = [k for k, v in c["input_features"].items() if v["type"] == "VISUAL"]
    views = a.views if a.views is not None else len(slots)
    L = c["tokenizer_max_length"]

    def obs(b):
        images = [torch.rand(b, 3, res, res) * 2 - 1 for _ in slots]
        masks = [torch.full((b,), i < views) for i in range(len(slots))]
        tokens = (torch.arange(L) * 7 + 2).remainder(s["vocab_size"]).expand(b, L).clone()
        tmask = (torch.arange(L) < L // 2).expand(b, L).clone()
        return images, masks, tokens, tmask

    out = {"threads": a.threads, "steps": a.steps, "runs": a.runs}
    for b, name in [(1, "median_ms_batch1"), (2, "median_ms_cfg_batch2")]:
        images, masks, tokens, tmask = obs(b)
        noise = torch.randn(b, c["chunk_size"], c["max_action_dim"])
        ms = []
        with torch.no_grad():
            for r in range(a.runs + 1):
                t0 = time.perf_counter()
                model.sample_actions(images, masks, tokens, tmask, noise=noise, num_steps=a.steps)
                if r > 0:
                    ms.append((time.perf_counter() - t0) * 1e3)
        out[name] = statistics.median(ms)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
