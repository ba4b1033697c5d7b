"""Tiny PointVLA that trains on 2 CPU cores in about a second per step; the tests and the quick start use it.

    python -m pointvla_jax.data.synthetic --output /tmp/pointvla_data --episodes 16
    python train.py --config configs/tiny.py --config.workdir=/tmp/pointvla_tiny \
        --config.data.datasets.main.path=/tmp/pointvla_data/synthetic_lift/1.0.0

Evaluate its export (closed loop in the simulator, or --config.eval.mode=offline on the val split):

    python eval.py --config configs/tiny.py --config.checkpoint=/tmp/pointvla_tiny/export \
        --config.num_episodes=1 --config.eval.sim.tasks="('transfer_cube',)" --config.eval.sim.max_steps=50 \
        --config.output_dir=/tmp/pointvla_tiny_eval

Overrides that matter: --config.num_steps, --config.batch_size, --config.parallel.mode=pmap,
--config.parallel.fsdp=2, --config.parallel.grad_accum_steps=2, --config.freeze=pointvla.
Every training config has the keys of this file (configs/pointvla.py and
configs/dexvla_2d.py change the sizes and hyper-parameters).
"""

import ml_collections

from pointvla_jax.data.pipeline import get_data_config
from pointvla_jax.eval.config import add_eval_keys


def get_config(arg=None):
    config = ml_collections.ConfigDict()
    config.workdir = "/tmp/pointvla_tiny"
    config.num_steps = 20
    config.batch_size = 8  # global, over all devices and hosts
    config.seed = 0
    config.checkpoint_every = 10
    config.keep_checkpoints = 3
    config.log_every = 5
    config.eval_every = 10  # 0: no validation
    config.val_batches = 2
    config.init_checkpoint = ""  # a converted DexVLA or exported directory (convert/dexvla.py layout)
    config.use_reasoning = True  # train the LM on "<reasoning>Next action:" answers
    config.stop_after_steps = 0  # stop (with a checkpoint) after this many steps in this process; 0: never
    config.dry_run = False  # compile the step from shapes, write WORKDIR/dry_run.json, exit (training/dry_run.py)

    horizon = ml_collections.FieldReference(16)
    config.model = ml_collections.ConfigDict()
    config.model.vlm = ml_collections.ConfigDict(dict(
        text=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                  num_key_value_heads=2, mrope_section=(2, 3, 3), rope_theta=10000.0, max_position_embeddings=1024),
        vision=dict(depth=1, embed_dim=32, num_heads=4, mlp_ratio=2.0),
        tie_word_embeddings=True))
    config.model.expert = ml_collections.ConfigDict(dict(
        depth=4, width=64, num_heads=4, action_dim=14, state_dim=14, horizon=horizon, inject_blocks=(2,),
        point_dim=3, combine_hidden_dim=64, point_hidden_dim=32, point_out_dim=32, injector_bottleneck_dim=8,
        dtype="float32"))
    config.model.using_film = True
    config.model.llm_loss_weight = 1.0
    config.model.max_reasoning_tokens = 16
    config.model.vlm_dtype = "float32"  # "bfloat16": bf16 compute, float32 master weights
    config.model.vision_per_row = True  # every row has the same cameras: attend within rows only

    config.processor = ml_collections.ConfigDict(dict(
        path="",  # "" trains a tiny tokenizer on the datasets' texts into workdir/processor
        camera_sizes={"top": (56, 56), "wrist": (28, 28)},
        max_length=160, tiny_vocab_size=256,
        length_buckets=()))  # () pads every batch to max_length; see configs/dexvla_2d.py

    config.data = get_data_config()
    config.data.cameras = ("top", "wrist")
    config.data.image_size = (56, 56)
    config.data.chunk_size = horizon
    config.data.batch_size = config.get_ref("batch_size")
    config.data.seed = config.get_ref("seed")
    config.data.point_cloud.num_points = 256
    config.data.point_cloud.crop_low = (-0.6, -0.6, -0.05)
    config.data.point_cloud.crop_high = (0.6, 0.6, 0.5)
    config.data.val_fraction = 0.15
    config.data.shuffle_buffer_size = 256

    config.optimizer = ml_collections.ConfigDict(dict(
        learning_rate=1e-3, warmup_steps=2, decay="cosine", b1=0.9, b2=0.95, weight_decay=1e-3, clip_grad_norm=1.0))
    config.freeze = "none"  # "pointvla": the expert frozen except final_layer (configs/pointvla.py)
    config.parallel = ml_collections.ConfigDict(dict(mode="jit", fsdp=1, grad_accum_steps=1))
    config.export = ml_collections.ConfigDict(dict(enabled=True, dtype="float32"))

    # Evaluation (eval.py): the keys of pointvla_jax/eval/config.py. In the simulator the tiny
    # policy's two cameras are rendered by the scene's top and left wrist cameras.
    add_eval_keys(config)
    config.eval.sim.cameras = ml_collections.ConfigDict({"top": "top", "wrist": "left_wrist"})
    config.eval.sim.image_size = (56, 56)
    return config
