"""Skip-block analysis (paper §3.3): which blocks of the trained 2D expert can be left out, so that
PointVLA injects point features there.

    python -m pointvla_jax.cli.skip_blocks --config configs/sim_2d.py --checkpoint EXPORT_DIR \
        --output_dir DIR [--metric offline|sim] [--max_consecutive 5] [--tolerance T] [--slack S] \
        [--start_block B] [--config.KEY=VALUE ...]

`--config` is the training config of the checkpoint (its `data` section finds the held-out
episodes, its `processor` and `eval.sim` sections build observations). Every variant uses the
same parameters with `ScaleDPConfig.skip_blocks` set: first each block alone, then k consecutive
blocks from a start block (k = 1..K). A checkpoint that already injects points is analysed
without its injector (the vanilla expert's blocks are what the analysis is about).

Scores (lower is better): `offline` (default, cheap) is the normalised action MSE on the
held-out episodes (`offline.score_expert`, the same condition, frames and noise for every
variant); `sim` is the closed-loop failure rate (1 - success rate over the config's scenes); it
needs a model that succeeds somewhere (an unskipped model that never succeeds is an error, since
every variant would then look skippable).

The rule. With e0 the unskipped model's error, a variant is *skippable* when its error is at
most tolerance * e0 + slack (defaults: offline 1.25 and 0; sim 1 and 0.1). The *critical
prefix* is blocks 0 .. s-1, s being the first block that is skippable alone (`--start_block`
overrides s). The recommended `inject_blocks` are s .. s+k-1 for the largest k <= K such that
skipping s .. s+j-1 together is skippable for every j <= k: the longest run of consecutive,
jointly skippable blocks right after the critical prefix. When no block is skippable the tool
recommends the single least harmful block and says so.

Writes DIR/skip_blocks.json (every variant's error, the threshold, the recommendation) and
DIR/skip_blocks.png (both curves), and prints `--config.model.expert.inject_blocks=(...)`.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Sequence

import numpy as np

logger = logging.getLogger(__name__)

SKIP_FILE = "skip_blocks.json"
SKIP_PLOT = "skip_blocks.png"
METRICS = ("offline", "sim")
DEFAULT_TOLERANCE = {"offline": (1.25, 0.0), "sim": (1.0, 0.1)}  # (tolerance factor, slack)


def skippable(error: float, baseline: float, tolerance: float, slack: float) -> bool:
    return error <= tolerance * baseline + slack


def choose_start(baseline: float, singles: Sequence[float], tolerance: float, slack: float) -> tuple[int, bool]:
    """(s, found): the first block skippable alone, or (least harmful block, False) when none is."""
    for block, error in enumerate(singles):
        if skippable(error, baseline, tolerance, slack):
            return block, True
    return int(np.argmin(singles)), False


def recommend(baseline: float, start: int, consecutive: Sequence[float], tolerance: float, slack: float
              ) -> tuple[int, ...]:
    """The blocks start .. start+k-1 for the largest k whose every shorter run is skippable (at least `start`).

    `consecutive[j]` is the error with blocks start .. start+j skipped together.
    """
    length = 0
    for error in consecutive:
        if not skippable(error, baseline, tolerance, slack):
            break
        length += 1
    return tuple(range(start, start + max(length, 1)))


def analyse(score: Callable[[tuple[int, ...]], dict], depth: int, max_consecutive: int, tolerance: float,
            slack: float, start_block: int | None = None, progress: bool = True) -> dict:
    """Scores every variant with `score(skip_blocks) -> {"error": float, ...}` and applies the rule."""
    from tqdm import tqdm

    bar = tqdm(total=1 + depth + max_consecutive, disable=not progress, unit="variant", dynamic_ncols=True)

    def run(blocks):
        bar.set_description(f"skip {list(blocks)}")
        out = score(tuple(blocks))
        bar.update(1)
        return out

    with bar:
        base = run(())
        e0 = base["error"]
        singles = [run((i,)) for i in range(depth)]
        if start_block is None:
            start, found = choose_start(e0, [s["error"] for s in singles], tolerance, slack)
        else:
            if not 0 <= start_block < depth:
                raise ValueError(f"--start_block {start_block} is outside the expert's blocks 0..{depth - 1}")
            start, found = start_block, skippable(singles[start_block]["error"], e0, tolerance, slack)
        runs = [tuple(range(start, start + k)) for k in range(1, min(max_consecutive, depth - start) + 1)]
        bar.total = 1 + depth + len(runs)
        consecutive = [run(blocks) for blocks in runs]
    recommended = recommend(e0, start, [c["error"] for c in consecutive], tolerance, slack)

    def entry(blocks, out):
        return {"skip_blocks": list(blocks), "error": out["error"],
                "skippable": skippable(out["error"], e0, tolerance, slack), "metrics": out}

    return {"depth": depth, "tolerance": tolerance, "slack": slack, "threshold": tolerance * e0 + slack,
            "baseline": entry((), base), "single": [entry((i,), s) for i, s in enumerate(singles)],
            "start_block": start, "start_found": found, "critical_prefix": list(range(start)),
            "consecutive": [dict(entry(blocks, c), k=len(blocks)) for blocks, c in zip(runs, consecutive)],
            "recommended_inject_blocks": list(recommended)}


def plot_curves(result: dict, path: str, label: str = "error") -> str:
    """skip_blocks.png: the error with each block skipped alone, and with k consecutive blocks skipped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (single, runs) = plt.subplots(1, 2, figsize=(10, 3.4))
    for axis in (single, runs):
        axis.axhline(result["baseline"]["error"], color="k", linestyle="--", linewidth=1, label="no block skipped")
        axis.axhline(result["threshold"], color="r", linestyle=":", linewidth=1, label="skippable below")
    single.plot([s["skip_blocks"][0] for s in result["single"]], [s["error"] for s in result["single"]], "o-")
    single.set(xlabel="skipped block", ylabel=label, title="one block skipped",
               xticks=[s["skip_blocks"][0] for s in result["single"]])
    start = result["start_block"]
    runs.plot([c["k"] for c in result["consecutive"]], [c["error"] for c in result["consecutive"]], "o-")
    runs.set(xlabel=f"k consecutive blocks skipped from block {start}", ylabel=label,
             title=f"recommended inject_blocks {tuple(result['recommended_inject_blocks'])}",
             xticks=[c["k"] for c in result["consecutive"]])
    single.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def offline_score(loaded, config) -> Callable[[tuple[int, ...]], dict]:
    """score(skip_blocks) from the held-out episodes: the VLM runs once, each variant only the expert."""
    from pointvla_jax.eval.offline import prepare_offline_data, score_expert

    data = prepare_offline_data(loaded, config)

    def score(blocks):
        variant = loaded.with_expert(skip_blocks=blocks)
        metrics = score_expert(variant.model.config.expert, variant.params["expert"], data, loaded.statistics,
                               config.eval.seed)
        return {"error": metrics["mse_normalized"], "mse": metrics["mse"], "num_samples": metrics["num_samples"]}

    return score


