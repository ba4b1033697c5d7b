"""Benchmark: a real-time-chunking chunk (guided DDIM, one VJP through the expert per step) against the plain one.

    python bench/realtime_chunking.py                                  # the sim size and ScaleDP_L, batch 1
    python bench/realtime_chunking.py --sizes sim --runs 10

Both samplers run the same random expert on params laid out once (`prepare_inference_params`, as the
`Policy` does), through `sample_action_chunk` with and without `realtime` (d = 10, s = 25 of a 50-action
chunk, β = 10, exp weights: every step guided). Reported: the median wall time of `--runs` chunks after one
warm-up (compilation), runs alternating between the two so that load from other processes falls on both,
and their ratio. "sim" is `configs/sim_2d.py`'s expert (8 blocks, 128 wide, a 128-wide condition, the
clean-chunk prediction); ScaleDP_L is DexVLA's (24 blocks, 1024 wide, a 1536-wide condition, ε). JSON goes
to bench/results/realtime_chunking.json.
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from machine import describe_machine, machine_line  # noqa: E402

from pointvla_jax.action_sampling import RealtimeChunking, prepare_inference_params, sample_action_chunk  # noqa: E402
from pointvla_jax.models.scaledp import ScaleDPConfig, init_scaledp  # noqa: E402

HORIZON, ACTION_DIM, DELAY, EXECUTE = 50, 14, 10, 25


def expert_config(size: str) -> ScaleDPConfig:
    if size == "sim":
        return ScaleDPConfig(
            depth=8,
            width=128,
            num_heads=4,
            action_dim=ACTION_DIM,
            state_dim=ACTION_DIM,
            cond_dim=128,
            horizon=HORIZON,
            combine_hidden_dim=128,
            prediction_type="sample",
        )
    return ScaleDPConfig.named(size, action_dim=ACTION_DIM, state_dim=ACTION_DIM, cond_dim=1536, horizon=HORIZON)


def bench_size(size: str, runs: int, log) -> dict:
    config = expert_config(size)
    params = prepare_inference_params(init_scaledp(config, jax.random.PRNGKey(0)))
    rng = np.random.default_rng(0)
    cond = rng.normal(size=(1, config.cond_dim)).astype(np.float32)
    state = rng.normal(size=(1, config.state_dim)).astype(np.float32)
    noise = rng.normal(size=(1, HORIZON, ACTION_DIM)).astype(np.float32)
    previous = rng.uniform(-1, 1, size=(1, HORIZON - DELAY, ACTION_DIM)).astype(np.float32)
    realtime = RealtimeChunking(previous, DELAY, EXECUTE, 10.0, "exp")
    key = jax.random.PRNGKey(1)
    phases = {
        "plain": lambda: sample_action_chunk(config, params, key, cond, state, initial_noise=noise),
        "rtc": lambda: sample_action_chunk(config, params, key, cond, state, initial_noise=noise, realtime=realtime),
    }
    times = {name: [] for name in phases}
    compile_s = {}
    for name, run in phases.items():
        start = time.perf_counter()
        jax.block_until_ready(run())
        compile_s[name] = time.perf_counter() - start
    for _ in range(runs):
        for name, run in phases.items():
            start = time.perf_counter()
            jax.block_until_ready(run())
            times[name].append(time.perf_counter() - start)
    medians = {name: statistics.median(values) for name, values in times.items()}
    row = {
        "size": size,
        "batch": 1,
        "runs": runs,
        "delay": DELAY,
        "execute_horizon": EXECUTE,
        "plain_ms": medians["plain"] * 1e3,
        "rtc_ms": medians["rtc"] * 1e3,
        "ratio_rtc_over_plain": medians["rtc"] / medians["plain"],
        "first_call_s": compile_s,
        "times_s": times,
    }
    log(
        f"{size} B=1: plain {row['plain_ms']:.1f} ms, rtc {row['rtc_ms']:.1f} ms (medians of {runs}), "
        f"rtc / plain {row['ratio_rtc_over_plain']:.2f}; first calls {compile_s['plain']:.1f} s / "
        f"{compile_s['rtc']:.1f} s"
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["sim", "ScaleDP_L"])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument(
        "--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "realtime_chunking.json")
    )
    args = parser.parse_args()
    machine = describe_machine()
    print(machine_line(machine), flush=True)
    rows = [bench_size(size, args.runs, lambda line: print(line, flush=True)) for size in args.sizes]
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as handle:
        json.dump({"machine": machine, "rows": rows}, handle, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
