"""The 2D baseline: DexVLA stage 2 (Qwen2-VL-2B + ScaleDP_H, images only), everything trainable.

    python -m pointvla_jax.convert dexvla --checkpoint DEXVLA_STAGE1_DIR --out /ckpt/dexvla_stage1
    python train.py --config configs/dexvla_2d.py --config.workdir=/runs/dexvla_2d \
        --config.init_checkpoint=/ckpt/dexvla_stage1 \
        --config.data.datasets.main.path=/data/my_task/1.0.0 --config.processor.path=/ckpt/dexvla_stage1_hf

`processor.path` is the directory with the checkpoint's tokenizer files (tokenizer.json,
chat template, preprocessor_config.json). On a pod slice add
--config.parallel.fsdp=8 (parameters and Adam moments sharded over 8 devices).
Hyper-parameters follow DexVLA's stage-2 script: learning rate 2e-5, constant after a
1% warm-up, bfloat16 compute, chunk 50, AdamW betas 0.9/0.95 and weight decay 1e-3
on kernels (ScaleDP's configure_optimizers).
"""

import ml_collections

from configs import tiny
from pointvla_jax.data.processor import length_buckets_by


def get_config(arg=None):
    config = tiny.get_config()
    config.workdir = "/tmp/dexvla_2d"
    config.num_steps = 20_000
    config.batch_size = 32
    config.checkpoint_every = 5_000
    config.keep_checkpoints = 4
    config.log_every = 50
    config.eval_every = 1_000
    config.val_batches = 20

    horizon = ml_collections.FieldReference(50)
    config.model.vlm.text = dict(hidden_size=1536, intermediate_size=8960, num_hidden_layers=28,
                                 num_attention_heads=12, num_key_value_heads=2, mrope_section=(16, 24, 24),
                                 rope_theta=1_000_000.0, max_position_embeddings=32768, vocab_size=151936)
    config.model.vlm.vision = dict(depth=32, embed_dim=1280, num_heads=16, mlp_ratio=4.0)
    config.model.expert = ml_collections.ConfigDict(dict(
        depth=32, width=1280, num_heads=16, action_dim=14, state_dim=14, horizon=horizon, inject_blocks=(),
        point_dim=3, dtype="bfloat16"))
    config.model.max_reasoning_tokens = 60
    config.model.vlm_dtype = "bfloat16"

    cameras = ("cam_high", "cam_left_wrist", "cam_right_wrist")
    # DexVLA's 320x240 images, rounded to the 28-pixel grid of Qwen2-VL's merged patches.
    config.processor.path = ""  # set to the checkpoint's tokenizer directory
    config.processor.camera_sizes = {camera: (252, 336) for camera in cameras}
    # A DexVLA-size sample is ~380 tokens: 3 cameras x 108 image tokens (252/14 * 336/14 / 4), the
    # chat template, instruction and reasoning answer. Batches pad to the smallest bucket that fits.
    config.processor.max_length = 512
    config.processor.length_buckets = length_buckets_by(128, 512)
    config.data.cameras = cameras
    config.data.image_size = (252, 336)
    config.data.chunk_size = horizon
    config.data.point_cloud.num_points = 1024
    config.data.point_cloud.crop_low = (-1.0, -1.0, -0.1)
    config.data.point_cloud.crop_high = (1.0, 1.0, 1.0)
    config.data.val_fraction = 0.05
    config.data.shuffle_buffer_size = 1000

    config.optimizer.learning_rate = 2e-5
    config.optimizer.warmup_steps = config.num_steps // 100
    config.optimizer.decay = "constant"
    config.optimizer.clip_grad_norm = 1.0
    config.freeze = "none"
    config.export.dtype = "bfloat16"
    # In the simulator (eval.py --config.eval.mode=sim) the ALOHA cameras render DexVLA's three views.
    config.eval.sim.cameras = ml_collections.ConfigDict(
        {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"})
    config.eval.sim.image_size = (240, 320)
    config.eval.reasoning = True
    return config
