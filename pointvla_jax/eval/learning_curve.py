"""Closed-loop success against training steps: every export of a run (`--config.export.every=N`) in the simulator.

    python -m pointvla_jax.cli.learning_curve --config configs/sim_2d.py:top \
        --exports /tmp/pointvla_sim_2d/exports --output_dir /tmp/sim_curve [--config.num_episodes=50 ...]

`--exports` holds `step_N` export directories (train.py writes them to WORKDIR/exports with
`--config.export.every=N`). Each is evaluated with `eval.py`'s closed loop (the config's scenes and
`num_episodes`, the same seeds at every step) into OUTPUT_DIR/step_N/sim.json; a step whose sim.json is
complete is not run again (unless --config.overwrite=true), so the command can be rerun while training is
still writing exports, and an interrupted curve resumes. Writes OUTPUT_DIR/learning_curve.json (per step
and scene: successes, rate, 95% Wilson interval, average stages completed) and learning_curve.png (success
rate with its interval and stages completed against steps, beside the run's training and validation losses
when WORKDIR/metrics.jsonl is next to the exports).

This process renders with MuJoCo's EGL: like `closed_loop` it must not import TensorFlow.
"""

from __future__ import annotations

import json
import logging
import os
import re

from pointvla_jax.eval.closed_loop import SIM_FILE
from pointvla_jax.eval.compare import load_sim_results, scene_row

CURVE_FILE, CURVE_PLOT = "learning_curve.json", "learning_curve.png"
_STEP_DIR = re.compile(r"^step_(\d+)$")

logger = logging.getLogger(__name__)


def step_exports(exports_dir: str) -> dict[int, str]:
    """{step: export directory} of the `step_N` folders of `exports_dir`, by step."""
    if not os.path.isdir(exports_dir):
        raise FileNotFoundError(f"--exports {exports_dir}: no such directory (train.py writes WORKDIR/exports "
                                "with --config.export.every=N)")
    found = {int(m.group(1)): os.path.join(exports_dir, name) for name in os.listdir(exports_dir)
             if (m := _STEP_DIR.match(name)) and os.path.isdir(os.path.join(exports_dir, name))}
    if not found:
        raise FileNotFoundError(f"--exports {exports_dir}: no step_N export in it (train with "
                                "--config.export.every=N, a multiple of checkpoint_every)")
    return dict(sorted(found.items()))


def _finished(output_dir: str) -> bool:
    try:
        load_sim_results(output_dir)
    except (FileNotFoundError, ValueError, json.JSONDecodeError):
        return False
    return True


def evaluate_steps(config, exports: dict[int, str], output_dir: str, overwrite: bool = False) -> dict[int, str]:
    """Runs the closed loop of `config` on every export not yet evaluated (every one with `overwrite`);
    {step: its sim.json}."""
    from pointvla_jax.eval.closed_loop import evaluate_sim

    results = {}
    for step, export in exports.items():
        step_dir = os.path.join(output_dir, f"step_{step}")
        if not overwrite and _finished(step_dir):
            logger.info("step %d: %s already complete", step, os.path.join(step_dir, SIM_FILE))
        else:
            logger.info("step %d: evaluating %s", step, export)
            step_config = config.copy_and_resolve_references()
            with step_config.unlocked():
                step_config.checkpoint, step_config.output_dir = export, step_dir
            evaluate_sim(step_config)
        results[step] = os.path.join(step_dir, SIM_FILE)
    return results


def curve(sim_files: dict[int, str]) -> dict:
    """{"steps": [...], "scenes": {scene: [scene_row of each step]}, "seeds": [...]} over the given sim.json files.

    Raises:
      ValueError: the steps were evaluated on different seeds or scenes (their points would not be comparable).
    """
    results = {step: load_sim_results(path) for step, path in sim_files.items()}
    first_step, first = next(iter(results.items()))
    for step, result in results.items():
        if result["seeds"] != first["seeds"] or sorted(result["scenes"]) != sorted(first["scenes"]):
            raise ValueError(f"step {step} was evaluated on other seeds or scenes than step {first_step}; "
                             "rerun it with the same config (remove its step_N folder)")
    scenes = {name: [scene_row(results[step]["scenes"][name]) for step in results] for name in first["scenes"]}
    return {"steps": list(results), "scenes": scenes, "seeds": first["seeds"],
            "execution": first.get("execution"), "checkpoints": [results[s]["checkpoint"] for s in results]}


def _losses(metrics_file: str) -> dict[str, tuple[list, list]]:
    series: dict[str, tuple[list, list]] = {}
    with open(metrics_file) as handle:
        for line in handle:
            record = json.loads(line)
            if "action_loss" in record:
                steps, values = series.setdefault(f"{record['split']} action loss", ([], []))
                steps.append(record["step"])
                values.append(record["action_loss"])
    return series


def plot_curve(result: dict, path: str, metrics_file: str | None = None) -> str:
    """Success rate (95% Wilson interval) and stages completed against steps; the losses in a third panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    losses = _losses(metrics_file) if metrics_file and os.path.exists(metrics_file) else {}
    panels = 3 if losses else 2
    fig, axes = plt.subplots(1, panels, figsize=(4.6 * panels, 3.4))
    steps = np.array(result["steps"])
    for scene, rows in result["scenes"].items():
        rates = np.array([row["success_rate"] for row in rows])
        low = rates - np.array([row["success_interval"][0] for row in rows])
        high = np.array([row["success_interval"][1] for row in rows]) - rates
        axes[0].errorbar(steps, rates, yerr=[low, high], marker="o", capsize=3, label=scene)
        axes[1].plot(steps, [row["average_stages_completed"] for row in rows], marker="o", label=scene)
    axes[0].set(ylim=(-0.02, 1.02), xlabel="training step",
                ylabel=f"success rate ({len(result['seeds'])} episodes, 95% CI)")
    axes[1].set(ylim=(0, 4.1), xlabel="training step", ylabel="stages completed (0-4)")
    axes[0].legend(fontsize=7)
    if losses:
        for name, (loss_steps, values) in losses.items():
            axes[2].plot(loss_steps, values, marker="." if name.startswith("val") else None, label=name)
        axes[2].set(yscale="log", xlabel="training step", ylabel="action loss (the expert's prediction_type)")
        axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_learning_curve(config, exports_dir: str, output_dir: str, overwrite: bool = False) -> dict:
    """Evaluates every `step_N` export of `exports_dir` not yet evaluated in output_dir (all with `overwrite`) and
    writes learning_curve.json / .png into output_dir."""
    exports = step_exports(exports_dir)
    os.makedirs(output_dir, exist_ok=True)
    result = curve(evaluate_steps(config, exports, output_dir, overwrite))
    with open(os.path.join(output_dir, CURVE_FILE), "w") as handle:
        json.dump(result, handle, indent=1)
    metrics_file = os.path.join(os.path.dirname(os.path.abspath(exports_dir)), "metrics.jsonl")
    plot_curve(result, os.path.join(output_dir, CURVE_PLOT), metrics_file)
    return result


if __name__ == "__main__":  # the library never imports the command layer: the command is pointvla_jax.cli's
    raise SystemExit("the learning curve's command is `pointvla-learning-curve` or "
                     "`python -m pointvla_jax.cli.learning_curve` (same flags)")
