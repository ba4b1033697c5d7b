"""Benchmark: one action chunk from the ScaleDP expert, our jitted JAX vs DexVLA-style eager PyTorch.

    python bench/expert.py                          # ScaleDP_L and ScaleDP_H, B=1 and B=8, float32
    python bench/expert.py --sizes ScaleDP_L --batches 1 --runs 5 --bf16

Both frameworks run the same weights in the same process: PyTorch as DexVLA
does (the whole head, `combine` included, at each of the 10 DDIM steps, with
diffusers' DDIMScheduler), ours as one compiled call (`sample_action_chunk`) on params laid out
for it once (`prepare_inference_params`, as the `Policy` does); `jax_f32_plain_params` passes the
checkpoint's tree instead, which the sampler then transposes on every call.
Reported: the median wall time of `--runs` chunks after one warm-up (runs of
the phases alternate, so load from other processes hits all alike), the ratio
ours / PyTorch, ours / a straightforward JAX port (full forward every step), the injector's
added latency and parameters over the vanilla expert (5 blocks from block 11, as PointVLA), and
the peak resident memory each phase adds. A table is printed and JSON written to bench/results/expert.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import statistics
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "tests"))  # the PyTorch DexVLA-layout module lives with the tests
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402
from diffusers import DDIMScheduler as TorchDDIM  # noqa: E402
from machine import describe_machine, machine_line  # noqa: E402
from torch_scaledp import TorchScaleDP  # noqa: E402

from pointvla_jax.action_sampling import prepare_inference_params, sample_action_chunk  # noqa: E402
from pointvla_jax.convert import scaledp_params_from_torch  # noqa: E402
from pointvla_jax.core.diffusion import dexvla_scheduler, sample_loop  # noqa: E402
from pointvla_jax.models.scaledp import ScaleDP, ScaleDPConfig, init_injector  # noqa: E402
from pointvla_jax.training.optimizer import count_parameters  # noqa: E402

INJECT_BLOCKS = (11, 12, 13, 14, 15)
NUM_POINTS = 1024


class PeakMemory:
    """Peak resident set size while the block runs, minus the size at entry (sampled every 5 ms)."""

    def __enter__(self):
        self.start = self.peak = self._rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    @property
    def added_mb(self) -> float:
        return (self.peak - self.start) / 2**20

    def _watch(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self._rss())

    @staticmethod
    def _rss() -> int:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def interleaved_medians(phases: dict, runs: int) -> dict:
    """Median seconds and peak added memory per phase; runs alternate between phases so that
    any load from other processes falls on every phase alike."""
    times = {name: [] for name in phases}
    peaks = {name: 0.0 for name in phases}
    for name, run in phases.items():
        with PeakMemory() as memory:
            run()  # warm-up (compiles on the JAX side)
        peaks[name] = memory.added_mb
    for _ in range(runs):
        for name, run in phases.items():
            gc.collect()
            with PeakMemory() as memory:
                start = time.perf_counter()
                run()
                times[name].append(time.perf_counter() - start)
            peaks[name] = max(peaks[name], memory.added_mb)
    return {name: dict(median_s=statistics.median(times[name]), times_s=times[name], peak_added_mb=peaks[name])
            for name in phases}


def naive_sampler(config: ScaleDPConfig):
    """A straightforward port for comparison: the full forward (combine, t-embedding, adaLN) at every step."""
    model, scheduler = ScaleDP(config), dexvla_scheduler()

    @jax.jit
    def sample(params, cond, state, noise):
        def denoise(x, t, _):
            timesteps = jnp.full((x.shape[0],), t, jnp.int32)
            return model.apply({"params": params}, x, timesteps, cond, state)
        return sample_loop(scheduler, denoise, noise)

    return sample


def bench_size(name: str, batches, runs: int, bf16: bool, naive_batches, log) -> list[dict]:
    config = ScaleDPConfig.named(name, action_dim=14, state_dim=14, cond_dim=1536, horizon=50)
    torch.manual_seed(0)
    build_start = time.perf_counter()
    torch_head = TorchScaleDP(config.depth, config.width, config.num_heads, 14, 14, 1536, 50).eval()
    state_dict = {f"policy_head.{k}": v for k, v in torch_head.state_dict().items()}
    params = jax.device_put(scaledp_params_from_torch(state_dict, config))
    point_config = dataclasses.replace(config, inject_blocks=INJECT_BLOCKS)
    point_params = {**params, "injector": jax.device_put(init_injector(point_config, jax.random.PRNGKey(1)))}
    log(f"{name}: built and converted in {time.perf_counter() - build_start:.1f}s; "
        f"{count_parameters(params)['total'] / 1e6:.1f}M params, injector "
        f"{count_parameters(point_params['injector'])['total'] / 1e6:.2f}M")
    scheduler = TorchDDIM(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")
    rows = []
    for batch in batches:
        rng = np.random.default_rng(batch)
        cond = rng.normal(size=(batch, 1536)).astype(np.float32)
        state = rng.normal(size=(batch, 14)).astype(np.float32)
        noise = rng.normal(size=(batch, 50, 14)).astype(np.float32)
        points = rng.uniform(-1, 1, size=(batch, NUM_POINTS, 3)).astype(np.float32)
        key = jax.random.PRNGKey(0)
        tensors = [torch.from_numpy(a) for a in (noise, cond, state)]

        def run_torch(dtype=torch.float32):
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype != torch.float32):
                torch_head.sample(scheduler, *tensors)

        prepared, point_prepared = prepare_inference_params(params), prepare_inference_params(point_params)
        def run_ours(cfg=config, p=prepared, pts=None):
            sample_action_chunk(cfg, p, key, cond, state, pts, initial_noise=noise).block_until_ready()

        phases = {"torch_f32": run_torch, "jax_f32": run_ours,
                  "jax_f32_plain_params": lambda: run_ours(p=params),
                  "jax_f32_injector": lambda: run_ours(point_config, point_prepared, points)}
        if batch in naive_batches:
            naive = naive_sampler(config)
            phases["jax_f32_naive_port"] = lambda: naive(params, cond, state, noise).block_until_ready()
        if bf16:
            bf16_config = dataclasses.replace(config, dtype="bfloat16")
            phases |= {"torch_bf16_autocast": lambda: run_torch(torch.bfloat16),
                       "jax_bf16": lambda: run_ours(bf16_config)}
        results = interleaved_medians(phases, runs)
        for phase, result in results.items():
            log(f"  {name} B={batch} {phase:>20}: {result['median_s'] * 1e3:9.1f} ms (median of {runs}), "
                f"+{result['peak_added_mb']:.0f} MB peak")
        row = dict(size=name, batch=batch, runs=runs, **{f"{k}_ms": v["median_s"] * 1e3 for k, v in results.items()},
                   ratio_ours_over_torch_f32=results["jax_f32"]["median_s"] / results["torch_f32"]["median_s"],
                   ratio_ours_over_naive_port=results["jax_f32"]["median_s"]
                   / results["jax_f32_naive_port"]["median_s"] if "jax_f32_naive_port" in results else None,
                   injector_latency_overhead=results["jax_f32_injector"]["median_s"] / results["jax_f32"]["median_s"]
                   - 1,
                   params_mb=count_parameters(params)["total"] * 4 / 2**20,
                   injector_param_overhead=count_parameters(point_params["injector"])["total"]
                   / count_parameters(params)["total"],
                   phases=results)
        if bf16:
            row["ratio_ours_bf16_over_torch_bf16"] = (results["jax_bf16"]["median_s"]
                                                      / results["torch_bf16_autocast"]["median_s"])
        rows.append(row)
    gc.collect()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["ScaleDP_L", "ScaleDP_H"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 8])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--bf16", action="store_true", help="also time bfloat16 (reported separately)")
    parser.add_argument("--naive-batches", nargs="*", type=int, default=[1],
                        help="batch sizes that also time the straightforward JAX port")
    parser.add_argument("--out", default=os.path.join(REPO, "bench", "results", "expert.json"))
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    log = lambda message: print(message, flush=True)
    machine = describe_machine()
    log(machine_line(machine))
    log(f"jax {jax.__version__} on {jax.devices()[0].platform}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    rows = [row for name in args.sizes
            for row in bench_size(name, args.batches, args.runs, args.bf16, args.naive_batches, log)]
    header = f"{'size':<10} {'B':>2} {'torch f32 ms':>13} {'ours f32 ms':>12} {'ours/torch':>10} " \
             f"{'ours/naive':>10} {'+injector':>9} {'inj params':>10}"
    log("\n" + header + "\n" + "-" * len(header))
    for row in rows:
        naive = row['ratio_ours_over_naive_port']
        naive_ratio = '-' if naive is None else format(naive, '.3f')
        log(f"{row['size']:<10} {row['batch']:>2} {row['torch_f32_ms']:>13.1f} {row['jax_f32_ms']:>12.1f} "
            f"{row['ratio_ours_over_torch_f32']:>10.3f} "
            f"{naive_ratio:>10} "
            f"{row['injector_latency_overhead']:>+9.1%} "
            f"{row['injector_param_overhead']:>10.2%}")
        if "ratio_ours_bf16_over_torch_bf16" in row:
            log(f"{'':<13} bf16: torch {row['torch_bf16_autocast_ms']:.1f} ms, ours {row['jax_bf16_ms']:.1f} ms, "
                f"ratio {row['ratio_ours_bf16_over_torch_bf16']:.3f}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as handle:
        json.dump(dict(machine=machine, jax=jax.__version__, torch=torch.__version__,
                       xla_flags=os.environ.get("XLA_FLAGS", ""),
                       cpu_count=os.cpu_count(), rows=rows), handle, indent=2)
    log(f"wrote {args.out}")


if __name__ == "__main__":
    main()
