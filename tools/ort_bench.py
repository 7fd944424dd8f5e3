#!/usr/bin/env python3
"""onnxruntime as the speed and correctness peer of dstcalib's tract runs (`dstcalib bench`).

For each ONNX file: one CPU session with the given thread count (intra-op; inter-op 1,
sequential, all graph optimisations on), the same deterministic input dstcalib feeds
(x[i] = ((i * 7919) % 1000) / 1000 - 0.5 over the flattened input), warm-up runs, then timed
runs. Prints one JSON object: {path: {"median_ms", "min_ms", "p90_ms", "runs", "threads", "version",
"output": [first output flattened, f32]}} on stdout.

  python3 tools/ort_bench.py --threads 1 --runs 20 a.onnx b.onnx
Needs: pip install onnxruntime numpy
"""

import argparse
import json
import sys
import time

import numpy as np

try:
    import onnxruntime as ort
except ImportError:
    sys.exit("tools/ort_bench.py needs onnxruntime: pip install onnxruntime numpy")


def deterministic_input(shape):
    n = int(np.prod(shape))
    i = np.arange(n, dtype=np.int64)
    return (((i * 7919) % 1000).astype(np.float32) / 1000.0 - 0.5).reshape(shape)


def bench(path, threads, runs, warmup):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    inp = s.get_inputs()[0]
    shape = [d if isinstance(d, int) and d > 0 else 1 for d in inp.shape]
    x = deterministic_input(shape)
    feed = {inp.name: x}
    for _ in range(warmup):
        out = s.run(None, feed)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        out = s.run(None, feed)
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return {
        "median_ms": float(np.median(times)),
        "min_ms": float(times[0]),
        "p90_ms": float(times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))]),
        "runs": runs,
        "threads": threads,
        "version": ort.__version__,
        "input_shape": shape,
        "output": [float(v) for v in np.asarray(out[0], dtype=np.float32).ravel()],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args()
    result = {}
    for m in a.models:
        print(f"ort_bench: {m} ({a.threads} thread(s), {a.runs} runs) ...", file=sys.stderr, flush=True)
        result[m] = bench(m, a.threads, a.runs, a.warmup)
    json.dump(result, sys.stdout)
    print()


if __name__ == "__main__":
    main()
