"""Gaussian diffusion: beta schedules, the epsilon objective and jit-able samplers.

Used by the SVA video / action heads and by the Diffusion Policy baseline.
Everything here is a pure function of a frozen :class:`DiffusionConfig`; the
schedule is computed in float64 NumPy at trace time and enters compiled code
as constants, so a whole sampling run (``lax.scan`` over the respaced steps)
is one compiled call.

Conventions:
  * ``denoise_fn(x_t, t, cond) -> eps_hat`` with ``x_t`` of shape (B, ...),
    ``t`` an int32 array (B,) of *training* timesteps in [0, num_train_steps),
    also when sampling a respaced schedule (the sampler maps respaced step k to
    its original timestep), and ``cond`` any pytree the function understands.
  * Epsilon prediction with a fixed variance. UVA (through MAR) also learns the
    variance with a VLB term ("learned range"); here the reverse variance is the
    fixed posterior variance (``variance="small"``, like diffusers'
    ``fixed_small``) or beta (``"large"``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = Any
DenoiseFn = Callable[[Array, Array, Any], Array]

SCHEDULES = ("cosine", "squaredcos_cap_v2", "linear")


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """How a diffusion head is trained and sampled."""

    schedule: str = "cosine"  # "cosine" (MAR/UVA) == "squaredcos_cap_v2" (diffusers/DP), or "linear" (DDPM)
    num_train_steps: int = 1000  # T: training timesteps
    num_inference_steps: int = 100  # K: respaced steps the samplers take (K <= T)
    sampler: str = "ddpm"  # "ddpm" (ancestral) or "ddim"
    ddim_eta: float = 0.0  # DDIM stochasticity; 0 = deterministic given the initial noise
    clip_sample: bool = False  # clip the predicted x0 to [-clip_range, clip_range] at every step
    clip_range: float = 1.0
    variance: str = "small"  # fixed reverse variance: "small" = posterior beta-tilde, "large" = beta

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise ValueError(f"DiffusionConfig.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.sampler not in ("ddpm", "ddim"):
            raise ValueError(f"DiffusionConfig.sampler must be 'ddpm' or 'ddim', got {self.sampler!r}")
        if self.variance not in ("small", "large"):
            raise ValueError(f"DiffusionConfig.variance must be 'small' or 'large', got {self.variance!r}")
        if not 1 <= self.num_inference_steps <= self.num_train_steps:
            raise ValueError(
                "DiffusionConfig.num_inference_steps must be in [1, num_train_steps], got "
                f"{self.num_inference_steps} with num_train_steps={self.num_train_steps}"
            )

    @classmethod
    def tiny(cls, **overrides) -> "DiffusionConfig":
        """A short schedule for tests: compiles and samples in a blink."""
        return dataclasses.replace(cls(num_train_steps=50, num_inference_steps=5), **overrides)


class Schedule(NamedTuple):
    """One row per (possibly respaced) step k = 0..K-1, all NumPy float64."""

    timesteps: np.ndarray  # (K,) original training timestep of step k
    alphas_cumprod: np.ndarray  # (K,) alpha-bar at step k
    alphas_cumprod_prev: np.ndarray  # (K,) alpha-bar at step k-1 (1.0 for k = 0)
    betas: np.ndarray  # (K,) 1 - abar_k / abar_{k-1}: the betas of the respaced chain


def beta_schedule(name: str, num_steps: int) -> np.ndarray:
    """Betas (num_steps,) of a named schedule, float64.

    "cosine" (improved DDPM, used by MAR / UVA) and "squaredcos_cap_v2"
    (diffusers' name, used by Diffusion Policy) are the same curve:
    alpha_bar(s) = cos((s + 0.008) / 1.008 * pi / 2)^2, betas capped at 0.999.
    """
    if name in ("cosine", "squaredcos_cap_v2"):
        def alpha_bar(s):
            return np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2

        i = np.arange(num_steps, dtype=np.float64)
        betas = 1.0 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps)
        return np.minimum(betas, 0.999)
    if name == "linear":
        scale = 1000.0 / num_steps
        return np.linspace(scale * 1e-4, scale * 0.02, num_steps, dtype=np.float64)
    raise ValueError(f"unknown beta schedule {name!r}; expected one of {SCHEDULES}")


@functools.lru_cache(maxsize=None)
def make_schedule(cfg: DiffusionConfig, num_steps: int | None = None) -> Schedule:
    """The chain over ``num_steps`` evenly spaced training timesteps (all of them by default)."""
    betas_full = beta_schedule(cfg.schedule, cfg.num_train_steps)
    abar_full = np.cumprod(1.0 - betas_full)
    k = cfg.num_train_steps if num_steps is None else num_steps
    if not 1 <= k <= cfg.num_train_steps:
        raise ValueError(f"num_steps must be in [1, {cfg.num_train_steps}], got {k}")
    # Evenly spaced, first and last training step included; a 1-step chain starts from pure noise.
    first = 0 if k > 1 else cfg.num_train_steps - 1
    timesteps = np.round(np.linspace(first, cfg.num_train_steps - 1, k)).astype(np.int64)
    abar = abar_full[timesteps]
    abar_prev = np.concatenate([[1.0], abar[:-1]])
    return Schedule(timesteps, abar, abar_prev, 1.0 - abar / abar_prev)


def train_schedule(cfg: DiffusionConfig) -> Schedule:
    return make_schedule(cfg, None)


def inference_schedule(cfg: DiffusionConfig) -> Schedule:
    return make_schedule(cfg, cfg.num_inference_steps)


def _bcast(v: Array, x: Array) -> Array:
    """Per-example scalars (B,) -> broadcastable against x (B, ...)."""
    return jnp.reshape(v, v.shape + (1,) * (x.ndim - v.ndim))


def q_sample(cfg: DiffusionConfig, x0: Array, t: Array, noise: Array) -> Array:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, for training timesteps t (B,)."""
    abar = jnp.asarray(train_schedule(cfg).alphas_cumprod, jnp.float32)[t]
    return _bcast(jnp.sqrt(abar), x0) * x0 + _bcast(jnp.sqrt(1.0 - abar), x0) * noise


def draw_noise(key: Array, shape: tuple[int, ...], cfg: DiffusionConfig) -> tuple[Array, Array]:
    """A training step's draws for ``shape[0]`` examples: uniform timesteps (N,) int32 and noise ``shape``."""
    k_t, k_noise = jax.random.split(key)
    t = jax.random.randint(k_t, (shape[0],), 0, cfg.num_train_steps, dtype=jnp.int32)
    return t, jax.random.normal(k_noise, shape, jnp.float32)


def epsilon_loss(denoise_fn: DenoiseFn, x0: Array, cond: Any, key: Array, cfg: DiffusionConfig,
                 draws: tuple[Array, Array] | None = None) -> Array:
    """Per-example epsilon MSE (B,), averaged over the non-batch axes.

    Each example gets its own uniform timestep and noise (:func:`draw_noise` of ``key``, or ``draws``:
    the leading rows of a larger batch's draws); callers weight and reduce the result (masked tokens,
    examples without actions).
    """
    t, noise = draw_noise(key, x0.shape, cfg) if draws is None else draws
    noise = noise.astype(x0.dtype)
    eps = denoise_fn(q_sample(cfg, x0, t, noise), t, cond)
    return jnp.mean(jnp.square(eps - noise).reshape(x0.shape[0], -1), axis=-1)


def _chain_constants(cfg: DiffusionConfig, num_steps: int | None) -> dict[str, Array]:
    """Per-step coefficients of the sampling chain, derived in float64 and cast once.

    Deriving them in float64 keeps identities exact in float32 that would not
    survive float32 arithmetic, e.g. the last DDPM step returns x0 itself
    (coefficients 1 and 0), so clipped samples stay inside the clip range.
    """
    s = make_schedule(cfg, cfg.num_inference_steps if num_steps is None else num_steps)
    abar, abar_prev, beta = s.alphas_cumprod, s.alphas_cumprod_prev, s.betas
    posterior_var = beta * (1.0 - abar_prev) / (1.0 - abar)
    ddim_sigma = cfg.ddim_eta * np.sqrt((1.0 - abar_prev) / (1.0 - abar) * (1.0 - abar / abar_prev))
    consts = {
        "sqrt_abar": np.sqrt(abar),
        "sqrt_1m_abar": np.sqrt(1.0 - abar),
        "sqrt_recip_abar": 1.0 / np.sqrt(abar),
        "sqrt_recipm1_abar": np.sqrt(1.0 / abar - 1.0),
        "mean_coef_x0": beta * np.sqrt(abar_prev) / (1.0 - abar),
        "mean_coef_xt": (1.0 - abar_prev) * np.sqrt(1.0 - beta) / (1.0 - abar),
        "ddpm_std": np.sqrt(posterior_var if cfg.variance == "small" else beta) * (np.arange(len(beta)) > 0),
        "sqrt_abar_prev": np.sqrt(abar_prev),
        "ddim_dir": np.sqrt(np.maximum(1.0 - abar_prev - ddim_sigma**2, 0.0)),
        "ddim_sigma": ddim_sigma,
    }
    out = {k: jnp.asarray(v, jnp.float32) for k, v in consts.items()}
    out["timesteps"] = jnp.asarray(s.timesteps, jnp.int32)
    return out


def _run_chain(step_fn, denoise_fn, cond, shape, key, cfg, num_steps):
    """Shared driver: x_K ~ N(0, I), then ``step_fn`` from k = K-1 down to 0 inside one lax.scan.

    At each step eps is predicted, x0 derived from it (clipped when
    cfg.clip_sample, with eps re-derived from the clipped x0 so both agree)
    and handed to ``step_fn(x0, eps, z, c)`` with c the step's constants.
    """
    consts = _chain_constants(cfg, num_steps)
    n = consts["timesteps"].shape[0]
    k_init, k_steps = jax.random.split(key)
    x = jax.random.normal(k_init, shape, jnp.float32)

    def body(x, inp):
        k, step_key = inp
        c = {name: v[k] for name, v in consts.items()}
        eps = denoise_fn(x, jnp.full((shape[0],), c["timesteps"], jnp.int32), cond)
        x0 = c["sqrt_recip_abar"] * x - c["sqrt_recipm1_abar"] * eps
        if cfg.clip_sample:
            x0 = jnp.clip(x0, -cfg.clip_range, cfg.clip_range)
            eps = (x - c["sqrt_abar"] * x0) / c["sqrt_1m_abar"]
        z = jax.random.normal(step_key, shape, jnp.float32)
        return step_fn(x, x0, eps, z, c).astype(x.dtype), None

    x, _ = jax.lax.scan(body, x, (jnp.arange(n - 1, -1, -1), jax.random.split(k_steps, n)))
    return x


def sample_ddpm(
    denoise_fn: DenoiseFn,
    cond: Any,
    shape: tuple[int, ...],
    key: Array,
    cfg: DiffusionConfig,
    temperature: float = 1.0,
    num_steps: int | None = None,
) -> Array:
    """Ancestral DDPM sampling over the respaced chain; ``temperature`` scales the per-step noise (MAR)."""

    def step(x, x0, eps, z, c):
        return c["mean_coef_x0"] * x0 + c["mean_coef_xt"] * x + c["ddpm_std"] * temperature * z

    return _run_chain(step, denoise_fn, cond, shape, key, cfg, num_steps)


def sample_ddim(
    denoise_fn: DenoiseFn,
    cond: Any,
    shape: tuple[int, ...],
    key: Array,
    cfg: DiffusionConfig,
    temperature: float = 1.0,
    num_steps: int | None = None,
) -> Array:
    """DDIM sampling (eta = cfg.ddim_eta) over the respaced chain."""

    def step(x, x0, eps, z, c):
        return c["sqrt_abar_prev"] * x0 + c["ddim_dir"] * eps + c["ddim_sigma"] * temperature * z

    return _run_chain(step, denoise_fn, cond, shape, key, cfg, num_steps)


def sample(
    denoise_fn: DenoiseFn,
    cond: Any,
    shape: tuple[int, ...],
    key: Array,
    cfg: DiffusionConfig,
    temperature: float = 1.0,
    num_steps: int | None = None,
) -> Array:
    """The sampler named by ``cfg.sampler``."""
    fn = sample_ddpm if cfg.sampler == "ddpm" else sample_ddim
    return fn(denoise_fn, cond, shape, key, cfg, temperature, num_steps)
