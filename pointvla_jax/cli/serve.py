"""Serve an exported policy over openpi's websocket protocol: the main of `python -m pointvla_jax.serve` and
`pointvla-serve`.

    python -m pointvla_jax.serve --checkpoint /tmp/pointvla_tiny/export --port 8000 \
        [--host 0.0.0.0] [--default_prompt "lift the box"] \
        [--camera_map cam_high=top,cam_left_wrist=wrist,cam_low=] [--dataset NAME] \
        [--reasoning true|false] [--max_new_tokens N] [--seed 0] [--empty_point_cloud error|no_points] \
        [--calibration FILE] [--max_frame_mb 64] [--verbose]

`--camera_map` renames the cameras clients send (openpi's ALOHA names cam_high, cam_low,
cam_left_wrist, cam_right_wrist) to the policy's; `NAME=` drops a camera the policy does not use.
The port is bound first (one in use is an error at once), the policy then loaded and compiled, and only then
does the server listen; `curl http://HOST:PORT/healthz` then answers OK.
"""

from __future__ import annotations

import argparse
import logging

from pointvla_jax.cli.arguments import ArgumentParser, non_negative, port_number
from pointvla_jax.cli.compilation_cache import enable_compilation_cache
from pointvla_jax.core.points import EMPTY_POINT_CLOUD_MODES
from pointvla_jax.serve.observation import parse_camera_map


def parse_args(argv=None) -> argparse.Namespace:
    parser = ArgumentParser(
        prog="python -m pointvla_jax.serve", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Serves an exported policy over openpi's websocket protocol (also `pointvla-serve`): each binary "
                    "msgpack\nobservation is answered with an action chunk in robot units; GET /healthz answers OK "
                    "once it is compiled.",
        epilog="example:\n  python -m pointvla_jax.serve --checkpoint /tmp/pointvla_tiny/export --port 8000 "
               "--default_prompt 'lift the box'")
    parser.add_argument("--checkpoint", required=True, help="an export directory (train.py writes WORKDIR/export)")
    parser.add_argument("--port", type=port_number, default=8000, help="the port to listen on (default 8000)")
    parser.add_argument("--host", default="0.0.0.0", help="the address to listen on (default 0.0.0.0: all)")
    parser.add_argument("--default_prompt", default="", help="the instruction when a request has no prompt")
    parser.add_argument("--camera_map", type=parse_camera_map, default={},
                        help="CLIENT_CAMERA=POLICY_CAMERA,... (CLIENT_CAMERA= drops it)")
    parser.add_argument("--dataset", default="", help="whose statistics (un)normalise ('' = the only one)")
    parser.add_argument("--reasoning", choices=("true", "false"), default=None,
                        help="generate reasoning before the actions (default: as the export says)")
    parser.add_argument("--max_new_tokens", type=non_negative(int), default=0,
                        help="reasoning length limit (0: the model's)")
    parser.add_argument("--seed", type=int, default=0, help="the server's key sequence for requests without rng")
    parser.add_argument("--empty_point_cloud", choices=EMPTY_POINT_CLOUD_MODES, default="error",
                        help="a point cloud with nothing inside the crop: an error (the default) or no_points "
                             "(a 2D-only query: the injector adds nothing)")
    parser.add_argument("--calibration", default=None, metavar="FILE",
                        help="replace the export's depth cameras (and self-filter) by this calibration file's, "
                             "for requests carrying raw 'depth' (a camera moved or re-calibrated since training)")
    parser.add_argument("--max_frame_mb", type=non_negative(float), default=64.0,
                        help="largest request frame read, in MiB (0: no limit); a larger one closes its "
                             "connection with code 1009")
    parser.add_argument("--verbose", action="store_true", help="show the traceback of an error, not its one line")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    # force: a library imported before (absl, through flax) may have put its own handler on the root logger.
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)
    logging.getLogger("websockets").setLevel(logging.WARNING)  # not a line per /healthz probe
    try:
        enable_compilation_cache()  # $POINTVLA_JAX_CACHE_DIR, default ~/.cache/pointvla_jax/jax_cache
    except ValueError as error:
        raise SystemExit(f"python -m pointvla_jax.serve: {error}") from None
    from pointvla_jax.serve.server import PolicyServer, bind_socket

    try:  # before the policy loads and compiles: a port in use is said at once
        sock = bind_socket(args.host, args.port)
    except OSError as error:
        raise SystemExit(f"python -m pointvla_jax.serve: {error.strerror}") from None
    from pointvla_jax.policy import Policy

    reasoning = None if args.reasoning is None else args.reasoning == "true"
    try:
        policy = Policy.load(args.checkpoint, dataset=args.dataset, reasoning=reasoning, seed=args.seed,
                             max_new_tokens=args.max_new_tokens or None, empty_point_cloud=args.empty_point_cloud,
                             calibration=args.calibration)
        server = PolicyServer(policy, camera_map=args.camera_map, default_prompt=args.default_prompt, seed=args.seed,
                              max_frame_bytes=int(args.max_frame_mb * 2**20) or None)
    except (ValueError, OSError) as error:  # a wrong directory, export or flag: say so, no traceback
        if args.verbose:
            raise
        raise SystemExit(f"python -m pointvla_jax.serve: {error}") from None
    server.run(host=args.host, port=args.port, sock=sock)


if __name__ == "__main__":
    main()
