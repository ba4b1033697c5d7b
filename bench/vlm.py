"""Benchmark: Qwen2-VL prefill of a 3-image prompt and greedy-decoding tokens/s, ours (jit) vs transformers.

Both run in this process on the same random weights (a mid-size config built with
transformers' `Qwen2VLConfig`, saved with `save_pretrained`, loaded with
`load_qwen2_vl`), float32 on CPU. Ours as the `Policy` runs it: the prefill on params in the
inference layout (`prepare_inference_params`, made once; a Policy without reasoning), decoding on
the plain tree (a reasoning Policy keeps it: one-row matmuls run slower in that layout); each is
also timed the other way.
Each number is the median of `--runs` timed runs after one warm-up (which also compiles
ours); the runs of all measurements alternate. Decoding speed is measured as
(new_tokens - 1) / (time(generate new_tokens) - time(generate 1 token)), so the
prefill cancels out.

    python bench/vlm.py                      # table on stdout, JSON in bench/results/vlm.json
    python bench/vlm.py --runs 7 --new-tokens 64 --image 224 224
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _config(args):
    from transformers import Qwen2VLConfig

    head_dim = args.hidden // args.heads
    section = [head_dim // 8, 3 * head_dim // 16, 3 * head_dim // 16]
    section[0] += head_dim // 2 - sum(section)
    return Qwen2VLConfig(
        text_config=dict(vocab_size=args.vocab, hidden_size=args.hidden,
                         intermediate_size=args.intermediate or args.hidden * 11 // 4,
                         num_hidden_layers=args.layers, num_attention_heads=args.heads,
                         num_key_value_heads=args.kv_heads,
                         max_position_embeddings=4096, bos_token_id=0, eos_token_id=args.vocab - 5,
                         pad_token_id=0, rope_parameters=dict(rope_type="default", rope_theta=1e6,
                                                                            mrope_section=section)),
        vision_config=dict(depth=args.vision_layers, embed_dim=args.vision_width, hidden_size=args.hidden,
                           num_heads=args.vision_heads or args.vision_width // 64, mlp_ratio=4),
        image_token_id=args.vocab - 1, video_token_id=args.vocab - 2, vision_start_token_id=args.vocab - 3,
        vision_end_token_id=args.vocab - 4)


def _inputs(args, config):
    rng = np.random.default_rng(0)
    gh, gw = args.image[0] // 14, args.image[1] // 14
    ids = list(rng.integers(0, args.vocab - 10, 12))
    for _ in range(3):  # three cameras
        ids += [config.vision_start_token_id] + [config.image_token_id] * (gh * gw // 4) + [config.vision_end_token_id]
    ids += list(rng.integers(0, args.vocab - 10, 20))
    ids = np.array([ids], np.int64)
    grid = np.array([[1, gh, gw]] * 3, np.int64)
    pixels = rng.standard_normal((3 * gh * gw, 3 * 2 * 14 * 14)).astype(np.float32)
    return ids, np.ones_like(ids), pixels, grid


def _interleaved_medians(fns: dict, runs: int) -> dict:
    """Median seconds per function; one warm-up each (compiles ours), then the runs alternate
    between the functions so that load from other processes hits both sides alike."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(runs):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layers", type=int, default=8)
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--kv-heads", type=int, default=2)
    parser.add_argument("--intermediate", type=int, default=0, help="the LM's MLP width (0: hidden * 11 / 4)")
    parser.add_argument("--vocab", type=int, default=8192)
    parser.add_argument("--vision-layers", type=int, default=8)
    parser.add_argument("--vision-width", type=int, default=256)
    parser.add_argument("--vision-heads", type=int, default=0, help="0: vision width / 64")
    parser.add_argument("--image", type=int, nargs=2, default=(224, 224), metavar=("H", "W"))
    parser.add_argument("--new-tokens", type=int, default=32)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "vlm.json"))
    args = parser.parse_args(argv)
    if args.runs < 5:
        parser.error("--runs must be at least 5")

    import torch
    from transformers import Qwen2VLForConditionalGeneration

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine import describe_machine, machine_line

    from pointvla_jax.convert import load_qwen2_vl
    from pointvla_jax.models.inference_layout import flax_params, prepare_inference_params
    from pointvla_jax.models.qwen2_vl import greedy_generate

    config = _config(args)
    torch.manual_seed(0)
    model = Qwen2VLForConditionalGeneration(config).eval()
    with tempfile.TemporaryDirectory() as tmp:
        model.save_pretrained(tmp)
        vlm, params = load_qwen2_vl(tmp)
    ids, mask, pixels, grid = _inputs(args, config)
    t_ids, t_mask, t_pix, t_grid = map(torch.tensor, (ids, mask, pixels, grid))
    t_types = (t_ids == config.image_token_id).long()
    j_inputs = tuple(jnp.asarray(x) for x in (ids, mask, pixels, grid))

    # The prefill on the params in the inference layout, made once (`prepare_inference_params`).
    prepared = prepare_inference_params(params)
    # The last position's logits only, as transformers' `logits_to_keep=1` (a sliced full-logits matrix is
    # still computed whole: (L, vocab) instead of (1, vocab)).
    def last_logits(module, *inputs):
        return module.head(module(*inputs)[:, -1])

    prefill_jit = jax.jit(lambda p, *x: vlm.apply({"params": flax_params(p)}, *x, method=last_logits))

    def ours_prefill(p=prepared):
        prefill_jit(p, *j_inputs).block_until_ready()

    # Each image's patches attending alone, as transformers' vision attention does (it splits at cu_seqlens);
    # ours does that with `vision_per_image` (equal image sizes), else one block-diagonal masked attention.
    per_image = vlm.clone(vision_per_image=True)
    prefill_per_image_jit = jax.jit(
        lambda p, *x: per_image.apply({"params": flax_params(p)}, *x, method=last_logits))
    np.testing.assert_allclose(np.asarray(prefill_per_image_jit(prepared, *j_inputs)),
                               np.asarray(prefill_jit(prepared, *j_inputs)), rtol=1e-4, atol=1e-4)

    def ours_prefill_per_image():
        prefill_per_image_jit(prepared, *j_inputs).block_until_ready()

    def hf_prefill():
        with torch.no_grad():
            model(input_ids=t_ids, attention_mask=t_mask, pixel_values=t_pix, image_grid_thw=t_grid,
                  mm_token_type_ids=t_types, logits_to_keep=1)

    def ours_generate(n, p=params):  # a reasoning Policy decodes on the plain tree (module docstring)
        return lambda: greedy_generate(vlm, p, *j_inputs, max_new_tokens=n, eos_token_id=(-1,),
                                       pad_token_id=0).tokens.block_until_ready()

    def hf_generate(n):
        def run():
            with torch.no_grad():
                model.generate(input_ids=t_ids, attention_mask=t_mask, pixel_values=t_pix, image_grid_thw=t_grid,
                               mm_token_type_ids=t_types, do_sample=False, max_new_tokens=n, min_new_tokens=n,
                               pad_token_id=0)
        return run

    n = args.new_tokens
    medians = _interleaved_medians({
        ("ours_jax_jit", "prefill_s"): ours_prefill, ("transformers_torch", "prefill_s"): hf_prefill,
        ("ours_jax_jit", "prefill_plain_params_s"): lambda: ours_prefill(params),
        ("ours_jax_jit", "prefill_vision_per_image_s"): ours_prefill_per_image,
        ("ours_jax_jit", "generate_1_s"): ours_generate(1), ("transformers_torch", "generate_1_s"): hf_generate(1),
        ("ours_jax_jit", "generate_n_s"): ours_generate(n), ("transformers_torch", "generate_n_s"): hf_generate(n),
        ("ours_jax_jit", "generate_1_inference_layout_s"): ours_generate(1, prepared),
        ("ours_jax_jit", "generate_n_inference_layout_s"): ours_generate(n, prepared),
    }, args.runs)
    results = {}
    for (name, metric), value in medians.items():
        results.setdefault(name, {})[metric] = value
    for r in results.values():
        r["decode_tokens_per_s"] = (n - 1) / max(r["generate_n_s"] - r["generate_1_s"], 1e-9)
    ours = results["ours_jax_jit"]
    ours["decode_tokens_per_s_inference_layout"] = (n - 1) / max(
        ours["generate_n_inference_layout_s"] - ours["generate_1_inference_layout_s"], 1e-9)
    ours, hf = results["ours_jax_jit"], results["transformers_torch"]
    ratios = dict(prefill_speedup=hf["prefill_s"] / ours["prefill_s"],
                  prefill_speedup_vision_per_image=hf["prefill_s"] / ours["prefill_vision_per_image_s"],
                  decode_speedup=ours["decode_tokens_per_s"] / hf["decode_tokens_per_s"])
    report = dict(config=vars(args) | {"image": list(args.image)}, prompt_tokens=int(ids.shape[1]),
                  image_patches=int(pixels.shape[0]), results=results, ratios=ratios,
                  jax_backend=jax.default_backend(), jax_devices=[str(d) for d in jax.devices()],
                  torch_threads=torch.get_num_threads(), cpu_count=os.cpu_count(), machine=describe_machine())
    print(machine_line(report["machine"]))
    print(f"Qwen2-VL bench: {args.layers}L x {args.hidden} LM, {args.vision_layers}L x {args.vision_width} ViT, "
          f"3 images {args.image[0]}x{args.image[1]} ({pixels.shape[0]} patches), prompt {ids.shape[1]} tokens, "
          f"{n} new tokens, median of {args.runs}; jax on {jax.default_backend()}, "
          f"torch {torch.get_num_threads()} threads")
    print(f"| {'':20} | prefill (ms) | decode (tokens/s) |")
    print(f"|{'-' * 22}|--------------|-------------------|")
    for name, r in results.items():
        print(f"| {name:20} | {r['prefill_s'] * 1e3:12.1f} | {r['decode_tokens_per_s']:17.1f} |")
    print(f"| {'ours, plain params':20} | {ours['prefill_plain_params_s'] * 1e3:12.1f} | {'':17} |")
    print(f"| {'ours, inference lay.':20} | {ours['prefill_s'] * 1e3:12.1f} | "
          f"{ours['decode_tokens_per_s_inference_layout']:17.1f} |")
    print(f"| {'ours, per-image ViT':20} | {ours['prefill_vision_per_image_s'] * 1e3:12.1f} | {'':17} |")
    print(f"| {'ours / transformers':20} | {ratios['prefill_speedup']:11.2f}x | {ratios['decode_speedup']:16.2f}x |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