def sim_score(loaded, config) -> Callable[[tuple[int, ...]], dict]:
    """score(skip_blocks) = closed-loop failure rate over the config's scenes and episodes."""
    from pointvla_jax.eval.closed_loop import run_scenes
    from pointvla_jax.eval.config import camera_map, sim_scenes
    from pointvla_jax.eval.policy import VLAPolicy

    scenes = sim_scenes(config, loaded.use_points, loaded.metadata["state_dim"])
    ev = config.eval

    def score(blocks):
        policy = VLAPolicy(loaded.with_expert(skip_blocks=blocks), camera_map(config))
        results = run_scenes(policy, scenes, config.num_episodes, ev.sim, progress=False)
        success = float(np.mean([r["success_rate"] for r in results.values()]))
        if not blocks and success == 0.0:
            # Checked on the unskipped model, which is scored first: stop before the variants' episodes.
            raise ValueError(
                f"the unskipped model succeeds in none of the {config.num_episodes} episode(s) of each of "
                f"{sorted(results)}: a failure rate of 1 cannot get worse, so every block would look skippable. "
                f"Use --metric offline, or scenes where the model succeeds")
        return {"error": 1.0 - success, "success_rate": success,
                "average_stages_completed": float(np.mean([r["average_stages_completed"] for r in results.values()]))}

    return score


def run_analysis(config, metric: str = "offline", max_consecutive: int = 5, tolerance: float | None = None,
                 slack: float | None = None, start_block: int | None = None) -> dict:
    """The whole analysis of `config.checkpoint`; writes `config.output_dir`/skip_blocks.{json,png}."""
    from pointvla_jax.eval.config import validate_eval_config
    from pointvla_jax.eval.policy import load_for_eval

    if metric not in METRICS:
        raise ValueError(f"--metric: expected one of {METRICS}, got {metric!r}")
    if max_consecutive < 1:
        raise ValueError(f"--max_consecutive must be positive, got {max_consecutive}")
    validate_eval_config(config)
    default_tolerance, default_slack = DEFAULT_TOLERANCE[metric]
    tolerance = default_tolerance if tolerance is None else tolerance
    slack = default_slack if slack is None else slack
    loaded = load_for_eval(config)
    injected = loaded.model.config.expert.inject_blocks
    if injected:
        logger.warning("the checkpoint injects points into blocks %s: analysing its expert without the injector",
                       injected)
        loaded = loaded.with_expert(inject_blocks=())
    score = offline_score(loaded, config) if metric == "offline" else sim_score(loaded, config)
    result = analyse(score, loaded.model.config.expert.depth, max_consecutive, tolerance, slack, start_block)
    result.update(checkpoint=os.path.abspath(config.checkpoint), metric=metric, dropped_injector=list(injected),
                  score="mse_normalized" if metric == "offline" else "failure_rate")
    os.makedirs(config.output_dir, exist_ok=True)
    path = os.path.join(config.output_dir, SKIP_FILE)
    with open(path, "w") as handle:
        json.dump(result, handle, indent=1)
    plot_curves(result, os.path.join(config.output_dir, SKIP_PLOT),
                "normalised action MSE" if metric == "offline" else "failure rate")
    return result


if __name__ == "__main__":  # the library never imports the command layer: the command is pointvla_jax.cli's
    raise SystemExit("the skip-block analysis's command is `pointvla-skip-blocks` or "
                     "`python -m pointvla_jax.cli.skip_blocks` (same flags)")
