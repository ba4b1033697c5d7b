"""An export like another but with a larger expert of random weights, for start-up and serving benchmarks.

    python bench/resized_export.py --like experiments/sim/export_2d --expert ScaleDP_L \
        --output /tmp/export_scaledp_l

Keeps the export's VLM, fusion, tokenizer, statistics and preprocessing; replaces its expert by a
fresh one of the named size (`models.scaledp.SCALEDP_SIZES`, same action and condition widths,
same injection blocks where they exist in the new depth). The actions it samples mean nothing:
it is for timing what a policy of that size costs to start and to serve, with nothing trained or
downloaded. Prints the expert's parameter count and the export's size.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def directory_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(root, name)) for root, _, names in os.walk(path) for name in names)


def main(argv=None) -> None:
    from pointvla_jax.models.scaledp import SCALEDP_SIZES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--like", required=True, help="the export whose VLM, processor and statistics are kept")
    parser.add_argument("--expert", required=True, choices=sorted(SCALEDP_SIZES))
    parser.add_argument("--output", required=True, help="the new export's directory (must not exist)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import jax

    from pointvla_jax.models.pointvla import PointVLA
    from pointvla_jax.models.scaledp import init_scaledp
    from pointvla_jax.policy import Policy

    source = Policy.load(args.like)
    old = source.model.config.expert
    size = SCALEDP_SIZES[args.expert]
    expert = dataclasses.replace(old, **size, inject_blocks=tuple(b for b in old.inject_blocks if b < size["depth"]),
                                 skip_blocks=())
    if bool(expert.inject_blocks) != bool(old.inject_blocks):
        raise SystemExit(f"{args.like} injects points into blocks {old.inject_blocks}, none of which exists in "
                         f"{args.expert}'s {size['depth']} blocks")
    params = dict(source.params, expert=init_scaledp(expert, jax.random.PRNGKey(args.seed)))
    model = PointVLA(dataclasses.replace(source.model.config, expert=expert))
    resized = Policy(model, params, source.statistics, source.processor_dir, source.spec, processor=source.processor)
    resized.save(args.output)
    count = sum(leaf.size for leaf in jax.tree_util.tree_leaves(params["expert"]))
    print(f"wrote {args.output}: {args.expert} expert ({count / 1e6:.0f}M params), "
          f"{directory_bytes(args.output) / 2**30:.2f} GiB")


if __name__ == "__main__":
    main()
