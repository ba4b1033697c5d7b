"""The sim-sized "pre-trained VLA": a small Qwen2-VL + ScaleDP trained on scripted ALOHA TransferCube
demos, top camera only, everything trainable. It is the 2D baseline of the sim experiment;
configs/sim_pointvla.py adds points, and configs/sim_state.py is its state-only reference.

    # 1. demonstrations: 50 TransferCube demos, top camera at 120x160, 1024-point clouds (~7 min)
    python -m pointvla_jax.sim.make_demos --tasks transfer_cube --episodes-per-task 50 --cameras top \
        --output /tmp/sim_demos
    # 2. the 2D model: writes /tmp/pointvla_sim_2d/export, plus exports/step_N every 500 steps
    python train.py --config configs/sim_2d.py
    # 3. closed loop: 50 episodes at the training height, on 26 and 52 mm platforms and against the photo
    python eval.py --config configs/sim_2d.py --config.checkpoint=/tmp/pointvla_sim_2d/export \
        --config.output_dir=/tmp/sim_eval_2d
    # (the learning curve, skip blocks, PointVLA and its control: docs/sim_experiment.md, "Reproduce")

The shipped 2D export, docs/sim_experiment/export_2d, is the best 2D policy: this config's 3000-step
export plus 2000 steps of configs/sim_pointvla.py:control. It is evaluated the same way:
--config.checkpoint=docs/sim_experiment/export_2d.

Measured (docs/sim_experiment.md), on a 2-core Xeon (session 5 with other jobs beside it):
- 3000 steps took 48 min (~41 samples/s).
- TransferCube at the training height: 17/50 (34%). On 26 and 52 mm platforms: 17/50 and 17/50.
  Against the photo, 23/50 left it alone.
- The learning curve over seeds 900000-19 (500 ... 3000 steps): 0, 2, 2, 5, 9, 6 of 20.
- 2000 more steps of the VLM and the expert's final layer (configs/sim_pointvla.py:control, 21 min) give
  35/50 (70%) at the training height and 132/200 over seeds 900000-900199: the shipped export.
  Resuming this run on a 5000-step schedule instead gave 7/20 and 5/20 at steps 3500 and 4000.
- `:insertion` (50 Insertion demos, session 7): 0/50 after 3000 steps (43 min, shared cores), and 0/50
  after 2000 more steps of configs/sim_pointvla.py:insertion,control, which lifts both objects in 7/50;
  configs/sim_state.py:insertion (poses, no images) completes 12/50: the gap is perception.

Why each choice (measured unless said otherwise):
- The expert predicts the clean chunk (`prediction_type="sample"`). With DexVLA's ε, every session-4 run
  was 0/20 at every export up to 2000 steps; its chunks were no better than the t=90 estimate.
- The top camera alone. The wrist cameras would triple the vision tokens; `:three_cameras` is the
  sessions 3-4 layout.
- Batch 32 with a cosine decay over 3000 steps, 50 demos.
- float32: `:bf16` was slower on these CPUs.
- Chunk execution of 25 steps: temporal ensembling gave 19/50 against 17/50.

Overrides that matter: --config.data.datasets.main.path (another make_demos output), --config.num_steps,
--config.eval.sim.variants, --config.eval.sim.platform_heights, --config.eval.sim.tasks, and
--config.eval.sim.video=true (an mp4 per episode).
Sizes: the top camera at 84x112 (12 merged patches), a 2-layer 128-wide LM, an 8-block 128-wide ScaleDP,
chunk 50; 3.2M parameters.
"""

import ml_collections

from configs import tiny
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
      smoke          the CI-sized variant (tests/test_sim_smoke.py): the top camera at 48x64, a 2-block
                     64-wide expert, chunk 10, batch 2, 3 steps, one 20-step episode; for make_demos data
                     made with `--cameras top --image-size 48 64 --num-points 256`
    """
    options = [option for option in (arg or "").split(",") if option]
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"configs/sim_2d.py: unknown options {unknown}; known: {OPTIONS} (comma-separated)")
    if "top" in options and "three_cameras" in options:
        raise ValueError("configs/sim_2d.py: `top` and `three_cameras` exclude each other")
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
    # steps (where the condition alone decides the chunk) too slowly; docs/sim_experiment.md, session 5.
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
    # the models of docs/sim_experiment.md were trained so.
    config.data.normalization.state = "min_max"
    config.data.val_fraction = 0.1  # 5 of 50 episodes held out: the skip-block tool's split
    config.data.shuffle_buffer_size = 2000

    config.optimizer.learning_rate = 3e-4
    config.optimizer.warmup_steps = 100
    config.optimizer.decay = "cosine"
    # From scratch, not DexVLA's stage 2 (configs/pointvla.py): ScaleDP's configure_optimizers values,
    # those of the runs in docs/sim_experiment.md.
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
    # The platforms and the photo are TransferCube's 3D-only tests (docs/sim_experiment.md).
    config.eval.sim.variants = ("standard",)


def _shrink_for_smoke_test(config: ml_collections.ConfigDict) -> None:
    config.workdir = "/tmp/pointvla_sim_smoke"
    config.num_steps, config.batch_size, config.log_every = 3, 2, 1
    config.checkpoint_every, config.eval_every = 3, 0
    config.export.every = 0
    config.data.val_fraction = 0.0
    config.data.point_cloud.num_points = 256
    config.data.shuffle_buffer_size = 64
    expert = config.model.expert
    expert.depth, expert.width, expert.num_heads, expert.horizon = 2, 64, 4, 10
    expert.combine_hidden_dim = 64
    config.processor.camera_sizes = ml_collections.ConfigDict({"top": (56, 56)})
    config.eval.sim.image_size = (48, 64)
    config.eval.sim.tasks = ("transfer_cube",)
    config.eval.sim.variants = ("standard",)
    config.eval.sim.max_steps = 20
    config.eval.sim.execute_steps = 10
    config.num_episodes = 1
    config.output_dir = "/tmp/sim_eval_smoke"
