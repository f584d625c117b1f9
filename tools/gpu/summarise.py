#!/usr/bin/env python3
"""Summarises a tools/gpu/check.sh run directory: distal's figures
(gpu_figures.json), LeRobot's (lerobot.jsonl), each section's peak GPU
memory (memory.csv, nvidia-smi every 100 ms) and issue 19's goals.

    python3 tools/gpu/summarise.py DIR [FIGURES.json] > DIR/summary.json

Standard library only (runs on the GPU machine and here).
"""

import datetime
import json
import pathlib
import sys


def load_json(p):
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def memory(d):
    """[(unix_ms, MiB used)] from nvidia-smi's CSV (local time stamps)."""
    rows = []
    p = d / "memory.csv"
    if not p.is_file():
        return rows
    for line in p.read_text().splitlines():
        parts = [x.strip() for x in line.split(",")]
        if len(parts) != 2:
            continue
        try:
            t = datetime.datetime.strptime(parts[0], "%Y/%m/%d %H:%M:%S.%f").timestamp() * 1e3
            rows.append((t, float(parts[1])))
        except ValueError:
            continue
    return rows


def peak(mem, start, end):
    vals = [m for t, m in mem if start <= t <= end]
    return max(vals) if vals else None


def main():
    d = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "gpu_out")
    figs = load_json(pathlib.Path(sys.argv[2]) if len(sys.argv) > 2 else d / "gpu_figures.json") or {}
    mem = memory(d)
    out = {"device": None, "quick": figs.get("quick"), "sections": {}, "goals": {}}
    gpu = (d / "nvidia-smi.txt").read_text() if (d / "nvidia-smi.txt").is_file() else ""
    for line in gpu.splitlines():
        if "NVIDIA" in line and ("H100" in line or "H200" in line or "GB" in line):
            out["device"] = " ".join(line.replace("|", " ").split()[:6])
            break
    phases = list(figs.get("phases", []))
    lp = load_json(d / "lerobot_phase.json")
    if lp and "end_unix_ms" in lp:
        phases.append(lp)
    for ph in phases:
        out["sections"][ph["section"]] = {
            "seconds": ph.get("seconds", (ph["end_unix_ms"] - ph["start_unix_ms"]) / 1e3),
            "peak_gpu_memory_mib": peak(mem, ph["start_unix_ms"], ph["end_unix_ms"]),
            "error": (figs.get(ph["section"]) or {}).get("error") if isinstance(figs.get(ph["section"]), dict) else None,
        }
    par = figs.get("parity") or {}
    out["parity_f32_within_1e-4"] = par.get("f32_within_1e-4")
    out["parity_f32_worst"] = par.get("f32_worst_vs_cpu")
    bf = {}
    for model in ("pi05_tiny", "value_tiny"):
        rows = (par.get(model) or {}).get("bf16") or {}
        bf[model] = {k: v.get("vs_cpu_f32") for k, v in rows.items() if isinstance(v, dict)}
    out["parity_bf16_vs_f32"] = bf

    distal = {}
    for r in (figs.get("pi05_latency") or {}).get("rows", []):
        distal[(r["horizon"], r["batch"])] = r["timing"]
    lerobot = {}
    p = d / "lerobot.jsonl"
    if p.is_file():
        for line in p.read_text().splitlines():
            try:
                j = json.loads(line)
            except ValueError:
                continue
            for b, key in ((1, "batch1"), (2, "cfg_batch2")):
                if key in j:
                    lerobot[(j["horizon"], b)] = j[key]
    lat = []
    for (h, b), t in sorted(distal.items()):
        row = {"horizon": h, "batch": b, "distal_p50_ms": t["p50_ms"], "distal_p99_ms": t["p99_ms"]}
        if (h, b) in lerobot:
            lr = lerobot[(h, b)]
            row["lerobot_p50_ms"] = lr["p50_ms"]
            row["lerobot_p99_ms"] = lr["p99_ms"]
            row["speedup_vs_lerobot"] = lr["p50_ms"] / t["p50_ms"]
        lat.append(row)
    out["pi05_sampling"] = lat
    # The goals are for the full-size model on a GPU, not a --quick dry run.
    h10 = None if figs.get("quick") else distal.get((10, 1))
    if h10:
        out["goals"]["h10_b1_bf16_p50_le_20ms"] = {"value_ms": h10["p50_ms"], "met": h10["p50_ms"] <= 20.0}
    if h10 and (10, 1) in lerobot:
        s = lerobot[(10, 1)]["p50_ms"] / h10["p50_ms"]
        out["goals"]["ge_1.5x_lerobot_eager"] = {"value": s, "met": s >= 1.5}
    emb = figs.get("embed") or {}
    out["embed_frames_per_s"] = emb.get("frames_per_s")
    out["value_train_step_ms"] = {k: (v.get("timing") or {}).get("p50_ms") for k, v in (figs.get("value_train_step") or {}).items() if isinstance(v, dict)}
    ft = figs.get("pi05_finetune_step") or {}
    out["pi05_finetune_step_ms"] = (ft.get("timing") or {}).get("p50_ms")
    out["peak_gpu_memory_mib"] = max((m for _, m in mem), default=None)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
