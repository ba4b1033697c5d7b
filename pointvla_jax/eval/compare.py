"""Side-by-side closed-loop results of several checkpoints (e.g. the 2D baseline and PointVLA).

    python -m pointvla_jax.eval.compare 2D=/tmp/sim_eval_2d PointVLA=/tmp/sim_eval_pointvla \
        --output_dir /tmp/sim_compare

Each argument is NAME=PATH, PATH an `eval.py` output directory (or its `sim.json`), or PATH1,PATH2,... the
shards of one run: the same checkpoint and seeds evaluated by several processes, each on its own scenes
(`--config.eval.sim.tasks`), merged into one (`merge_sim_shards`). Writes
DIR/compare.json (per scene and model: success rate with its 95% Wilson interval, average stages
completed, average length, and for photo scenes the reaches and grasp attempts), DIR/compare.md (the
same as a Markdown table) and DIR/compare.png (success rates with their intervals, grouped by scene).
Only scenes every model was evaluated on are compared; models must share the episode seeds, so
they met the same initial scenes.

Because the seeds are shared, every model after the first is also compared with the first episode by
episode ("paired" in compare.json, a second table in compare.md): how many seeds both solved, only one
of the two, or neither, and the exact two-sided McNemar p-value of the difference (a binomial test on
the seeds only one of the two solved). Paired, the same seeds' luck cancels, so this test tells a
difference between two models apart from noise more sharply than two overlapping intervals do. Name the
reference (e.g. the equal-budget control) first.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Sequence

from pointvla_jax.eval.closed_loop import SIM_FILE

COMPARE_FILES = ("compare.json", "compare.md", "compare.png")


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% for z = 1.96); (0, 1) for no trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def load_sim_results(path: str) -> dict:
    """An `eval.py` sim.json, given it or its directory; raises if it is not a finished sim run."""
    file = os.path.join(path, SIM_FILE) if os.path.isdir(path) else path
    if not os.path.exists(file):
        raise FileNotFoundError(f"{file}: no such file (expected an eval.py --config.eval.mode=sim output)")
    try:
        with open(file) as handle:
            result = json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{file}: not an eval.py sim.json (not JSON: {error})") from None
    if not isinstance(result, dict) or result.get("mode") != "sim":
        raise ValueError(f"{file}: mode is {result.get('mode') if isinstance(result, dict) else None!r}, not 'sim'")
    if not result.get("complete", True):
        raise ValueError(f"{file}: the evaluation did not finish (complete: false; scenes done: "
                         f"{sorted(result.get('scenes', {}))}); rerun it before comparing")
    return result


# What every shard of one evaluation must agree on: the same policy, run the same way, on the same seeds.
SHARD_KEYS = ("checkpoint", "policy_server", "reasoning", "num_episodes", "uses_point_cloud", "execution",
              "execute_steps", "inference_delay", "rtc", "seeds")


def merge_sim_shards(shards: dict[str, dict]) -> dict:
    """One evaluation run as several `eval.py` processes (each its own `--config.eval.sim.tasks`, e.g. on other
    machines) as one sim result: {path: sim.json} → the first's header with every shard's scenes and "shards"
    (the paths). Refuses shards that disagree on a key of SHARD_KEYS or that share a scene."""
    (first_path, merged), *rest = shards.items()
    merged = {**merged, "scenes": dict(merged["scenes"]), "shards": list(shards)}
    for path, shard in rest:
        for key in SHARD_KEYS:
            if shard.get(key) != merged.get(key):
                raise ValueError(f"{path} and {first_path} are not shards of one evaluation: their {key!r} differ "
                                 f"({shard.get(key)!r} vs {merged.get(key)!r})")
        shared = sorted(set(shard["scenes"]) & set(merged["scenes"]))
        if shared:
            raise ValueError(f"{path} repeats scene(s) {shared} of an earlier shard: each scene may come from one "
                             "shard only")
        merged["scenes"].update(shard["scenes"])
    return merged


def load_run(path: str) -> dict:
    """`load_sim_results(path)`, or for PATH1,PATH2,... (one run's shards) `merge_sim_shards` of each."""
    paths = [p for p in path.split(",") if p]
    if len(paths) == 1:
        return load_sim_results(paths[0])
    if len(set(paths)) != len(paths):
        raise ValueError(f"{path!r}: a shard is named twice")
    return merge_sim_shards({p: load_sim_results(p) for p in paths})


def mcnemar_exact_p_value(only_reference: int, only_model: int) -> float:
    """Two-sided exact McNemar p-value: the binomial(n, 1/2) probability of a split of the n = a + b
    discordant pairs at least as uneven as (a, b); 1.0 when no pair is discordant."""
    discordant = only_reference + only_model
    if discordant == 0:
        return 1.0
    tail = sum(math.comb(discordant, k) for k in range(min(only_reference, only_model) + 1))
    return min(1.0, 2.0 * tail / 2.0 ** discordant)


def paired_row(reference_scene: dict, scene: dict) -> dict:
    """Episode-by-episode outcome counts of a model against the reference on one scene, and the
    McNemar p-value of their difference."""
    reference_episodes, episodes = reference_scene["episodes"], scene["episodes"]
    reference_seeds = [e.get("seed") for e in reference_episodes]
    if len(episodes) != len(reference_episodes) or [e.get("seed") for e in episodes] != reference_seeds:
        raise ValueError("paired comparison: the two runs' episodes are not the same seeds in the same order")
    pairs = [(bool(r["success"]), bool(m["success"])) for r, m in zip(reference_episodes, episodes)]
    only_reference = sum(r and not m for r, m in pairs)
    only_model = sum(m and not r for r, m in pairs)
    return {"both": sum(r and m for r, m in pairs), "only_reference": only_reference, "only_model": only_model,
            "neither": sum(not r and not m for r, m in pairs),
            "p_value": mcnemar_exact_p_value(only_reference, only_model)}


def scene_row(scene: dict) -> dict:
    """The compared numbers of one scene of one model."""
    episodes = scene["episodes"]
    successes = sum(bool(e["success"]) for e in episodes)
    low, high = wilson_interval(successes, len(episodes))
    row = {"successes": successes, "num_episodes": len(episodes), "success_rate": successes / max(1, len(episodes)),
           "success_interval": [low, high], "average_stages_completed": scene["average_stages_completed"],
           "average_length": scene["average_length"]}
    if "photo" in scene:
        row["average_reaches"] = scene["photo"]["average_reaches"]
        row["average_grasp_attempts"] = scene["photo"]["average_grasp_attempts"]
    return row


def compare(results: dict[str, dict]) -> dict:
    """{"models", "seeds", "scenes": {scene: {model: scene_row}}, "paired": {scene: {model: paired_row}}}
    over the scenes all models share; "paired" compares each model after the first with the first."""
    if not results:
        raise ValueError("nothing to compare: give at least one NAME=PATH")
    names = list(results)
    seeds = {name: result["seeds"] for name, result in results.items()}
    if len({tuple(s) for s in seeds.values()}) > 1:
        raise ValueError(f"the models were evaluated on different seeds: {seeds}")
    shared = [scene for scene in results[names[0]]["scenes"] if all(scene in r["scenes"] for r in results.values())]
    if not shared:
        raise ValueError("the models share no scene: " + "; ".join(
            f"{name}: {sorted(r['scenes'])}" for name, r in results.items()))
    return {"models": names, "seeds": seeds[names[0]],
            "uses_point_cloud": {name: r["uses_point_cloud"] for name, r in results.items()},
            "scenes": {scene: {name: scene_row(results[name]["scenes"][scene]) for name in names}
                       for scene in shared},
            "reference": names[0],
            "paired": {scene: {name: paired_row(results[names[0]]["scenes"][scene], results[name]["scenes"][scene])
                               for name in names[1:]} for scene in shared}}


def markdown_table(comparison: dict) -> str:
    """One row per scene and model: success (count, rate, 95% interval), stages, length, photo counts."""
    lines = ["| scene | model | success | 95% interval | stages (0-4) | length | reaches | grasp attempts |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for scene, rows in comparison["scenes"].items():
        for name, row in rows.items():
            low, high = row["success_interval"]
            photo = (f"{row['average_reaches']:.2f} | {row['average_grasp_attempts']:.2f}"
                     if "average_reaches" in row else "– | –")
            lines.append(f"| {scene} | {name} | {row['successes']}/{row['num_episodes']} ({row['success_rate']:.0%})"
                         f" | {low:.2f}-{high:.2f} | {row['average_stages_completed']:.2f} | "
                         f"{row['average_length']:.0f} | {photo} |")
    if len(comparison["models"]) > 1:
        reference = comparison["reference"]
        lines += ["", f"Paired by seed against {reference}:", "",
                  f"| scene | model | both | only {reference} | only the model | neither | McNemar p |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for scene, rows in comparison["paired"].items():
            for name, row in rows.items():
                p_value = f"{row['p_value']:.3f}" if row["p_value"] >= 0.001 else "< 0.001"
                lines.append(f"| {scene} | {name} | {row['both']} | {row['only_reference']} | {row['only_model']} | "
                             f"{row['neither']} | {p_value} |")
    return "\n".join(lines) + "\n"


def plot_comparison(comparison: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    scenes, names = list(comparison["scenes"]), comparison["models"]
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(scenes)), 4.0))
    for i, name in enumerate(names):
        rows = [comparison["scenes"][scene][name] for scene in scenes]
        rates = np.array([row["success_rate"] for row in rows])
        low = rates - np.array([row["success_interval"][0] for row in rows])
        high = np.array([row["success_interval"][1] for row in rows]) - rates
        ax.bar(np.arange(len(scenes)) + (i - (len(names) - 1) / 2) * width, rates, width, yerr=[low, high],
               capsize=3, label=name)
    ax.set_xticks(np.arange(len(scenes)), [scene.replace("/", "\n") for scene in scenes], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.set_title(f"closed loop, {len(comparison['seeds'])} episodes per scene (photo: criterion met)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_json_table_and_plot(report: dict, output_dir: str, file_names: Sequence[str], table, plot) -> dict[str, str]:
    """Writes `report` as JSON, `table(report)` as markdown and `plot(report, path)` as PNG under `output_dir`,
    named by `file_names` (json, md, png); returns their paths by kind."""
    os.makedirs(output_dir, exist_ok=True)
    paths = dict(zip(("json", "md", "png"), (os.path.join(output_dir, f) for f in file_names)))
    with open(paths["json"], "w") as handle:
        json.dump(report, handle, indent=1)
    with open(paths["md"], "w") as handle:
        handle.write(table(report))
    plot(report, paths["png"])
    return paths


def write_comparison(comparison: dict, output_dir: str) -> dict[str, str]:
    """Writes compare.json, compare.md and compare.png; returns their paths."""
    return write_json_table_and_plot(comparison, output_dir, COMPARE_FILES, markdown_table, plot_comparison)


def parse_named_paths(arguments: Sequence[str]) -> dict[str, str]:
    named = {}
    for argument in arguments:
        name, sep, path = argument.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"{argument!r}: expected NAME=PATH (e.g. 2D=/tmp/sim_eval_2d)")
        if name in named:
            raise ValueError(f"model name {name!r} given twice")
        named[name] = path
    return named


def report_main(parser: argparse.ArgumentParser, argv, work) -> None:
    """Parses `argv` with `parser` and runs `work(args)`; a bad input (a missing, unfinished or malformed sim
    result, an unwritable output directory, a bad NAME=PATH) exits with one line `PROG: ...` (status 1)."""
    args = parser.parse_args(argv)
    try:
        work(args)
    except (ValueError, OSError) as error:  # json.JSONDecodeError is a ValueError
        parser.exit(1, f"{parser.prog}: {error}\n")
    except (KeyError, TypeError) as error:
        parser.exit(1, f"{parser.prog}: a run is not an eval.py sim output ({type(error).__name__}: {error})\n")


def named_runs_main(prog: str, doc: str, files: Sequence[str], argv, report) -> None:
    """The main of a report over NAME=PATH sim results (`doc`: its module docstring, whose first two paragraphs are
    the description and the example): loads every run, writes `report(results)`'s (report, table, plot) as
    `files` (json, md, png) under --output_dir and prints the table; bad input as `report_main`."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="example:\n  " + doc.split("\n\n")[1].strip())
    parser.add_argument("runs", nargs="+", help="NAME=PATH, PATH an eval.py sim output directory or its sim.json, "
                                                "or PATH1,PATH2,... the shards of one run (split by task list)")
    parser.add_argument("--output_dir", required=True, help=f"where {', '.join(files)} go")

    def work(args):
        results = {name: load_run(path) for name, path in parse_named_paths(args.runs).items()}
        result, table, plot = report(results)
        paths = write_json_table_and_plot(result, args.output_dir, files, table, plot)
        print(table(result), end="")
        print("wrote " + ", ".join(paths.values()))

    report_main(parser, argv, work)


def main(argv=None) -> None:
    named_runs_main("python -m pointvla_jax.eval.compare", __doc__, COMPARE_FILES, argv,
                    lambda results: (compare(results), markdown_table, plot_comparison))


if __name__ == "__main__":
    main()
