"""Tiny PointVLA that trains on 2 CPU cores in about a second per step; the tests and the quick start use it.

    python train.py --config configs/tiny.py

trains from scratch on a synthetic dataset that it makes under the workdir (WORKDIR/synthetic_data;
pass --config.data.datasets.main.path=NAME/VERSION for another), and exports to WORKDIR/export.
Evaluate the export (closed loop in the simulator, or --config.eval.mode=offline on the val split):

    python eval.py --config configs/tiny.py --config.checkpoint=/tmp/pointvla_tiny/export \
        --config.num_episodes=1 --config.eval.sim.max_steps=50 --config.output_dir=/tmp/pointvla_tiny_eval

Its tokenizer is trained on the dataset's few texts, so the simulator's instructions take many
tokens: TransferCube's prompt takes 84, Insertion's 110 (both fit max_length=160; add Insertion with
--config.eval.sim.tasks="('transfer_cube','insertion')").

Overrides that matter: --config.num_steps, --config.batch_size, --config.parallel.mode=pmap,
--config.parallel.fsdp=2, --config.parallel.grad_accum_steps=2, --config.freeze=pointvla.
configs/pointvla.py (the paper's settings) with the sizes shrunk: every training config has its keys.
"""

import ml_collections

from configs import pointvla


def get_config(arg=None):
    del arg
    config = pointvla.get_config()
    config.workdir = "/tmp/pointvla_tiny"
    config.init_checkpoint = ""
    config.num_steps = 20
    config.batch_size = 8
    config.checkpoint_every = 10
    config.keep_checkpoints = 3
    config.log_every = 5
    config.eval_every = 10
    config.val_batches = 2

    model = config.model
    model.vlm.text = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                          num_key_value_heads=2, mrope_section=(2, 3, 3), rope_theta=10000.0,
                          max_position_embeddings=1024)
    model.vlm.vision = dict(depth=1, embed_dim=32, num_heads=4, mlp_ratio=2.0)
    expert = model.expert
    expert.depth, expert.width, expert.num_heads = 4, 64, 4
    expert.horizon = 16
    expert.inject_blocks = (2,)
    expert.combine_hidden_dim, expert.point_hidden_dim, expert.point_out_dim = 64, 32, 32
    expert.injector_bottleneck_dim = 8
    expert.dtype = "float32"
    expert.prediction_type = "epsilon"  # DexVLA's; "sample" or "v_prediction" for an expert trained here
    model.max_reasoning_tokens = 16
    model.vlm_dtype = "float32"
    model.remat = "none"  # tiny activations: nothing to save by recomputing them

    config.processor.path = ""  # a tiny tokenizer trained on the datasets' texts into workdir/processor
    config.processor.camera_sizes = ml_collections.ConfigDict({"top": (56, 56), "wrist": (28, 28)})
    config.processor.max_length = 160
    config.processor.length_buckets = ()  # every batch padded to max_length

    config.data.datasets.main.path = ""  # "": train.py makes the synthetic dataset under the workdir
    config.data.image_size = (56, 56)
    config.data.point_cloud.num_points = 256
    config.data.point_cloud.crop_low = (-0.6, -0.6, -0.05)
    config.data.point_cloud.crop_high = (0.6, 0.6, 0.5)
    config.data.val_fraction = 0.15
    config.data.shuffle_buffer_size = 256

    opt = config.optimizer
    opt.learning_rate = 1e-3
    opt.warmup_steps = 2
    opt.decay = "cosine"
    config.freeze = "none"  # "pointvla": the expert frozen except final_layer (configs/pointvla.py)
    config.frozen_param_dtype = "float32"  # frozen leaves as trained (configs/pointvla.py stores them in bf16)
    config.export.dtype = "float32"

    # In the simulator the tiny policy's two cameras are rendered by the scene's top and left wrist cameras.
    config.eval.sim.cameras = ml_collections.ConfigDict({"top": "top", "wrist": "left_wrist"})
    config.eval.sim.image_size = (56, 56)
    config.eval.sim.tasks = ("transfer_cube",)
    return config
