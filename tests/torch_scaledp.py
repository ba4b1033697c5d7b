"""A PyTorch ScaleDP with DexVLA's parameter names and forward semantics: the oracle of the parity tests.

It follows DexVLA's `policy_heads/models/transformer_diffusion/modeling_scaledp.py`
(timm's Mlp and attention, adaLN-Zero blocks, the bfloat16 timestep
frequencies), written here so the tests depend on torch alone. Unlike DexVLA
it keeps the module in float32 and casts the bfloat16 timestep embedding back
to the weights' dtype (DexVLA runs the whole head in bfloat16).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def dexvla_timestep_embedding(t: torch.Tensor, dim: int = 256, max_period: float = 10000.0) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(start=0, end=half, dtype=torch.bfloat16) / half)
    args = t[:, None].float() * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1).to(dtype=torch.bfloat16)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        batch, length, width = x.shape
        qkv = self.qkv(x).reshape(batch, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(batch, length, width))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class Block(nn.Module):
    def __init__(self, width: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(width, num_heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(width, int(width * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width, bias=True))

    def forward(self, x, c):
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_modulation(c).chunk(6, dim=1)
        x = x + gate_msa.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift_msa, scale_msa))
        return x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))


class FinalLayer(nn.Module):
    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(width, out_dim, bias=True)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width, bias=True))

    def forward(self, x, c):
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


class TimestepEmbedder(nn.Module):
    def __init__(self, width: int, frequency_dim: int = 256):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, t):
        embedding = dexvla_timestep_embedding(t, self.frequency_dim)
        return self.mlp(embedding.to(self.mlp[0].weight.dtype))


class TorchScaleDP(nn.Module):
    """DexVLA's ScaleDP: `model_forward(x, t, cond, state)` returns ε̂; `sample` is DexVLA's inference loop."""

    def __init__(self, depth, width, num_heads, action_dim, state_dim, cond_dim, horizon, mlp_ratio=4.0,
                 combine_hidden=1024):
        super().__init__()
        self.combine = nn.Sequential(nn.Linear(cond_dim + state_dim, combine_hidden), nn.ReLU(),
                                     nn.Linear(combine_hidden, combine_hidden), nn.ReLU(),
                                     nn.Linear(combine_hidden, cond_dim))
        self.x_embedder = nn.Linear(action_dim, width)
        self.t_embedder = TimestepEmbedder(width)
        self.cond_obs_emb = nn.Linear(cond_dim, width)
        self.pos_embed = nn.Parameter(torch.zeros(1, horizon, width))
        self.blocks = nn.ModuleList([Block(width, num_heads, mlp_ratio) for _ in range(depth)])
        self.final_layer = FinalLayer(width, action_dim)
        self.horizon, self.action_dim = horizon, action_dim

    def model_forward(self, x, t, cond, state, skip_blocks=()):
        global_cond = self.combine(torch.cat([cond, state], dim=-1))
        if not torch.is_tensor(t) or t.ndim == 0:
            t = torch.as_tensor(t).reshape(1)
        t = t.expand(x.shape[0])
        x = self.x_embedder(x) + self.pos_embed
        c = self.t_embedder(t) + self.cond_obs_emb(global_cond)
        for index, block in enumerate(self.blocks):
            if index not in skip_blocks:
                x = block(x, c)
        return self.final_layer(x, c)

    @torch.no_grad()
    def sample(self, scheduler, noise, cond, state, num_inference_steps=10):
        scheduler.set_timesteps(num_inference_steps)
        action = noise
        for k in scheduler.timesteps:
            eps = self.model_forward(action, k, cond, state)
            action = scheduler.step(model_output=eps, timestep=k, sample=action).prev_sample
        return action


def randomize_(module: nn.Module, seed: int, scale: float = 0.3) -> nn.Module:
    """Non-zero random weights everywhere (DexVLA's zero adaLN init would hide bugs)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in module.parameters():
            fan_in = param.shape[-1] if param.ndim > 1 else 16
            param.copy_(torch.randn(param.shape, generator=generator) * scale / math.sqrt(fan_in) * 2)
    return module
