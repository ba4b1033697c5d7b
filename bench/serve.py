"""Benchmark: round-trip latency through the policy server vs the same policy in-process.

    python bench/serve.py --export tiny=/tmp/pointvla_tiny/export [--export sim_2d=/tmp/pointvla_sim_2d/export] \
        [--runs 20] [--clients 2]
    python bench/serve.py --random tiny=configs/tiny.py --random sim_2d=configs/sim_2d.py  # random-init

`--random NAME=CONFIG` writes a random-init export of a config first (no training: the
latency does not depend on the weights). For each export: `Policy.load`, `warmup`, then
`--runs` chunks alternating in-process `policy.sample(obs, rng)` and
`PolicyClient.sample(obs, rng)` through a `PolicyServer` on a loopback port in this process
(alternating, so load from other processes hits both alike).
The observation is what a robot would send (uint8 HWC images at the policy's camera sizes,
a state, a point cloud inside the crop box when the policy needs one). Reported per export:
median in-process ms, median round trip ms, the server's median infer_ms, the transport
(median of round trip − that request's infer_ms: client, codec, loopback), the first
request's round trip (compiled at start: it should be like the rest), and with `--clients N`
the median round trip and requests/s of N clients sending at once (queued FIFO on one
worker), beside the samples/s of in-process `sample_batch` of N (what batching them instead
would give). The CPU model is printed beside the numbers;
JSON goes to bench/results/serve.json.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import sys
import tempfile
import threading
import time

import jax
import numpy as np
from machine import cpu_model, write_result
from tqdm import tqdm

from pointvla_jax.policy import Policy
from pointvla_jax.policy.observation import example_observation
from pointvla_jax.serve.client import PolicyClient
from pointvla_jax.serve.server import PolicyServer

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "tests"))  # the random-init export helper lives with the tests


def random_export(config_path: str, directory: str) -> str:
    """A random-init export of the config file at `config_path` (tests/policy_helpers.py)."""
    from policy_helpers import write_random_export

    spec = importlib.util.spec_from_file_location("bench_config", config_path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return write_random_export(module.get_config(), directory)


def concurrent_round_trips(url: str, obs: dict, clients: int, per_client: int) -> tuple[list[float], float]:
    """`clients` connections each sending `per_client` requests at once: (round trips ms, requests/s)."""
    latencies, errors, lock = [], [], threading.Lock()

    def run(index):
        try:
            with PolicyClient(url) as client:
                for query in range(per_client):
                    started = time.perf_counter()
                    client.sample(obs, rng=jax.random.PRNGKey(1000 * index + query))
                    with lock:
                        latencies.append((time.perf_counter() - started) * 1e3)
        except Exception as error:  # reported below
            errors.append(error)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    started = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if errors:
        raise errors[0]
    return latencies, clients * per_client / (time.perf_counter() - started)


def bench_export(name: str, directory: str, runs: int, clients: int) -> dict:
    policy = Policy.load(directory)
    started = time.perf_counter()
    server = PolicyServer(policy)
    server.warmup()
    compile_s = time.perf_counter() - started
    obs = example_observation(policy.metadata, prompt="lift the box")
    local, remote, infer = [], [], []
    with server.running() as url, PolicyClient(url) as client:
        first_started = time.perf_counter()
        first = client.infer({**obs, "rng": np.asarray(jax.random.PRNGKey(0))})
        first_ms = (time.perf_counter() - first_started) * 1e3
        following = [client.infer({**obs, "rng": np.asarray(jax.random.PRNGKey(0))})["server_timing"]["infer_ms"]
                     for _ in range(3)]
        for run in tqdm(range(runs), desc=name, unit="pair"):
            key = jax.random.PRNGKey(run + 1)
            started = time.perf_counter()
            expected = policy.sample(obs, rng=key)
            local.append((time.perf_counter() - started) * 1e3)
            started = time.perf_counter()
            reply = client.infer({**obs, "rng": np.asarray(key)})
            remote.append((time.perf_counter() - started) * 1e3)
            infer.append(reply["server_timing"]["infer_ms"])
            if not np.array_equal(reply["actions"], expected):
                raise AssertionError(f"{name}: the server's actions differ from in-process ones for the same rng")
        many, rate = concurrent_round_trips(url, obs, clients, max(2, runs // 2)) if clients > 1 else ([], 0.0)
    batched = []
    if clients > 1:  # what batching the clients' requests would give instead of queueing them
        policy.warmup(batch_size=clients)
        for run in range(max(2, runs // 2)):
            started = time.perf_counter()
            policy.sample_batch([obs] * clients, rng=jax.random.PRNGKey(run))
            batched.append((time.perf_counter() - started) * 1e3)
    result = {"export": directory, "metadata": {k: policy.metadata[k] for k in ("cameras", "action_horizon",
                                                                                  "action_dim", "point_cloud")},
              "compile_s": compile_s, "first_round_trip_ms": first_ms,
              "first_infer_ms": first["server_timing"]["infer_ms"], "next_three_infer_ms": following,
              "in_process_ms": statistics.median(local),
              "round_trip_ms": statistics.median(remote), "server_infer_ms": statistics.median(infer),
              "runs": runs}
    result["overhead_ms"] = result["round_trip_ms"] - result["in_process_ms"]
    # Client + codec + loopback: robust to load, unlike the difference of two separately timed medians.
    result["transport_ms"] = statistics.median(r - i for r, i in zip(remote, infer, strict=True))
    if many:
        result.update(clients=clients, concurrent_round_trip_ms=statistics.median(many),
                      concurrent_requests_per_s=rate, sequential_requests_per_s=1e3 / result["round_trip_ms"],
                      in_process_batch_ms=statistics.median(batched),
                      in_process_batch_samples_per_s=clients * 1e3 / statistics.median(batched))
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--export", action="append", default=[], metavar="NAME=DIR",
                        help="an export to serve (repeatable)")
    parser.add_argument("--random", action="append", default=[], metavar="NAME=CONFIG",
                        help="serve a random-init export of this config file (repeatable)")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--clients", type=int, default=2, help="clients at once in the concurrency phase (1: skip)")
    parser.add_argument("--output", default=os.path.join(REPO, "bench", "results", "serve.json"))
    args = parser.parse_args()
    cpu = cpu_model()
    print(f"CPU: {cpu} ({os.cpu_count()} cores), jax {jax.__version__}, backend {jax.default_backend()}")
    results = {"cpu": cpu, "cores": os.cpu_count(), "jax": jax.__version__, "exports": {}}
    if not args.export and not args.random:
        parser.error("give at least one --export NAME=DIR or --random NAME=CONFIG")
    scratch = tempfile.mkdtemp(prefix="bench_serve_")
    for flag, items in (("--export", args.export), ("--random", args.random)):
        for item in items:
            name, sep, path = item.partition("=")
            if not sep:
                parser.error(f"{flag}: expected NAME=PATH, got {item!r}")
            directory = path if flag == "--export" else random_export(path, os.path.join(scratch, name))
            results["exports"][name] = bench_export(name, directory, args.runs, args.clients)
    print(f"\n| export | in-process | round trip | server infer | transport | first round trip | "
          f"{args.clients} clients: round trip, req/s (1 client req/s) | in-process batch {args.clients}: samples/s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, r in results["exports"].items():
        concurrent = (f"{r['concurrent_round_trip_ms']:.1f} ms, {r['concurrent_requests_per_s']:.2f} "
                      f"({r['sequential_requests_per_s']:.2f})" if "clients" in r else "–")
        batch = f"{r['in_process_batch_samples_per_s']:.2f}" if "clients" in r else "–"
        print(f"| {name} | {r['in_process_ms']:.1f} ms | {r['round_trip_ms']:.1f} ms | {r['server_infer_ms']:.1f} ms | "
              f"{r['transport_ms']:.1f} ms | {r['first_round_trip_ms']:.1f} ms | {concurrent} | {batch} |")
    write_result(args.output, results)


if __name__ == "__main__":
    main()
