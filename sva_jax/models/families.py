"""Model families: one record per value of ``--model``, the only place that knows what each model is.

A :class:`Family` says how a model is configured from the training config,
how it trains (parameters, model inputs from loader batches, loss), how it
acts (normalized action chunks from images, optionally predicted video),
whether it works in the frozen VAE's latent space and takes a trace, and what
its runs are called. The trainer (:mod:`sva_jax.train.programs`), policy
loading (:mod:`sva_jax.train.policy`), evaluation and the experiment runner
look the record up by ``cfg.model``; adding a model is one :func:`register`
call with a new record.

Every function of a record is pure; those that run inside ``jax.jit`` take a
:class:`Setup` first (static: the run's configs and the VAE's latent scale)
and arrays after it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import numpy as np

from sva_jax.data import windows
from sva_jax.models import sva as sva_lib
from sva_jax.models import vae as vae_lib
from sva_jax.models.diffusion_policy import DiffusionPolicy

Array = Any

STAGES = ("vae", "pretrain", "finetune")
TRACE_MODES = sva_lib.TRACE_MODES


@dataclasses.dataclass(frozen=True)
class Setup:
    """What a family's functions know besides weights and arrays (hashable: safe as a jit closure)."""

    cfg: Any  # the run's sva_jax.config.TrainConfig
    model: Any  # Family.model_config(cfg)
    stage: str = "finetune"  # the stage being trained ("finetune" for a trained policy)
    latent_scale: float | None = None  # families in the VAE's latent space: what the vae stage measured
    cached: tuple[str, ...] = ()  # model inputs that arrive as cached VAE posterior moments (sva_jax.data.latents)
    actionless_windows: bool = True  # whether the stage's batches may hold windows without actions (video data)


def _no_check(cfg: Any) -> None:
    return None


def _one_token(setup: Setup) -> int:
    return 1


def _all_frames(setup: Setup) -> None:
    return None


@dataclasses.dataclass(frozen=True)
class Family:
    """One model family. ``act`` / ``predict_video`` take images in [-1, 1] and return NORMALIZED actions.

    Signatures (``s`` a :class:`Setup`; ``trace`` / ``lang`` are always passed, a family reads what it uses):

    * ``init(s, key) -> params``
    * ``inputs(s, batch, text) -> dict``: loader batch (NumPy) and the (languages, D) text table -> what
      ``loss`` reads
    * ``loss(s, params, frozen, inputs, key) -> (loss, metrics)``; ``frozen`` maps each of
      :attr:`frozen_stages` to that stage's EMA weights
    * ``act(s, params, frozen, history, trace, lang, key[, proprio]) -> (B, chunk, 7)``; ``proprio`` (B, D)
      normalized, the robot's state at the current frame, is passed only to a policy trained with
      ``--data.proprio`` (a family that never reads it need not take it)
    * ``predict_video(...same...) -> (future (B, h, H, W, 3) in [-1, 1], actions)``, or None: no video head
    * ``encode_frames(s, frozen, frames) -> latents`` (FVD surrogate), or None
    * ``frames_read(s) -> (k, m) | None``: the training windows' history and future frames ``inputs``
      reads (the last k, the first m), which are all the loader reads; None: every one
    """

    name: str  # the value of --model
    model_config: Callable[[Any], Any]  # TrainConfig -> the model's config, data-derived fields filled in
    run_name: Callable[[Any], str]  # TrainConfig -> the policy's name ("sva-channel", "uva", ...)
    uses_trace: Callable[[Setup], bool]  # whether act and the model inputs read the trace image
    init: Callable[..., Any]
    inputs: Callable[..., dict]
    loss: Callable[..., tuple[Array, dict]]
    act: Callable[..., Array]
    predict_video: Callable[..., tuple[Array, Array]] | None = None
    encode_frames: Callable[..., Array] | None = None
    tokens_per_sample: Callable[[Setup], int] = _one_token  # sequence length, for tokens/s
    check: Callable[[Any], None] = _no_check  # TrainConfig cross-field checks (ValueError naming the fields)
    trace_modes: tuple[str, ...] = ()  # values --trace-mode accepts, the default first; (): the flag must stay unset
    uses_vae: bool = False  # trains in the frozen VAE's latent space: stages vae -> pretrain -> finetune
    frames_read: Callable[[Setup], tuple[int, int] | None] = _all_frames

    @property
    def stages(self) -> tuple[str, ...]:
        """The stages this family trains, in order."""
        return STAGES if self.uses_vae else ("finetune",)

    @property
    def frozen_stages(self) -> tuple[str, ...]:
        """Earlier stages whose EMA weights later stages (and the policy) use frozen."""
        return ("vae",) if self.uses_vae else ()

    @property
    def trains_on_video(self) -> bool:
        """Whether actionless video is part of its finetune data (models that predict video)."""
        return self.predict_video is not None


