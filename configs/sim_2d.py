"""The sim-sized "pre-trained VLA": a small Qwen2-VL + ScaleDP trained on scripted ALOHA demos, images
only, everything trainable (the 2D baseline of the sim experiment; configs/sim_pointvla.py adds points).

The experiment (2 CPU cores; each training 30-45 minutes):

    # 1. demonstrations: TransferCube + Insertion, 20 each, 3 cameras at 120x160, 1024-point clouds (~10 min)
    python -m pointvla_jax.sim.make_demos --tasks transfer_cube insertion --episodes-per-task 20 \
        --output /tmp/sim_demos
    # 2. the 2D model (writes /tmp/pointvla_sim_2d/export)
    python train.py --config configs/sim_2d.py
    # 3. which blocks of its expert can be skipped (prints --config.model.expert.inject_blocks=(...))
    python -m pointvla_jax.eval.skip_blocks --config configs/sim_2d.py \
        --checkpoint /tmp/pointvla_sim_2d/export --output_dir /tmp/sim_skip_blocks
    # 4. PointVLA from the 2D export, injecting into the recommended blocks
    python train.py --config configs/sim_pointvla.py:/tmp/pointvla_sim_2d/export \
        --config.model.expert.inject_blocks="(6,)"
    # 5. both in closed loop, at the training height, on a 52 mm platform and against the photo
    python eval.py --config configs/sim_2d.py --config.checkpoint=/tmp/pointvla_sim_2d/export \
        --config.num_episodes=20 --config.output_dir=/tmp/sim_eval_2d
    python eval.py --config configs/sim_pointvla.py --config.checkpoint=/tmp/pointvla_sim_pointvla/export \
        --config.num_episodes=20 --config.output_dir=/tmp/sim_eval_pointvla
    # (+ --config.eval.mode=offline: action error on the held-out demos)
    # 6. the table and plot of both
    python -m pointvla_jax.eval.compare 2D=/tmp/sim_eval_2d PointVLA=/tmp/sim_eval_pointvla \
        --output_dir /tmp/sim_compare

The run of these commands and its numbers: docs/sim_experiment.md.

Overrides that matter: --config.data.datasets.main.path (another make_demos output),
--config.num_steps, --config.eval.sim.variants, --config.eval.sim.platform_heights,
--config.eval.sim.video=true (an mp4 per episode). Sizes: 3 cameras at 84x112 (12 merged
patches each), a 2-layer 128-wide LM, an 8-block 128-wide ScaleDP, chunk 50 (3.4M parameters with
sim_pointvla's injector).
Measured on 2 cores with the 40 demos: this config's 3500 steps in 32 min (~30 samples/s), 120
closed-loop episodes of 400 steps (6 scenes x 20) in 3.3 min.
"""

import ml_collections

from configs import tiny
from pointvla_jax.sim.config import DEFAULT_CROP_HIGH, DEFAULT_CROP_LOW

CAMERAS = ("top", "left_wrist", "right_wrist")


def get_config(arg=None):
    del arg
    config = tiny.get_config()
    config.workdir = "/tmp/pointvla_sim_2d"
    config.num_steps = 3500  # 32 min on 2 cores (docs/sim_experiment.md)
    config.batch_size = 16
    config.checkpoint_every = 500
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
    config.model.max_reasoning_tokens = 8

    # make_demos' 120x160 images, resized by the processor (PIL bicubic, in training and in the
    # simulator alike) to the 28-pixel grid at the same aspect ratio.
    config.processor.camera_sizes = ml_collections.ConfigDict({camera: (84, 112) for camera in CAMERAS})
    config.processor.max_length = 256
    config.data.datasets.main.path = "/tmp/sim_demos/aloha_sim_fewshot/1.0.0"
    config.data.image_size = ()  # keep the stored size; the processor resizes
    config.data.point_cloud.num_points = 1024
    config.data.point_cloud.crop_low = DEFAULT_CROP_LOW  # the simulator's workspace box
    config.data.point_cloud.crop_high = DEFAULT_CROP_HIGH
    # Bounded joint ranges: the state goes to [-1, 1] like the actions (DexVLA's default is mean/std);
    # the models of docs/sim_experiment.md were trained so.
    config.data.normalization.state = "min_max"
    config.data.val_fraction = 0.1  # 4 of 40 episodes held out
    config.data.shuffle_buffer_size = 2000

    config.optimizer.learning_rate = 3e-4
    config.optimizer.warmup_steps = 100
    config.optimizer.decay = "cosine"
    config.freeze = "none"

    config.output_dir = "/tmp/sim_eval_2d"
    config.num_episodes = 20
    config.eval.reasoning = False  # the demos carry no reasoning text
    config.eval.offline.frame_stride = 10  # every 10th step of the 4 held-out demos: 160 frames
    config.eval.sim.cameras = ml_collections.ConfigDict({camera: camera for camera in CAMERAS})
    config.eval.sim.image_size = (120, 160)
    config.eval.sim.variants = ("standard", "height", "photo")
    config.eval.sim.tasks = ("transfer_cube", "insertion")
    config.eval.sim.platform_heights = (0.052,)
    config.eval.sim.execution = "chunk"
    config.eval.sim.execute_steps = 25  # 16 queries per 400-step episode
    return config
