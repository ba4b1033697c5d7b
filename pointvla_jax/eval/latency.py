"""Success and smoothness against inference delay, one line per execution method (docs/realtime_chunking.md).

    python -m pointvla_jax.eval.latency --output_dir OUT RUN_DIR [RUN_DIR ...]

Each RUN_DIR is an `eval.py` sim output: a single delay's (its sim.json) or a sweep's (delay_D/sim.json for
each D). Cells are (method, delay) per scene; every cell must hold the same seeds, so methods are paired
episode by episode. Writes OUT/latency.json, OUT/latency.md (success with 95% Wilson intervals, largest and
mean seam jump, median step within chunks, their ratio, waiting steps) and OUT/latency.png (success and
seam jump against the delay).
"""

from __future__ import annotations

import argparse
import glob
import os

import numpy as np

from pointvla_jax.eval.closed_loop import SIM_FILE
from pointvla_jax.eval.compare import load_sim_results, report_main, wilson_interval, write_json_table_and_plot

LATENCY_FILES = ("latency.json", "latency.md", "latency.png")


def run_files(path: str) -> list[str]:
    """The sim.json files of one eval.py output (a directory, a sweep's directory, or a sim.json)."""
    if os.path.isfile(path):
        return [path]
    if os.path.isfile(os.path.join(path, SIM_FILE)):
        return [os.path.join(path, SIM_FILE)]
    files = sorted(glob.glob(os.path.join(path, "delay_*", SIM_FILE)))
    if not files:
        raise FileNotFoundError(f"{path}: no sim.json and no delay_*/sim.json (expected an eval.py sim output)")
    return files


def cell(scene: dict) -> dict:
    """One (method, delay, scene) cell's row from its sim.json scene entry."""
    episodes = scene["episodes"]
    successes = sum(bool(e["success"]) for e in episodes)
    low, high = wilson_interval(successes, len(episodes))

    def mean(key):
        return float(np.mean([e.get(key, np.nan) for e in episodes]))

    max_jump, median_step = mean("max_seam_jump"), mean("median_chunk_step")
    return {
        "episodes": len(episodes),
        "successes": successes,
        "success_rate": successes / len(episodes),
        "success_interval": [low, high],
        "max_seam_jump": max_jump,
        "mean_seam_jump": mean("mean_seam_jump"),
        "median_chunk_step": median_step,
        "seam_to_step": float(
            np.mean(
                [e["max_seam_jump"] / e["median_chunk_step"] for e in episodes if e.get("median_chunk_step")]
                or [np.nan]
            )
        ),
        "waiting_steps": mean("waiting_steps"),
        "success_by_seed": {int(e["seed"]): bool(e["success"]) for e in episodes},
    }


def collect(paths: list[str]) -> dict:
    """{"cells": {scene: {method: {delay: row}}}, "seeds"}; raises on a repeated cell or differing seeds."""
    cells, seeds = {}, None
    for path in paths:
        for file in run_files(path):
            result = load_sim_results(file)
            method, delay = result["execution"], int(result.get("inference_delay", 0))
            if seeds is None:
                seeds = list(result["seeds"])
            elif list(result["seeds"]) != seeds:
                raise ValueError(
                    f"{file}: seeds differ from the other runs' ({len(result['seeds'])} vs "
                    f"{len(seeds)} episodes from {result['seeds'][:1]} / {seeds[:1]}): cells must be "
                    f"paired"
                )
            for name, scene in result["scenes"].items():
                by_delay = cells.setdefault(name, {}).setdefault(method, {})
                if delay in by_delay:
                    raise ValueError(f"{file}: {name} with {method} at delay {delay} given twice")
                by_delay[delay] = cell(scene)
    return {"cells": cells, "seeds": seeds or []}


def markdown_table(report: dict) -> str:
    lines = []
    for scene, methods in report["cells"].items():
        lines += [
            f"**{scene}**, {len(report['seeds'])} episodes per cell (the same seeds)",
            "",
            "| method | d | success | 95% interval | largest seam jump | mean seam jump | median step "
            "in chunk | largest seam / median step | waiting steps |",
            "|" + " --- |" * 9,
        ]
        for method, by_delay in methods.items():
            for delay in sorted(by_delay):
                row = by_delay[delay]
                low, high = row["success_interval"]
                lines.append(
                    f"| {method} | {delay} | {row['successes']}/{row['episodes']} "
                    f"({row['success_rate']:.0%}) | {low:.2f}-{high:.2f} | {row['max_seam_jump']:.4f} | "
                    f"{row['mean_seam_jump']:.4f} | {row['median_chunk_step']:.4f} | "
                    f"{row['seam_to_step']:.1f} | {row['waiting_steps']:.1f} |"
                )
        lines.append("")
    return "\n".join(lines)


def plot(report: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(report["cells"])
    fig, axes = plt.subplots(len(scenes), 2, figsize=(10, 3.6 * len(scenes)), squeeze=False)
    for (success_ax, jump_ax), scene in zip(axes, scenes):
        for method, by_delay in report["cells"][scene].items():
            delays = sorted(by_delay)
            rows = [by_delay[d] for d in delays]
            rates = np.array([r["success_rate"] for r in rows])
            low = np.array([r["success_interval"][0] for r in rows])
            high = np.array([r["success_interval"][1] for r in rows])
            errors = [rates - low, high - rates]
            success_ax.errorbar(delays, rates, yerr=errors, marker="o", capsize=3, label=method)
            jump_ax.plot(delays, [r["max_seam_jump"] for r in rows], marker="o", label=method)
        success_ax.set(
            xlabel="inference delay d (control steps, 50 Hz)",
            ylabel="success (95% Wilson)",
            ylim=(0, 1.05),
            title=scene,
        )
        jump_ax.set(
            xlabel="inference delay d (control steps, 50 Hz)",
            ylabel="largest seam jump per episode (mean, rad)",
            title=scene,
        )
        success_ax.legend()
        jump_ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(report: dict, output_dir: str) -> dict[str, str]:
    """Writes latency.json, latency.md and latency.png; returns their paths."""
    return write_json_table_and_plot(report, output_dir, LATENCY_FILES, markdown_table, plot)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m pointvla_jax.eval.latency", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="example:\n  python -m pointvla_jax.eval.latency --output_dir /tmp/latency "
                                            "/tmp/eval_async_sweep /tmp/eval_rtc_sweep")
    parser.add_argument("runs", nargs="+", help="eval.py sim output directories (single delays or sweeps)")
    parser.add_argument("--output_dir", required=True, help="where latency.json, latency.md and latency.png go")

    def work(args):
        report = collect(args.runs)
        paths = write_report(report, args.output_dir)
        print(markdown_table(report), end="")
        print("wrote " + ", ".join(paths.values()))

    report_main(parser, argv, work)


if __name__ == "__main__":
    main()
