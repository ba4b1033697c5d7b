"""Configuration of the simulation, importable without MuJoCo, dm_control or a renderer.

(TensorFlow and MuJoCo's EGL rendering crash when they share a process; code that writes
TFDS datasets imports only this module of the simulation.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pointvla_jax.core.points import SAMPLING_METHODS, check_empty_point_cloud_mode
from pointvla_jax.sim import metaworld_tasks
from pointvla_jax.sim.tasks import ACTION_DIM, get_task, state_names

# The simulators behind the one episode loop: gym-aloha's bimanual ViperX scenes (`env.AlohaSimEnv`) and
# Meta-World's Sawyer tasks (`metaworld_env.MetaWorldEnv`).
SUITES = ("aloha", "metaworld")

# How the arms' own points leave the cloud: "kinematic", a real robot's way (its model file posed by the
# measured joint state, `core.self_filter`); "segmentation", the simulator's geom-id render (an input no
# real robot has; kept to compare with); "none".
ROBOT_FILTERS = ("kinematic", "segmentation", "none")

VARIANT_KINDS = ("standard", "height", "height_range", "photo")
PLATFORM_KINDS = ("height", "height_range")  # the variants whose objects stand on platforms
# Platform heights are metres: a larger one is taken for millimetres given by mistake.
MAX_PLATFORM_HEIGHT = 0.5
# Mixed into the episode seed to draw its platform height: a stream of its own, independent of the
# object poses that gym-aloha draws from the same seed.
PLATFORM_HEIGHT_STREAM = 0x50_1A7F


@dataclasses.dataclass(frozen=True)
class Variant:
    """A scene variant: "standard", "height" (objects on a platform of one height), "height_range"
    (a platform height per episode, drawn from its seed) or "photo" (flat visual-only plates);
    `pointvla_jax.sim.scenes` describes how each is built. Lengths in metres.

    Attributes:
      platform_height: the "height" variant's platform height, in (0, MAX_PLATFORM_HEIGHT].
      platform_height_range: the "height_range" variant's (low, high), 0 <= low < high <=
        MAX_PLATFORM_HEIGHT: each episode's height is uniform in [low, high) (`platform_height_for`);
        a height of 0 puts the objects on the table (the platform is switched off).
      platform_margin: added to each side of the object's footprint to make the platform's; negative
        makes a post narrower than the object (`scenes` checks that the post keeps a positive width).
      platform_height_modes: "height_range" only: 1 draws the height uniformly over the range; k > 1
        takes mode `seed % k` of k equally spaced heights from low to high (both included; consecutive
        seeds visit them in turn), then adds a uniform jitter in [-platform_height_jitter,
        +platform_height_jitter] drawn from the seed, clipped to the range (a multimodal family whose modes
        are farther apart than a height-blind grasp tolerates).
      platform_height_jitter: the modes' half width, metres, >= 0 (only with platform_height_modes > 1).
      pick_slide: TransferCube's scripted pick slides the closed gripper this far (metres, along +x, away
        from the left arm) before it lifts, so that a grasp planned too low, which closes on the post or on
        nothing, leaves the cube behind instead of scooping it up on the way (0: ACT's straight lift).
      photo_thickness: the photo variant's plate thickness, in (0, 0.01).
    """

    kind: str = "standard"
    platform_height: float = 0.0
    platform_height_range: tuple[float, float] | None = None
    platform_margin: float = 0.0
    platform_height_modes: int = 1
    platform_height_jitter: float = 0.0
    pick_slide: float = 0.0
    photo_thickness: float = 0.001

    def __post_init__(self):
        if self.kind not in VARIANT_KINDS:
            raise ValueError(f"unknown scene variant {self.kind!r}; expected one of {VARIANT_KINDS}")
        if self.kind == "height" and not 0 < self.platform_height <= MAX_PLATFORM_HEIGHT:
            raise ValueError(f"the height variant needs platform_height > 0 and at most {MAX_PLATFORM_HEIGHT} "
                             f"(metres), got {self.platform_height}")
        if self.kind != "height" and self.platform_height:
            raise ValueError(f"platform_height={self.platform_height} is only used by the height variant, "
                             f"not {self.kind!r}")
        if self.kind == "height_range":
            bounds = self.platform_height_range
            if bounds is None or len(bounds) != 2:
                raise ValueError(f"the height_range variant needs platform_height_range=(low, high) in metres, "
                                 f"got {bounds}")
            low, high = (float(b) for b in bounds)
            if not 0 <= low < high <= MAX_PLATFORM_HEIGHT:
                raise ValueError(f"platform_height_range: expected 0 <= low < high <= {MAX_PLATFORM_HEIGHT} "
                                 f"(metres), got ({low}, {high})")
            object.__setattr__(self, "platform_height_range", (low, high))
        elif self.platform_height_range is not None:
            raise ValueError(f"platform_height_range={self.platform_height_range} is only used by the "
                             f"height_range variant, not {self.kind!r}")
        if abs(self.platform_margin) >= MAX_PLATFORM_HEIGHT or not 0 < self.photo_thickness < 0.01:
            raise ValueError(f"bad variant sizes: platform_margin {self.platform_margin} (|margin| < "
                             f"{MAX_PLATFORM_HEIGHT} m), photo_thickness {self.photo_thickness} (in (0, 0.01) m)")
        if self.platform_margin and not self.has_platforms:
            raise ValueError(f"platform_margin={self.platform_margin} needs a platform variant, not {self.kind!r}")
        modes, jitter = int(self.platform_height_modes), float(self.platform_height_jitter)
        if modes < 1 or jitter < 0 or (modes == 1 and jitter) or (modes > 1 and self.kind != "height_range"):
            raise ValueError(f"platform_height_modes={self.platform_height_modes} (an int >= 1; > 1 only in the "
                             f"height_range variant) and platform_height_jitter={self.platform_height_jitter} "
                             f"(>= 0 metres, only with modes > 1)")
        object.__setattr__(self, "platform_height_modes", modes)
        object.__setattr__(self, "platform_height_jitter", jitter)
        if not 0 <= self.pick_slide <= 0.2 or (self.pick_slide and not self.has_platforms):
            raise ValueError(f"pick_slide={self.pick_slide}: expected 0 <= pick_slide <= 0.2 metres, and a "
                             f"platform variant when it is not 0")

    @property
    def name(self) -> str:
        if self.kind == "height_range":
            low, high = self.platform_height_range
            name = f"height_{low * 1000:g}-{high * 1000:g}mm"
            if self.platform_height_modes > 1:
                name += f"_{self.platform_height_modes}modes_jitter{self.platform_height_jitter * 1000:g}mm"
        elif self.kind == "height":
            name = f"height_{self.platform_height * 1000:g}mm"
        else:
            return self.kind
        # The scene's other options, so that a demonstration's file_path names its whole scene.
        if self.platform_margin:
            name += f"_margin{self.platform_margin * 1000:g}mm"
        if self.pick_slide:
            name += f"_slide{self.pick_slide * 1000:g}mm"
        return name

    @property
    def has_platforms(self) -> bool:
        return self.kind in PLATFORM_KINDS

    def platform_height_for(self, seed: int) -> float:
        """The platform height (metres) of the episode with `seed`: 0 without platforms, the height
        variant's own, or for "height_range" a draw from the seed alone (uniform in [low, high), or a mode
        and its jitter with `platform_height_modes` > 1; the same seed gives the same height in
        demonstrations, scripted checks and closed loop)."""
        if self.kind == "height":
            return self.platform_height
        if self.kind != "height_range":
            return 0.0
        low, high = self.platform_height_range
        rng = np.random.default_rng([PLATFORM_HEIGHT_STREAM, int(seed)])
        if self.platform_height_modes == 1:
            return float(rng.uniform(low, high))
        # The mode is the seed's residue, so that consecutive seeds (make_demos' attempts, an evaluation's
        # episodes) visit the modes in turn and any k consecutive seeds hold each mode once.
        centre = np.linspace(low, high, self.platform_height_modes)[int(seed) % self.platform_height_modes]
        jitter = self.platform_height_jitter
        return float(np.clip(centre + rng.uniform(-jitter, jitter), low, high))


SCENE_CAMERAS = ("top", "angle", "left_pillar", "right_pillar", "front_close", "left_wrist", "right_wrist")
# Table area in front of the robots, world frame (metres): x across, y away from the robots'
# bases, z up. The lower z keeps the table plane out of the cloud (it is at z = 0 and would
# take most of the points); the platforms of the height variants stay in it.
DEFAULT_CROP_LOW = (-0.45, 0.15, 0.002)
DEFAULT_CROP_HIGH = (0.45, 1.05, 0.60)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Configuration of a simulated task and its observations.

    Attributes:
      suite: "aloha" (gym-aloha) or "metaworld" (Meta-World; `metaworld_tasks`: its tasks, cameras, the 9-D
        state, 200-step episodes, the standard scene only, no self-filter: its cloud keeps the arm where the
        crop holds it, as DP3's does).
      task: "transfer_cube" or "insertion"; in Meta-World one of `metaworld_tasks.TASK_NAMES`.
      cameras: cameras whose RGB images an observation carries (any of SCENE_CAMERAS, or Meta-World's
        `metaworld_tasks.CAMERAS`).
      image_size: (H, W) of those images.
      point_cloud_cameras: cameras whose depth is back-projected and merged; () for no point cloud.
      depth_size: (H, W) of the depth renders; None: image_size.
      num_points: points per observation after the crop (sampled, see `sampling`).
      point_dim: 3 (xyz) or 6 (xyz + rgb in [0, 1]; the rgb cameras must be among `cameras`).
      sampling: "uniform" or "farthest".
      crop_low, crop_high: the workspace box, world frame, metres.
      robot_filter: how the arms' own points leave the cloud, in demonstrations and closed loop alike
        (ROBOT_FILTERS): "kinematic" drops the points within `self_filter_margin` of the arms' links posed
        from the measured joint state (`scenes.aloha_self_filter_spec`); "segmentation" drops the pixels a
        geom-id render says are the arms' (privileged: no real robot has it); "none" keeps them.
      self_filter_margin: metres, the kinematic filter's margin around each link.
      hold_last_point_cloud: an observation whose cropped cloud holds no point (with the arms' points
        removed, the arms can hide the object and its support from the camera) sees the episode's last
        non-empty cloud instead, as a live pipeline holds the last good frame of a depth camera
        (`AlohaSimEnv.held_point_cloud_steps` counts them); an episode's first observation still needs points.
        False: such an observation raises `EmptyPointCloudError`.
      empty_point_cloud: an empty cropped cloud with none to hold: "error" (`EmptyPointCloudError`) or
        "no_points" (zeros and an all-False mask, `AlohaSimEnv.empty_point_cloud_steps` counts them): a scene
        with nothing but the arms in the box, e.g. the photo variant's 1 mm plates under a crop that drops the
        table; the policy must then take such clouds too (`Policy.load(..., empty_point_cloud="no_points")`).
      variant: the scene variant (`Variant`).
      episode_len: steps of an episode; None: the task's (400; Meta-World 200, at most its 500).
      shadow_size, offsamples: MuJoCo render quality (see `scenes.build_physics`).
      object_state: append the task objects' poses to the robot state (`tasks.state_names`: per object
        xyz then quaternion w, x, y, z, world frame), in demonstrations and in closed loop alike: the
        state-only reference policy reads them instead of images.
    """

    suite: str = "aloha"
    task: str = "transfer_cube"
    cameras: tuple[str, ...] = ("top", "left_wrist", "right_wrist")
    image_size: tuple[int, int] = (120, 160)
    point_cloud_cameras: tuple[str, ...] = ("top",)
    depth_size: tuple[int, int] | None = None
    num_points: int = 1024
    point_dim: int = 3
    sampling: str = "uniform"
    crop_low: tuple[float, float, float] = DEFAULT_CROP_LOW
    crop_high: tuple[float, float, float] = DEFAULT_CROP_HIGH
    robot_filter: str = "kinematic"
    self_filter_margin: float = 0.01
    hold_last_point_cloud: bool = False
    empty_point_cloud: str = "error"
    variant: Variant = Variant()
    episode_len: int | None = None
    shadow_size: int = 0
    offsamples: int = 0
    object_state: bool = False

    def __post_init__(self):
        if self.suite not in SUITES:
            raise ValueError(f"SimConfig.suite: expected one of {SUITES}, got {self.suite!r}")
        if self.metaworld:
            metaworld_tasks.check_task(self.task)
        else:
            get_task(self.task)
        scene_cameras = self.scene_cameras
        for field in ("cameras", "point_cloud_cameras"):
            names = tuple(getattr(self, field))
            object.__setattr__(self, field, names)
            unknown = [c for c in names if c not in scene_cameras]
            if unknown:
                raise ValueError(f"SimConfig.{field}: unknown cameras {unknown}; the {self.suite} scenes have "
                                 f"{scene_cameras}")
            if len(set(names)) != len(names):
                raise ValueError(f"SimConfig.{field}: duplicate cameras in {names}")
        for field in ("image_size", "depth_size"):
            size = getattr(self, field)
            if size is None:
                continue
            if len(size) != 2 or min(size) < 1:
                raise ValueError(f"SimConfig.{field}: expected (H, W) with positive sizes, got {size}")
            object.__setattr__(self, field, tuple(int(s) for s in size))
        if self.point_cloud_cameras:
            if self.num_points < 1:
                raise ValueError(f"SimConfig.num_points must be positive, got {self.num_points}")
            if self.point_dim not in (3, 6):
                raise ValueError(f"SimConfig.point_dim: expected 3 or 6, got {self.point_dim}")
            if self.point_dim == 6 and not set(self.point_cloud_cameras) <= set(self.cameras):
                raise ValueError("SimConfig: rgb point clouds (point_dim 6) need their cameras among `cameras`")
            if self.sampling not in SAMPLING_METHODS:
                raise ValueError(f"SimConfig.sampling: expected one of {SAMPLING_METHODS}, got {self.sampling!r}")
            low, high = np.asarray(self.crop_low, float), np.asarray(self.crop_high, float)
            if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
                raise ValueError(f"SimConfig: crop box needs 3 coordinates with low < high, got {low} and {high}")
        check_empty_point_cloud_mode(self.empty_point_cloud, "SimConfig.empty_point_cloud")
        if self.robot_filter not in ROBOT_FILTERS:
            raise ValueError(f"SimConfig.robot_filter: expected one of {ROBOT_FILTERS}, got {self.robot_filter!r}")
        if not 0 <= self.self_filter_margin <= 0.2:
            raise ValueError(f"SimConfig.self_filter_margin: expected metres in [0, 0.2], got "
                             f"{self.self_filter_margin}")
        if not isinstance(self.variant, Variant):
            raise ValueError(f"SimConfig.variant must be a Variant, got {type(self.variant).__name__}")
        if self.episode_len is not None and self.episode_len < 1:
            raise ValueError(f"SimConfig.episode_len must be positive, got {self.episode_len}")
        if self.metaworld:
            self._check_metaworld()

    def _check_metaworld(self) -> None:
        if self.variant.kind != "standard":
            raise ValueError(f"SimConfig.variant: Meta-World has its standard scenes only, not {self.variant.name!r}")
        if self.robot_filter != "none":
            raise ValueError(f"SimConfig.robot_filter: Meta-World's cloud keeps the arm (robot_filter 'none', as "
                             f"DP3's): its 9-D state holds no joint angles to pose a kinematic self-filter by, and "
                             f"'segmentation' is no real robot's; got {self.robot_filter!r}")
        if self.object_state:
            raise ValueError("SimConfig.object_state: Meta-World's state is the arm's own (9-D), never object poses")
        if self.episode_len is not None and self.episode_len > metaworld_tasks.MAX_PATH_LENGTH:
            raise ValueError(f"SimConfig.episode_len={self.episode_len}: Meta-World ends every episode at "
                             f"{metaworld_tasks.MAX_PATH_LENGTH} steps (a step past it raises there)")

    @property
    def control_hz(self) -> int:
        """Control steps per second: gym-aloha 50 (DT 0.02 s), Meta-World 80 (frame_skip 5 of 2.5 ms)."""
        return 80 if self.metaworld else 50

    @property
    def metaworld(self) -> bool:
        return self.suite == "metaworld"

    @property
    def scene_cameras(self) -> tuple[str, ...]:
        """The cameras of the suite's scenes."""
        return metaworld_tasks.CAMERAS if self.metaworld else SCENE_CAMERAS

    @property
    def instruction(self) -> str:
        return metaworld_tasks.INSTRUCTIONS[self.task] if self.metaworld else get_task(self.task).instruction

    @property
    def max_steps(self) -> int:
        if self.metaworld:
            return self.episode_len or metaworld_tasks.EPISODE_LEN
        return self.episode_len or get_task(self.task).episode_len

    @property
    def has_point_cloud(self) -> bool:
        return bool(self.point_cloud_cameras)

    @property
    def state_dim(self) -> int:
        """Length of an observation's state: 14 (robot), + 7 per task object with `object_state`; Meta-World 9."""
        return len(self.state_names)

    @property
    def state_names(self) -> tuple[str, ...]:
        """The name of every entry of an observation's state (`tasks.state_names`, `metaworld_tasks.STATE_NAMES`)."""
        if self.metaworld:
            return metaworld_tasks.STATE_NAMES
        return state_names(get_task(self.task), self.object_state)

    @property
    def action_dim(self) -> int:
        return metaworld_tasks.ACTION_DIM if self.metaworld else ACTION_DIM


