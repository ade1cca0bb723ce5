"""What each (model, stage) trains: parameters, loss, model inputs from loader batches, data sources.

A :class:`Program` is everything the generic loop in :mod:`sva_jax.train.trainer`
needs to know about one stage, so the loop itself has no model-specific code.
The VAE stage is shared; the others come from the model's family record
(:mod:`sva_jax.models.families`):

=========  ===========  =============================================  ==========================
stage      models       loss                                           data
=========  ===========  =============================================  ==========================
vae        sva, uva     KL-VAE reconstruction + KL on single frames    every file, train split
                        (and trace images: VAEConfig.trace_fraction)
pretrain   sva, uva     video mode only (actionless + robot videos)    every file, as video only
finetune   sva, uva     one of the five modes per window, drawn with   robot files with actions,
                        SVAConfig.mode_weights; actionless windows     actionless files as video
                        always video
finetune   dp, dp_tr    epsilon MSE on the action chunk                robot files only
=========  ===========  =============================================  ==========================
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import numpy as np

from sva_jax.config import TrainConfig
from sva_jax.data import generate as generate_lib
from sva_jax.data import hdf5
from sva_jax.data import windows
from sva_jax.data.loader import Source
from sva_jax.models import families
from sva_jax.models import vae as vae_lib
from sva_jax.models.text import TextEncoder
from sva_jax.sim.scene import EMBODIMENTS
from sva_jax.suite import get_suite, task_names

Array = Any


@dataclasses.dataclass(frozen=True)
class DataFiles:
    """The run's HDF5 files, split by role."""

    robot: tuple[str, ...]  # files whose actions train the policy
    video: tuple[str, ...]  # actionless: tasks marked actionless, plus extra video files

    @property
    def all(self) -> tuple[str, ...]:
        return self.robot + self.video


def _expand(cfg: TrainConfig, field: str) -> set[str]:
    """A task-list field of ``cfg.data`` with suite names expanded to their tasks, checked against the suite."""
    try:
        return set(task_names(cfg.data.suite, getattr(cfg.data, field)))
    except ValueError as err:
        raise ValueError(f"data.{field}: {err}") from None


def task_file(cfg: TrainConfig, task: str) -> str:
    """Where a task's demos live in the run's data folder."""
    return generate_lib.task_path(cfg.data.resolved_dir(), task)


def trained_tasks(cfg: TrainConfig) -> list[str]:
    """The suite's tasks less ``data.exclude_tasks``, in suite order."""
    excluded = _expand(cfg, "exclude_tasks")
    return [t.name for t in get_suite(cfg.data.suite) if t.name not in excluded]


def data_files(cfg: TrainConfig) -> DataFiles:
    """Robot files (actions train the policy) and video files: ``data.actionless_tasks`` (a task or a
    whole suite, e.g. "libero90" in the ``libero`` suite) plus ``data.extra_video`` and the
    ``data.embodiment_video`` files of every trained task; ``data.exclude_tasks`` are left out entirely."""
    bad = [e for e in cfg.data.embodiment_video if e == "panda" or e not in EMBODIMENTS]
    if bad:
        raise ValueError(f"data.embodiment_video: {bad} are not other embodiments; "
                         f"choose from {[e for e in EMBODIMENTS if e != 'panda']}")
    d = cfg.data
    actionless = _expand(cfg, "actionless_tasks")
    names = trained_tasks(cfg)
    if not [n for n in names if n not in actionless]:
        raise ValueError(f"data.actionless_tasks / data.exclude_tasks leave no task of suite {d.suite!r} with "
                         "actions; the finetune stage needs tasks with actions")
    robot = tuple(task_file(cfg, n) for n in names if n not in actionless)
    video = tuple(task_file(cfg, n) for n in names if n in actionless) + tuple(d.extra_video)
    video += tuple(generate_lib.task_path(d.resolved_dir(), n, e) for e in d.embodiment_video for n in names)
    return DataFiles(robot, video)


def window_spec(cfg: TrainConfig) -> windows.WindowSpec:
    d = cfg.data
    return windows.WindowSpec(history=d.history, future=d.future, stride=d.stride, chunk=d.chunk,
                              trace_span=d.trace_span, image_hw=(d.image_size, d.image_size),
                              trace_thickness=d.trace_thickness, action_pad=d.action_pad, proprio=tuple(d.proprio))


