"""Transformer blocks of the Mixture-of-Transformers (paper Sec. 2).

Two kinds of block:

* :class:`BackboneBlock`: a pre-norm self-attention block that also returns the
  keys and values it computed, so they can be cached and read by experts.
* :class:`ExpertBlock`: an expert's block. Its tokens (action, noise or query
  tokens) have their own weights; their queries attend to the *cached* keys and
  values of one backbone layer concatenated with their own (GR-3 / pi0 style),
  under a mask over their own tokens (full for the DiT, causal for the critic).
  An optional condition vector modulates the block (DiT's adaLN-Zero, used for
  the flow time).
"""
from __future__ import annotations

import math

import torch
from torch import nn, Tensor

__all__ = ["attend", "BackboneBlock", "ExpertBlock", "ExpertStack", "timestep_embedding"]


def _heads(x: Tensor, num_heads: int) -> Tensor:
    # [B, T, D] -> [B, heads, T, D / heads]
    return x.unflatten(-1, (num_heads, -1)).transpose(-2, -3)


def _merge(x: Tensor) -> Tensor:
    return x.transpose(-2, -3).flatten(-2)


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """Softmax attention; ``mask`` (True = may attend) broadcasts to ``[B, heads, T, S]``.

    Every query needs at least one key it may attend to: a row of ``mask`` with no ``True`` gives NaN
    (the blocks here always keep one: the state token for the backbone, each expert token's own key).

    Written out rather than ``F.scaled_dot_product_attention`` because the latter
    has no vmap batching rule on CPU, and the TorchRL losses vmap the critics
    over their stacked ensemble weights.
    """
    scores = (q @ k.transpose(-1, -2)) * q.shape[-1] ** -0.5
    scores = scores.masked_fill(~mask, float("-inf"))
    return scores.softmax(-1) @ v


def _mlp(d_model: int, ratio: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_model, ratio * d_model), nn.GELU(), nn.Linear(ratio * d_model, d_model))


def timestep_embedding(time: Tensor, dim: int, max_period: float = 1000.0) -> Tensor:
    """Sinusoidal features ``[..., dim]`` of a flow time ``t in [0, 1]`` given as ``[..., 1]``."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=time.device, dtype=time.dtype) / half)
    angles = time * max_period * freqs  # t scaled to the DiT's [0, 1000] range
    return torch.cat([angles.cos(), angles.sin()], -1)


class BackboneBlock(nn.Module):
    """Pre-norm self-attention + MLP over the observation tokens.

    Args:
        d_model (int): token width.
        num_heads (int): attention heads.
        mlp_ratio (int): MLP hidden width over ``d_model``.

    Keyword Args:
        kv_only (bool): only compute keys and values (the last backbone layer:
            nothing reads its output, so it has no projection or MLP weights).
    """

    def __init__(self, d_model: int, num_heads: int, mlp_ratio: int, *, kv_only: bool = False) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.kv_only = kv_only
        self.norm1 = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 2 * d_model if kv_only else 3 * d_model)
        if not kv_only:
            self.proj = nn.Linear(d_model, d_model)
            self.norm2 = nn.LayerNorm(d_model)
            self.mlp = _mlp(d_model, mlp_ratio)

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor | None, Tensor, Tensor]:
        """``x [B, N, D]``, ``mask [B, N]`` (True = real token) -> (``x'``, or None if kv_only; keys, values ``[B, N, D]``)."""
        if self.kv_only:
            k, v = self.qkv(self.norm1(x)).chunk(2, -1)
            return None, k, v
        q, k, v = self.qkv(self.norm1(x)).chunk(3, -1)
        attn = attend(_heads(q, self.num_heads), _heads(k, self.num_heads), _heads(v, self.num_heads), mask[:, None, None, :])
        x = x + self.proj(_merge(attn))
        x = x + self.mlp(self.norm2(x))
        return x, k, v


class ExpertBlock(nn.Module):
    """An expert's block attending to ``[cached backbone KV ; its own KV]``.

    Args:
        d_model (int): token width (the backbone's, so the cached keys fit).
        num_heads (int): attention heads (the backbone's).
        mlp_ratio (int): MLP hidden width over ``d_model``.

    Keyword Args:
        conditioned (bool): adaLN-Zero modulation by a condition vector ``[B, D]``.
    """

    def __init__(self, d_model: int, num_heads: int, mlp_ratio: int, *, conditioned: bool = False) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.conditioned = conditioned
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=not conditioned)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=not conditioned)
        self.mlp = _mlp(d_model, mlp_ratio)
        if conditioned:
            # adaLN-Zero (DiT): shift/scale/gate per sub-block, zero-initialised so
            # every block starts as the identity.
            self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 6 * d_model))
            nn.init.zeros_(self.modulation[-1].weight)
            nn.init.zeros_(self.modulation[-1].bias)

    def forward(
        self,
        x: Tensor,
        context_keys: Tensor,
        context_values: Tensor,
        mask: Tensor,
        cond: Tensor | None = None,
    ) -> Tensor:
        """``x [B, T, D]``; cached ``context_* [B, N, D]``; ``mask [B, T, N + T]`` (True = may attend)."""
        h = self.norm1(x)
        if self.conditioned != (cond is not None):
            raise ValueError(f"ExpertBlock: conditioned={self.conditioned} but cond is {'missing' if cond is None else 'given'}.")
        if self.conditioned:
            shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(cond).unsqueeze(-2).chunk(6, -1)
            h = h * (1 + scale1) + shift1
        q, k, v = self.qkv(h).chunk(3, -1)
        keys = torch.cat([context_keys, k], -2)
        values = torch.cat([context_values, v], -2)
        attn = attend(_heads(q, self.num_heads), _heads(keys, self.num_heads), _heads(values, self.num_heads), mask[:, None])
        out = self.proj(_merge(attn))
        if self.conditioned:
            x = x + gate1 * out
            x = x + gate2 * self.mlp(self.norm2(x) * (1 + scale2) + shift2)
        else:
            x = x + out
            x = x + self.mlp(self.norm2(x))
        return x


