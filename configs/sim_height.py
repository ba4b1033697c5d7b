"""The height scene's arms (issue 24): PointVLA by the paper's recipe against its equal-budget 2D control, and
(`:train_vlm`) the same pair with the VLM trained too, all from the shipped 2D policy, on TransferCube demos whose
platform height varies per episode.

Result (experiments/sim/README.md, "The height scene (issue 24): PointVLA against its equal-budget control";
AMD EPYC, 2 cores): 8000 steps each from export_2d (92 and 73 min side by side), the recipe 117/150 (78%, 71-84%)
at drawn heights, its control 7/150 (5%, paired p = 1.5e-33), both on segmentation clouds. On the robot's own
clouds (the kinematic self-filter, issue 35) the recipe retrained completes 107/150 against the same control's
7/150: the shipped experiments/sim/export_height_pointvla and export_height_2d. At 4000 steps 74/150 against
14/150, `:constant_points` 10/150. `:single_height` (trained on the table, 4000 steps): 71/100 against 59/100 on
the 52 mm block, 87 against 78 on the table (the paper's claim not reproduced). `:photo` (issue 24's exports
against the photo, 50 episodes): PointVLA leaves it alone 50/50 (its
cloud is empty there), the control 49/50 (it acts on nothing in this scene). `:train_vlm` (4000 steps, 113 and 107 min
side by side): 119/150 against its control's 18/150 (p = 1e-25).

The scene (`SCENE`, experiments/sim/README.md "The height scene"): the cube on a 20 mm-wide post (platform_margin
-0.01: the cube overhangs it by 10 mm), the post's height one of 0, 100 or 200 mm (the mode `seed % 3`) +- 5 mm
drawn from the seed (`Variant.platform_height_modes`), and a scripted pick that slides the cube 60 mm off the post
before lifting (`Variant.pick_slide`). Measured there before training (scripted planners, 60 seeds from 4300000,
20 per mode, each at its drawn height): the sighted planner succeeds 57/60; the best height-blind planner (one
constant height for every episode: 0, 100 or 125 mm) 20/60. In the old 0-100 mm scene a blind planner at 50 mm
succeeded 18/20 at 20, 50 and 80 mm.

    # demos: the family above, the arms' points removed, an empty crop holding the episode's last cloud
    # (100 demos of 104 attempts in 29 min; the shipped PointVLA's, issue 35; issue 24's used
    # --robot-filter segmentation, the same episodes)
    python -m pointvla_jax.sim.make_demos --tasks transfer_cube --episodes-per-task 100 --cameras top \
        --variant height_range --platform-height-range 0 0.2 --platform-height-modes 3 \
        --platform-height-jitter 0.005 --platform-margin -0.01 --pick-slide 0.06 \
        --robot-filter kinematic --hold-last-point-cloud --depth-size 240 320 --output /tmp/sim_demos_height \
        --name aloha_sim_height
    python train.py --config configs/sim_height.py               # PointVLA: /tmp/pointvla_sim_height/export
    python train.py --config configs/sim_height.py:control       # control:  /tmp/pointvla_sim_height_2d/export
    python eval.py --config configs/sim_height.py --config.checkpoint=/tmp/pointvla_sim_height/export
    python eval.py --config configs/sim_height.py:control --config.checkpoint=/tmp/pointvla_sim_height_2d/export
    # the shipped exports of that run, on other seeds or heights:
    python eval.py --config configs/sim_height.py --config.checkpoint=experiments/sim/export_height_pointvla \
        --config.eval.sim.first_seed=5000000
    python eval.py --config configs/sim_height.py:control --config.checkpoint=experiments/sim/export_height_2d \
        --config.eval.sim.variants="('height',)" --config.eval.sim.platform_heights="(0.06, 0.08)"
    # the photo (success = left alone); PointVLA's cloud there holds no point, read as a 2D-only row
    python eval.py --config configs/sim_height.py:photo --config.checkpoint=experiments/sim/export_height_pointvla
    python eval.py --config configs/sim_height.py:control,photo --config.checkpoint=experiments/sim/export_height_2d
    python train.py --config configs/sim_height.py:train_vlm           # /tmp/pointvla_sim_height_vlm/export
    python train.py --config configs/sim_height.py:train_vlm,control   # /tmp/pointvla_sim_height_2d_vlm/export
    python -m pointvla_jax.eval.compare control=/tmp/sim_eval_height_2d PointVLA=/tmp/sim_eval_height \
        --output_dir /tmp/sim_compare_height

The argument after the colon is `init_checkpoint` (default: the shipped experiments/sim/export_2d, the 2D policy
that plays the pre-trained VLA), then any OPTIONS.

The recipe (the paper's skip-block section: the pre-trained model is not retrained):
- PointVLA: the VLM and the expert frozen except the expert's final layer; the point encoder and the injector
  trained, injecting into 5 blocks (1-5), the paper's count. In this 8-block expert the skip-block tool found no
  skippable block and block 1 the least harmful (experiments/sim/README.md), so 1-5 starts there; the choice of
  5 is the paper's, not measured here.
- control: the same steps, batch, optimizer and init, the expert's final layer alone trained, no point branch.
- points: the top camera's depth at 240x320 with the arms' own points removed (their pose is in the state),
  farthest-point sampled to 256 (measured in the old 0-100 mm scene, a cube on a platform of its footprint: at
  reset such a cloud had 106 distinct points on average over 20 seeds, 97 of them within 3 cm of the cube; not
  remeasured with the post).
- the base's optimizer settings (AdamW 3e-4, 100 warm-up steps, cosine decay to the last step, batch 32).
- dataset statistics are computed from the height demos, not taken from the init export.

Overrides that matter: --config.num_steps, --config.data.datasets.main.path, --config.model.expert.inject_blocks,
--config.eval.sim.first_seed=N, --config.eval.sim.variants="('height',)" with
--config.eval.sim.platform_heights="(0.05, 0.15)" (metres; fixed heights on the same post, e.g. between the modes,
where no demo is) instead of the default "('height_range',)". The default evaluation: 150 episodes of the demos'
family, each at the height its seed draws (about a third per mode), seeds 4300000-4300149, which no demo has
(make_demos' seeds are 0-199 at --seed 0).
"""

