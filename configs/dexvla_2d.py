"""The 2D baseline: DexVLA stage 2 (Qwen2-VL-2B + ScaleDP_H, images only), everything trainable.

    python -m pointvla_jax.convert dexvla --checkpoint DEXVLA_STAGE1_DIR --out /ckpt/dexvla_stage1
    python train.py --config configs/dexvla_2d.py --config.workdir=/runs/dexvla_2d \
        --config.init_checkpoint=/ckpt/dexvla_stage1 \
        --config.data.datasets.main.path=/data/my_task/1.0.0 --config.processor.path=/ckpt/dexvla_stage1_hf

`processor.path` is the directory with the checkpoint's tokenizer files (tokenizer.json,
chat template, preprocessor_config.json). On a pod slice add
--config.parallel.fsdp=8 (parameters and Adam moments sharded over 8 devices).
configs/pointvla.py with the point branch removed: the same sizes and DexVLA stage-2
hyper-parameters (learning rate 2e-5, constant after a 1% warm-up, bfloat16 compute, chunk 50,
AdamW betas 0.9/0.95 and weight decay 1e-3 on kernels).
"""

from configs import pointvla


def get_config(arg=None):
    del arg
    config = pointvla.get_config()
    config.workdir = "/tmp/dexvla_2d"
    config.init_checkpoint = ""
    config.model.expert.inject_blocks = ()
    config.freeze = "none"
    return config
