"""PointVLA with the paper's settings: the DexVLA expert frozen except its final layer, the point
encoder and 5 injectors (blocks 11-15, from the skip-block analysis) and the VLM trained, chunk 50,
DexVLA's stage-2 hyper-parameters, starting from a converted DexVLA checkpoint:

    python -m pointvla_jax.convert dexvla --checkpoint DEXVLA_STAGE1_DIR --out /ckpt/dexvla_stage1
    python train.py --config configs/pointvla.py:/ckpt/dexvla_stage1 --config.workdir=/runs/pointvla \
        --config.data.datasets.main.path=/data/my_3d_task/1.0.0 --config.processor.path=/ckpt/dexvla_stage1_hf

The argument after the colon is `init_checkpoint` (a `convert dexvla` output or a 2D export of
configs/dexvla_2d.py) and/or one recipe, comma-separated (`configs/pointvla.py:/ckpt/dexvla_stage1,lora`;
`configs/pointvla.py:lora` alone for a dry run):

  (none)       the expert frozen except its final layer; the VLM, the fusion, the point encoder and the
               injectors trained (the paper's real-robot runs, which teach the VLM new instructions)
  inject_only  the paper's PointVLA stage: the VLM, the fusion and the expert frozen except the expert's
               final layer; the point encoder and the injectors trained. No backward pass reaches the VLM.
  lora         inject_only + LoRA rank 16 (alpha 16) on every attention and MLP projection of the LM
  full         DexVLA stage 2: everything trained (float32 master weights and moments for all 3.2 B)

Frozen leaves are stored in bfloat16 (`frozen_param_dtype`; the bf16 compute rounds them so anyway) and
carry no optimizer state; trained ones keep float32 weights and moments. One device, remat "dots"
(the default), sequence bucket 384, CPU dry runs of 2026-12-23 on a shared 2-core AMD EPYC (XLA's memory
analysis; XLA:CPU's memory-minimising scheduler for the frozen-VLM two; docs/scaling.md, "One-GPU fine-tuning"):

  inject_only  batch 8:  8.89 GiB (frozen 5.92, trained 0.10, Adam 0.20, temp 2.63), 25.0 TFLOPs per step
  lora         batch 8: 16.07 GiB (frozen 5.92, trained 0.17, Adam 0.33, temp 9.61), 34.7 TFLOPs per step
  full         batch 4: 54.17 GiB (frozen 0, trained 11.93, Adam 23.86, temp 18.36), 38.4 TFLOPs per step
Add --config.device_memory_gib=24 to a dry run to be told whether a plan fits and what to change.

Overrides that matter: --config.model.expert.inject_blocks (the blocks
`python -m pointvla_jax.cli.skip_blocks` recommends), --config.data.point_cloud.crop_low/crop_high
(the workspace box), --config.parallel.fsdp.

This is the base of every config: configs/dexvla_2d.py drops the point branch, configs/tiny.py
shrinks the sizes (and configs/sim_*.py build on tiny). Each quantity is set once:
`model.expert.horizon` is also `data.chunk_size`, `model.expert.point_dim` also
`data.point_cloud.point_dim`, and the cameras of `processor.camera_sizes` are `data.cameras`
(`pointvla_jax.cli.config.tie_config_keys`); override the first and the other follows.

Hyper-parameters are DexVLA's stage 2, which the paper (§4) says PointVLA trains with: from
DexVLA's scripts/stage2_train.sh, learning rate 2e-5, constant after a 1% warm-up
(`--warmup_ratio 0.01 --lr_scheduler_type constant`), weight decay 0 (`--weight_decay 0.`), bfloat16,
12 samples per device on 8 GPUs (a global batch of 96; here 32, pass --config.batch_size=96 to match);
AdamW betas 0.9/0.98 from the TrainingArguments defaults of its train_vla.py (its eps 1e-7 against
optax's 1e-8 and the batch are what differs) and gradient clipping at 1.0 (the HF Trainer's default).
ScaleDP's own configure_optimizers (betas 0.9/0.95, weight decay 1e-3) is not what DexVLA's trainer
calls. Stage 3 (scripts/stage3_train.sh) differs only by a cosine decay after a 0.1% warm-up.
`processor.path` is the directory with the checkpoint's tokenizer files
(tokenizer.json, chat template, preprocessor_config.json).
"""

import ml_collections

from pointvla_jax.cli.config import parse_config_arg, reference_config, tie_config_keys
from pointvla_jax.data.processor import length_buckets_by

CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")
RECIPES = ("inject_only", "lora", "full")
# The paper's PointVLA stage: only the point branch and the expert's final layer learn.
INJECT_ONLY_TRAINABLE = ("expert/injector/*", "expert/final_layer/*")
LORA_TRAINABLE = ("vlm/*lora_*",)


def apply_recipe(config: ml_collections.ConfigDict, recipe: str | None) -> ml_collections.ConfigDict:
    """Sets the freeze, LoRA and storage keys of `recipe` (RECIPES, or None for the default) on `config`."""
    if recipe is None:
        return config
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; known: {RECIPES}")
    del config["freeze"]  # a preset name by default; a section of globs for the frozen-VLM recipes
    if recipe == "full":
        config.freeze = "none"
        return config
    trainable = INJECT_ONLY_TRAINABLE + (LORA_TRAINABLE if recipe == "lora" else ())
    config.freeze = ml_collections.ConfigDict(dict(frozen=("*",), trainable=trainable))
    if recipe == "lora":
        config.model.lora_rank, config.model.lora_alpha = 16, 16.0
    return config


