"""KL autoencoder (LDM / MAR "kl16" style) for observation and trace frames.

Images are NHWC floats in [-1, 1]. The encoder halves the resolution once per
entry of ``ch_mult`` after the first, so downsampling = 2 ** (len(ch_mult) - 1),
and outputs the mean and log-variance of a diagonal Gaussian posterior over
``latent_channels`` channels. The decoder mirrors it. The VAE is trained
first (stage ``vae``) and then frozen; the video-action models only see
latents scaled by ``latent_scale`` (measured on data, :func:`measure_latent_scale`).

Loss: L1 (or L2) reconstruction + a small KL weight. LDM / MAR also train
with an LPIPS perceptual loss and a patch GAN; neither is available offline
(LPIPS needs pretrained VGG weights), so reconstructions are blurrier than
those of MAR's pretrained kl16 at the same size.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from sva_jax.models.init import init_unoptimized

Array = Any


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Architecture and loss of the KL autoencoder."""

    image_size: int = 128  # input frames are image_size x image_size RGB in [-1, 1]
    ch: int = 128  # base channel count (MAR kl16: 128)
    ch_mult: tuple[int, ...] = (1, 1, 2, 2, 4)  # per-level multipliers; downsampling = 2 ** (len - 1) = 16
    num_res_blocks: int = 2  # ResNet blocks per level (decoder: one more, like LDM)
    latent_channels: int = 16  # channels of the latent grid
    mid_attention: bool = True  # self-attention block in the bottleneck
    norm_groups: int = 32  # GroupNorm groups; must divide every level's channel count
    dropout: float = 0.0
    recon_loss: str = "l1"  # "l1" or "l2" pixel reconstruction
    kl_weight: float = 1e-6  # relative to the per-pixel reconstruction sum, as in LDM
    # Share of each vae-stage batch that is trace images (the windows' steering traces, red lines on black)
    # instead of camera frames. SVA encodes its trace image with this VAE; the paper's VAE is pretrained on
    # broad image data, ours only on this project's frames, and one never shown a trace decodes it as a
    # tabletop (BUILD_NOTES.md, "A VAE that has seen traces"). 0: frames only.
    trace_fraction: float = 0.0
    # Convolutions, dense layers and norms compute in this type ("bfloat16": mixed precision, float32 parameters;
    # GroupNorm's statistics, attention's softmax and the moments and reconstructions it returns stay float32)
    compute_dtype: Literal["float32", "bfloat16"] = "float32"

    def __post_init__(self):
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"VAEConfig.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.recon_loss not in ("l1", "l2"):
            raise ValueError(f"VAEConfig.recon_loss must be 'l1' or 'l2', got {self.recon_loss!r}")
        for m in self.ch_mult:
            if (self.ch * m) % self.norm_groups:
                raise ValueError(f"VAEConfig.norm_groups={self.norm_groups} must divide ch*mult={self.ch * m}")
        if not 0.0 <= self.trace_fraction < 1.0:
            raise ValueError(f"VAEConfig.trace_fraction must be in [0, 1), got {self.trace_fraction}")
        if self.image_size % self.downsample:
            raise ValueError(f"VAEConfig.image_size={self.image_size} is not divisible by downsample={self.downsample}")

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.ch_mult) - 1)

    @property
    def latent_size(self) -> int:
        return self.image_size // self.downsample

    @property
    def dtype(self) -> Any:
        return jnp.dtype(self.compute_dtype)

    @classmethod
    def tiny(cls, **overrides) -> "VAEConfig":
        """16x16 images -> 4x4x4 latents, a few thousand parameters."""
        base = cls(image_size=16, ch=8, ch_mult=(1, 2, 2), num_res_blocks=1, latent_channels=4, norm_groups=4)
        return dataclasses.replace(base, **overrides)

    def fake_batch(self, key: Array, batch: int) -> Array:
        """Smooth random images (B, H, W, 3) in [-1, 1], so that reconstruction is learnable."""
        coarse = jax.random.uniform(key, (batch, 4, 4, 3), minval=-1.0, maxval=1.0)
        return jax.image.resize(coarse, (batch, self.image_size, self.image_size, 3), "linear")


