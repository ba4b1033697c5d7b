"""The training input path before and after the input feed: host samples/s at paper size, training samples/s.

  python bench/input_feed.py pipeline [--batch-size 32] [--batches 6] [--repeats 3] [--workers 0 2]
  python bench/input_feed.py train --dataset DIR/aloha_sim_fewshot/1.0.0 [--steps 60] [--repeats 1]

`pipeline`: what the training thread waited for before every step, at the paper's
sizes (`configs/pointvla.py`: 3 cameras at 252x336, instruction and reasoning,
batch 32, sequences padded to 128-token buckets): a synthetic RLDS dataset of
480x640 camera frames goes through `make_dataset` (decode, resize), then the
processor (`policy_batch`: normalise, patchify, tokenise) and the transfer to the
device, through `training.input_feed.InputFeed` with 0 workers (the processor on
the consuming thread, as the loop ran before the feed) and with N workers. The
tokenizer is a tiny one trained on the texts (no checkpoint's tokenizer here), so
tokenisation is cheaper than Qwen2-VL's. Variants are interleaved `--repeats`
times; medians are reported, the runs listed.

`train`: `train.py --config configs/sim_2d.py:top` for `--steps` steps on a
make_demos dataset, with `data.processor_workers=0` (before) and the default
(after), back to back; training samples/s and input_wait_fraction from
metrics.jsonl, past the first `--skip` steps (compilation).

Prints the CPU (bench/machine.py) and writes bench/results/input_feed_{part}.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np
from data import samples_per_second, synthetic_episode, time_pipeline
from machine import describe_machine, machine_line

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")
STORED_SIZE = (480, 640)  # ALOHA's camera frames
CAMERA_SIZE = (252, 336)  # configs/pointvla.py processor.camera_sizes
INSTRUCTION = "fold the shirt"
REASONING = "Grasp both sleeves, then fold the shirt in half."


def paper_processor(directory: str):
    from pointvla_jax.data.processor import VLAProcessor, length_buckets_by
    from pointvla_jax.data.tokenizer import build_tiny_processor_dir

    build_tiny_processor_dir(directory, [INSTRUCTION, REASONING])
    return VLAProcessor(directory, {cam: CAMERA_SIZE for cam in CAMERAS}, max_length=512,
                        length_buckets=length_buckets_by(128, 512))


def time_feed(config, statistics, processor, workers: int, batches: int, warmup: int = 2) -> float:
    """samples/s of pipeline → processor → device through an InputFeed with `workers` threads."""
    import copy

    import jax

    from pointvla_jax.data import pipeline
    from pointvla_jax.policy.batches import policy_batch
    from pointvla_jax.training.input_feed import InputFeed

    def make_transform():
        own = copy.deepcopy(processor) if workers else processor

        def transform(raw, index):
            batch = policy_batch(raw, own, train=True, use_points=False, use_reasoning=True)
            return jax.block_until_ready(jax.device_put(batch))
        return transform

    raw = pipeline.numpy_batches(pipeline.make_dataset(config, "train", statistics, 0, 1))
    with InputFeed(raw, make_transform, workers=workers, ahead=2, name="bench_feed") as feed:
        return samples_per_second(feed, config.batch_size, batches, warmup)


def run_pipeline(args, machine: dict) -> dict:
    from pointvla_jax.data import pipeline
    from pointvla_jax.data.features import DatasetSpec
    from pointvla_jax.data.writer import write_dataset

    pipeline.configure_tensorflow(args.cores)
    with tempfile.TemporaryDirectory(prefix="bench_input_") as root:
        start = time.perf_counter()
        episodes = (synthetic_episode(args.steps, i, CAMERAS, STORED_SIZE, raw_points=0,
                                      language_instruction=INSTRUCTION, reasoning=REASONING)
                    for i in range(args.episodes))
        path = write_dataset(episodes, root, DatasetSpec("bench", CAMERAS, STORED_SIZE, point_dim=0))
        print(f"{args.episodes} episodes x {args.steps} steps of 3 x {STORED_SIZE} written in "
              f"{time.perf_counter() - start:.1f} s", flush=True)
        config = pipeline.get_data_config()
        config.datasets.main.path = path
        config.cameras = CAMERAS
        config.image_size = CAMERA_SIZE
        config.batch_size = args.batch_size
        config.val_fraction = 0.0
        config.shuffle_buffer_size = 64
        config.num_parallel_calls = config.num_threads = args.cores
        statistics = pipeline.load_or_compute_statistics(config, os.path.join(root, "work"))
        processor = paper_processor(os.path.join(root, "processor"))
        probe = next(pipeline.numpy_batches(pipeline.make_dataset(config, "train", statistics, 0, 1)))
        from pointvla_jax.policy.batches import policy_batch

        shapes = {k: list(v.shape) for k, v in policy_batch(probe, processor, train=True, use_points=False).items()}
        print("batch:", json.dumps(shapes), flush=True)
        runs = {"tf.data alone": [], **{f"workers={w}": [] for w in args.workers}}
        for repeat in range(args.repeats):
            for name in runs:
                if name == "tf.data alone":
                    rate = time_pipeline(config, statistics, args.batches, warmup=2)
                else:
                    rate = time_feed(config, statistics, processor, int(name.split("=")[1]), args.batches)
                runs[name].append(rate)
                print(f"round {repeat + 1}/{args.repeats} {name}: {rate:.1f} samples/s", flush=True)
    rows = [{"variant": name, "samples_per_s": float(np.median(rates)), "runs": rates} for name, rates in runs.items()]
    print(machine_line(machine))
    print(f"{'variant':>14} {'samples/s':>10}  (median of {args.repeats}; batch {args.batch_size}, 3 cameras "
          f"{STORED_SIZE} -> {CAMERA_SIZE}, reasoning)")
    for row in rows:
        print(f"{row['variant']:>14} {row['samples_per_s']:>10.1f}   {', '.join(f'{r:.1f}' for r in row['runs'])}")
    return {"batch_shapes": shapes, "batch_size": args.batch_size, "batches": args.batches, "cores": args.cores,
            "stored_size": STORED_SIZE, "camera_size": CAMERA_SIZE, "results": rows}


def train_once(dataset: str, workdir: str, steps: int, workers: int | None, batch_size: int) -> list[dict]:
    args = [sys.executable, os.path.join(REPO, "train.py"), "--config", os.path.join(REPO, "configs", "sim_2d.py:top"),
            f"--config.workdir={workdir}", f"--config.data.datasets.main.path={dataset}",
            f"--config.num_steps={steps}", f"--config.batch_size={batch_size}", "--config.log_every=10",
            f"--config.checkpoint_every={steps}", "--config.eval_every=0", "--config.export.enabled=false",
            "--config.export.every=0"]
    if workers is not None:
        args.append(f"--config.data.processor_workers={workers}")
    result = subprocess.run(args, capture_output=True, text=True, cwd=REPO)
    if result.returncode:
        raise RuntimeError(f"train.py failed:\n{result.stderr[-3000:]}")
    with open(os.path.join(workdir, "metrics.jsonl")) as handle:
        return [json.loads(line) for line in handle if '"train"' in line]


def run_train(args, machine: dict) -> dict:
    variants = {"before (processor_workers=0)": 0, "after (default feed)": None}
    runs = {name: [] for name in variants}
    with tempfile.TemporaryDirectory(prefix="bench_train_") as root:
        for repeat in range(args.repeats):
            for name, workers in variants.items():
                start = time.perf_counter()
                records = train_once(args.dataset, os.path.join(root, f"{repeat}_{workers}"), args.train_steps,
                                     workers, args.train_batch_size)
                steady = [r for r in records if r["step"] > args.skip]
                run = {"samples_per_s": float(np.median([r["samples_per_second"] for r in steady])),
                       "input_wait_fraction": float(np.mean([r.get("input_wait_fraction", np.nan) for r in steady])),
                       "wall_s": time.perf_counter() - start,
                       "records": [{k: r[k] for k in ("step", "samples_per_second", "input_wait_fraction")
                                    if k in r} for r in records]}
                runs[name].append(run)
                print(f"round {repeat + 1}/{args.repeats} {name}: {run['samples_per_s']:.1f} samples/s, input wait "
                      f"{run['input_wait_fraction']:.0%} (steps {args.skip + 1}-{args.train_steps}), "
                      f"{run['wall_s']:.0f} s in all", flush=True)
    print(machine_line(machine))
    for name, rows in runs.items():
        print(f"{name}: samples/s {[round(r['samples_per_s'], 1) for r in rows]}, input wait "
              f"{[round(r['input_wait_fraction'], 3) for r in rows]}")
    return {"dataset": args.dataset, "steps": args.train_steps, "batch_size": args.train_batch_size,
            "skip": args.skip, "runs": runs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("part", choices=("pipeline", "train"))
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=24, help="steps per synthetic episode")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dataset", default="/work/runs/demos_top/aloha_sim_fewshot/1.0.0")
    parser.add_argument("--train-steps", type=int, default=60)
    parser.add_argument("--train-batch-size", type=int, default=32)
    parser.add_argument("--skip", type=int, default=20, help="first steps left out of the rate (compilation)")
    parser.add_argument("--output", default="")
    args = parser.parse_args()
    machine = describe_machine()
    print(machine_line(machine), flush=True)
    load_before = os.getloadavg()
    result = run_pipeline(args, machine) if args.part == "pipeline" else run_train(args, machine)
    result.update(machine=machine, load_average_before=load_before, load_average_after=os.getloadavg(),
                  date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    print(f"load average before {load_before[0]:.1f}, after {os.getloadavg()[0]:.1f}")
    output = args.output or os.path.join(os.path.dirname(__file__), "results", f"input_feed_{args.part}.json")
    os.makedirs(os.path.dirname(output), exist_ok=True)
    with open(output, "w") as handle:
        json.dump(result, handle, indent=1)
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