def get_config(arg=None):
    recipes, init_checkpoint = parse_config_arg(arg, "configs/pointvla.py", RECIPES, path="init_checkpoint",
                                                exclusive=[(a, b) for i, a in enumerate(RECIPES)
                                                           for b in RECIPES[i + 1:]])
    config = reference_config()  # every section's keys with their defaults, the eval keys among them
    config.workdir = "/tmp/pointvla"
    config.init_checkpoint = init_checkpoint or ""
    config.num_steps = 20_000
    config.batch_size = 32  # global, over all devices and hosts
    config.seed = 0
    config.checkpoint_every = 5_000
    config.keep_checkpoints = 4
    config.log_every = 50
    config.eval_every = 1_000  # 0: no validation
    config.val_batches = 20
    config.use_reasoning = True  # train the LM on "<reasoning>Next action:" answers
    config.stop_after_steps = 0  # stop (with a checkpoint) after this many steps in this process; 0: never

    # Qwen2-VL-2B and ScaleDP_H (~1B).
    model = config.model
    model.vlm.text = dict(hidden_size=1536, intermediate_size=8960, num_hidden_layers=28, num_attention_heads=12,
                          num_key_value_heads=2, mrope_section=(16, 24, 24), rope_theta=1_000_000.0,
                          max_position_embeddings=32768, vocab_size=151936)
    model.vlm.vision = dict(depth=32, embed_dim=1280, num_heads=16, mlp_ratio=4.0)
    model.vlm.tie_word_embeddings = True
    model.expert = dict(depth=32, width=1280, num_heads=16, action_dim=14, state_dim=14, horizon=50,
                        inject_blocks=(11, 12, 13, 14, 15), point_dim=3, combine_hidden_dim=1024,
                        point_hidden_dim=128, point_out_dim=128, injector_bottleneck_dim=32, dtype="bfloat16",
                        prediction_type="epsilon")  # DexVLA's checkpoints predict the noise
    model.using_film = True
    model.llm_loss_weight = 1.0
    model.max_reasoning_tokens = 256
    model.vlm_dtype = "bfloat16"  # bf16 compute, float32 master weights
    model.vision_per_row = True  # every row has the same cameras: attend within rows only
    # Rematerialisation of the ViT blocks, LM layers and expert blocks: "none", "full" (recompute each block in
    # the backward pass) or "dots" (keep its matmul outputs); same numbers, less memory (docs/scaling.md).
    # "dots" by default: DexVLA's 12 samples per device need it to fit 40 GiB on 8 devices (docs/scaling.md).
    model.remat = "dots"
    model.attention = "xla"  # or "dot_product_attention" (jax.nn.dot_product_attention, JAX's kernel choice)

    # DexVLA's 320x240 images, rounded to the 28-pixel grid of Qwen2-VL's merged patches.
    config.processor.path = ""  # set to the checkpoint's tokenizer directory ("": a tiny one trained on the data)
    config.processor.camera_sizes = ml_collections.ConfigDict({camera: (252, 336) for camera in CAMERAS})
    # A DexVLA-size sample is ~380 tokens: 3 cameras x 108 image tokens ((252/14)(336/14)/4), the chat
    # template, the instruction and the reasoning answer. Each batch pads to the smallest bucket that fits.
    config.processor.max_length = 512
    config.processor.length_buckets = length_buckets_by(128, 512)
    config.processor.tiny_vocab_size = 512  # >= 271: the byte alphabet and the special tokens, then merges

    tie_config_keys(config)  # data.chunk_size, point_dim, cameras, batch_size, seed follow their sources
    config.data.image_size = (252, 336)
    config.data.point_cloud.num_points = 1024
    config.data.point_cloud.crop_low = (-1.0, -1.0, -0.1)
    config.data.point_cloud.crop_high = (1.0, 1.0, 1.0)
    config.data.val_fraction = 0.05
    config.data.shuffle_buffer_size = 1000

    opt = config.optimizer
    opt.learning_rate = 2e-5
    opt.warmup_steps = config.get_ref("num_steps") // 100  # 1%, of the num_steps given
    opt.decay = "constant"  # DexVLA stage 2 (stage2_train.sh); its stage 3 is "cosine"
    opt.b1, opt.b2, opt.weight_decay = 0.9, 0.98, 0.0  # train_vla.py's TrainingArguments; --weight_decay 0.
    opt.clip_grad_norm = 1.0
    config.freeze = "pointvla"  # the expert frozen except final_layer; "none": everything trained
    config.frozen_param_dtype = "bfloat16"  # frozen leaves' storage; trained ones stay float32
    config.parallel = ml_collections.ConfigDict(dict(mode="jit", fsdp=1, grad_accum_steps=1))
    config.export = ml_collections.ConfigDict(dict(enabled=True, dtype="bfloat16", every=0, merge_lora=True))

    # Evaluation (eval.py): the keys of pointvla_jax/eval/config.py. In the simulator
    # (--config.eval.mode=sim) the ALOHA cameras render DexVLA's three views.
    config.eval.sim.cameras = ml_collections.ConfigDict(
        {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"})
    config.eval.sim.image_size = (240, 320)
    config.eval.reasoning = True
    return apply_recipe(config, next(iter(recipes), None))
