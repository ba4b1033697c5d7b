"""Checkpoint conversion CLI.

  python -m pointvla_jax.convert scaledp --checkpoint DEXVLA_DIR_OR_FILE --out OUT_DIR \
      [--prefix policy_head.] [--num-heads 16] [--inject-blocks 11,12,13,14,15] [--point-dim 3]

reads a DexVLA checkpoint (safetensors, sharded or not, or pytorch_model.bin),
detects the ScaleDP sizes from its tensors and writes an orbax checkpoint of
the Flax parameters with a config.json (the format of `pointvla_jax/policy/checkpoint.py`).

  python -m pointvla_jax.convert dexvla --checkpoint DEXVLA_DIR --out OUT_DIR \
      [--num-heads 16] [--inject-blocks 11,12,13,14,15] [--point-dim 3]

converts the whole policy (Qwen2-VL + FiLM fusion + ScaleDP head; `convert/dexvla.py`),
loadable with `pointvla_jax.policy.load_pointvla(OUT_DIR)`.

An existing OUT_DIR is an error unless --overwrite is given; the new checkpoint is
written beside it and swapped in only when complete (a killed conversion leaves the old
one whole). A NaN or inf weight, or a file that is not what its name says, is an error
naming it (exit status 2).
"""

from __future__ import annotations

import argparse
import sys
import time

from pointvla_jax.convert.scaledp import scaledp_config_from_torch, scaledp_params_from_torch
from pointvla_jax.convert.torch_io import CheckpointError, load_state_dict
from pointvla_jax.core.errors import DiskFullError
from pointvla_jax.core.run_lock import DirectoryBusyError
from pointvla_jax.models.parameters import parameter_count
from pointvla_jax.policy.checkpoint import check_output_dir, save_params


def _block_list(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split(",") if part.strip())


def convert_scaledp(args: argparse.Namespace) -> None:
    start = time.perf_counter()
    check_output_dir(args.out, args.overwrite)  # before reading a multi-GB checkpoint
    state_dict = load_state_dict(args.checkpoint, prefixes=(args.prefix,))
    print(f"read {len(state_dict)} tensors under {args.prefix!r} from {args.checkpoint} "
          f"in {time.perf_counter() - start:.1f}s", flush=True)
    config = scaledp_config_from_torch(state_dict, prefix=args.prefix, num_heads=args.num_heads,
                                       inject_blocks=args.inject_blocks, point_dim=args.point_dim)
    params = scaledp_params_from_torch(state_dict, config, prefix=args.prefix, injector_seed=args.injector_seed)
    out = save_params(args.out, params, config, overwrite=args.overwrite, source=args.checkpoint, prefix=args.prefix)
    sizes = ", ".join(f"{f}={getattr(config, f)}" for f in ("depth", "width", "num_heads", "horizon", "action_dim",
                                                              "state_dim", "cond_dim", "inject_blocks"))
    print(f"wrote {parameter_count(params):,} parameters ({sizes}) to {out} "
          f"in {time.perf_counter() - start:.1f}s total")


def convert_dexvla(args: argparse.Namespace) -> None:
    from pointvla_jax.convert.dexvla import load_dexvla
    from pointvla_jax.policy.checkpoint import save_pointvla

    start = time.perf_counter()
    check_output_dir(args.out, args.overwrite)
    policy, params = load_dexvla(args.checkpoint, inject_blocks=args.inject_blocks, point_dim=args.point_dim,
                                 num_heads=args.num_heads, injector_seed=args.injector_seed)
    out = save_pointvla(args.out, policy, params, source=args.checkpoint, overwrite=args.overwrite)
    counts = {part: parameter_count(tree) for part, tree in params.items()}
    print(f"wrote {sum(counts.values()):,} parameters ({', '.join(f'{k}={v:,}' for k, v in counts.items())}) "
          f"to {out} in {time.perf_counter() - start:.1f}s")


def _add_conversion_arguments(parser: argparse.ArgumentParser, checkpoint_help: str) -> None:
    """The arguments both conversions take: where from and to, and the expert's point branch."""
    parser.add_argument("--checkpoint", required=True, help=checkpoint_help)
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--num-heads", type=int, default=None, help="expert attention heads (default: by named size)")
    parser.add_argument("--inject-blocks", type=_block_list, default=(),
                        help="comma-separated expert blocks to add a fresh point injector to, e.g. 11,12,13,14,15")
    parser.add_argument("--point-dim", type=int, default=3, choices=(3, 6))
    parser.add_argument("--injector-seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing converted --out")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pointvla_jax.convert", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    scaledp = commands.add_parser("scaledp", help="DexVLA policy head (ScaleDP) → Flax params")
    _add_conversion_arguments(scaledp, "checkpoint file or directory")
    scaledp.add_argument("--prefix", default="policy_head.", help="name prefix of the head's tensors")
    scaledp.set_defaults(run=convert_scaledp)
    dexvla = commands.add_parser("dexvla", help="whole DexVLA checkpoint (VLM + fusion + ScaleDP) → PointVLA params")
    _add_conversion_arguments(dexvla, "DexVLA checkpoint directory (config.json + weights)")
    dexvla.set_defaults(run=convert_dexvla)
    args = parser.parse_args(argv)
    try:
        args.run(args)
    except (CheckpointError, FileNotFoundError, DirectoryBusyError, DiskFullError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
