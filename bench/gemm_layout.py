"""Benchmark: one matmul `x @ W` by kernel layout, XLA:CPU against PyTorch, at the row counts of a chunk.

    python bench/gemm_layout.py                  # rows 50 (a batch-1 chunk) and 400 (batch 8)
    python bench/gemm_layout.py --rows 50 236 --repeats 50

For each of ScaleDP_L's block matmuls (qkv, proj, fc1, fc2) it times, in GFLOP/s (median of
`--repeats` after two warm-ups): jitted `x @ W` with W stored (in, out), Flax's layout; jitted
`x @ W_t.T` with W_t stored (out, in), PyTorch's `Linear` layout and the inference layout of
`pointvla_jax.models.inference_layout`; and `torch.mm`. JSON in bench/results/gemm_layout.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine import describe_machine, machine_line  # noqa: E402

# (name, in, out) of a ScaleDP_L block's matmuls.
MATMULS = (("qkv", 1024, 3072), ("proj", 1024, 1024), ("fc1", 1024, 4096), ("fc2", 4096, 1024))


def median_seconds(run, repeats: int) -> float:
    run()
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def layout_rates(x: np.ndarray, w: np.ndarray, flax_layout, torch_layout, repeats: int) -> dict:
    """GFLOP/s of x (M, in) @ w (in, out) three ways (module docstring); the two JAX results checked equal."""
    x_jax, w_jax, w_t_jax = jax.device_put(x), jax.device_put(w), jax.device_put(np.ascontiguousarray(w.T))
    x_torch, w_torch = torch.from_numpy(x), torch.from_numpy(w)
    np.testing.assert_allclose(np.asarray(torch_layout(x_jax, w_t_jax)), np.asarray(flax_layout(x_jax, w_jax)),
                               rtol=1e-4, atol=1e-3)
    gflop = 2 * x.shape[0] * w.shape[0] * w.shape[1] / 1e9
    return {
        "flax_in_out": gflop / median_seconds(lambda: flax_layout(x_jax, w_jax).block_until_ready(), repeats),
        "stored_out_in": gflop / median_seconds(lambda: torch_layout(x_jax, w_t_jax).block_until_ready(), repeats),
        "torch_mm": gflop / median_seconds(lambda: torch.mm(x_torch, w_torch), repeats),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", nargs="+", type=int, default=[50, 400])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "gemm_layout.json"))
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    machine = describe_machine()
    print(machine_line(machine), flush=True)
    flax_layout = jax.jit(lambda x, w: x @ w)
    torch_layout = jax.jit(lambda x, w_t: x @ w_t.T)
    rng = np.random.default_rng(0)
    rows = []
    print(f"{'matmul':>6} {'rows':>5} {'(in, out) GF/s':>15} {'(out, in) GF/s':>15} {'torch.mm GF/s':>14}")
    for m in args.rows:
        for name, k, n in MATMULS:
            x = rng.standard_normal((m, k), dtype=np.float32)
            w = rng.standard_normal((k, n), dtype=np.float32)
            rates = layout_rates(x, w, flax_layout, torch_layout, args.repeats)
            rows.append(dict(matmul=name, rows=m, inputs=k, outputs=n, gflops_per_s=rates))
            print(f"{name:>6} {m:>5} {rates['flax_in_out']:>15.0f} {rates['stored_out_in']:>15.0f} "
                  f"{rates['torch_mm']:>14.0f}", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as handle:
        json.dump(dict(machine=machine, repeats=args.repeats, rows=rows), handle, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
