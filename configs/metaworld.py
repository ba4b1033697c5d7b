"""Meta-World's benchmark (issue 36): one multi-task policy on DP3's 22 Medium, Hard and Very hard tasks, PointVLA
by the paper's recipe against its equal-budget 2D control, both from a 2D base that plays the pre-trained VLA.

Observations are what a real Sawyer with one depth camera has: corner2's RGB at 128x128 (resized to 84x84 by the
processor), its depth at DP3's pose through the camera pipeline (pinhole, world-frame crop above the table, 512
farthest points; the arm kept where the crop holds it, as DP3's cloud does), the 9-D arm state (hand and finger
sites) and the task's instruction as the prompt; never object poses or the goal. Episodes: 200 steps, success at
any step (Meta-World's `info["success"]`), 20 fixed configurations per task drawn from `eval.sim.first_seed`.

    # demos: 40 per task for the 2D base (seeds --seed 0), 10 per task with clouds for the arms (--seed 1)
    pointvla-demos --suite metaworld --episodes-per-task 40 --seed 0 --output /tmp/mw_demos_base \
        --name metaworld_base
    pointvla-demos --suite metaworld --episodes-per-task 10 --max-attempts-factor 3 --seed 1 \
        --output /tmp/mw_demos_fewshot --name metaworld_fewshot
    python train.py --config configs/metaworld.py:base           # the 2D base: /tmp/pointvla_mw_base/export
    python train.py --config configs/metaworld.py                # PointVLA:    /tmp/pointvla_mw/export
    python train.py --config configs/metaworld.py:control        # its control: /tmp/pointvla_mw_2d/export
    python train.py --config configs/metaworld.py:points_only    # the point-only row: /tmp/pointvla_mw_points/export
    python eval.py --config configs/metaworld.py --config.checkpoint=experiments/metaworld/export_pointvla
    python eval.py --config configs/metaworld.py:control --config.checkpoint=experiments/metaworld/export_2d
    # other configurations, fewer tasks:
    python eval.py --config configs/metaworld.py --config.checkpoint=experiments/metaworld/export_pointvla \
        --config.eval.sim.first_seed=6000000 --config.eval.sim.tasks="('pick-place', 'shelf-place')" \
        --config.num_episodes=10

Result (experiments/metaworld/README.md): PointVLA 4/440 against its control's 2/440 over the 22 tasks x 20
configurations (McNemar p = 0.63), far below DP3's published group means: the 2D base trained by `:base` (6000
steps, 1 h 49 min on 2 cores) does not act, even on its own training configurations, and both arms inherit that;
`:points_only` from scratch completes 10/440.

The argument after the colon is `init_checkpoint` (default: the 2D base's export, /tmp/pointvla_mw_base/export),
then any OPTIONS. The recipe of the arms is configs/sim_height.py's: the VLM and the expert frozen but the
expert's final layer, the point encoder and the injector (blocks 1-5 of 8) trained; the control trains the final
layer alone, the same steps, batch and optimizer, on the same 10 demos per task.
"""

import ml_collections

from configs import sim_2d, sim_height
from pointvla_jax.cli.config import parse_config_arg
from pointvla_jax.sim import metaworld_tasks

OPTIONS = ("base", "control", "points_only", "smoke")
CAMERA = "corner2"
BASE_DEMOS = "/tmp/mw_demos_base/metaworld_base/1.0.0"
FEWSHOT_DEMOS = "/tmp/mw_demos_fewshot/metaworld_fewshot/1.0.0"
DEFAULT_INIT_CHECKPOINT = "/tmp/pointvla_mw_base/export"
# Evaluation configurations: MT1 blocks 100000+ (episode seed // 50), far from make_demos' (seed < 900000, so
# blocks < 18000): no evaluated configuration is one a demo was recorded in.
FIRST_TEST_SEED = 5_000_000
BASE_STEPS = 6000
ARM_STEPS = 4000
INJECT_BLOCKS = sim_height.INJECT_BLOCKS  # blocks 1-5 of 8, the height recipe's