class ResnetBlock(nn.Module):
    out_ch: int
    groups: int
    dropout: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array, train: bool) -> Array:
        conv = functools.partial(nn.Conv, dtype=self.dtype)
        norm = functools.partial(nn.GroupNorm, self.groups, dtype=self.dtype)
        h = conv(self.out_ch, (3, 3), name="conv1")(nn.swish(norm(name="norm1")(x)))
        h = nn.swish(norm(name="norm2")(h))
        h = conv(self.out_ch, (3, 3), name="conv2")(nn.Dropout(self.dropout, deterministic=not train)(h))
        if x.shape[-1] != self.out_ch:
            x = conv(self.out_ch, (1, 1), name="shortcut")(x)
        return x + h


class AttnBlock(nn.Module):
    """Single-head self-attention over all spatial positions."""

    groups: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        b, hh, ww, c = x.shape
        h = nn.GroupNorm(self.groups, dtype=self.dtype, name="norm")(x).reshape(b, hh * ww, c)
        q, k, v = (nn.Dense(c, dtype=self.dtype, name=n)(h) for n in ("q", "k", "v"))
        scores = jnp.einsum("bic,bjc->bij", q, k).astype(jnp.float32) / jnp.sqrt(c)
        att = jax.nn.softmax(scores, axis=-1).astype(self.dtype)
        out = nn.Dense(c, dtype=self.dtype, name="proj")(jnp.einsum("bij,bjc->bic", att, v))
        return x + out.reshape(b, hh, ww, c)


class MidBlock(nn.Module):
    """Bottleneck: ResNet block, optional attention, ResNet block."""

    cfg: VAEConfig

    @nn.compact
    def __call__(self, h: Array, train: bool) -> Array:
        c = self.cfg
        h = ResnetBlock(h.shape[-1], c.norm_groups, c.dropout, c.dtype, name="block1")(h, train)
        if c.mid_attention:
            h = AttnBlock(c.norm_groups, c.dtype, name="attn")(h)
        return ResnetBlock(h.shape[-1], c.norm_groups, c.dropout, c.dtype, name="block2")(h, train)


class Encoder(nn.Module):
    cfg: VAEConfig

    @nn.compact
    def __call__(self, x: Array, train: bool) -> tuple[Array, Array]:
        c = self.cfg
        conv = functools.partial(nn.Conv, dtype=c.dtype)
        h = conv(c.ch, (3, 3), name="conv_in")(x)
        for level, mult in enumerate(c.ch_mult):
            for i in range(c.num_res_blocks):
                h = ResnetBlock(c.ch * mult, c.norm_groups, c.dropout, c.dtype, name=f"down{level}_block{i}")(h, train)
            if level != len(c.ch_mult) - 1:
                # Asymmetric (0, 1) padding + stride 2 halves the size exactly, as in LDM.
                h = conv(h.shape[-1], (3, 3), strides=2, padding=((0, 1), (0, 1)), name=f"down{level}_sample")(h)
        h = MidBlock(c, name="mid")(h, train)
        h = nn.swish(nn.GroupNorm(c.norm_groups, dtype=c.dtype, name="norm_out")(h))
        moments = conv(2 * c.latent_channels, (3, 3), name="conv_out")(h)
        moments = conv(2 * c.latent_channels, (1, 1), name="quant_conv")(moments).astype(jnp.float32)
        mean, logvar = jnp.split(moments, 2, axis=-1)
        return mean, jnp.clip(logvar, -30.0, 20.0)


class Decoder(nn.Module):
    cfg: VAEConfig

    @nn.compact
    def __call__(self, z: Array, train: bool) -> Array:
        c = self.cfg
        conv = functools.partial(nn.Conv, dtype=c.dtype)
        z = conv(c.latent_channels, (1, 1), name="post_quant_conv")(z)
        h = conv(c.ch * c.ch_mult[-1], (3, 3), name="conv_in")(z)
        h = MidBlock(c, name="mid")(h, train)
        for level in reversed(range(len(c.ch_mult))):
            for i in range(c.num_res_blocks + 1):
                h = ResnetBlock(c.ch * c.ch_mult[level], c.norm_groups, c.dropout, c.dtype,
                                name=f"up{level}_block{i}")(h, train)
            if level != 0:
                b, hh, ww, ch = h.shape
                h = jax.image.resize(h, (b, 2 * hh, 2 * ww, ch), "nearest")
                h = conv(ch, (3, 3), name=f"up{level}_sample")(h)
        h = nn.swish(nn.GroupNorm(c.norm_groups, dtype=c.dtype, name="norm_out")(h))
        return conv(3, (3, 3), name="conv_out")(h).astype(jnp.float32)


