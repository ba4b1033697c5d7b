"""The sim-sized "pre-trained VLA": a small Qwen2-VL + ScaleDP trained on scripted ALOHA TransferCube
demos, top camera only, everything trainable. The 2D baseline of the sim experiment; configs/sim_pointvla.py
adds points to its export, configs/sim_state.py is its state-only reference.

    python -m pointvla_jax.sim.make_demos --tasks transfer_cube --episodes-per-task 50 --cameras top \
        --robot-filter none --output /tmp/sim_demos      # 50 demos, top camera 120x160, 1024-point clouds (arms in)
    python train.py --config configs/sim_2d.py         # /tmp/pointvla_sim_2d/export (+ exports/step_N)
    python eval.py --config configs/sim_2d.py --config.checkpoint=/tmp/pointvla_sim_2d/export \
        --config.output_dir=/tmp/sim_eval_2d             # 50 episodes: training height, 26/52 mm, photo

Result: 17/50 at the training height after 3000 steps (48 min on 2 cores); with 2000 more steps of
configs/sim_pointvla.py:control it is the shipped experiments/sim/export_2d, 35/50 (experiments/sim/README.md).

Why each choice (measured in experiments/sim/README.md):
- The expert predicts the clean chunk (`prediction_type="sample"`): from scratch on 50 demos an ε-expert never
  learnt the nearly-pure-noise steps of the schedule.
- The top camera alone at 84x112 (12 merged patches): the wrist cameras would triple the vision tokens.
- Batch 32, AdamW 3e-4 with a cosine decay over 3000 steps; float32 (`:bf16` was slower on these CPUs).
- Chunk execution of 25 steps (temporal ensembling was no better).
Sizes: a 2-layer 128-wide LM, a 2-block ViT, an 8-block 128-wide ScaleDP, chunk 50; 3.2M parameters.

Overrides that matter: --config.data.datasets.main.path (another make_demos output), --config.num_steps,
--config.eval.sim.variants, --config.eval.sim.platform_heights, --config.eval.sim.tasks, and
--config.eval.sim.video=true (an mp4 per episode).
"""

import ml_collections

from configs import tiny
from pointvla_jax.cli.config import parse_config_arg
from pointvla_jax.sim.config import DEFAULT_CROP_HIGH, DEFAULT_CROP_LOW

CAMERAS = ("top", "left_wrist", "right_wrist")


OPTIONS = ("top", "three_cameras", "insertion", "bf16", "smoke")


