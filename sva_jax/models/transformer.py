"""MAR-style encoder-decoder transformer (pre-LN blocks) used by SVA / UVA.

The encoder sees every token (masked video tokens arrive already replaced by
a learned mask latent, as in UVA), so unlike MAR nothing is dropped or
re-inserted between encoder and decoder. The decoder adds its own learned
position embedding, and the output gets a third one (MAR's
``diffusion_pos_embed``) before it conditions the diffusion heads.

Dropout applies to attention outputs and MLP outputs; dropout on attention
probabilities (MAR's ``attn_drop``) is left out so the attention can use
``jax.nn.dot_product_attention``. Its default implementation (JAX 0.9-0.11)
is XLA's, which computes the full attention matrix; ``attention="cudnn"``
picks cuDNN's fused kernel instead (GPU only, bf16 compute; no dropout on
probabilities, which we do not use), which never writes that matrix out.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = Any

dense_init = nn.initializers.xavier_uniform()
pos_init = nn.initializers.normal(0.02)


@dataclasses.dataclass(frozen=True)
class TransformerConfig:
    """Size of the encoder-decoder backbone."""

    width: int = 512  # token width of encoder and decoder (UVA base: 768)
    encoder_depth: int = 8  # encoder blocks (UVA base: 12)
    decoder_depth: int = 8  # decoder blocks (UVA base: 12)
    num_heads: int = 8  # attention heads; width must divide evenly
    mlp_ratio: float = 4.0  # MLP hidden = mlp_ratio * width
    dropout: float = 0.1  # on attention and MLP outputs, training only
    # jax.nn.dot_product_attention's implementation: "xla" (the full attention matrix; any backend) or
    # "cudnn" (cuDNN's fused kernel: a GPU, bf16 compute, head size a multiple of 8 up to 128)
    attention: Literal["xla", "cudnn"] = "xla"

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ValueError(f"TransformerConfig.width={self.width} is not divisible by num_heads={self.num_heads}")
        if self.attention not in ("xla", "cudnn"):
            raise ValueError(f"TransformerConfig.attention must be 'xla' or 'cudnn', got {self.attention!r}")
        head = self.width // self.num_heads
        if self.attention == "cudnn" and (head % 8 or head > 128):
            raise ValueError(f"TransformerConfig.attention='cudnn' needs a head size (width / num_heads) that is a "
                             f"multiple of 8 up to 128, got {head}")

    @classmethod
    def tiny(cls, **overrides) -> "TransformerConfig":
        base = cls(width=32, encoder_depth=1, decoder_depth=1, num_heads=2, dropout=0.0)
        return dataclasses.replace(base, **overrides)


def attend(q: Array, k: Array, v: Array, implementation: str) -> Array:
    """``jax.nn.dot_product_attention`` (B, L, heads, head size) with ``implementation`` where it runs.

    ``"cudnn"`` is cuDNN's kernel for the programs lowered for a CUDA GPU and XLA's (the same function)
    for any other (a CPU evaluating a GPU-trained policy, parameters initialized on the host), through
    ``lax.platform_dependent``; on an install without cuDNN, whose tracing of the kernel refuses, XLA's.
    """

    def xla(q, k, v):
        return jax.nn.dot_product_attention(q, k, v, implementation="xla")

    if implementation == "xla":
        return xla(q, k, v)
    try:
        return jax.lax.platform_dependent(
            q, k, v, cuda=lambda q, k, v: jax.nn.dot_product_attention(q, k, v, implementation="cudnn"), default=xla)
    except RuntimeError:  # "cuDNN is not detected": a CPU-only install
        return xla(q, k, v)


class SelfAttention(nn.Module):
    num_heads: int
    dtype: Any = jnp.float32  # compute dtype (bf16 on GPU); parameters stay float32
    implementation: str = "xla"  # TransformerConfig.attention

    @nn.compact
    def __call__(self, x: Array) -> Array:
        b, n, d = x.shape
        qkv = nn.Dense(3 * d, kernel_init=dense_init, dtype=self.dtype, name="qkv")(x)
        q, k, v = jnp.split(qkv.reshape(b, n, 3, self.num_heads, d // self.num_heads), 3, axis=2)
        out = attend(q[:, :, 0], k[:, :, 0], v[:, :, 0], self.implementation)
        return nn.Dense(d, kernel_init=dense_init, dtype=self.dtype, name="out")(out.reshape(b, n, d))


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(LN(x)), then x + MLP(LN(x))."""

    num_heads: int
    mlp_ratio: float
    dropout: float
    dtype: Any = jnp.float32
    attention: str = "xla"  # TransformerConfig.attention

    @nn.compact
    def __call__(self, x: Array, train: bool) -> Array:
        d, dt = x.shape[-1], self.dtype
        drop = nn.Dropout(self.dropout, deterministic=not train)
        attn = SelfAttention(self.num_heads, dt, self.attention, name="attn")
        x = x + drop(attn(nn.LayerNorm(dtype=dt, name="norm1")(x)))
        h = nn.LayerNorm(dtype=dt, name="norm2")(x)
        h = nn.Dense(int(d * self.mlp_ratio), kernel_init=dense_init, dtype=dt, name="fc1")(h)
        h = nn.Dense(d, kernel_init=dense_init, dtype=dt, name="fc2")(drop(nn.gelu(h)))
        return x + drop(h)


class EncoderDecoder(nn.Module):
    """Tokens (B, L, width) with input position embeddings already added -> (B, L, width) float32.

    ``dtype`` is the compute dtype of the blocks (bfloat16 for mixed precision);
    the residual stream enters and the output leaves in float32.
    """

    cfg: TransformerConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array, train: bool) -> Array:
        c, dt = self.cfg, self.dtype
        seq_len = x.shape[1]
        x = x.astype(dt)
        for i in range(c.encoder_depth):
            x = Block(c.num_heads, c.mlp_ratio, c.dropout, dt, c.attention, name=f"encoder_{i}")(x, train)
        x = nn.LayerNorm(dtype=dt, name="encoder_norm")(x)
        x = nn.Dense(c.width, kernel_init=dense_init, dtype=dt, name="decoder_embed")(x)
        x = x + self.param("decoder_pos", pos_init, (seq_len, c.width)).astype(dt)
        for i in range(c.decoder_depth):
            x = Block(c.num_heads, c.mlp_ratio, c.dropout, dt, c.attention, name=f"decoder_{i}")(x, train)
        x = nn.LayerNorm(dtype=jnp.float32, name="decoder_norm")(x)
        return x + self.param("output_pos", pos_init, (seq_len, c.width))
