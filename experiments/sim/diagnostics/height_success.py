"""Success against platform height, in one table and one figure: the scripted policies of height_scripted.py and
any closed-loop evaluations of eval.py (sim.json), each rate with its Wilson 95% interval.

    python experiments/sim/diagnostics/height_success.py OUTPUT_DIR --scripted DIR/height_scripted.json \
        ["2D export=/tmp/e_2d_height" ...]

An eval.py run enters with its scenes "transfer_cube/standard" (0 mm) and "transfer_cube/height_Hmm"; other
scenes are left out. Writes OUTPUT_DIR/height_success.json ({policy: {"H mm": {successes, trials, rate,
wilson95, average_stages_completed (eval runs only)}}}) and OUTPUT_DIR/height_success.png. Reads files only.
"""

from __future__ import annotations

import argparse
import json
import os
import re

from pointvla_jax.eval.compare import load_sim_results, parse_named_paths, wilson_interval

SCENE = re.compile(r"^transfer_cube/(standard|height_(\d+(?:\.\d+)?)mm)$")


def eval_rows(result: dict) -> dict:
    """{"H mm": row} of an eval.py sim.json's TransferCube standard (0 mm) and fixed-height scenes."""
    rows = {}
    for scene, data in result["scenes"].items():
        match = SCENE.match(scene)
        if not match:
            continue
        height = 0.0 if match.group(1) == "standard" else float(match.group(2))
        episodes = data["episodes"]
        successes = sum(bool(e["success"]) for e in episodes)
        low, high = wilson_interval(successes, len(episodes))
        rows[f"{height:g}mm"] = {"successes": successes, "trials": len(episodes),
                                 "rate": successes / max(1, len(episodes)), "wilson95": [round(low, 3), round(high, 3)],
                                 "average_stages_completed": data["average_stages_completed"],
                                 "seeds": [episodes[0]["seed"], episodes[-1]["seed"]] if episodes else []}
    if not rows:
        raise ValueError(f"{result.get('checkpoint')}: no transfer_cube standard or height scene in this sim.json")
    return rows


def plot(table: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(8, 4.8))
    for index, (name, rows) in enumerate(table.items()):
        heights = sorted(rows, key=lambda h: float(h[:-2]))
        x = [float(h[:-2]) + (index - len(table) / 2) * 0.8 for h in heights]  # a small offset per policy
        rates = [rows[h]["rate"] for h in heights]
        errors = [[r - rows[h]["wilson95"][0] for h, r in zip(heights, rates)],
                  [rows[h]["wilson95"][1] - r for h, r in zip(heights, rates)]]
        trials = sorted({rows[h]["trials"] for h in heights})
        axis.errorbar(x, rates, yerr=errors, marker="o", capsize=3, label=f"{name} (n={'/'.join(map(str, trials))})")
    axis.set_xlabel("platform height (mm; 0: the table)")
    axis.set_ylabel("TransferCube success (Wilson 95%)")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    axis.set_title("does the platform height decide success?")
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("output_dir")
    parser.add_argument("--scripted", default="", help="a height_scripted.json")
    parser.add_argument("runs", nargs="*", help="NAME=PATH of eval.py outputs (a sim.json or its directory)")
    args = parser.parse_intermixed_args(argv)  # the runs may come after --scripted
    table = {}
    if args.scripted:
        with open(args.scripted) as f:
            scripted = json.load(f)
        for name, rows in scripted["policies"].items():
            table[f"scripted {name}"] = {h: {k: v for k, v in row.items() if k != "outcomes"}
                                         for h, row in rows.items()}
    for name, path in parse_named_paths(args.runs).items():
        table[name] = eval_rows(load_sim_results(path))
    if not table:
        raise SystemExit("nothing to plot: give --scripted and/or NAME=PATH eval runs")
    os.makedirs(args.output_dir, exist_ok=True)
    with open(os.path.join(args.output_dir, "height_success.json"), "w") as f:
        json.dump(table, f, indent=1)
    plot(table, os.path.join(args.output_dir, "height_success.png"))
    for name, rows in table.items():
        cells = [f"{h} {r['successes']}/{r['trials']} [{r['wilson95'][0]:.2f}, {r['wilson95'][1]:.2f}]"
                 for h, r in sorted(rows.items(), key=lambda item: float(item[0][:-2]))]
        print(f"{name}: " + "; ".join(cells))


if __name__ == "__main__":
    main()
