"""Trained models as policies: batched prediction for end-of-stage metrics and the eval bundle.

Both paths go through :func:`predict_batch`'s pieces, so what training
reports on held-out windows and what evaluation executes are the same code.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from sva_jax.config import TrainConfig
from sva_jax.data import windows
from sva_jax.models import sva as sva_lib
from sva_jax.models import vae as vae_lib
from sva_jax.models.diffusion_policy import DiffusionPolicy
from sva_jax.models.text import TextEncoder
from sva_jax.train import checkpoint as ckpt_lib
from sva_jax.train import programs
from sva_jax.train.bundle import PolicyBundle

Array = Any


def _policy_fns(cfg: TrainConfig, params: Any, frozen: Any, meta: dict):
    """(act_normalized, predict_video or None, encode_frames or None) closed over the weights.

    act_normalized(history, trace, lang, key) -> (B, chunk, 7) in [-1, 1].
    """
    mcfg = cfg.model_config()
    if cfg.uses_vae:
        model = sva_lib.SVA(mcfg)
        vae_params, scale = frozen["vae"], float(meta["latent_scale"])
        uses_trace, uses_lang = mcfg.trace_mode != "none", mcfg.use_lang

        def latents(history, trace):
            batch = {"history": history, **({"trace": trace} if uses_trace else {})}
            lat = sva_lib.encode_window_images(vae_params, cfg.vae, scale, batch)
            return lat["history"], lat.get("trace")

        def act(history, trace, lang, key):
            h, tr = latents(history, trace)
            return model.predict_actions(params, h, tr, lang if uses_lang else None, key)

        def predict_video(history, trace, lang, key):
            h, tr = latents(history, trace)
            future, actions = model.predict_video_and_actions(params, h, tr, lang if uses_lang else None, key)
            return vae_lib.decode_latents(vae_params, future, cfg.vae, scale), actions

        def encode_frames(frames):
            return vae_lib.encode_latents(vae_params, frames, cfg.vae, scale)

        return act, predict_video, encode_frames

    model = DiffusionPolicy(mcfg)
    n_obs = mcfg.n_obs_steps

    def dp_act(history, trace, lang, key):
        return model.predict_actions(params, history[:, -n_obs:], trace if mcfg.cond_mode == "trace" else None,
                                     lang if mcfg.cond_mode == "lang" else None, key)

    return dp_act, None, None


def predict_batch(cfg: TrainConfig, params: Any, frozen: Any, meta: dict, inputs: dict, key: Array,
                  with_video: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Normalized actions (and decoded future frames) for a batch of model inputs (programs.Program.model_inputs)."""
    act, predict_video, _ = _policy_fns(cfg, params, frozen, meta)
    history = inputs["history"] if "history" in inputs else inputs["obs"]
    trace, lang = inputs.get("trace"), inputs.get("lang")
    if with_video and predict_video is not None:
        future, actions = jax.jit(predict_video)(history, trace, lang, key)
        return np.asarray(actions), np.asarray(future)
    return np.asarray(jax.jit(act)(history, trace, lang, key)), None


def bundle_from_run(run_dir: str, cfg: TrainConfig) -> PolicyBundle:
    """Restore the run's final finetune EMA weights (and frozen VAE) into a :class:`PolicyBundle`."""
    params, extra, step = ckpt_lib.final_ema(run_dir, "finetune")
    meta = dict(extra.get("meta", {}))
    frozen = {}
    if cfg.uses_vae:
        frozen["vae"], _, _ = ckpt_lib.final_ema(run_dir, "vae")
    stats = windows.ActionStats.from_json(extra["action_stats"], source=f"{run_dir}: checkpoint extra")
    act_n, predict_video, encode_frames = _policy_fns(cfg, params, frozen, meta)
    mcfg = cfg.model_config()
    uses_trace = (cfg.uses_vae and mcfg.trace_mode != "none") or cfg.model == "dp_tr"
    encoder = TextEncoder(cfg.text)

    def act(history, history_mask, trace, lang, key):
        del history_mask  # training windows repeat the first frame the same way, unflagged to the model
        return stats.unnormalize(act_n(history, trace, lang, key))

    def video(history, history_mask, trace, lang, key):
        del history_mask
        future, actions = predict_video(history, trace, lang, key)
        return future, stats.unnormalize(actions)

    data_json = os.path.join(run_dir, "data.json")  # absolute paths, written when training started
    robot = ckpt_lib.read_json(data_json).get("robot") if os.path.exists(data_json) else None
    robot = robot or programs.data_files(cfg).robot
    data_dir = os.path.dirname(robot[0]) if robot else ""
    name = cfg.model + (f"-{mcfg.trace_mode}" if cfg.model == "sva" else "")
    if cfg.data.trace_span == "fixed":
        name += "-fixed"
    return PolicyBundle(
        name=name, model=cfg.model, run_dir=run_dir, step=step, suite=cfg.data.suite, data_dir=data_dir,
        window=programs.window_spec(cfg), uses_trace=uses_trace, action_stats=stats, act=act,
        embed_language=lambda texts: encoder(list(texts)).astype(np.float32),
        predict_video=video if predict_video is not None else None, encode_frames=encode_frames,
    )


__all__ = ["predict_batch", "bundle_from_run"]
