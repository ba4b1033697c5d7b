"""Benchmark: the LM's SwiGLU MLP with gate and up as two matmuls or as one on their concatenated kernels.

    python bench/swiglu_fusion.py                 # 230 rows (bench/vlm.py's prompt), median of 30
    python bench/swiglu_fusion.py --rows 230 1024 --repeats 50

`down(silu(x @ gate) * (x @ up))` with kernels stored (out, in) (the inference layout), jitted:
as the model runs it (two matmuls sharing x), and with gate and up stored as one (2I, D) kernel
whose product is split in two; `torch.nn.functional.linear` as the reference. Widths: bench/vlm.py's
mid-size LM (512 → 1408) and Qwen2-VL-2B's (1536 → 8960). Milliseconds per MLP; JSON in
bench/results/swiglu_fusion.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gemm_layout import median_seconds  # noqa: E402
from machine import describe_machine, machine_line  # noqa: E402

WIDTHS = (("bench/vlm.py mid-size", 512, 1408), ("Qwen2-VL-2B", 1536, 8960))


@jax.jit
def two_matmuls(x, gate, up, down):
    return (jax.nn.silu(x @ gate.T) * (x @ up.T)) @ down.T


@jax.jit
def one_matmul(x, gate_up, down):
    gate, up = jnp.split(x @ gate_up.T, 2, axis=-1)
    return (jax.nn.silu(gate) * up) @ down.T


def time_widths(rng: np.random.Generator, rows: int, width: int, inner: int, repeats: int) -> dict:
    """Milliseconds of the MLP at one size, both forms and PyTorch; checks that the forms agree."""
    x, gate, up = (rng.standard_normal(shape, np.float32) for shape in ((rows, width), (inner, width), (inner, width)))
    down = (rng.standard_normal((width, inner), np.float32) / np.sqrt(inner)).astype(np.float32)
    j_x, j_gate, j_up, j_down = map(jnp.asarray, (x, gate, up, down))
    j_gate_up = jnp.concatenate([j_gate, j_up])
    np.testing.assert_allclose(np.asarray(one_matmul(j_x, j_gate_up, j_down)),
                               np.asarray(two_matmuls(j_x, j_gate, j_up, j_down)), rtol=1e-5, atol=1e-4)
    t_x, t_gate, t_up, t_down = map(torch.from_numpy, (x, gate, up, down))
    linear, silu = torch.nn.functional.linear, torch.nn.functional.silu

    def reference():
        with torch.no_grad():
            linear(silu(linear(t_x, t_gate)) * linear(t_x, t_up), t_down)

    runs = {"two_matmuls_ms": lambda: two_matmuls(j_x, j_gate, j_up, j_down).block_until_ready(),
            "one_matmul_ms": lambda: one_matmul(j_x, j_gate_up, j_down).block_until_ready(),
            "torch_ms": reference}
    return {name: median_seconds(run, repeats) * 1e3 for name, run in runs.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, nargs="+", default=[230])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "swiglu_fusion.json"))
    args = parser.parse_args(argv)
    machine = describe_machine()
    print(machine_line(machine), flush=True)
    rng = np.random.default_rng(0)
    results = []
    for rows in args.rows:
        for name, width, inner in WIDTHS:
            timings = time_widths(rng, rows, width, inner, args.repeats)
            results.append(dict(rows=rows, widths=name, width=width, inner=inner, **timings))
            print(f"{rows} rows, {name} ({width} -> {inner}): two matmuls {timings['two_matmuls_ms']:.2f} ms, "
                  f"one matmul {timings['one_matmul_ms']:.2f} ms, torch {timings['torch_ms']:.2f} ms", flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as handle:
        json.dump({"machine": machine, "torch_threads": torch.get_num_threads(), "results": results}, handle, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