FAMILIES: dict[str, Family] = {}


def register(family: Family) -> Family:
    """Add a family to :data:`FAMILIES` (its name becomes a valid ``--model``)."""
    if family.name in FAMILIES:
        raise ValueError(f"model family {family.name!r} is already registered")
    FAMILIES[family.name] = family
    return family


def get(name: str) -> Family:
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"TrainConfig.model: unknown model {name!r}; choose one of {tuple(FAMILIES)}") from None


# ----------------------------------------------------------------- SVA and UVA
def _sva_config(cfg: Any, trace_mode: str, use_lang: bool) -> sva_lib.SVAConfig:
    d = cfg.data
    return dataclasses.replace(
        cfg.sva, trace_mode=trace_mode, latent_size=cfg.vae.latent_size, latent_channels=cfg.vae.latent_channels,
        n_history=d.history, n_future=d.future, action_chunk=d.chunk, action_dim=7, text_dim=cfg.text.dim,
        use_lang=use_lang, compute_dtype="bfloat16" if cfg.bf16 else "float32", proprio_dim=proprio_dim(cfg),
    )


def proprio_dim(cfg: Any) -> int:
    """Width of the policy's proprio input (``--data.proprio``'s keys); 0 without one."""
    return windows.WindowSpec(proprio=tuple(cfg.data.proprio)).proprio_dim


def _sva_trace_mode(cfg: Any) -> str:
    return cfg.trace_mode or TRACE_MODES[0]


def _check_vae_size(cfg: Any) -> None:
    if cfg.vae.image_size != cfg.data.image_size:
        raise ValueError(f"vae.image_size={cfg.vae.image_size} must equal data.image_size={cfg.data.image_size}")


def _sva_uses_trace(s: Setup) -> bool:
    return s.model.trace_mode != "none"


def _sva_inputs(s: Setup, batch: dict, text: np.ndarray) -> dict:
    out = {"history": batch["history"], "future": batch["future"], "actions": batch["actions"],
           "has_actions": batch["has_actions"] & (s.stage != "pretrain")}
    if _sva_uses_trace(s):
        out["trace"] = batch["trace"]
    if s.model.use_lang:
        out["lang"] = text[batch["language_id"]]
    if s.model.proprio_dim:
        out["proprio"] = batch["proprio"]
    return out


def _sva_loss(s: Setup, params: Any, frozen: Any, batch: dict, key: Array) -> tuple[Array, dict]:
    k_enc, k_mode, k_loss = jax.random.split(key, 3)
    latents = sva_lib.encode_window_images(frozen["vae"], s.cfg.vae, s.latent_scale, batch, k_enc, s.cached)
    model = sva_lib.SVA(s.model)
    b = batch["history"].shape[0]
    if s.stage == "pretrain":
        return model.loss(params, latents, k_loss, sva_lib.MODE_VIDEO)
    # The video head only where sample_modes can put a video mode, unless a window without actions
    # (trained in video mode wherever it lands) may be in the batch.
    video_windows = None if s.actionless_windows else model.video_windows(b)
    return model.loss(params, latents, k_loss, model.sample_modes(k_mode, b), video_windows)


def _sva_obs(s: Setup, frozen: Any, history: Array, trace: Array | None, lang: Array | None):
    """Images -> (history latents, trace latents or None, lang or None) as the SVA model takes them."""
    batch = {"history": history, **({"trace": trace} if _sva_uses_trace(s) else {})}
    lat = sva_lib.encode_window_images(frozen["vae"], s.cfg.vae, s.latent_scale, batch)
    return lat["history"], lat.get("trace"), lang if s.model.use_lang else None


def _sva_act(s: Setup, params: Any, frozen: Any, history: Array, trace: Array, lang: Array, key: Array,
             proprio: Array | None = None) -> Array:
    return sva_lib.SVA(s.model).predict_actions(params, *_sva_obs(s, frozen, history, trace, lang), key, proprio)


