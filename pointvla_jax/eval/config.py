"""The evaluation keys of a config, their checks, and the simulated scenes they describe.

Every training config carries these keys (`add_eval_keys`), so the file a model was trained
with also evaluates it (`python eval.py --config configs/X.py --config.checkpoint=EXPORT_DIR`):
its `processor` and `data` sections say how observations reach the model.

  checkpoint        an export directory (`train.py` writes WORKDIR/export)
  num_episodes      closed-loop episodes per task and scene variant
  output_dir        JSON results, plots and videos go here (a directory holding results is refused)
  overwrite         replace the results an output_dir already holds (default False: refuse it)
  eval.mode         "offline" (action error on held-out RLDS episodes) or "sim" (closed loop)
  eval.seed         diffusion noise; closed-loop episode seeds are eval.sim.first_seed + i
  eval.reasoning, eval.max_new_tokens   greedy reasoning before the actions (0: the model's limit)
  eval.dataset      which dataset's statistics normalise the simulator's states ("": the only one)
  eval.policy_server  ws://HOST:PORT of a policy server (pointvla_jax.serve) to run the closed loop
                    through instead of loading `checkpoint` ("": in process)
  eval.offline.*    split, max_batches (0: all), frame_stride (every k-th step of an episode)
  eval.sim.*        suite ("aloha" or "metaworld"), tasks, variants, platform_heights, platform_height_range
                    (platform_height_modes, platform_height_jitter, platform_margin, pick_slide), cameras, image_size,
                    depth_size, point_cloud_cameras, robot_filter, self_filter_margin, hold_last_point_cloud,
                    empty_point_cloud, object_state, max_steps, execution, execute_steps, query_every, decay,
                    first_seed, video, ...
  eval.sim.inference_delay, eval.sim.rtc.*   simulated inference latency (control steps; a tuple sweeps)
                    and real-time chunking's beta / schedule (docs/realtime_chunking.md)

Nothing here imports MuJoCo or TensorFlow; the simulation's (MuJoCo-free) config modules are
imported only by the functions that build scenes, so training configs load without the sim extra.
"""

from __future__ import annotations

import dataclasses
import os
from typing import TYPE_CHECKING

import ml_collections

from pointvla_jax.core.config_checks import check_config_keys
from pointvla_jax.core.errors import training_workdir_hint
from pointvla_jax.core.points import check_empty_point_cloud_mode

if TYPE_CHECKING:  # imported by the functions that build scenes only
    from pointvla_jax.sim.config import SimConfig, Variant

MODES = ("offline", "sim")
VIDEO_FORMATS = ("mp4", "gif")
# Seeds of evaluation episodes start far from make_demos' (seed * 100000 + task * 10000 + attempt,
# so below 900000 for its --seed 0..8): a policy is never scored on a scene it was trained on.
FIRST_EVAL_SEED = 900_000
SIM_FILE, SWEEP_FILE = "sim.json", "sim_sweep.json"
OFFLINE_FILE, OFFLINE_PLOT = "offline.json", "offline_errors.png"
# What each mode writes into config.output_dir (fnmatch patterns): eval.py refuses a directory holding any of
# them unless config.overwrite.
RESULT_PATTERNS = {"sim": (SIM_FILE, SWEEP_FILE, "delay_*", "videos"), "offline": (OFFLINE_FILE, OFFLINE_PLOT)}


