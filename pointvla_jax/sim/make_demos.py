"""Makes a few-shot multi-task RLDS dataset of scripted demonstrations (gym-aloha's bimanual tasks, or Meta-World's).

    python -m pointvla_jax.sim.make_demos --tasks transfer_cube insertion --episodes-per-task 20 --output DIR
    python -m pointvla_jax.sim.make_demos --suite metaworld --tasks pick-place shelf-place --episodes-per-task 10 \
        --output DIR

Meta-World (`--suite metaworld`): its scripted experts (they read the privileged 39-D observation; the episodes
keep only RGB, the depth camera's cloud and the 9-D arm state), each episode in the configuration its seed
draws (`metaworld_env`), run until the first successful step or --episode-len (200) steps; failed attempts are
retried and counted, and a task whose expert fails every attempt is reported and left out. Defaults there:
--cameras corner2 at 128x128, its cloud from DP3's corner2 pose, Meta-World's crop box, 512 farthest points,
no robot filter.

writes DIR/NAME/1.0.0 (load it with `tfds.builder_from_directory`) with only successful
demonstrations, and DIR/NAME/1.0.0/demos_summary.json with the scripted policy's success
rate per task, every attempt's seed and the time spent. Attempt k of task i (in --tasks
order) uses seed SEED * 100000 + i * 10000 + k, so datasets made with different --seed
values never share an initial scene. The height variant is available for demonstrations
(`--variant height --platform-height 0.003` is the paper's training height), and so is a height per
episode: `--variant height_range --platform-height-range 0 0.1` draws each attempt's platform height
uniformly in [0, 0.1) m from its own seed (`Variant.platform_height_for`, as closed loop does), records
it in the episode's `episode_metadata/file_path` (".../seed=SEED/platform_height=H") and in every
attempt of demos_summary.json's attempt_log. `--check-only --assume-platform-height H` checks a
height-blind scripted policy that plans every grasp for a platform of height H (0: the table).

With --object-state every step's `observation/state` continues after the robot's 14 entries with
the task objects' poses (per object xyz and quaternion w, x, y, z, world frame: TransferCube 21
entries, Insertion 28), read from the simulator as the closed loop reads them
(`SimConfig.object_state`); demos_summary.json names every entry (`state_names`). The tasks of one
such dataset must then have the same number of objects (one state width per dataset).

TensorFlow and MuJoCo's EGL rendering crash (segfault) when they share a process here, so the
demonstrations are recorded in a spawned worker process and handed to this one, which writes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import queue as queue_module
import sys
import time
import traceback

# Only the MuJoCo-free modules here: this process imports TensorFlow (see the docstring).
from pointvla_jax.sim import metaworld_tasks
from pointvla_jax.sim.config import (
    DEFAULT_CROP_HIGH,
    DEFAULT_CROP_LOW,
    ROBOT_FILTERS,
    SUITES,
    VARIANT_KINDS,
    SimConfig,
    Variant,
)
from pointvla_jax.sim.tasks import TASKS, state_names

# Each suite's defaults of the flags left unset (None): its scenes' cameras, sizes, crop box and cloud.
SUITE_DEFAULTS = {
    "aloha": dict(name="aloha_sim_fewshot", tasks=["transfer_cube", "insertion"],
                  cameras=["top", "left_wrist", "right_wrist"], image_size=[120, 160], point_cloud_cameras=["top"],
                  num_points=1024, sampling="uniform", crop_low=list(DEFAULT_CROP_LOW),
                  crop_high=list(DEFAULT_CROP_HIGH), robot_filter="kinematic"),
    "metaworld": dict(name="metaworld_fewshot", tasks=list(metaworld_tasks.BENCHMARK_TASKS), cameras=["corner2"],
                      image_size=[128, 128], point_cloud_cameras=["corner2"], num_points=512, sampling="farthest",
                      crop_low=list(metaworld_tasks.DEFAULT_CROP_LOW),
                      crop_high=list(metaworld_tasks.DEFAULT_CROP_HIGH), robot_filter="none"),
}

SEED_STRIDE_TASK = 10_000


def episode_seed(base_seed: int, task_index: int, attempt: int) -> int:
    """The seed of attempt `attempt` of the `task_index`-th task."""
    if not 0 <= attempt < SEED_STRIDE_TASK:
        raise ValueError(f"at most {SEED_STRIDE_TASK} attempts per task, got attempt {attempt}")
    return base_seed * 10 * SEED_STRIDE_TASK + task_index * SEED_STRIDE_TASK + attempt


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example (20 TransferCube demos, the top camera's cloud self-filtered from the arms' joints):\n"
               "  pointvla-demos --tasks transfer_cube --episodes-per-task 20 --cameras top --output /tmp/demos\n"
               "more: docs/simulation.md#scripted-demonstrations")
    parser.add_argument("--suite", default="aloha", choices=SUITES,
                        help="aloha (gym-aloha's bimanual scenes) or metaworld (Meta-World's Sawyer tasks)")
    parser.add_argument("--tasks", nargs="+", default=None,
                        help="gym-aloha: transfer_cube, insertion; Meta-World: its task names without -v3 (default: "
                             "the 22 Medium, Hard and Very hard tasks)")
    parser.add_argument("--episodes-per-task", type=int, default=20)
    parser.add_argument("--output", required=True, help="parent folder of the dataset")
    parser.add_argument("--name", default=None, help="dataset name (folder under --output; aloha_sim_fewshot, "
                        "Meta-World: metaworld_fewshot)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-attempts-factor", type=float, default=2.0,
                        help="give up on a task after this many times --episodes-per-task attempts")
    parser.add_argument("--cameras", nargs="+", default=None, help="gym-aloha: top left_wrist right_wrist; "
                        "Meta-World: corner2")
    parser.add_argument("--image-size", nargs=2, type=int, default=None, metavar=("H", "W"),
                        help="gym-aloha: 120 160; Meta-World: 128 128")
    parser.add_argument("--point-cloud-cameras", nargs="*", default=None,
                        help="cameras whose depth makes the point cloud (gym-aloha: top; Meta-World: corner2); none "
                             "for a 2D-only dataset")
    parser.add_argument("--num-points", type=int, default=None, help="gym-aloha: 1024; Meta-World: 512")
    parser.add_argument("--point-dim", type=int, default=3, choices=(3, 6))
    parser.add_argument("--sampling", default=None, choices=("uniform", "farthest"),
                        help="gym-aloha: uniform; Meta-World: farthest")
    parser.add_argument("--crop-low", nargs=3, type=float, default=None, help="metres, world frame (each suite's "
                        "workspace box by default)")
    parser.add_argument("--crop-high", nargs=3, type=float, default=None)
    parser.add_argument("--robot-filter", default=None, choices=ROBOT_FILTERS,
                        help="how the arms' own points leave the cloud: kinematic (their links posed by the measured "
                        "joints, a real robot's self-filter; gym-aloha's default), segmentation (the simulator's "
                        "geom-id render, privileged), none (Meta-World's only; SimConfig.robot_filter)")
    parser.add_argument("--episode-len", type=int, default=None,
                        help="control steps an attempt may take (gym-aloha: the task's 400; Meta-World: 200, at most "
                             "its 500)")
    parser.add_argument("--self-filter-margin", type=float, default=0.01,
                        help="metres around each link the kinematic filter drops")
    parser.add_argument("--hold-last-point-cloud", action="store_true",
                        help="a step whose cropped cloud is empty records the episode's last non-empty cloud "
                             "(counted per episode) instead of leaving the demonstration unrecorded")
    parser.add_argument("--variant", default="standard", choices=VARIANT_KINDS,
                        help="photo only with --check-only, judged by the photo criterion (the scripted "
                             "policy grasps at the photo, so it fails)")
    parser.add_argument("--platform-height", type=float, default=0.0, help="metres (height variant)")
    parser.add_argument("--platform-height-range", nargs=2, type=float, default=None, metavar=("LOW", "HIGH"),
                        help="metres (height_range variant): each episode's platform height is uniform in "
                             "[LOW, HIGH), drawn from its seed; 0 is the table")
    parser.add_argument("--platform-margin", type=float, default=0.0,
                        help="metres added to each side of the object's footprint to make a platform's "
                             "(negative: a post narrower than the object)")
    parser.add_argument("--platform-height-modes", type=int, default=1, metavar="K",
                        help="height_range variant: K > 1 draws one of K equally spaced heights from LOW to "
                             "HIGH per episode, plus --platform-height-jitter (Variant.platform_height_modes)")
    parser.add_argument("--platform-height-jitter", type=float, default=0.0, metavar="M",
                        help="metres: the half width of each mode of --platform-height-modes")
    parser.add_argument("--pick-slide", type=float, default=0.0, metavar="M",
                        help="metres: TransferCube's scripted pick slides the closed gripper this far along +x "
                             "before it lifts (Variant.pick_slide)")
    parser.add_argument("--depth-size", nargs=2, type=int, default=None, metavar=("H", "W"),
                        help="size of the depth renders the point cloud is made from (default: --image-size)")
    parser.add_argument("--assume-platform-height", type=float, default=None, metavar="H",
                        help="with --check-only: a height-blind scripted policy that plans every grasp for a "
                             "platform of H metres (0: the table), whatever the episode's height")
    parser.add_argument("--image-encoding", default="png", choices=("png", "jpeg"))
    parser.add_argument("--object-state", action="store_true",
                        help="append the task objects' poses (7 per object) to the recorded state, for the "
                             "state-only reference (configs/sim_state.py)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--check-only", action="store_true",
                        help="run the scripted policy without rendering and report its success rate; write "
                             "OUTPUT/scripted_check.json instead of a dataset (any --variant, photo included)")
    args = parser.parse_args(argv)
    for key, value in SUITE_DEFAULTS[args.suite].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    known = metaworld_tasks.TASK_NAMES if args.suite == "metaworld" else tuple(sorted(TASKS))
    unknown = [t for t in args.tasks if t not in known]
    if unknown:
        parser.error(f"--tasks: unknown {args.suite} task(s) {unknown}; expected some of {list(known)}")
    if len(set(args.tasks)) != len(args.tasks):
        parser.error(f"--tasks: a task is named twice in {args.tasks}")
    if args.suite == "metaworld" and (args.variant != "standard" or args.assume_platform_height is not None
                                      or args.object_state):
        parser.error("--suite metaworld: Meta-World has its standard scenes only (no --variant, "
                     "--assume-platform-height or --object-state)")
    if args.episodes_per_task < 1:
        parser.error("--episodes-per-task must be positive")
    if args.variant == "photo" and not args.check_only:
        parser.error("demonstrations of the photo variant cannot succeed; use it with --check-only")
    if (args.platform_height_range is not None) != (args.variant == "height_range"):
        parser.error("--platform-height-range goes with --variant height_range, and that variant needs it")
    if args.assume_platform_height is not None and not args.check_only:
        parser.error("--assume-platform-height (a height-blind scripted policy) only with --check-only: its "
                     "demonstrations are not recorded")
    if args.object_state and args.suite == "aloha":
        widths = {task: len(state_names(TASKS[task], object_state=True)) for task in args.tasks}
        if len(set(widths.values())) > 1:
            parser.error(f"--object-state: the tasks' states have different widths {widths} and a dataset "
                         f"has one state width; record each task into a dataset of its own (--tasks, --name)")
    return args


def _record(configs, episodes_per_task: int, max_attempts: int, base_seed: int, check_only: bool,
            assumed_platform_height: float | None, queue) -> None:
    """Worker process: records demonstrations task by task and sends ("attempt", task, attempt dict,
    episode or None) messages, then ("done",); ("error", traceback) if anything fails. Only plain
    data crosses: unpickling a class of the simulation would import MuJoCo's renderer here.
    With `check_only`, every attempt is only checked (no rendering, no episode), by a height-blind
    scripted policy when `assumed_platform_height` is given."""
    parent = multiprocessing.parent_process()

    def send(message):
        # Give up when the parent is gone (e.g. killed): a blocked put would wait forever.
        while parent.is_alive():
            try:
                return queue.put(message, timeout=5)
            except queue_module.Full:
                continue
        sys.exit(1)

    try:
        from pointvla_jax.sim.demos import demo_recorder

        for index, config in enumerate(configs):
            recorder, kept, attempts = demo_recorder(config, assumed_platform_height), 0, 0
            while kept < episodes_per_task and attempts < max_attempts:
                seed = episode_seed(base_seed, index, attempts)
                episode, attempt = (None, recorder.check(seed)[1]) if check_only else recorder.record(seed)
                attempts += 1
                kept += (episode is not None) or check_only
                send(("attempt", config.task, dataclasses.asdict(attempt), episode))
            recorder.close()
        send(("done",))
    except Exception:  # noqa: BLE001 - the parent reports it
        send(("error", traceback.format_exc()))


def main(argv=None) -> int:
    args = parse_args(argv)
    from tqdm import tqdm

    from pointvla_jax.data.features import DatasetSpec
    from pointvla_jax.data.writer import dataset_dir, write_dataset

    try:
        height_range = tuple(args.platform_height_range) if args.platform_height_range is not None else None
        variant = Variant(args.variant, platform_height=args.platform_height, platform_height_range=height_range,
                          platform_margin=args.platform_margin, platform_height_modes=args.platform_height_modes,
                          platform_height_jitter=args.platform_height_jitter, pick_slide=args.pick_slide)
        depth_size = tuple(args.depth_size) if args.depth_size is not None else None
        configs = [SimConfig(suite=args.suite, task=task, cameras=tuple(args.cameras),
                             image_size=tuple(args.image_size),
                             depth_size=depth_size,
                             point_cloud_cameras=tuple(args.point_cloud_cameras), num_points=args.num_points,
                             point_dim=args.point_dim, sampling=args.sampling, crop_low=tuple(args.crop_low),
                             crop_high=tuple(args.crop_high), robot_filter=args.robot_filter,
                             self_filter_margin=args.self_filter_margin,
                             hold_last_point_cloud=args.hold_last_point_cloud, variant=variant,
                             object_state=args.object_state, episode_len=args.episode_len)
                   for task in args.tasks]
        spec = DatasetSpec(name=args.name, cameras=tuple(args.cameras), image_size=tuple(args.image_size),
                           state_dim=configs[0].state_dim, action_dim=configs[0].action_dim,
                           point_dim=args.point_dim if args.point_cloud_cameras else 0,
                           image_encoding=args.image_encoding)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if os.path.exists(dataset_dir(args.output, spec)) and not args.overwrite and not args.check_only:
        print(f"error: {dataset_dir(args.output, spec)} exists; pass --overwrite", file=sys.stderr)
        return 2

    max_attempts = int(round(args.episodes_per_task * args.max_attempts_factor))
    context = multiprocessing.get_context("spawn")
    queue = context.Queue(maxsize=2)
    worker = context.Process(target=_record, daemon=True, args=(configs, args.episodes_per_task, max_attempts,
                                                                args.seed, args.check_only,
                                                                args.assume_platform_height, queue))
    attempts = {task: [] for task in args.tasks}
    started = time.perf_counter()
    progress = tqdm(total=args.episodes_per_task * len(configs), desc="demos", unit="episode")

    def episodes():
        while True:
            try:
                message = queue.get(timeout=5)
            except queue_module.Empty:
                if not worker.is_alive():
                    raise RuntimeError(f"the recording worker died (exit code {worker.exitcode})") from None
                continue
            if message[0] == "done":
                return
            if message[0] == "error":
                raise RuntimeError(f"recording failed in the worker process:\n{message[1]}")
            _, task, attempt, episode = message
            attempts[task].append(attempt)
            progress.set_postfix(task=task, failed=sum(not a["success"] for a in attempts[task]))
            if episode is not None or args.check_only:
                progress.update()
            if episode is not None:
                yield episode

    worker.start()
    try:
        if args.check_only:
            for _ in episodes():
                pass
            path = args.output
            os.makedirs(path, exist_ok=True)
        else:
            path = write_dataset(episodes(), args.output, spec, overwrite=args.overwrite)
    finally:
        progress.close()
        worker.join(timeout=10)
    summary = {"command": " ".join(sys.argv), "variant": variant.name, "seconds": time.perf_counter() - started,
               "platform_height_range": list(height_range) if height_range else None,
               "assumed_platform_height": args.assume_platform_height,
               "object_state": args.object_state,
               "suite": args.suite,
               "state_names": {c.task: list(c.state_names) for c in configs},
               "tasks": {}}
    for task, log in attempts.items():
        kept = sum(a["success"] for a in log)  # successful attempts (all of them are kept)
        seconds = sum(a["plan_seconds"] + a["record_seconds"] for a in log)
        summary["tasks"][task] = {"episodes": kept, "attempts": len(log), "success_rate": kept / max(len(log), 1),
                                  "recording_seconds": seconds, "seconds_per_attempt": seconds / max(len(log), 1),
                                  "seconds_per_kept_episode": seconds / max(kept, 1),
                                  # scripted successes not written: a step of their replay had an empty cloud
                                  "unrecordable": sum(bool(a.get("unrecordable")) for a in log),
                                  # steps of the kept episodes that hold an earlier cloud (--hold-last-point-cloud)
                                  "held_point_cloud_steps": sum(a.get("held_point_cloud_steps", 0) for a in log),
                                  "episodes_with_held_point_clouds": sum(a.get("held_point_cloud_steps", 0) > 0
                                                                         for a in log),
                                  "attempt_log": log}
        if kept == 0 and not args.check_only:
            print(f"warning: {task}: the scripted policy failed all {len(log)} attempts; the dataset holds no "
                  f"episode of it", file=sys.stderr)
        elif kept < args.episodes_per_task and not args.check_only:
            print(f"warning: {task}: only {kept} successful demonstrations in {len(log)} attempts", file=sys.stderr)
        print(f"{task}: scripted success rate {kept / max(len(log), 1):.0%} ({kept} of {len(log)} attempts), "
              f"{seconds / max(len(log), 1):.1f} s per attempt")
    name = "scripted_check.json" if args.check_only else "demos_summary.json"
    with open(os.path.join(path, name), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"{'summary' if args.check_only else 'dataset'}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
