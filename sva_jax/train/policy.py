"""Trained models as policies: batched prediction for end-of-stage metrics, and loading a run's policy.

Loading reads the run's ``finetune/policy.json`` (written by the trainer when
the finetune stage starts) and the EMA weights of the model's last finetune
checkpoint and of its family's frozen stages, nothing else::

    RUN/finetune/policy.json   format, the TrainConfig, latent scale, action statistics, window spec,
                               data files (absolute) and instructions

The act / predict functions come from the model's family record
(:mod:`sva_jax.models.families`), so what training reports on held-out
windows and what evaluation executes are the same code.
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable

import jax
import numpy as np

from sva_jax import config as config_lib
from sva_jax import runtime
from sva_jax.config import TrainConfig
from sva_jax.data import windows
from sva_jax.models import families
from sva_jax.models.text import TextEncoder
from sva_jax.train import checkpoint as ckpt_lib
from sva_jax.train import programs
from sva_jax.train.bundle import PolicyBundle

Array = Any

POLICY_FORMAT = "sva_jax.policy/1"


def policy_json_path(run_dir: str) -> str:
    return os.path.join(run_dir, "finetune", "policy.json")


def batch_predictor(setup: families.Setup, with_video: bool) -> Callable:
    """jit-compiled ``(params, frozen, history, trace, lang, key[, proprio]) -> (normalized actions, future or
    None)``; ``proprio`` normalized, as the loader's batches hold it, only for a policy with ``--data.proprio``
    (a family's ``act`` takes it only then).

    ``future`` (decoded frames in [-1, 1]) only with ``with_video`` for a family with a video head.
    """
    family = families.get(setup.cfg.model)
    if with_video and family.predict_video is not None:
        def predict(params, frozen, history, trace, lang, key, *proprio):
            future, actions = family.predict_video(setup, params, frozen, history, trace, lang, key, *proprio)
            return actions, future
    else:
        def predict(params, frozen, history, trace, lang, key, *proprio):
            return family.act(setup, params, frozen, history, trace, lang, key, *proprio), None
    return runtime.jit_model(predict)


# --------------------------------------------------------------- policy.json
def write_policy_json(run_dir: str, cfg: TrainConfig, latent_scale: float | None, stats: windows.ActionStats,
                      window: windows.WindowSpec, robot: tuple[str, ...], video: tuple[str, ...],
                      languages: tuple[str, ...], proprio_stats: windows.ActionStats | None = None) -> None:
    """What loading the run's policy needs besides the weights (process 0 writes it)."""
    if jax.process_index() != 0:
        return
    os.makedirs(os.path.dirname(policy_json_path(run_dir)), exist_ok=True)
    ckpt_lib.write_json(policy_json_path(run_dir), {
        "format": POLICY_FORMAT, "config": config_lib.to_json(cfg), "latent_scale": latent_scale,
        "action_stats": stats.to_json(), "window": config_lib.to_json(window),
        "proprio_stats": proprio_stats.to_json() if proprio_stats is not None else None,
        "data": {"robot": [os.path.abspath(p) for p in robot], "video": [os.path.abspath(p) for p in video],
                 "languages": list(languages)},
    })


def _read_policy_json(run_dir: str) -> tuple[TrainConfig, float | None, windows.ActionStats, windows.WindowSpec,
                                              list[str]]:
    """(config, latent scale, action stats, window spec, robot files) from policy.json."""
    path = policy_json_path(run_dir)
    if not os.path.exists(path):
        return _legacy_policy(run_dir)
    doc = ckpt_lib.read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != POLICY_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else None
        raise ckpt_lib.RunFolderError(f"{path}: field 'format' is {got!r}, expected {POLICY_FORMAT!r}")
    field = "config"
    try:
        cfg = config_lib.from_json(doc["config"], source=f"{path}: config")
        field = "action_stats"
        stats = windows.ActionStats.from_json(doc["action_stats"], source=f"{path}: action_stats")
        field = "window"
        window = config_lib.from_json(doc["window"], windows.WindowSpec, source=f"{path}: window")
        field = "latent_scale"
        scale = None if doc["latent_scale"] is None else float(doc["latent_scale"])
        field = "data.robot"
        robot = list(doc["data"]["robot"])
    except KeyError as err:
        raise ckpt_lib.RunFolderError(f"{path}: field {field!r} is missing ({err})") from None
    except (TypeError, ValueError) as err:
        raise ckpt_lib.RunFolderError(f"{path}: field {field!r}: {err}") from None
    return cfg, scale, stats, window, robot


def _legacy_policy(run_dir: str):
    """Runs trained before policy.json existed: config.json, action_stats.json, data.json, vae/done.json."""
    cfg = ckpt_lib.load_config(run_dir)
    stats = windows.ActionStats.load(os.path.join(run_dir, "action_stats.json"))
    scale = ckpt_lib.vae_latent_scale(run_dir) if "vae" in cfg.family.frozen_stages else None
    data_json = os.path.join(run_dir, "data.json")
    robot = ckpt_lib.read_json(data_json).get("robot") if os.path.exists(data_json) else None
    return cfg, scale, stats, programs.window_spec(cfg), list(robot or programs.data_files(cfg).robot)


def _proprio_stats(run_dir: str, window: windows.WindowSpec) -> windows.ActionStats | None:
    """The statistics the run normalized its proprio input with (policy.json), None for a policy without it."""
    if not window.proprio:
        return None
    path = policy_json_path(run_dir)
    data = ckpt_lib.read_json(path).get("proprio_stats")
    if data is None:
        raise ValueError(f"{path}: proprio_stats: missing for window.proprio {list(window.proprio)}")
    return windows.ActionStats.from_json(data, source=f"{path}: proprio_stats")


# ------------------------------------------------------------------- loading
def load_bundle(run_dir: str) -> PolicyBundle:
    """The run's policy (EMA weights of its last finetune checkpoint) as a :class:`PolicyBundle`."""
    if not os.path.isdir(run_dir):
        raise ckpt_lib.RunFolderError(f"run folder {run_dir!r} does not exist")
    ckpt_dir = os.path.join(run_dir, "finetune", "checkpoints")
    if not os.path.isdir(ckpt_dir) or not any(s.isdigit() for s in os.listdir(ckpt_dir)):
        raise ckpt_lib.RunFolderError(f"{run_dir}: no finetune checkpoint yet (train with actions first)")
    cfg, scale, stats, window, robot = _read_policy_json(run_dir)
    family = cfg.family
    setup = families.Setup(cfg, cfg.model_config(), "finetune", scale)
    params, _, step = ckpt_lib.final_ema(run_dir, "finetune")
    frozen = {stage: ckpt_lib.final_ema(run_dir, stage)[0] for stage in family.frozen_stages}
    encoder = TextEncoder(cfg.text)

    proprio_stats = _proprio_stats(run_dir, window)

    def normalized(proprio) -> tuple:  # the family's extra argument: (normalized proprio,) or none at all
        if not window.proprio:
            return ()
        if proprio is None:
            raise ValueError(f"{run_dir}: the policy reads its proprio {list(window.proprio)}; none was given")
        return (proprio_stats.normalize(proprio),)

    def act(history, history_mask, trace, lang, key, proprio=None):
        del history_mask  # training windows repeat the first frame the same way, unflagged to the model
        return stats.unnormalize(family.act(setup, params, frozen, history, trace, lang, key, *normalized(proprio)))

    def video(history, history_mask, trace, lang, key, proprio=None):
        del history_mask
        future, actions = family.predict_video(setup, params, frozen, history, trace, lang, key,
                                               *normalized(proprio))
        return future, stats.unnormalize(actions)

    encode = None if family.encode_frames is None else functools.partial(family.encode_frames, setup, frozen)
    return PolicyBundle(
        name=cfg.run_name, model=cfg.model, run_dir=run_dir, step=step, suite=cfg.data.suite,
        data_dir=os.path.dirname(robot[0]) if robot else "", window=window, uses_trace=family.uses_trace(setup),
        action_stats=stats, act=act, embed_language=lambda texts: encoder(list(texts)).astype(np.float32),
        predict_video=video if family.predict_video is not None else None, encode_frames=encode,
    )


__all__ = ["POLICY_FORMAT", "batch_predictor", "load_bundle", "policy_json_path", "write_policy_json"]