def get_eval_config() -> ml_collections.ConfigDict:
    """The evaluation section (`eval`) with its defaults; every key evaluation reads is here."""
    return ml_collections.ConfigDict(dict(
        mode="sim",
        seed=0,
        reasoning=True,
        max_new_tokens=0,
        dataset="",
        policy_server="",  # ws://HOST:PORT: the closed loop queries a running `python -m pointvla_jax.serve`
        offline=dict(split="val", max_batches=0, frame_stride=1),
        sim=dict(
            suite="aloha",  # or "metaworld" (its tasks, cameras and 9-D state; sim.config.SimConfig.suite)
            tasks=("transfer_cube", "insertion"),
            # any of "standard", "height" (one per platform height), "height_range", "photo"
            variants=("standard",),
            platform_heights=(0.052,),  # metres (paper: 3 mm in training, 52 mm at test)
            # metres (low, high): "height_range" draws each episode's height uniformly from it, from the
            # episode's seed (the same scenes for every model; 0 is the table)
            platform_height_range=(0.0, 0.1),
            # the platform scenes' other options (`sim.config.Variant`, make_demos' flags of the same names):
            # modes > 1 draws one of that many equally spaced heights over platform_height_range per episode,
            # +- jitter metres ("height_range" only); margin < 0 makes a post narrower than the object
            # ("height" and "height_range"); pick_slide only names the scene (the scripted pick's, which closed
            # loop does not run) so that it matches its demos' variant
            platform_height_modes=1,
            platform_height_jitter=0.0,
            platform_margin=0.0,
            pick_slide=0.0,
            cameras={},  # policy camera → scene camera; {}: the same names
            image_size=(120, 160),  # (H, W) rendered; the processor resizes to its camera sizes
            depth_size=(),  # (H, W) of the point cloud's depth renders; (): image_size (make_demos --depth-size)
            point_cloud_cameras=("top",),  # depth cameras of the point cloud (a 2D policy renders none)
            # how the arms' points leave the cloud: "kinematic" (their model posed by the measured joints, what a
            # real robot can do), "segmentation" (the simulator's geom-id render, privileged: to compare only),
            # "none" (SimConfig.robot_filter; make_demos --robot-filter)
            robot_filter="kinematic",
            self_filter_margin=0.01,  # metres around each link ("kinematic")
            hold_last_point_cloud=False,  # an empty cropped cloud sees the episode's last one (SimConfig)
            # an empty cropped cloud with none to hold: "error", or "no_points" (the policy reads a 2D-only row;
            # a policy_server must then run with --empty_point_cloud no_points)
            empty_point_cloud="error",
            object_state=False,  # the state continues with the objects' poses (SimConfig.object_state)
            max_steps=0,  # 0: the task's episode length (400)
            execution="chunk",  # or "temporal_ensemble"; with inference_delay > 0 also "sync", "async", "rtc"
            execute_steps=0,  # actions executed per chunk, s (0: all of it)
            # control steps a chunk takes to compute (the simulator runs on); several run a sweep (a bare int
            # on the command line arrives as a 1-tuple)
            inference_delay=(0,),
            rtc=dict(beta=10.0, schedule="exp"),  # real-time chunking's guidance clip β and prefix weights
            query_every=1, decay=0.01,  # temporal ensembling
            first_seed=FIRST_EVAL_SEED,
            video=False, video_camera="top", video_format="mp4", video_size=(240, 320), video_every=2,
        ),
    ))


