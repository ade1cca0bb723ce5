"""Diffusion Policy (CNN) baselines: DP (language-conditioned) and DP-Tr (trace-conditioned).

Observation encoder: ResNet-18 with GroupNorm (group size 16, as DP swaps
BatchNorm for GroupNorm), spatial-softmax keypoints and a linear layer, shared
across the n_obs_steps frames; random crop in training, centre crop at eval.
The global condition is the concatenation of the per-frame features plus
  * DP (``cond_mode="lang"``): a learned projection of the text vector;
  * DP-Tr (``cond_mode="trace"``): the trace image, fused by
    ``trace_fusion="channels"`` (default; the trace image is stacked as three
    extra input channels on every observation frame, so the encoder sees the
    trace spatially aligned with the scene, the closest DP analogue of SVA's
    channel concatenation) or ``"encoder"`` (a second ResNet encodes the trace
    image into extra global features).
The noise predictor is DP's 1-D temporal conditional U-Net (conv blocks with
GroupNorm + Mish, FiLM scale and bias from the global condition + diffusion
step embedding); DDPM with 100 squaredcos_cap_v2 steps, epsilon prediction,
clipped x0.

Batch contract (images, not latents: DP has no VAE):

===========  ==============================  ==================================
key          shape                           meaning
===========  ==============================  ==================================
obs          (B, n_obs_steps, H, W, 3)       last frames in [-1, 1], current last
actions      (B, horizon, action_dim)        chunk starting at the current frame
lang         (B, text_dim)                   text vector (cond_mode "lang")
trace        (B, H, W, 3)                    trace image in [-1, 1] (cond_mode "trace")
proprio      (B, proprio_dim)                the robot's own state, normalized (proprio_dim > 0), appended
                                             to the global condition as Diffusion Policy does its low-dim obs
===========  ==============================  ==================================

Departure from DP: the action chunk starts at the current frame (as in UVA /
SVA, so action MSE compares the same targets) instead of at the first
observation step, and there is no proprioceptive input.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sva_jax.models import Derived, diffusion
from sva_jax.models.init import init_unoptimized
from sva_jax.models.diffusion import DiffusionConfig
from sva_jax.models.heads import timestep_embedding
from sva_jax.models.text import LangProjection

Array = Any

COND_MODES = ("lang", "trace", "none")


@dataclasses.dataclass(frozen=True)
class DPConfig:
    """DP / DP-Tr. Defaults: the ``gpu`` preset (128x128 frames)."""

    # Fields marked Derived are filled in by the training config's model family (sva_jax.models.families)
    # from --model and --data.*, so they are not command-line flags.
    cond_mode: Derived[str] = "lang"  # "lang" (DP), "trace" (DP-Tr) or "none" (observations only)
    trace_fusion: str = "channels"  # DP-Tr: "channels" (stacked on each frame) or "encoder" (second ResNet)
    image_size: Derived[int] = 128  # input frames image_size x image_size
    crop_size: int = 116  # random crop in training, centre crop at eval (DP: 84 -> 76)
    n_obs_steps: int = 2  # observation frames in the condition
    horizon: Derived[int] = 16  # actions predicted per step (must divide by 2 ** (len(down_dims) - 1))
    action_dim: Derived[int] = 7
    text_dim: Derived[int] = 512  # size of batch["lang"]
    proprio_dim: Derived[int] = 0  # width of batch["proprio"] (--data.proprio); 0: no proprio input
    resnet_widths: tuple[int, ...] = (64, 128, 256, 512)  # ResNet-18 stage widths
    resnet_blocks: tuple[int, ...] = (2, 2, 2, 2)  # basic blocks per stage (ResNet-18)
    norm_group_size: int = 16  # GroupNorm groups = channels // norm_group_size
    num_keypoints: int = 32  # spatial-softmax keypoints
    obs_feature_dim: int = 64  # per-frame (and text / trace) feature size
    down_dims: tuple[int, ...] = (256, 512, 1024)  # U-Net widths (DP: 512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8  # GroupNorm groups in the U-Net
    step_embed_dim: int = 128  # diffusion step embedding
    diffusion: DiffusionConfig = DiffusionConfig(
        schedule="squaredcos_cap_v2", num_train_steps=100, num_inference_steps=100, clip_sample=True
    )

    def __post_init__(self):
        if self.cond_mode not in COND_MODES:
            raise ValueError(f"DPConfig.cond_mode must be one of {COND_MODES}, got {self.cond_mode!r}")
        if self.trace_fusion not in ("channels", "encoder"):
            raise ValueError(f"DPConfig.trace_fusion must be 'channels' or 'encoder', got {self.trace_fusion!r}")
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(f"DPConfig.horizon={self.horizon} must divide by 2 ** (len(down_dims) - 1)")
        if not 0 < self.crop_size <= self.image_size:
            raise ValueError(f"DPConfig.crop_size={self.crop_size} must be in (0, image_size={self.image_size}]")
        if len(self.resnet_widths) != len(self.resnet_blocks):
            raise ValueError("DPConfig.resnet_widths and resnet_blocks must have the same length")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"DPConfig.n_groups={self.n_groups} must divide every down_dims entry {self.down_dims}")

    @classmethod
    def tiny(cls, **overrides) -> "DPConfig":
        base = cls(
            image_size=16,
            crop_size=14,
            horizon=8,
            action_dim=3,
            text_dim=16,
            resnet_widths=(8, 16),
            resnet_blocks=(1, 1),
            num_keypoints=4,
            obs_feature_dim=16,
            down_dims=(16, 32),
            diffusion=DiffusionConfig.tiny(schedule="squaredcos_cap_v2", clip_sample=True),
        )
        return dataclasses.replace(base, **overrides)

    def fake_batch(self, key: Array, batch: int) -> dict[str, Array]:
        ks = jax.random.split(key, 4)
        size = (self.image_size, self.image_size)
        smooth = lambda k, lead: jax.image.resize(  # noqa: E731
            jax.random.uniform(k, lead + (4, 4, 3), minval=-1, maxval=1), lead + size + (3,), "linear"
        )
        out = {
            "obs": smooth(ks[0], (batch, self.n_obs_steps)),
            "actions": jax.random.uniform(ks[1], (batch, self.horizon, self.action_dim), minval=-1, maxval=1),
        }
        if self.cond_mode == "lang":
            lang = jax.random.normal(ks[2], (batch, self.text_dim))
            out["lang"] = lang / jnp.linalg.norm(lang, axis=-1, keepdims=True)
        if self.cond_mode == "trace":
            out["trace"] = smooth(ks[3], (batch,))
        if self.proprio_dim:
            out["proprio"] = jax.random.uniform(jax.random.fold_in(key, 4), (batch, self.proprio_dim),
                                                minval=-1, maxval=1)
        return out


def _groups(channels: int, group_size: int) -> int:
    return max(1, channels // group_size)


class BasicBlock(nn.Module):
    features: int
    strides: int
    group_size: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        g = _groups(self.features, self.group_size)
        h = nn.Conv(self.features, (3, 3), self.strides, padding=1, use_bias=False, name="conv1")(x)
        h = nn.relu(nn.GroupNorm(g, name="norm1")(h))
        h = nn.Conv(self.features, (3, 3), padding=1, use_bias=False, name="conv2")(h)
        h = nn.GroupNorm(g, name="norm2")(h)
        if x.shape[-1] != self.features or self.strides != 1:
            x = nn.Conv(self.features, (1, 1), self.strides, use_bias=False, name="down_conv")(x)
            x = nn.GroupNorm(g, name="down_norm")(x)
        return nn.relu(h + x)


class ResNetEncoder(nn.Module):
    """ResNet-18 trunk (GroupNorm) -> spatial-softmax keypoints -> linear feature."""

    cfg: DPConfig

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = self.cfg
        x = nn.Conv(c.resnet_widths[0], (7, 7), 2, padding=3, use_bias=False, name="stem_conv")(x)
        x = nn.relu(nn.GroupNorm(_groups(c.resnet_widths[0], c.norm_group_size), name="stem_norm")(x))
        x = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        for s, (width, blocks) in enumerate(zip(c.resnet_widths, c.resnet_blocks)):
            for i in range(blocks):
                x = BasicBlock(width, 2 if (s > 0 and i == 0) else 1, c.norm_group_size, name=f"stage{s}_{i}")(x)
        return nn.Dense(c.obs_feature_dim, name="out")(SpatialSoftmax(c.num_keypoints, name="keypoints")(x))


class SpatialSoftmax(nn.Module):
    """Feature map (B, H, W, C) -> expected (x, y) in [-1, 1] of num_keypoints softmax maps, (B, 2K)."""

    num_keypoints: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        b, h, w, _ = x.shape
        logits = nn.Conv(self.num_keypoints, (1, 1), name="proj")(x).reshape(b, h * w, self.num_keypoints)
        attn = jax.nn.softmax(logits, axis=1)
        ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
        grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # (HW, 2)
        return jnp.einsum("bpk,pd->bkd", attn, grid).reshape(b, 2 * self.num_keypoints)


def mish(x: Array) -> Array:
    return x * jnp.tanh(jax.nn.softplus(x))


class Conv1dBlock(nn.Module):
    features: int
    kernel_size: int
    n_groups: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = nn.Conv(self.features, (self.kernel_size,), padding="SAME", name="conv")(x)
        return mish(nn.GroupNorm(self.n_groups, name="norm")(x))


class CondResBlock1D(nn.Module):
    """Two conv blocks; FiLM (per-channel scale and bias from the condition) after the first."""

    features: int
    kernel_size: int
    n_groups: int

    @nn.compact
    def __call__(self, x: Array, cond: Array) -> Array:
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block1")(x)
        scale, bias = jnp.split(nn.Dense(2 * self.features, name="film")(mish(cond)), 2, axis=-1)
        h = scale[:, None] * h + bias[:, None]
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block2")(h)
        if x.shape[-1] != self.features:
            x = nn.Conv(self.features, (1,), name="residual")(x)
        return h + x


class ConditionalUnet1D(nn.Module):
    """Noisy action chunk (B, T, A), steps (B,), global condition (B, G) -> epsilon (B, T, A)."""

    cfg: DPConfig

    @nn.compact
    def __call__(self, x: Array, t: Array, global_cond: Array) -> Array:
        c = self.cfg
        k, g = c.kernel_size, c.n_groups
        d = c.step_embed_dim
        step = nn.Dense(d, name="step_fc2")(mish(nn.Dense(4 * d, name="step_fc1")(timestep_embedding(t, d))))
        cond = jnp.concatenate([step, global_cond], axis=-1)
        skips = []
        for i, dim in enumerate(c.down_dims):
            x = CondResBlock1D(dim, k, g, name=f"down{i}_a")(x, cond)
            x = CondResBlock1D(dim, k, g, name=f"down{i}_b")(x, cond)
            skips.append(x)
            if i < len(c.down_dims) - 1:
                x = nn.Conv(dim, (3,), strides=2, padding=1, name=f"down{i}_sample")(x)
        x = CondResBlock1D(c.down_dims[-1], k, g, name="mid_a")(x, cond)
        x = CondResBlock1D(c.down_dims[-1], k, g, name="mid_b")(x, cond)
        # Up path, as in DP: level i's skip joins the way back up, for i = last .. 1.
        for i in reversed(range(len(c.down_dims) - 1)):
            x = jnp.concatenate([x, skips[i + 1]], axis=-1)
            x = CondResBlock1D(c.down_dims[i], k, g, name=f"up{i}_a")(x, cond)
            x = CondResBlock1D(c.down_dims[i], k, g, name=f"up{i}_b")(x, cond)
            x = nn.ConvTranspose(c.down_dims[i], (4,), strides=(2,), padding="SAME", name=f"up{i}_sample")(x)
        x = Conv1dBlock(c.down_dims[0], k, g, name="final_block")(x)
        return nn.Conv(c.action_dim, (1,), name="final_conv")(x)


class DPNet(nn.Module):
    cfg: DPConfig

    def setup(self):
        c = self.cfg
        self.obs_encoder = ResNetEncoder(c)
        if c.cond_mode == "lang":
            self.lang_proj = LangProjection(c.obs_feature_dim)
        if c.cond_mode == "trace" and c.trace_fusion == "encoder":
            self.trace_encoder = ResNetEncoder(c)
        self.unet = ConditionalUnet1D(c)

    def global_cond(self, obs: Array, trace: Array | None, lang: Array | None, proprio: Array | None = None) -> Array:
        """Cropped obs (B, n_obs, h, w, 3) [+ cropped trace (B, h, w, 3)] [+ lang] [+ proprio] -> (B, G)."""
        c = self.cfg
        b, n = obs.shape[:2]
        frames = obs
        if c.cond_mode == "trace" and c.trace_fusion == "channels":
            frames = jnp.concatenate([obs, jnp.broadcast_to(trace[:, None], obs.shape)], axis=-1)
        feats = [self.obs_encoder(frames.reshape((b * n,) + frames.shape[2:])).reshape(b, -1)]
        if c.cond_mode == "lang":
            feats.append(self.lang_proj(lang))
        if c.cond_mode == "trace" and c.trace_fusion == "encoder":
            feats.append(self.trace_encoder(trace))
        if c.proprio_dim:
            feats.append(proprio.astype(feats[0].dtype))
        return jnp.concatenate(feats, axis=-1)

    def eps(self, x_t: Array, t: Array, cond: Array) -> Array:
        return self.unet(x_t, t, cond)

    def __call__(self, obs, trace, lang, actions, proprio=None):
        cond = self.global_cond(obs, trace, lang, proprio)
        return self.eps(actions, jnp.zeros((actions.shape[0],), jnp.int32), cond)


def crop(images: Array, size: int, key: Array | None) -> Array:
    """Crop (B, ..., H, W, C) to size x size: one random offset per example (key) or the centre (None).

    Every frame of an example, and its trace image, gets the same offset, so
    the trace stays aligned with the scene.
    """
    b, h, w = images.shape[0], images.shape[-3], images.shape[-2]
    if key is None:
        oy, ox = jnp.full((b,), (h - size) // 2), jnp.full((b,), (w - size) // 2)
    else:
        ky, kx = jax.random.split(key)
        oy = jax.random.randint(ky, (b,), 0, h - size + 1)
        ox = jax.random.randint(kx, (b,), 0, w - size + 1)

    def one(img, y, x):
        starts = (0,) * (img.ndim - 3) + (y, x, 0)
        return jax.lax.dynamic_slice(img, starts, img.shape[:-3] + (size, size, img.shape[-1]))

    return jax.vmap(one)(images, oy, ox)


class DiffusionPolicy:
    """Pure functions of (params, arrays); jit ``loss`` and ``predict_actions`` at the call site."""

    def __init__(self, cfg: DPConfig):
        self.cfg = cfg
        self.net = DPNet(cfg)

    def init(self, key: Array) -> Any:
        """Fresh parameters (see :func:`sva_jax.models.init.init_unoptimized`)."""

        def fn(key):
            k_params, k_batch = jax.random.split(key)
            b = self.cfg.fake_batch(k_batch, 1)
            obs, trace = self._crop(b["obs"], b.get("trace"), None)
            return self.net.init(k_params, obs, trace, b.get("lang"), b["actions"], b.get("proprio"))

        return init_unoptimized(fn, key)

    def _check(self, obs: Array, trace: Array | None, lang: Array | None, proprio: Array | None = None) -> None:
        c = self.cfg
        want = (c.n_obs_steps, c.image_size, c.image_size, 3)
        if obs.ndim != 5 or tuple(obs.shape[1:]) != want:
            raise ValueError(f"DiffusionPolicy: 'obs' has shape {tuple(obs.shape)}, expected (B,) + {want}")
        if c.cond_mode == "trace" and (trace is None or tuple(trace.shape[1:]) != want[1:]):
            got = None if trace is None else tuple(trace.shape)
            raise ValueError(f"DiffusionPolicy: 'trace' has shape {got}, expected (B,) + {want[1:]}")
        if c.cond_mode == "lang" and (lang is None or lang.shape[-1] != c.text_dim):
            got = None if lang is None else tuple(lang.shape)
            raise ValueError(f"DiffusionPolicy: 'lang' has shape {got}, expected (B, {c.text_dim})")
        if c.proprio_dim and (proprio is None or tuple(proprio.shape) != (obs.shape[0], c.proprio_dim)):
            got = None if proprio is None else tuple(proprio.shape)
            raise ValueError(f"DiffusionPolicy: 'proprio' has shape {got}, expected (B, {c.proprio_dim})")

    def _crop(self, obs, trace, key):
        if self.cfg.cond_mode != "trace":
            return crop(obs, self.cfg.crop_size, key), None
        both = crop(jnp.concatenate([obs, trace[:, None]], axis=1), self.cfg.crop_size, key)
        return both[:, :-1], both[:, -1]

    def loss(self, params: Any, batch: dict[str, Array], key: Array) -> tuple[Array, dict[str, Array]]:
        """Epsilon MSE over the action chunk, with random-crop augmentation."""
        c = self.cfg
        obs, trace, lang, proprio = batch["obs"], batch.get("trace"), batch.get("lang"), batch.get("proprio")
        self._check(obs, trace, lang, proprio)
        actions = batch["actions"]
        if tuple(actions.shape[1:]) != (c.horizon, c.action_dim):
            want = f"(B, {c.horizon}, {c.action_dim})"
            raise ValueError(f"DiffusionPolicy: 'actions' has shape {tuple(actions.shape)}, expected {want}")
        k_crop, k_diff = jax.random.split(key)
        obs, trace = self._crop(obs, trace, k_crop)
        cond = self.net.apply(params, obs, trace, lang, proprio, method=DPNet.global_cond)
        eps = lambda x, t, cc: self.net.apply(params, x, t, cc, method=DPNet.eps)  # noqa: E731
        loss = jnp.mean(diffusion.epsilon_loss(eps, actions, cond, k_diff, c.diffusion))
        return loss, {"loss": loss}

    def predict_actions(
        self, params: Any, obs: Array, trace: Array | None, lang: Array | None, key: Array,
        proprio: Array | None = None,
    ) -> Array:
        """obs (B, n_obs, H, W, 3), trace (B, H, W, 3) or None, lang (B, text_dim) or None, proprio
        (B, proprio_dim) when the model has it -> (B, horizon, A)."""
        c = self.cfg
        self._check(obs, trace, lang, proprio)
        obs, trace = self._crop(obs, trace, None)
        cond = self.net.apply(params, obs, trace, lang, proprio, method=DPNet.global_cond)
        eps = lambda x, t, cc: self.net.apply(params, x, t, cc, method=DPNet.eps)  # noqa: E731
        return diffusion.sample(eps, cond, (obs.shape[0], c.horizon, c.action_dim), key, c.diffusion)
