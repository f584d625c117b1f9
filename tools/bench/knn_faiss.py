#!/usr/bin/env python3
"""The anchor of `distal bench knn`: faiss-cpu IndexFlatL2 on the same data.

`distal bench knn` writes x.npy (N, d) and q.npy (M, d) float32, runs this
script with the same thread count, and reads back its timings (JSON on
stdout) and answers (faiss_i.npy int64, faiss_d2.npy float32 squared
distances, as faiss returns them).

Pinned versions (what docs/PERFORMANCE.md was measured with):
    numpy==2.4.6
    faiss-cpu==1.16.1

Usage: python knn_faiss.py --dir DIR --k 10 --threads 2 [--repeat 3]
"""

import argparse
import json
import pathlib
import time

import numpy as np
import faiss

p = argparse.ArgumentParser()
p.add_argument("--dir", required=True)
p.add_argument("--k", type=int, default=10)
p.add_argument("--threads", type=int, default=2)
p.add_argument("--repeat", type=int, default=3)
a = p.parse_args()
d = pathlib.Path(a.dir)

faiss.omp_set_num_threads(a.threads)
x = np.load(d / "x.npy")
q = np.load(d / "q.npy")
assert x.dtype == np.float32 and q.dtype == np.float32

t0 = time.perf_counter()
index = faiss.IndexFlatL2(x.shape[1])
index.add(x)
build_s = time.perf_counter() - t0

index.search(q[: min(64, len(q))], a.k)  # warm-up (thread pool, pages)
times = []
for _ in range(a.repeat):
    t0 = time.perf_counter()
    D, I = index.search(q, a.k)
    times.append(time.perf_counter() - t0)

np.save(d / "faiss_i.npy", I.astype(np.int64))
np.save(d / "faiss_d2.npy", D.astype(np.float32))
print(json.dumps({
    "faiss_version": faiss.__version__,
    "numpy_version": np.__version__,
    "threads": a.threads,
    "build_s": build_s,
    "search_s": times,
}))