def add_eval_keys(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Adds `checkpoint`, `num_episodes`, `output_dir`, `overwrite` and the `eval` section to a training config."""
    config.checkpoint = ""
    config.num_episodes = 10
    config.output_dir = "/tmp/pointvla_eval"
    config.overwrite = False  # eval.py, skip_blocks, learning_curve: replace results output_dir already holds
    config.eval = get_eval_config()
    return config


def validate_eval_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming a missing, unknown or bad evaluation key (not the scenes: `sim_scenes`)."""
    for key in ("checkpoint", "num_episodes", "output_dir", "overwrite", "eval"):
        if key not in config:
            raise ValueError(f"config has no {key!r}: not an evaluation config (see pointvla_jax.eval.config)")
    ev = config.eval
    check_config_keys(ev, get_eval_config(), "config.eval", skip=("cameras",))
    if ev.mode not in MODES:
        raise ValueError(f"config.eval.mode: expected one of {MODES}, got {ev.mode!r}")
    if ev.policy_server:  # the server holds the checkpoint
        if not ev.policy_server.startswith(("ws://", "wss://")):
            raise ValueError(f"config.eval.policy_server: expected ws://HOST:PORT, got {ev.policy_server!r}")
        if ev.mode != "sim":
            raise ValueError("config.eval.policy_server: only the closed loop (eval.mode=sim) runs through a server")
    elif not config.checkpoint:
        raise ValueError("config.checkpoint: empty; set it to an export directory (train.py writes WORKDIR/export)")
    elif not os.path.isdir(config.checkpoint):
        raise ValueError(f"config.checkpoint: directory {config.checkpoint!r} does not exist")
    elif training_workdir_hint(config.checkpoint):  # its config.json is the training config, not an export's
        raise ValueError(f"config.checkpoint: {config.checkpoint} is not a checkpoint"
                         f"{training_workdir_hint(config.checkpoint)}")
    elif not os.path.isfile(os.path.join(config.checkpoint, "config.json")):
        raise ValueError(f"config.checkpoint: {config.checkpoint!r} has no config.json; pass an export "
                         f"directory (WORKDIR/export)")
    if config.num_episodes < 1:
        raise ValueError(f"config.num_episodes: must be positive, got {config.num_episodes}")
    if not config.output_dir:
        raise ValueError("config.output_dir: empty")
    if ev.offline.max_batches < 0 or ev.offline.frame_stride < 1:
        raise ValueError(f"config.eval.offline: max_batches >= 0 and frame_stride >= 1, got "
                         f"{ev.offline.max_batches} and {ev.offline.frame_stride}")
    if ev.sim.video_format not in VIDEO_FORMATS:
        raise ValueError(f"config.eval.sim.video_format: expected one of {VIDEO_FORMATS}, got {ev.sim.video_format!r}")
    check_empty_point_cloud_mode(ev.sim.empty_point_cloud, "config.eval.sim.empty_point_cloud")
    for delay in inference_delays(ev.sim):  # the execution keys at every delay of a sweep
        try:
            execution_config(ev.sim, delay)
        except ValueError as error:
            raise ValueError(f"config.eval.sim (execution={ev.sim.execution!r}, inference_delay={delay}): "
                             f"{error}") from None



def check_prompts_fit(config: ml_collections.ConfigDict) -> None:
    """Closed-loop evaluation: each task's prompt, tokenized by the checkpoint's tokenizer, fits
    `processor.max_length` (else a ValueError naming the task, its length and the override)."""
    import numpy as np

    from pointvla_jax.data.processor import VLAProcessor
    from pointvla_jax.policy.export import PROCESSOR_DIR, spec_from_config

    tokenizer_dir = os.path.join(config.checkpoint, PROCESSOR_DIR)
    if not os.path.isdir(tokenizer_dir):
        raise ValueError(f"config.checkpoint: {config.checkpoint!r} has no {PROCESSOR_DIR}/ (its tokenizer); "
                         f"pass an export directory (WORKDIR/export)")
    sizes = spec_from_config(config, injects_points=False).cameras  # as the export gives them to its processor
    processor = VLAProcessor(tokenizer_dir, sizes, max_length=1 << 30)
    image = np.zeros((*config.eval.sim.image_size, 3), np.uint8)
    instructions = suite_instructions(config.eval.sim.suite)
    for task in config.eval.sim.tasks:
        if task not in instructions:
            raise ValueError(f"config.eval.sim.tasks: unknown {config.eval.sim.suite} task {task!r}; expected some of "
                             f"{list(instructions)}")
        batch = processor([{camera: image for camera in sizes}], [instructions[task]])
        length = int(batch["attention_mask"].sum())
        if length > config.processor.max_length:
            raise ValueError(
                f"config.eval.sim.tasks: the prompt of {task!r} is {length} tokens with this checkpoint's tokenizer, "
                f"over config.processor.max_length={config.processor.max_length}; pass "
                f"--config.processor.max_length={length} or leave {task!r} out of --config.eval.sim.tasks")


def _check_suite(suite: str) -> None:
    from pointvla_jax.sim.config import SUITES

    if suite not in SUITES:
        raise ValueError(f"config.eval.sim.suite: expected one of {SUITES}, got {suite!r}")


def suite_instructions(suite: str) -> dict[str, str]:
    """{task: instruction} of a simulation suite ("aloha" or "metaworld")."""
    from pointvla_jax.sim import metaworld_tasks
    from pointvla_jax.sim.tasks import TASKS

    _check_suite(suite)
    if suite == "metaworld":
        return dict(metaworld_tasks.INSTRUCTIONS)
    return {name: task.instruction for name, task in TASKS.items()}


def suite_cameras(suite: str) -> tuple[str, ...]:
    """The scene cameras of a simulation suite."""
    from pointvla_jax.sim import metaworld_tasks
    from pointvla_jax.sim.config import SCENE_CAMERAS

    _check_suite(suite)
    return metaworld_tasks.CAMERAS if suite == "metaworld" else SCENE_CAMERAS


def camera_map(config: ml_collections.ConfigDict) -> dict[str, str]:
    """Policy camera (the processor's, in its order) → scene camera that renders it."""
    scene_cameras = suite_cameras(config.eval.sim.suite)
    mapping = dict(config.eval.sim.cameras.items())
    policy_cameras = list(config.processor.camera_sizes)
    unknown = sorted(set(mapping) - set(policy_cameras))
    if unknown:
        raise ValueError(f"config.eval.sim.cameras maps {unknown}, which the policy does not have; its cameras "
                         f"are {policy_cameras} (config.processor.camera_sizes)")
    out = {}
    for camera in policy_cameras:
        scene = mapping.get(camera, camera)
        if scene not in scene_cameras:
            raise ValueError(f"policy camera {camera!r} has no scene camera: {scene!r} is not one of the "
                             f"{config.eval.sim.suite} scenes' {scene_cameras}; map it with "
                             f"--config.eval.sim.cameras.{camera}=SCENE_CAMERA")
        out[camera] = scene
    return out


def scene_variants(config: ml_collections.ConfigDict) -> list[Variant]:
    """The configured scene variants, "height" expanded to one per platform height."""
    from pointvla_jax.sim.config import VARIANT_KINDS, Variant

    sim = config.eval.sim
    platform = {"platform_margin": float(sim.platform_margin),
                "pick_slide": float(sim.pick_slide)}
    variants = []
    for kind in sim.variants:
        if kind not in VARIANT_KINDS:
            raise ValueError(f"config.eval.sim.variants: unknown variant {kind!r}; expected some of {VARIANT_KINDS}")
        if kind == "height":
            if not sim.platform_heights:
                raise ValueError("config.eval.sim.variants has 'height' but platform_heights is empty")
            variants += [Variant("height", platform_height=float(h), **platform) for h in sim.platform_heights]
        elif kind == "height_range":
            variants.append(Variant("height_range", platform_height_range=tuple(float(h) for h in
                                                                                 sim.platform_height_range),
                                    platform_height_modes=int(sim.platform_height_modes),
                                    platform_height_jitter=float(sim.platform_height_jitter),
                                    **platform))
        else:
            variants.append(Variant(kind))
    if not variants:
        raise ValueError("config.eval.sim.variants: empty")
    return variants


@dataclasses.dataclass(frozen=True)
class Scene:
    """One (task, variant) cell of a closed-loop evaluation."""

    name: str  # "TASK/VARIANT", the key in the results
    sim: SimConfig


def sim_scenes(config: ml_collections.ConfigDict, use_points: bool, state_dim: int | None = None) -> list[Scene]:
    """Every (task, variant) SimConfig the config asks for, observations shaped like the training data.

    Point clouds (only when `use_points`) take the data config's count, channels, sampling and
    workspace box, so the policy sees what its training pipeline produced. `state_dim` (the policy's),
    when given, must be every scene's state width (14, or with `eval.sim.object_state` 14 + 7 per object).
    """
    from pointvla_jax.sim.config import SimConfig

    sim, points = config.eval.sim, config.data.point_cloud
    if not sim.tasks:
        raise ValueError("config.eval.sim.tasks: empty")
    known = suite_instructions(sim.suite)
    unknown = [t for t in sim.tasks if t not in known]
    if unknown:
        raise ValueError(f"config.eval.sim.tasks: unknown {sim.suite} tasks {unknown}; expected some of {list(known)}")
    if len(set(sim.tasks)) != len(sim.tasks):
        raise ValueError(f"config.eval.sim.tasks: a task is named twice in {tuple(sim.tasks)}")
    cameras = tuple(dict.fromkeys(camera_map(config).values()))  # in order, each scene camera once
    if use_points and not sim.point_cloud_cameras:
        raise ValueError("the policy reads point clouds but config.eval.sim.point_cloud_cameras is empty")
    common = dict(suite=sim.suite, cameras=cameras, image_size=tuple(sim.image_size),
                  depth_size=tuple(sim.depth_size) or None,
                  point_cloud_cameras=tuple(sim.point_cloud_cameras) if use_points else (),
                  robot_filter=sim.robot_filter, self_filter_margin=float(sim.self_filter_margin),
                  hold_last_point_cloud=bool(sim.hold_last_point_cloud), empty_point_cloud=sim.empty_point_cloud,
                  num_points=points.num_points, point_dim=points.point_dim, sampling=points.sampling,
                  crop_low=tuple(points.crop_low), crop_high=tuple(points.crop_high),
                  episode_len=sim.max_steps or None, object_state=bool(sim.object_state))
    scenes = [Scene(f"{task}/{variant.name}", SimConfig(task=task, variant=variant, **common))
              for task in sim.tasks for variant in scene_variants(config)]
    wrong = {scene.name: scene.sim.state_dim for scene in scenes if state_dim not in (None, scene.sim.state_dim)}
    if wrong:
        hint = ("the policy was trained on states with object poses: set --config.eval.sim.object_state=true"
                if not sim.object_state else "set --config.eval.sim.object_state=false, or evaluate the task(s) "
                "its object poses were recorded for")
        raise ValueError(f"the policy reads states of {state_dim} values, the scenes give {wrong} "
                         f"(config.eval.sim.object_state={bool(sim.object_state)}): {hint}")
    return scenes


def execution_config(sim: ml_collections.ConfigDict, delay: int | None = None):
    """The `sim.execution.ExecutionConfig` of an `eval.sim` section, at `delay` control steps (None: the
    section's inference_delay, which must then be one int)."""
    from pointvla_jax.sim.execution import ExecutionConfig

    if delay is None:
        delays = inference_delays(sim)
        if len(delays) != 1:
            raise ValueError(f"config.eval.sim.inference_delay is a sweep {delays}: give one delay")
        delay = delays[0]
    return ExecutionConfig(sim.execution, execute_steps=sim.execute_steps or None, query_every=sim.query_every,
                           decay=sim.decay, inference_delay=int(delay), rtc_max_guidance=float(sim.rtc.beta),
                           rtc_schedule=sim.rtc.schedule)


def inference_delays(sim: ml_collections.ConfigDict) -> tuple[int, ...]:
    """The delays of `eval.sim.inference_delay` (an int or a tuple of ints, control steps), checked."""
    value = sim.inference_delay
    delays = tuple(value) if isinstance(value, (tuple, list)) else (value,)
    if not delays or any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in delays):
        raise ValueError(f"config.eval.sim.inference_delay: expected an int >= 0 or a tuple of them, got {value!r}")
    if len(set(delays)) != len(delays):
        raise ValueError(f"config.eval.sim.inference_delay: repeated delays in {delays}")
    return delays