class ExpertStack(nn.Module):
    """One :class:`ExpertBlock` per cached backbone layer, then a final norm.

    Block ``l`` reads the cached keys/values of the ``l``-th layer of the
    backbone's latter half.

    Args:
        d_model (int): token width.
        num_heads (int): attention heads.
        num_layers (int): number of cached backbone layers.
        mlp_ratio (int): MLP hidden width over ``d_model``.

    Keyword Args:
        conditioned (bool): adaLN-Zero conditioning (also on the final norm).
    """

    def __init__(self, d_model: int, num_heads: int, num_layers: int, mlp_ratio: int, *, conditioned: bool = False) -> None:
        super().__init__()
        self.num_layers = num_layers
        self.conditioned = conditioned
        self.blocks = nn.ModuleList(
            ExpertBlock(d_model, num_heads, mlp_ratio, conditioned=conditioned) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(d_model, elementwise_affine=not conditioned)
        if conditioned:
            self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
            nn.init.zeros_(self.final_modulation[-1].weight)
            nn.init.zeros_(self.final_modulation[-1].bias)

    def forward(
        self,
        x: Tensor,
        keys: Tensor,
        values: Tensor,
        context_mask: Tensor,
        self_mask: Tensor,
        cond: Tensor | None = None,
    ) -> Tensor:
        """``x [B, T, D]``, ``keys/values [B, L, N, D]``, ``context_mask [B, N]``, ``self_mask [T, T]`` -> ``[B, T, D]``."""
        if keys.shape[-3] != self.num_layers:
            raise ValueError(
                f"ExpertStack: expected cached keys of {self.num_layers} backbone layers, got {keys.shape[-3]} "
                f"(shape {list(keys.shape)})."
            )
        batch, tokens = x.shape[0], x.shape[-2]
        mask = torch.cat(
            [
                context_mask[:, None, :].expand(batch, tokens, context_mask.shape[-1]),
                self_mask.expand(batch, tokens, tokens),
            ],
            -1,
        )
        for layer, block in enumerate(self.blocks):
            x = block(x, keys[:, layer], values[:, layer], mask, cond)
        x = self.norm(x)
        if self.conditioned:
            shift, scale = self.final_modulation(cond).unsqueeze(-2).chunk(2, -1)
            x = x * (1 + scale) + shift
        return x
