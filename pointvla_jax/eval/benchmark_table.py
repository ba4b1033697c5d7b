"""Meta-World results as the paper's kind of benchmark table: per task and per DP3 difficulty group, our runs
beside DP3's and Diffusion Policy's published group means.

    python -m pointvla_jax.eval.benchmark_table control=/tmp/mw_eval_2d PointVLA=/tmp/mw_eval \
        --output_dir /tmp/mw_table

Each argument is NAME=PATH, an `eval.py` Meta-World output directory (or its sim.json), the reference (e.g. the
equal-budget control) first; the runs must share their seeds (`pointvla_jax.eval.compare`). Writes
DIR/benchmark.json, DIR/benchmark.md and DIR/benchmark.png: every task's success per run (with its 95% Wilson
interval), each group's mean over its tasks (as DP3 reports groups), the published means
(`sim.metaworld_tasks.PUBLISHED_GROUP_SUCCESS`: v2 scenes, one policy per task, the best 5 of many evaluations,
which is not our protocol: v3 scenes, one multi-task policy, its last checkpoint, fixed configurations), and for
each run after the first the paired comparison with the first over all the tasks' episodes (exact McNemar:
episodes paired by task and seed) and per group.
"""

from __future__ import annotations

import numpy as np

from pointvla_jax.eval.compare import compare, mcnemar_exact_p_value, named_runs_main
from pointvla_jax.sim import metaworld_tasks

TABLE_FILES = ("benchmark.json", "benchmark.md", "benchmark.png")
GROUPS = ("easy", "medium", "hard", "very_hard")


def benchmark_table(results: dict[str, dict]) -> dict:
    """{"models", "reference", "seeds", "tasks": {task: {"group", model: scene_row}}, "groups": {group: {model:
    mean %, "tasks": [...]}}, "published", "paired": {model: {"all" | group: paired counts and p}}}."""
    comparison = compare(results)
    names = comparison["models"]
    tasks = {}
    for scene, rows in comparison["scenes"].items():
        task = scene.split("/")[0]
        tasks[task] = {"group": metaworld_tasks.difficulty(task), **rows}
    groups = {}
    for group in GROUPS:
        members = [t for t in tasks if tasks[t]["group"] == group]
        if members:
            groups[group] = {"tasks": members, **{name: 100 * float(np.mean([tasks[t][name]["success_rate"]
                                                                              for t in members])) for name in names}}
    every = [t for t in tasks]
    groups["all"] = {"tasks": every, **{name: 100 * float(np.mean([tasks[t][name]["success_rate"] for t in every]))
                                        for name in names}}
    paired = {}
    for name in names[1:]:
        paired[name] = {}
        for group, row in groups.items():
            counts = [comparison["paired"][f"{t}/standard"][name] for t in row["tasks"]]
            totals = {key: sum(c[key] for c in counts) for key in ("both", "only_reference", "only_model", "neither")}
            paired[name][group] = {**totals, "p_value": mcnemar_exact_p_value(totals["only_reference"],
                                                                              totals["only_model"])}
    return {"models": names, "reference": names[0], "seeds": comparison["seeds"],
            "uses_point_cloud": comparison["uses_point_cloud"], "tasks": tasks, "groups": groups,
            "published": metaworld_tasks.PUBLISHED_GROUP_SUCCESS, "paired": paired}


def _p(value: float) -> str:
    return f"{value:.3f}" if value >= 0.001 else f"{value:.1e}"


def markdown(table: dict) -> str:
    names, published = table["models"], table["published"]
    lines = [f"| task | group | {' | '.join(names)} |", "| --- | --- |" + " --- |" * len(names)]
    for task, row in table["tasks"].items():
        cells = [f"{row[n]['successes']}/{row[n]['num_episodes']} ({row[n]['success_rate']:.0%})" for n in names]
        lines.append(f"| {task} | {row['group']} | {' | '.join(cells)} |")
    lines += ["", "Group means (% success, the mean over the group's tasks); published: their protocol, not ours:", "",
              f"| group | tasks | {' | '.join(names)} | {' | '.join(f'{m} (published)' for m in published)} |",
              "| --- | --- |" + " --- |" * (len(names) + len(published))]
    for group, row in table["groups"].items():
        ours = [f"{row[n]:.1f}" for n in names]
        theirs = [f"{published[m][group]:.1f}" if group in published[m] else "–" for m in published]
        lines.append(f"| {group} | {len(row['tasks'])} | {' | '.join(ours)} | {' | '.join(theirs)} |")
    for name, groups in table["paired"].items():
        reference = table["reference"]
        lines += ["", f"{name} against {reference}, episodes paired by task and seed:", "",
                  f"| group | both | only {reference} | only {name} | neither | McNemar p |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for group, row in groups.items():
            lines.append(f"| {group} | {row['both']} | {row['only_reference']} | {row['only_model']} | "
                         f"{row['neither']} | {_p(row['p_value'])} |")
    return "\n".join(lines) + "\n"


def plot(table: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, published = table["models"], table["published"]
    tasks = list(table["tasks"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(max(10.0, 0.5 * len(tasks) + 6), 4.2),
                                      gridspec_kw={"width_ratios": [max(3, len(tasks)), 6]})
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        rates = np.array([table["tasks"][t][name]["success_rate"] for t in tasks])
        left.bar(np.arange(len(tasks)) + (i - (len(names) - 1) / 2) * width, 100 * rates, width, label=name)
    left.set_xticks(np.arange(len(tasks)), tasks, rotation=70, fontsize=7)
    left.set_ylabel("success (%)")
    left.set_ylim(0, 105)
    left.set_title(f"per task, {len(table['seeds'])} fixed configurations each")
    left.legend(fontsize=8)
    groups = [g for g in table["groups"] if g != "all"]
    columns = [(n, False) for n in names] + [(m, True) for m in published]
    width = 0.8 / len(columns)
    for i, (name, is_published) in enumerate(columns):
        values = [published[name].get(g, np.nan) if is_published else table["groups"][g][name] for g in groups]
        right.bar(np.arange(len(groups)) + (i - (len(columns) - 1) / 2) * width, values, width,
                  label=f"{name} (published, v2, best 5)" if is_published else name,
                  hatch="//" if is_published else None, alpha=0.6 if is_published else 1.0)
    right.set_xticks(np.arange(len(groups)), [f"{g}\n({len(table['groups'][g]['tasks'])})" for g in groups])
    right.set_ylim(0, 105)
    right.set_title("group means")
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _report(results: dict[str, dict]):
    for name, result in results.items():
        unknown = [s for s in result["scenes"] if s.split("/")[0] not in metaworld_tasks.INSTRUCTIONS]
        if unknown:
            raise ValueError(f"{name}: scenes {unknown} are not Meta-World tasks (this table is Meta-World's; "
                             f"python -m pointvla_jax.eval.compare compares any runs)")
    return benchmark_table(results), markdown, plot


def main(argv=None) -> None:
    named_runs_main("python -m pointvla_jax.eval.benchmark_table", __doc__, TABLE_FILES, argv, _report)


if __name__ == "__main__":
    main()