def check_execution_horizon(sim: ml_collections.ConfigDict, horizon: int,
                            source: str = "config.model.expert.horizon") -> None:
    """Raises ValueError naming `eval.sim.inference_delay` / `execute_steps` when they do not fit the policy's
    action horizon H (`source` says where H comes from): a chunk that arrives d ≥ H steps after its observation
    has no action left to execute under async, rtc and temporal_ensemble (the robot would wait), and async / rtc
    execute s + d ≤ H actions of each chunk."""
    steps = int(sim.execute_steps or 0)
    if steps > horizon:
        raise ValueError(f"config.eval.sim.execute_steps={steps}: more than the action horizon {horizon} ({source})")
    for delay in inference_delays(sim):
        if delay >= horizon and sim.execution in ("async", "rtc", "temporal_ensemble"):
            raise ValueError(f"config.eval.sim.inference_delay={delay}: not below the action horizon {horizon} "
                             f"({source}): under execution={sim.execution!r} a chunk arriving {delay} steps after "
                             f"its observation has no action left to execute; give delays below {horizon}")
        if steps and delay and steps + delay > horizon and sim.execution in ("async", "rtc"):
            raise ValueError(f"config.eval.sim.execute_steps={steps} with inference_delay={delay}: under "
                             f"execution={sim.execution!r} s + d must be at most the action horizon {horizon} "
                             f"({source}); lower one of them")
