"""Optimizer, learning-rate schedule and EMA: the UVA recipe, one definition."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from sva_jax.config import OptimConfig, StageConfig

Array = Any


def schedule(stage: StageConfig, opt: OptimConfig) -> optax.Schedule:
    """Linear warmup from 0 to the peak, then cosine decay to ``min_lr_ratio * peak`` at the last step."""
    warmup = min(stage.warmup_steps, max(stage.steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=stage.lr,
        warmup_steps=warmup,
        decay_steps=max(stage.steps, warmup + 1),
        end_value=stage.lr * opt.min_lr_ratio,
    )


def decay_mask(params: Any) -> Any:
    """Weight decay on matrices and kernels only: not on biases, norm scales, embeddings' 1-D params."""
    return jax.tree.map(lambda p: p.ndim > 1, params)


def optimizer(stage: StageConfig, opt: OptimConfig) -> optax.GradientTransformation:
    parts = [optax.clip_by_global_norm(opt.grad_clip)] if opt.grad_clip > 0 else []
    parts.append(
        optax.adamw(schedule(stage, opt), b1=opt.b1, b2=opt.b2, weight_decay=opt.weight_decay, mask=decay_mask)
    )
    return optax.chain(*parts)


def ema_decay(step: Array, opt: OptimConfig) -> Array:
    """Warmed-up EMA decay (diffusers' EMAModel): min(max, 1 - (1 + step) ** -power), 0 at step 0."""
    step = jnp.asarray(step, jnp.float32)
    value = 1.0 - (1.0 + step) ** -opt.ema_power
    return jnp.clip(value, 0.0, opt.ema_max)


def ema_update(ema: Any, params: Any, step: Array, opt: OptimConfig) -> Any:
    d = ema_decay(step, opt)
    return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)