def get_config(arg=None):
    """`configs/sim_2d.py` is the recipe above; `configs/sim_2d.py:OPTIONS` (comma-separated) varies it:

      top            the top camera alone: the default since session 5 (kept so older commands run)
      three_cameras  top and both wrist cameras at 84x112 (sessions 3-4's recipe; 3-camera demos)
      insertion      the same recipe on Insertion demos (`make_demos --tasks insertion ... --output
                     /tmp/sim_demos_insertion`), evaluated on Insertion at the training height; its own workdir
                     and output_dir
      bf16           bfloat16 compute in the VLM and the expert (float32 master weights)
      smoke          the CI-sized variant (tests/test_sim_smoke.py): the top camera at 48x64, a one-layer VLM
                     (one vision block), a 2-block 64-wide expert, chunk 10, batch 2, 3 steps, one 20-step
                     episode; for make_demos data
                     made with `--cameras top --image-size 48 64 --num-points 256`
    """
    options, _ = parse_config_arg(arg, "configs/sim_2d.py", OPTIONS, exclusive=[("top", "three_cameras")])
    config = tiny.get_config()
    config.workdir = "/tmp/pointvla_sim_2d"
    config.num_steps = 3000
    config.batch_size = 32
    config.checkpoint_every = 500
    config.export.every = 500  # the learning curve's exports
    config.log_every = 25
    config.eval_every = 500
    config.val_batches = 4

    model = config.model
    model.vlm.text = dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
                          num_key_value_heads=2, mrope_section=(4, 6, 6), rope_theta=10000.0,
                          max_position_embeddings=1024)
    model.vlm.vision = dict(depth=2, embed_dim=64, num_heads=4, mlp_ratio=2.0)
    expert = model.expert
    expert.depth, expert.width, expert.num_heads = 8, 128, 4
    expert.horizon = 50
    expert.inject_blocks = ()
    expert.combine_hidden_dim, expert.point_hidden_dim, expert.point_out_dim = 128, 64, 64
    expert.injector_bottleneck_dim = 8
    expert.dtype = "float32"
    # The clean chunk, not DexVLA's noise: from scratch on 50 demos an ε-expert learns the nearly-pure-noise
    # steps (where the condition alone decides the chunk) too slowly; experiments/sim/README.md, session 5.
    expert.prediction_type = "sample"
    config.model.max_reasoning_tokens = 8

    # make_demos' 120x160 images, resized by the processor (PIL bicubic, in training and in the
    # simulator alike) to the 28-pixel grid at the same aspect ratio.
    config.processor.camera_sizes = ml_collections.ConfigDict({"top": (84, 112)})
    config.processor.max_length = 256
    config.data.datasets.main.path = "/tmp/sim_demos/aloha_sim_fewshot/1.0.0"
    config.data.image_size = ()  # keep the stored size; the processor resizes
    config.data.point_cloud.num_points = 1024
    config.data.point_cloud.crop_low = DEFAULT_CROP_LOW  # the simulator's workspace box
    config.data.point_cloud.crop_high = DEFAULT_CROP_HIGH
    # Bounded joint ranges: the state goes to [-1, 1] like the actions (DexVLA's default is mean/std);
    # the models of experiments/sim/README.md were trained so.
    config.data.normalization.state = "min_max"
    config.data.val_fraction = 0.1  # 5 of 50 episodes held out: the skip-block tool's split
    config.data.shuffle_buffer_size = 2000

    config.optimizer.learning_rate = 3e-4
    config.optimizer.warmup_steps = 100
    config.optimizer.decay = "cosine"
    # From scratch, not DexVLA's stage 2 (configs/pointvla.py): ScaleDP's configure_optimizers values,
    # those of the runs in experiments/sim/README.md.
    config.optimizer.b1, config.optimizer.b2, config.optimizer.weight_decay = 0.9, 0.95, 1e-3
    config.freeze = "none"

    config.output_dir = "/tmp/sim_eval_2d"
    config.num_episodes = 50
    config.eval.reasoning = False  # the demos carry no reasoning text
    config.eval.offline.frame_stride = 10  # every 10th step of the 4 held-out demos: 160 frames
    config.eval.sim.cameras = ml_collections.ConfigDict({"top": "top"})
    config.eval.sim.image_size = (120, 160)
    config.eval.sim.variants = ("standard", "height", "photo")
    config.eval.sim.tasks = ("transfer_cube",)  # the demos' task; --config.eval.sim.tasks for Insertion
    config.eval.sim.platform_heights = (0.026, 0.052)
    config.eval.sim.execution = "chunk"
    config.eval.sim.execute_steps = 25  # 16 queries per 400-step episode
    # The first experiment's clouds kept the arms (made before the self-filter existed); its exports are
    # evaluated on the clouds they were trained on. configs/sim_height.py uses the robot's self-filter.
    config.eval.sim.robot_filter = "none"
    if "three_cameras" in options:
        config.processor.camera_sizes = ml_collections.ConfigDict({camera: (84, 112) for camera in CAMERAS})
        config.eval.sim.cameras = ml_collections.ConfigDict({camera: camera for camera in CAMERAS})
    if "insertion" in options:
        _switch_to_insertion(config)
    if "bf16" in options:
        config.model.vlm_dtype = "bfloat16"
        config.model.expert.dtype = "bfloat16"
    if "smoke" in options:
        _shrink_for_smoke_test(config)
    return config


def _switch_to_insertion(config: ml_collections.ConfigDict) -> None:
    config.workdir = "/tmp/pointvla_sim_2d_insertion"
    config.output_dir = "/tmp/sim_eval_2d_insertion"
    config.data.datasets.main.path = "/tmp/sim_demos_insertion/aloha_sim_fewshot/1.0.0"
    config.eval.sim.tasks = ("insertion",)
    # The platforms and the photo are TransferCube's 3D-only tests (experiments/sim/README.md).
    config.eval.sim.variants = ("standard",)


def shrink_for_smoke_test(config: ml_collections.ConfigDict, steps: int = 3, horizon: int = 10) -> None:
    """The CI-sized model and run of a sim config: a one-layer VLM with one vision block, a 2-block 64-wide
    expert with `horizon`, batch 2, `steps` steps, no validation split, no learning-curve exports."""
    config.num_steps, config.batch_size, config.log_every = steps, 2, 1
    config.checkpoint_every, config.eval_every = steps, 0
    config.export.every = 0
    config.data.val_fraction = 0.0
    config.data.shuffle_buffer_size = 64
    config.model.vlm.text.num_hidden_layers, config.model.vlm.vision.depth = 1, 1
    expert = config.model.expert
    expert.depth, expert.width, expert.num_heads, expert.horizon = 2, 64, 4, horizon
    expert.combine_hidden_dim = 64


def _shrink_for_smoke_test(config: ml_collections.ConfigDict) -> None:
    config.workdir = "/tmp/pointvla_sim_smoke"
    shrink_for_smoke_test(config)
    config.data.point_cloud.num_points = 256
    config.processor.camera_sizes = ml_collections.ConfigDict({"top": (56, 56)})
    config.eval.sim.image_size = (48, 64)
    config.eval.sim.tasks = ("transfer_cube",)
    config.eval.sim.variants = ("standard",)
    config.eval.sim.max_steps = 20
    config.eval.sim.execute_steps = 10
    config.num_episodes = 1
    config.output_dir = "/tmp/sim_eval_smoke"