def get_config(arg=None):
    """`configs/metaworld.py[:EXPORT][,OPTION...]`, OPTIONS (comma-separated, any order):

      base     the 2D base: everything trained from scratch on the 40-per-task demos, no point branch
               (configs/sim_2d.py's model and optimizer). Own workdir, output_dir
      control  the equal-budget 2D control: from the base, the expert's final layer alone trained on the
               10-per-task demos, no point branch
      points_only  DP3's design on our parts, the row beside the arms: no image and no pre-trained weight, the
               cloud (through the point encoder and an injector into every expert block) the policy's only
               view of the scene, the prompt still naming the task; everything trained from scratch on the
               10-per-task demos, the arms' steps, batch and optimizer. Own workdir, output_dir
      smoke    the CI-sized variant (tests/test_metaworld.py): one small model, 2 steps, one 10-step episode
               of pick-place
    """
    options, init_checkpoint = parse_config_arg(arg, "configs/metaworld.py", OPTIONS, path="init_checkpoint",
                                                exclusive=[("base", "control"), ("base", "points_only"),
                                                           ("control", "points_only")])
    config = sim_2d.get_config("top")
    config.workdir = "/tmp/pointvla_mw"
    config.output_dir = "/tmp/mw_eval"
    config.init_checkpoint = init_checkpoint or DEFAULT_INIT_CHECKPOINT
    config.data.datasets.main.path = FEWSHOT_DEMOS
    config.num_steps = ARM_STEPS
    config.data.val_fraction = 0.05  # a held-out split for the training curve's validation loss

    config.processor.camera_sizes = ml_collections.ConfigDict({CAMERA: (84, 84)})  # 3x3 merged patches
    # Meta-World runs at 80 Hz and its episodes are 200 steps: DP3's horizon of 16, half of it executed.
    config.model.expert.horizon = 16
    config.model.expert.state_dim = metaworld_tasks.STATE_DIM
    config.model.expert.action_dim = metaworld_tasks.ACTION_DIM
    points = config.data.point_cloud
    points.num_points = 512  # DP3's
    points.sampling = "farthest"
    points.crop_low, points.crop_high = metaworld_tasks.DEFAULT_CROP_LOW, metaworld_tasks.DEFAULT_CROP_HIGH
    config.data.normalization.state = "min_max"

    sim_height.apply_paper_recipe(config, INJECT_BLOCKS)

    sim = config.eval.sim
    sim.suite = "metaworld"
    sim.tasks = metaworld_tasks.BENCHMARK_TASKS
    sim.variants = ("standard",)
    sim.cameras = ml_collections.ConfigDict({CAMERA: CAMERA})
    sim.image_size = (128, 128)
    sim.depth_size = ()
    sim.point_cloud_cameras = (CAMERA,)
    sim.robot_filter = "none"
    sim.hold_last_point_cloud = False
    sim.max_steps = 0  # Meta-World's 200
    sim.execution = "chunk"
    sim.execute_steps = 8
    sim.first_seed = FIRST_TEST_SEED
    sim.video_camera = CAMERA
    sim.video_size = (128, 128)
    config.num_episodes = 20

    if "base" in options:
        config.init_checkpoint = ""
        config.workdir = "/tmp/pointvla_mw_base"
        config.output_dir = "/tmp/mw_eval_base"
        config.data.datasets.main.path = BASE_DEMOS
        config.num_steps = BASE_STEPS
        config.model.expert.inject_blocks = ()
        del config["freeze"]
        config.freeze = "none"
    if "control" in options:
        config.model.expert.inject_blocks = ()
        config.freeze.trainable = ("expert/final_layer/*",)
        config.workdir = "/tmp/pointvla_mw_2d"
        config.output_dir = "/tmp/mw_eval_2d"
    if "points_only" in options:
        config.init_checkpoint = ""
        config.workdir = "/tmp/pointvla_mw_points"
        config.output_dir = "/tmp/mw_eval_points"
        config.processor.camera_sizes = ml_collections.ConfigDict({})
        config.model.expert.inject_blocks = tuple(range(config.model.expert.depth))
        del config["freeze"]
        config.freeze = ml_collections.ConfigDict({"frozen": ("vlm/visual/*",), "trainable": ()})  # no image
        sim.cameras = ml_collections.ConfigDict({})
    if "smoke" in options:
        _shrink_for_smoke_test(config)
    return config


def _shrink_for_smoke_test(config: ml_collections.ConfigDict) -> None:
    config.workdir += "_smoke"
    config.output_dir += "_smoke"
    sim_2d.shrink_for_smoke_test(config, steps=2, horizon=8)
    config.data.point_cloud.num_points = 64
    config.optimizer.warmup_steps = 1
    if config.model.expert.inject_blocks:
        config.model.expert.inject_blocks = (1,)
    if config.processor.camera_sizes:
        config.processor.camera_sizes = ml_collections.ConfigDict({CAMERA: (56, 56)})
    sim = config.eval.sim
    sim.tasks = ("pick-place",)
    sim.image_size = (48, 48)
    sim.max_steps, sim.execute_steps = 10, 4
    config.num_episodes = 1