def _sva_predict_video(s: Setup, params: Any, frozen: Any, history: Array, trace: Array, lang: Array,
                       key: Array, proprio: Array | None = None) -> tuple[Array, Array]:
    future, actions = sva_lib.SVA(s.model).predict_video_and_actions(
        params, *_sva_obs(s, frozen, history, trace, lang), key, proprio)
    return vae_lib.decode_latents(frozen["vae"], future, s.cfg.vae, s.latent_scale), actions


def _vae_encode_frames(s: Setup, frozen: Any, frames: Array) -> Array:
    return vae_lib.encode_latents(frozen["vae"], frames, s.cfg.vae, s.latent_scale)


def _latent_family(name: str, model_config: Callable, run_name: Callable, trace_modes: tuple[str, ...]) -> Family:
    """A video-action model on the frozen VAE's latents (SVA's code; UVA is SVA without a trace)."""
    return Family(
        name=name, model_config=model_config, run_name=run_name, uses_trace=_sva_uses_trace,
        init=lambda s, key: sva_lib.SVA(s.model).init(key), inputs=_sva_inputs, loss=_sva_loss, act=_sva_act,
        predict_video=_sva_predict_video, encode_frames=_vae_encode_frames,
        tokens_per_sample=lambda s: s.model.seq_len, check=_check_vae_size, trace_modes=trace_modes,
        uses_vae=True,
    )


# ------------------------------------------------------------ Diffusion Policy
def _dp_config(cfg: Any, cond_mode: str) -> Any:
    return dataclasses.replace(cfg.dp, cond_mode=cond_mode, image_size=cfg.data.image_size, horizon=cfg.data.chunk,
                               action_dim=7, text_dim=cfg.text.dim, proprio_dim=proprio_dim(cfg))


def _check_dp(cfg: Any) -> None:
    if cfg.dp.crop_size > cfg.data.image_size:
        raise ValueError(f"dp.crop_size={cfg.dp.crop_size} exceeds data.image_size={cfg.data.image_size}")
    if cfg.dp.n_obs_steps > cfg.data.history:
        raise ValueError(f"dp.n_obs_steps={cfg.dp.n_obs_steps} exceeds data.history={cfg.data.history}")


def _dp_uses_trace(s: Setup) -> bool:
    return s.model.cond_mode == "trace"


def _dp_cond(s: Setup, trace: Array | None, lang: Array | None):
    return (trace if _dp_uses_trace(s) else None), (lang if s.model.cond_mode == "lang" else None)


def _dp_inputs(s: Setup, batch: dict, text: np.ndarray) -> dict:
    out = {"obs": batch["history"][:, -s.model.n_obs_steps:], "actions": batch["actions"]}
    if _dp_uses_trace(s):
        out["trace"] = batch["trace"]
    if s.model.cond_mode == "lang":
        out["lang"] = text[batch["language_id"]]
    if s.model.proprio_dim:
        out["proprio"] = batch["proprio"]
    return out


def _dp_loss(s: Setup, params: Any, frozen: Any, batch: dict, key: Array) -> tuple[Array, dict]:
    return DiffusionPolicy(s.model).loss(params, batch, key)


def _dp_act(s: Setup, params: Any, frozen: Any, history: Array, trace: Array, lang: Array, key: Array,
            proprio: Array | None = None) -> Array:
    obs = history[:, -s.model.n_obs_steps:]
    return DiffusionPolicy(s.model).predict_actions(params, obs, *_dp_cond(s, trace, lang), key, proprio)


def _dp_frames(s: Setup) -> tuple[int, int]:
    return s.model.n_obs_steps, 0  # the observation frames; no future


def _dp_family(name: str, cond_mode: str) -> Family:
    """Diffusion Policy on images (robot data only, finetune stage only)."""
    return Family(
        name=name, model_config=lambda cfg: _dp_config(cfg, cond_mode), run_name=lambda cfg: name,
        uses_trace=_dp_uses_trace, init=lambda s, key: DiffusionPolicy(s.model).init(key), inputs=_dp_inputs,
        loss=_dp_loss, act=_dp_act, check=_check_dp, frames_read=_dp_frames,
    )


register(_latent_family("sva", lambda cfg: _sva_config(cfg, _sva_trace_mode(cfg), cfg.sva.use_lang),
                        lambda cfg: f"sva-{_sva_trace_mode(cfg)}", TRACE_MODES))
register(_latent_family("uva", lambda cfg: _sva_config(cfg, "none", True),  # UVA is told the task in words
                        lambda cfg: "uva", ("none",)))
register(_dp_family("dp", "lang"))
register(_dp_family("dp_tr", "trace"))