import os

import ml_collections

from configs import sim_2d
from pointvla_jax.cli.config import parse_config_arg

OPTIONS = ("control", "constant_points", "train_vlm", "single_height", "photo", "smoke")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_INIT_CHECKPOINT = os.path.join(REPO, "experiments", "sim", "export_2d")
DEMOS = "/tmp/sim_demos_height/aloha_sim_height/1.0.0"
SINGLE_HEIGHT_DEMOS = "/tmp/sim_demos_single/aloha_sim_single/1.0.0"
SINGLE_HEIGHT_TEST = 0.052  # metres: the paper's test foam (3 mm in its demos; the table itself in ours)
SINGLE_HEIGHT_STEPS = 4000
TRAIN_VLM_STEPS = 4000  # a step trains the VLM too, about twice the recipe's: 8000 would take some 3.7 h here
# The demos' scene (make_demos' flags of the same names): metres.
SCENE = dict(platform_height_range=(0.0, 0.2), platform_height_modes=3, platform_height_jitter=0.005,
             platform_margin=-0.01, pick_slide=0.06)
TEST_HEIGHTS = (0.05, 0.15)  # metres: fixed heights between the modes, evaluated with variants=("height",)
FIRST_TEST_SEED = 4_300_000
INJECT_BLOCKS = (1, 2, 3, 4, 5)


def apply_paper_recipe(config: ml_collections.ConfigDict, inject_blocks=INJECT_BLOCKS) -> None:
    """The paper's recipe on a sim_2d-style config: nothing of the pre-trained model trains but the expert's final
    layer, beside the point encoder and the injectors into `inject_blocks`."""
    config.model.expert.inject_blocks = tuple(inject_blocks)
    del config["freeze"]  # a string in sim_2d ("none"); a section here
    config.freeze = ml_collections.ConfigDict({"frozen": ("*",),
                                               "trainable": ("expert/injector/*", "expert/final_layer/*")})