class AutoencoderKL(nn.Module):
    cfg: VAEConfig

    def setup(self):
        self.encoder = Encoder(self.cfg)
        self.decoder = Decoder(self.cfg)

    def encode(self, x: Array, train: bool = False) -> tuple[Array, Array]:
        return self.encoder(x, train)

    def decode(self, z: Array, train: bool = False) -> Array:
        return self.decoder(z, train)

    def __call__(self, x: Array, train: bool = False) -> tuple[Array, Array, Array]:
        mean, logvar = self.encode(x, train)
        return self.decode(mean, train), mean, logvar


def init(key: Array, cfg: VAEConfig) -> Any:
    """Parameters of a fresh VAE (see :func:`sva_jax.models.init.init_unoptimized`)."""
    x = jnp.zeros((1, cfg.image_size, cfg.image_size, 3), jnp.float32)
    return init_unoptimized(AutoencoderKL(cfg).init, key, x)


def encode(params: Any, images: Array, cfg: VAEConfig) -> tuple[Array, Array]:
    """Images (B, H, W, 3) -> posterior mean and log-variance (B, H/d, W/d, latent_channels)."""
    return AutoencoderKL(cfg).apply(params, images, method=AutoencoderKL.encode)


def sample(key: Array, mean: Array, logvar: Array) -> Array:
    """A reparameterized draw from the posterior."""
    return mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape, mean.dtype)


def decode(params: Any, z: Array, cfg: VAEConfig) -> Array:
    """Unscaled latents (B, h, w, C) -> images (B, H, W, 3), roughly in [-1, 1] (not clipped)."""
    return AutoencoderKL(cfg).apply(params, z, method=AutoencoderKL.decode)


def kl_divergence(mean: Array, logvar: Array) -> Array:
    """KL(q || N(0, I)) per example (B,), summed over latent elements."""
    kl = 0.5 * (jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar)
    return kl.reshape(kl.shape[0], -1).sum(-1)


def loss(params: Any, images: Array, key: Array, cfg: VAEConfig) -> tuple[Array, dict[str, Array]]:
    """Reconstruction (mean over pixels) + kl_weight * KL / pixels-per-image, and its parts.

    Dividing both LDM terms (summed reconstruction, summed KL) by the pixel
    count keeps LDM's ratio, so kl_weight = 1e-6 means what it means there.
    """
    k_sample, k_drop = jax.random.split(key)
    model = AutoencoderKL(cfg)
    mean, logvar = model.apply(params, images, True, method=AutoencoderKL.encode, rngs={"dropout": k_drop})
    z = sample(k_sample, mean, logvar)
    recon = model.apply(params, z, True, method=AutoencoderKL.decode, rngs={"dropout": k_drop})
    err = recon - images
    rec = jnp.mean(jnp.abs(err)) if cfg.recon_loss == "l1" else jnp.mean(jnp.square(err))
    kl = jnp.mean(kl_divergence(mean, logvar)) / (images.shape[1] * images.shape[2] * images.shape[3])
    total = rec + cfg.kl_weight * kl
    return total, {"loss": total, "recon": rec, "kl": kl, "mse": jnp.mean(jnp.square(err))}


def measure_latent_scale(latents: Array) -> float:
    """1 / std of latents (any shape): the factor that gives the diffusion models unit-variance inputs."""
    std = float(jnp.std(jnp.asarray(latents, jnp.float32)))
    if not std > 0.0:
        raise ValueError(f"cannot measure latent scale: latent std is {std}")
    return 1.0 / std


def encode_latents(
    params: Any, images: Array, cfg: VAEConfig, latent_scale: float, key: Array | None = None
) -> Array:
    """Images (..., H, W, 3) -> scaled latents (..., n, n, C): the posterior mean, or a draw when key is given.

    Leading axes are flattened for the VAE and restored, so whole windows
    (B, frames, H, W, 3) encode in one call.
    """
    lead = images.shape[:-3]
    flat = images.reshape((-1,) + images.shape[-3:])
    mean, logvar = encode(params, flat, cfg)
    z = mean if key is None else sample(key, mean, logvar)
    return (z * latent_scale).reshape(lead + z.shape[1:])


def decode_latents(params: Any, latents: Array, cfg: VAEConfig, latent_scale: float) -> Array:
    """Scaled latents (..., n, n, C) -> images (..., H, W, 3) clipped to [-1, 1]."""
    lead = latents.shape[:-3]
    flat = latents.reshape((-1,) + latents.shape[-3:]) / latent_scale
    images = jnp.clip(decode(params, flat, cfg), -1.0, 1.0)
    return images.reshape(lead + images.shape[1:])
