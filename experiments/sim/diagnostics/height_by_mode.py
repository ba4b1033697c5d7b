"""Closed-loop success by height mode: eval.py's sim.json of several models on the multimodal post scene.

    python experiments/sim/diagnostics/height_by_mode.py control=EVAL_DIR PointVLA=EVAL_DIR \
        --output experiments/sim/results/height/range

The first run is the reference. Each episode's mode is its platform height rounded to the scene's nearest
mode (0, 100 or 200 mm). Per mode and model: successes / episodes with the 95% Wilson interval; per mode and
model against the reference, paired by seed (`eval.compare.paired_row`): both, only the reference, only the
model, neither, and the exact two-sided McNemar p-value. Writes OUTPUT/by_mode.json and OUTPUT/by_mode.png.
"""

import argparse
import json
import os
import sys

import numpy as np

from pointvla_jax.eval.compare import paired_row, wilson_interval

MODES_MM = (0, 100, 200)


def episodes_of(path: str) -> dict[int, dict]:
    """{seed: episode summary} of the one scene in an eval.py sim output (directory or sim.json)."""
    path = os.path.join(path, "sim.json") if os.path.isdir(path) else path
    with open(path) as f:
        scenes = json.load(f)["scenes"]
    if len(scenes) != 1:
        raise SystemExit(f"{path}: expected one scene (the height_range family), got {sorted(scenes)}")
    return {e["seed"]: e for e in next(iter(scenes.values()))["episodes"]}


def mode_of(height: float) -> int:
    return min(MODES_MM, key=lambda mode: abs(height * 1000 - mode))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="NAME=PATH; the first is the reference")
    parser.add_argument("--output", required=True)
    args = parser.parse_args(argv)
    runs = dict(run.split("=", 1) for run in args.runs)
    episodes = {name: episodes_of(path) for name, path in runs.items()}
    reference = next(iter(runs))
    seeds = sorted(set.intersection(*(set(e) for e in episodes.values())))
    if not seeds:
        raise SystemExit("the runs share no seed")
    result = {"runs": runs, "seeds": [seeds[0], seeds[-1]], "num_seeds": len(seeds), "modes": {}}
    for mode in (*MODES_MM, "all"):
        picked = [s for s in seeds if mode == "all" or mode_of(episodes[reference][s]["platform_height"]) == mode]
        row = {"episodes": len(picked), "models": {}}
        for name in runs:
            successes = sum(bool(episodes[name][s]["success"]) for s in picked)
            row["models"][name] = {"successes": successes, "interval": list(wilson_interval(successes, len(picked)))}
            if name != reference:
                row["models"][name]["paired"] = paired_row({"episodes": [episodes[reference][s] for s in picked]},
                                                           {"episodes": [episodes[name][s] for s in picked]})
        result["modes"][str(mode)] = row
        cells = "  ".join(f"{name} {m['successes']}/{len(picked)} ({m['interval'][0]:.2f}-{m['interval'][1]:.2f})"
                          + (f" p={m['paired']['p_value']:.2g}" if "paired" in m else "")
                          for name, m in row["models"].items())
        print(f"{mode if mode == 'all' else f'{mode} mm'}: {cells}")
    os.makedirs(args.output, exist_ok=True)
    with open(os.path.join(args.output, "by_mode.json"), "w") as f:
        json.dump(result, f, indent=2)
    plot(result, os.path.join(args.output, "by_mode.png"))
    print(f"wrote {args.output}/by_mode.json and by_mode.png")
    return 0


def plot(result: dict, path: str) -> None:
    """Success rate per mode, one bar per model, with the Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(result["modes"])
    names = list(result["runs"])
    width = 0.8 / len(names)
    figure, axes = plt.subplots(figsize=(6.5, 3.5))
    for index, name in enumerate(names):
        rates, errors = [], [[], []]
        for mode in modes:
            row = result["modes"][mode]
            cell = row["models"][name]
            rate = cell["successes"] / max(row["episodes"], 1)
            rates.append(rate)
            errors[0].append(rate - cell["interval"][0])
            errors[1].append(cell["interval"][1] - rate)
        x = np.arange(len(modes)) + (index - (len(names) - 1) / 2) * width
        axes.bar(x, rates, width, yerr=errors, capsize=3, label=name)
    axes.set_xticks(np.arange(len(modes)), [f"{m} mm" if m != "all" else "all" for m in modes])
    axes.set_ylim(0, 1)
    axes.set_ylabel("success rate (95% Wilson)")
    axes.set_title(f"TransferCube on the post, seeds {result['seeds'][0]}-{result['seeds'][1]}", fontsize=9)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    sys.exit(main())