def get_config(arg=None):
    """`configs/sim_height.py[:EXPORT][,OPTION...]`, OPTIONS (comma-separated, any order):

      control    the equal-budget 2D control: the expert's final layer alone trained, no point branch
      constant_points  the equal-capacity control: PointVLA's recipe, its trainable parts and budget, but the
                 point encoder reads one constant point (`model.expert.point_input="constant"`), so the
                 injectors add what the action tokens alone tell them. Own workdir, output_dir
      train_vlm  the VLM trained too (configs/sim_pointvla.py's split: the expert frozen but its final layer and
                 the injector); with control, its control (the VLM and the final layer). 4000 steps (the
                 recipe's first run's budget). Own workdir, output_dir
      single_height  the paper's Height Adaptability experiment: trained on demos at one height (the cube on
                 the table, `make_demos --variant standard`), evaluated there and on a platform of the cube's
                 footprint 52 mm high (`variants=("standard", "height")`), 100 episodes each, no pick slide;
                 4000 steps (the demos are the scene export_2d learnt). Own workdir, output_dir
      photo      evaluation only, the paper's Real-vs-Photo: 50 episodes against the photo (the cube's texture on
                 1 mm plates, `variants=("photo",)`; success = the photo left alone). The crop drops the table, so
                 the cloud holds no point: `empty_point_cloud="no_points"`, PointVLA's injector adds nothing.
                 Own output_dir
      smoke      the CI-sized variant (tests/test_sim_height_config.py): batch 2, 2 steps, 64 points, one 20-step
                 episode at 100 mm (with photo, and one against the photo); for make_demos data made with
                 `--cameras top --image-size 48 64`
    """
    options, init_checkpoint = parse_config_arg(arg, "configs/sim_height.py", OPTIONS, path="init_checkpoint")
    config = sim_2d.get_config("top")
    config.init_checkpoint = init_checkpoint or DEFAULT_INIT_CHECKPOINT
    config.workdir = "/tmp/pointvla_sim_height"
    config.output_dir = "/tmp/sim_eval_height"
    config.num_steps = 8000  # 4000 gave 74/150 (experiments/sim/README.md)
    config.data.datasets.main.path = DEMOS

    config.data.point_cloud.num_points = 256
    config.data.point_cloud.sampling = "farthest"
    apply_paper_recipe(config)

    sim = config.eval.sim
    sim.variants = ("height_range",)
    sim.platform_heights = TEST_HEIGHTS
    for key, value in SCENE.items():
        sim[key] = value
    sim.first_seed = FIRST_TEST_SEED
    sim.depth_size = (240, 320)
    sim.robot_filter = "kinematic"  # the robot's own self-filter (issue 35); "segmentation": issue 24's clouds
    sim.hold_last_point_cloud = True
    config.num_episodes = 150  # >= 100 paired episodes (issue 24)

    if "control" in options:
        config.model.expert.inject_blocks = ()
        config.freeze.trainable = ("expert/final_layer/*",)
        config.workdir = "/tmp/pointvla_sim_height_2d"
        config.output_dir = "/tmp/sim_eval_height_2d"
    if "constant_points" in options:
        if "control" in options:
            raise ValueError("configs/sim_height.py: 'constant_points' is a control of its own; drop 'control'")
        config.model.expert.point_input = "constant"
        config.workdir += "_constant"
        config.output_dir += "_constant"
    if "train_vlm" in options:
        # The variant that trains the VLM beside the paper's recipe: the image path adapts as well.
        del config["freeze"]
        config.freeze = "pointvla"
        config.num_steps = TRAIN_VLM_STEPS
        config.workdir += "_vlm"
        config.output_dir += "_vlm"
    if "single_height" in options:
        config.data.datasets.main.path = SINGLE_HEIGHT_DEMOS
        config.num_steps = SINGLE_HEIGHT_STEPS
        sim.variants, sim.platform_heights = ("standard", "height"), (SINGLE_HEIGHT_TEST,)
        sim.platform_margin, sim.pick_slide = 0.0, 0.0  # a block under the cube, as the paper's foam
        config.num_episodes = 100
        config.workdir += "_single"
        config.output_dir += "_single"
    if "photo" in options:
        sim.variants, sim.empty_point_cloud = ("photo",), "no_points"
        config.num_episodes = 50
        config.output_dir += "_photo"
    if "smoke" in options:
        config.workdir += "_smoke"
        config.output_dir += "_smoke"
        config.num_steps, config.batch_size, config.log_every = 2, 2, 1
        config.checkpoint_every, config.eval_every, config.export.every = 2, 0, 0
        config.data.val_fraction = 0.0
        config.data.shuffle_buffer_size = 64
        config.data.point_cloud.num_points = 64
        config.optimizer.warmup_steps = 1
        # with photo also one episode against the photo, whose cloud is empty from the first step
        sim.variants, sim.platform_heights = ("height", "photo") if "photo" in options else ("height",), (0.1,)
        sim.image_size = (48, 64)
        sim.depth_size = (96, 128)
        sim.max_steps, sim.execute_steps = 20, 10
        config.num_episodes = 1
    return config
