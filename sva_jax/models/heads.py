"""Diffusion heads of SVA / UVA.

* :class:`MLPAdaLNHead`: a per-item epsilon predictor (MAR's "SimpleMLPAdaLN").
  The condition vector (a decoder token, or an action feature) plus the
  timestep embedding modulates residual MLP blocks through AdaLN
  (shift, scale, gate). Gates and the output layer start at zero, so every
  block starts as the identity and the head starts by predicting eps = 0.
* :class:`ActionFeatures`: UVA's action decoder trunk. Per future frame a 3x3
  conv over the decoder tokens laid out on the n x n latent grid, average
  pooling to pool x pool, an MLP to one feature vector; then a learned linear
  map over time turns the h frame features into one feature per action of
  the chunk. Each action is then denoised independently by an
  :class:`MLPAdaLNHead` conditioned on its feature.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

Array = Any

zeros = nn.initializers.zeros
dense_init = nn.initializers.xavier_uniform()


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """A per-item MLP-AdaLN diffusion head."""

    width: int = 1024  # hidden width of the residual MLP (UVA/MAR video head: 1024)
    depth: int = 6  # residual AdaLN blocks (UVA/MAR: 6)

    @classmethod
    def tiny(cls, **overrides) -> "HeadConfig":
        return dataclasses.replace(cls(width=32, depth=2), **overrides)


@dataclasses.dataclass(frozen=True)
class ActionHeadConfig:
    """UVA's action decoder: per-frame conv + pool + MLP, time map to the chunk, per-action diffusion head."""

    conv_dim: int = 256  # channels of the per-frame 3x3 conv over the decoder tokens
    pool_size: int = 4  # decoder token grid pooled to pool_size x pool_size (must divide the latent size)
    feature_dim: int = 512  # per-frame feature, then per-action condition width
    head: HeadConfig = HeadConfig(width=512, depth=3)  # per-action diffusion head

    @classmethod
    def tiny(cls, **overrides) -> "ActionHeadConfig":
        return dataclasses.replace(cls(conv_dim=16, pool_size=2, feature_dim=32, head=HeadConfig.tiny()), **overrides)


def timestep_embedding(t: Array, dim: int, max_period: float = 10000.0) -> Array:
    """Sinusoidal embedding (B, dim) of integer or float timesteps (B,)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(t, jnp.float32)[:, None] * freqs[None]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    return jnp.pad(emb, ((0, 0), (0, dim - 2 * half)))


class TimestepEmbedder(nn.Module):
    """Sinusoidal features -> MLP, the usual diffusion timestep embedding."""

    features: int
    frequency_dim: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, t: Array) -> Array:
        init = nn.initializers.normal(0.02)
        h = nn.Dense(self.features, kernel_init=init, dtype=self.dtype, name="fc1")(
            timestep_embedding(t, self.frequency_dim)
        )
        return nn.Dense(self.features, kernel_init=init, dtype=self.dtype, name="fc2")(nn.silu(h))


class AdaLNResBlock(nn.Module):
    """x + gate * MLP(LN(x) * (1 + scale) + shift), (shift, scale, gate) from the condition."""

    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array, c: Array) -> Array:
        w, dt = x.shape[-1], self.dtype
        shift, scale, gate = jnp.split(nn.Dense(3 * w, kernel_init=zeros, dtype=dt, name="ada")(nn.silu(c)), 3, axis=-1)
        h = nn.LayerNorm(use_bias=False, use_scale=False, epsilon=1e-6, dtype=dt, name="norm")(x) * (1 + scale) + shift
        h = nn.Dense(w, kernel_init=dense_init, dtype=dt, name="fc1")(h)
        h = nn.Dense(w, kernel_init=dense_init, dtype=dt, name="fc2")(nn.silu(h))
        return x + gate * h


class MLPAdaLNHead(nn.Module):
    """Epsilon predictor for items x_t (M, D) given timesteps (M,) and condition vectors (M, C).

    ``dtype`` is the compute dtype of the hidden layers; the epsilon leaves in float32.
    """

    cfg: HeadConfig
    out_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_t: Array, t: Array, cond: Array) -> Array:
        w, dt = self.cfg.width, self.dtype
        x = nn.Dense(w, kernel_init=dense_init, dtype=dt, name="input")(x_t)
        c = TimestepEmbedder(w, dtype=dt, name="time")(t) + nn.Dense(w, kernel_init=dense_init, dtype=dt, name="cond")(cond)
        for i in range(self.cfg.depth):
            x = AdaLNResBlock(dt, name=f"block_{i}")(x, c)
        shift, scale = jnp.split(nn.Dense(2 * w, kernel_init=zeros, dtype=dt, name="final_ada")(nn.silu(c)), 2, axis=-1)
        x = nn.LayerNorm(use_bias=False, use_scale=False, epsilon=1e-6, dtype=dt, name="final_norm")(x) * (1 + scale) + shift
        return nn.Dense(self.out_dim, kernel_init=zeros, dtype=jnp.float32, name="output")(x)


class ActionFeatures(nn.Module):
    """Decoder tokens of the future frames (B, h, n, n, W) -> one condition vector per action (B, chunk, F)."""

    cfg: ActionHeadConfig
    chunk: int

    @nn.compact
    def __call__(self, z: Array) -> Array:
        b, frames, n, _, w = z.shape
        p = self.cfg.pool_size
        x = z.reshape(b * frames, n, n, w)
        x = nn.silu(nn.Conv(self.cfg.conv_dim, (3, 3), padding="SAME", name="conv")(x))
        x = x.reshape(b * frames, p, n // p, p, n // p, self.cfg.conv_dim).mean(axis=(2, 4))
        x = nn.Dense(self.cfg.feature_dim, kernel_init=dense_init, name="fc1")(x.reshape(b, frames, -1))
        x = nn.Dense(self.cfg.feature_dim, kernel_init=dense_init, name="fc2")(nn.silu(x))
        time_map = self.param(
            "time_map", nn.initializers.variance_scaling(1.0, "fan_out", "normal"), (self.chunk, frames)
        )  # fan_out = frames: each action starts as a random mix of unit-variance frame features
        bias = self.param("time_bias", nn.initializers.normal(0.02), (self.chunk, self.cfg.feature_dim))
        return jnp.einsum("btf,at->baf", x, time_map) + bias