@dataclasses.dataclass(frozen=True)
class Program:
    stage: str
    init: Callable[[Array], Any]  # key -> fresh params
    loss: Callable[[Any, Any, dict, Array], tuple[Array, dict]]  # (params, frozen, batch, key) -> loss, metrics
    model_inputs: Callable[[dict], dict]  # loader batch (NumPy) -> the arrays ``loss`` reads
    sources: tuple[Source, ...]
    windows_per_batch: int  # loader batch size (VAE: frames come 8 to a window)
    tokens_per_sample: int  # sequence length, for tokens/s
    cached_latents: bool = False  # history / future arrive as cached VAE moments (trainer builds the cache)
    setup: families.Setup | None = None  # the policy stages: what the family's functions are closed over
    text: np.ndarray | None = None  # (languages, D) instruction vectors, indexed by the loader's language_id
    frames_read: tuple[int, int] | None = None  # the window frames model_inputs reads (Loader's frames_read)


def text_table(cfg: TrainConfig, languages: tuple[str, ...]) -> np.ndarray:
    """(num_languages, text_dim) instruction vectors, indexed by the loader's ``language_id``."""
    return TextEncoder(cfg.text)(list(languages)).astype(np.float32)


def _sources(paths: tuple[str, ...], actionless: bool | None) -> tuple[Source, ...]:
    return tuple(Source(p, actionless=True if actionless else None) for p in paths)


def setup(cfg: TrainConfig, stage: str, latent_scale: float | None, actionless_windows: bool = True) -> families.Setup:
    """The family's view of ``stage`` of this run (latent cache: training inputs of latent families only)."""
    on_latents = "vae" in cfg.family.frozen_stages
    cached = ("history", "future") if on_latents and cfg.latent_cache and stage != "vae" else ()
    if on_latents and latent_scale is None:
        raise ValueError(f"model {cfg.model!r} trains on VAE latents: the vae stage's latent scale is needed")
    return families.Setup(cfg, cfg.model_config(), stage, latent_scale, cached, actionless_windows)


def vae_trace_count(vcfg: vae_lib.VAEConfig, batch_size: int) -> int:
    """How many of a vae-stage batch's ``batch_size`` images are trace images (``VAEConfig.trace_fraction``)."""
    return int(round(vcfg.trace_fraction * batch_size))


def _vae_program(cfg: TrainConfig, files: DataFiles) -> Program:
    sc, vcfg = cfg.vae_stage, cfg.vae
    frames_per_window = cfg.data.history + cfg.data.future
    n_traces = vae_trace_count(vcfg, sc.batch_size)  # one trace image per window
    n_frames = sc.batch_size - n_traces
    windows_per_batch = max(1, -(-n_frames // frames_per_window), n_traces)

    def inputs(batch):
        frames = np.concatenate([batch["history"], batch["future"]], axis=1)
        frames = frames.reshape((-1,) + frames.shape[2:])[:n_frames]
        return {"frames": np.concatenate([frames, batch["trace"][:n_traces]]) if n_traces else frames}

    def loss(params, frozen, batch, key):
        return vae_lib.loss(params, batch["frames"], key, vcfg)

    return Program("vae", lambda k: vae_lib.init(k, vcfg), loss, inputs, _sources(files.all, True),
                   windows_per_batch, vcfg.latent_size**2)


def build(cfg: TrainConfig, stage: str, files: DataFiles, languages: tuple[str, ...],
          latent_scale: float | None = None, actionless_windows: bool | None = None) -> Program:
    """The program of ``stage``. ``latent_scale``: what the vae stage measured (families on VAE latents).
    ``actionless_windows``: whether a batch may hold windows without actions (Setup.actionless_windows);
    None: whether a source is video only or its file says so. True costs SVA / UVA the video head on
    every window (benchmarks pass it for the step as it was before sample_modes' layout)."""
    family = cfg.family
    if stage not in family.stages:
        raise ValueError(f"model {cfg.model!r} has no stage {stage!r}")
    if stage == "vae":
        return _vae_program(cfg, files)
    if stage == "pretrain":
        sources = _sources(files.all, True)
    else:
        sources = _sources(files.robot, None) + (_sources(files.video, True) if family.trains_on_video else ())
    if actionless_windows is None:
        actionless_windows = any(src.actionless or (src.actionless is None and hdf5.file_actionless(src.path))
                                 for src in sources)
    s = setup(cfg, stage, latent_scale, actionless_windows)
    text = text_table(cfg, languages)
    return Program(
        stage, init=functools.partial(family.init, s), loss=functools.partial(family.loss, s),
        model_inputs=lambda batch: family.inputs(s, batch, text), sources=sources,
        windows_per_batch=cfg.stage_config(stage).batch_size, tokens_per_sample=family.tokens_per_sample(s),
        cached_latents=bool(s.cached), setup=s, text=text, frames_read=family.frames_read(s),
    )