FILE_PATH_SCHEME = "sim://"


def demo_file_path(config: SimConfig, seed: int, platform_height: float) -> str:
    """The `episode_metadata/file_path` of the demonstration of `seed`: "sim://TASK/VARIANT/seed=SEED", and in
    the height_range variant "sim://TASK/VARIANT/seed=SEED/platform_height=H" (H metres, Python's shortest
    repr, which reads back to the same float; the seed alone also redraws it, `Variant.platform_height_for`)."""
    path = f"{FILE_PATH_SCHEME}{config.task}/{config.variant.name}/seed={seed}"
    if config.variant.kind == "height_range":
        path += f"/platform_height={float(platform_height)!r}"
    return path


def parse_demo_file_path(path: str) -> dict:
    """Reads a demonstration's `file_path` back: {"task", "variant" (its name), "seed" int,
    "platform_height" float metres (only when the path records one)}; a ValueError names a bad path."""
    if not path.startswith(FILE_PATH_SCHEME):
        raise ValueError(f"not a simulated demonstration's file_path (expected {FILE_PATH_SCHEME}...): {path!r}")
    parts = path[len(FILE_PATH_SCHEME):].split("/")
    if len(parts) not in (3, 4) or not parts[2].startswith("seed=") or (
            len(parts) == 4 and not parts[3].startswith("platform_height=")):
        raise ValueError(f"file_path {path!r}: expected sim://TASK/VARIANT/seed=SEED[/platform_height=H]")
    try:
        out = {"task": parts[0], "variant": parts[1], "seed": int(parts[2][len("seed="):])}
        if len(parts) == 4:
            out["platform_height"] = float(parts[3][len("platform_height="):])
    except ValueError:
        raise ValueError(f"file_path {path!r}: the seed must be an int and the platform height a float") from None
    return out
