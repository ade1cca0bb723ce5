"""The training loop: stages vae -> pretrain -> finetune, one generic loop for all of them.

Each step is one jit-compiled, sharded call ``(state, frozen, batch) -> (state, metrics)``;
the per-step PRNG key is ``fold_in(stage_key, step)``, so a run resumed from a
checkpoint (state + loader position) continues bit-for-bit like one that
never stopped. A step whose loss or gradient is not finite is not applied,
and the loop stops with the last good checkpoint untouched.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import os
import sys
import threading
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from sva_jax import config as config_lib
from sva_jax import runtime
from sva_jax.config import STAGES, TrainConfig
from sva_jax.data import generate as generate_lib
from sva_jax.data import hdf5, windows
from sva_jax.data import latents as latents_lib
from sva_jax.data.loader import Loader, Source, batch_images_to_float, images_to_float, images_to_unit
from sva_jax.logging.mcap_log import McapLogger
from sva_jax.metrics import action as action_metrics
from sva_jax.metrics import video as video_metrics
from sva_jax.models import vae as vae_lib
from sva_jax.suite import get_suite
from sva_jax.train import checkpoint as ckpt_lib
from sva_jax.train import flops as flops_lib
from sva_jax.train import optim, programs, sharding
from sva_jax.train import policy as policy_lib

Array = Any

# Dense bf16 / tf32 tensor-core peaks per chip (vendor datasheets, SXM parts), for MFU.
PEAK_FLOPS = {"H100": (989.4e12, 494.7e12), "H200": (989.4e12, 494.7e12), "A100": (312e12, 156e12)}


class StoppedEarly(Exception):
    """This invocation's step or time budget ran out; the stage's checkpoint is on disk (rerun with --resume)."""


class NonFiniteLoss(RuntimeError):
    """The loss or gradient norm became NaN / Inf; the run stopped without applying that step."""


def peak_flops(device: Any, bf16: bool) -> float | None:
    kind = getattr(device, "device_kind", "")
    for name, (p_bf16, p_tf32) in PEAK_FLOPS.items():
        if name in kind:
            return p_bf16 if bf16 else p_tf32
    return None


# --------------------------------------------------------------------- the step
def make_train_step(loss_fn: Callable, tx: optax.GradientTransformation, lr_schedule: optax.Schedule,
                    opt: Any, stage_key: Array) -> Callable:
    def step(state: dict, frozen: Any, batch: dict) -> tuple[dict, dict]:
        """One optimizer step on ``batch`` (its images uint8, as the loader leaves them, or float)."""
        batch = batch_images_to_float(batch)
        key = jax.random.fold_in(stage_key, state["step"])
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"], frozen, batch, key)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new = {"params": params, "opt_state": opt_state, "step": state["step"] + 1}
        new["ema"] = optim.ema_update(state["ema"], params, new["step"], opt)
        new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, state)  # a bad step is not applied
        metrics = dict(metrics, grad_norm=grad_norm, finite=finite, lr=lr_schedule(state["step"]))
        return new, metrics

    return step


def init_state(params: Any, tx: optax.GradientTransformation) -> dict:
    ema = jax.tree.map(lambda x: jnp.array(x, copy=True), params)  # own buffers: the state is donated
    return {"params": params, "opt_state": tx.init(params), "ema": ema, "step": jnp.zeros((), jnp.int32)}


def step_flops(step: Callable, *args) -> float | None:
    """Model FLOPs (matmuls and convolutions, counted on the jaxpr: :mod:`sva_jax.train.flops`) of one step."""
    flops = flops_lib.count_flops(step, *args)
    return float(flops) if flops > 0 else None


# ------------------------------------------------------------------------- data
def ensure_dataset(cfg: TrainConfig) -> None:
    """Generate the suite's demos with the scripted expert where a task's file is missing or is the
    generator's own unfinished output (excluded tasks too: evaluation reads their held-out demos); any
    other unreadable file raises generate.DataFolderError. Process 0 writes; every process waits for it.
    Then the same for the ``data.embodiment_video`` files (another embodiment's video of the trained tasks)."""
    d = cfg.data
    programs.data_files(cfg)  # refuses bad data fields before anything is generated
    generating = generate_lib.GenerateConfig(suite=d.suite, demos=d.demos, valid=d.valid, out=d.resolved_dir(),
                                             image_size=d.image_size, seed=cfg.seed, max_steps=d.max_episode_steps,
                                             after_success=d.after_success)
    todo = generate_lib.pending(d.resolved_dir(), [t.name for t in get_suite(d.suite)])
    if todo:
        missing = [p for p in d.extra_video if not os.path.exists(p)]
        if missing:
            raise FileNotFoundError(f"data.extra_video: {missing} do not exist")
        print(f"generating the {d.suite!r} dataset in {d.resolved_dir()} ({d.demos} demos per task)", file=sys.stderr)
        if jax.process_index() == 0:
            generate_lib.generate(generating, todo=todo)
    trained = tuple(programs.trained_tasks(cfg))
    for embodiment in d.embodiment_video:
        todo = generate_lib.pending(d.resolved_dir(), trained, embodiment)
        if todo:
            print(f"generating {embodiment!r} video of {len(trained)} tasks in {d.resolved_dir()}", file=sys.stderr)
            if jax.process_index() == 0:
                generate_lib.generate(dataclasses.replace(generating, tasks=trained, embodiment=embodiment), todo=todo)
    sharding.sync_hosts("dataset ready")


def open_datasets(files: programs.DataFiles, after_success: int = 0) -> list:
    """Every data file of the run, opened and checked (hdf5.DatasetError names a file that cannot be used).
    A file our generator wrote with another ``after_success`` than the run's ``data.after_success`` is refused:
    its demos end differently from what the run asks for."""
    datasets: list = []
    try:
        for p in files.all:
            datasets.append(hdf5.read_dataset(p, actionless=(p in files.video) or None))
            meta = datasets[-1].info.env_metadata
            written = meta.get("after_success", 0)  # files from before the field: demos cut at the success
            if "suite" in meta and written != after_success:
                raise hdf5.DatasetError(
                    f"{p}: env_args after_success is {written}, but --data.after-success is {after_success} "
                    f"(generate the demos again into another --data.data-dir, or pass --data.after-success {written})")
    except BaseException:
        for d in datasets:
            d.close()
        raise
    return datasets


def _stats_once(path: str, compute) -> windows.ActionStats:
    """Statistics computed once per run (by ``compute()``, saved to ``path`` by the first host), then read back:
    a resumed run normalizes exactly as it started."""
    if os.path.exists(path):
        return windows.ActionStats.load(path)
    stats = compute()
    if jax.process_index() == 0:
        stats.save(path)
    return stats


def dataset_facts(cfg: TrainConfig, files: programs.DataFiles, datasets: list,
                  run_dir: str) -> tuple[windows.ActionStats, tuple]:
    """Action statistics (computed once per run, then read back) and the sorted instruction list, from
    ``datasets`` (the :func:`open_datasets` of ``files``)."""
    languages = hdf5.languages(datasets)
    data_file = os.path.join(run_dir, "data.json")
    if jax.process_index() == 0 and not os.path.exists(data_file):
        ckpt_lib.write_json(data_file, {
            "robot": [os.path.abspath(p) for p in files.robot],
            "video": [os.path.abspath(p) for p in files.video], "languages": list(languages)})
    stats = _stats_once(os.path.join(run_dir, "action_stats.json"),
                        lambda: windows.ActionStats.from_datasets(datasets, split="train"))
    return stats, languages


def proprio_facts(cfg: TrainConfig, datasets: list, run_dir: str) -> windows.ActionStats | None:
    """The policy's proprio statistics (``--data.proprio``; computed once per run, then read back), or None."""
    if not cfg.data.proprio:
        return None
    return _stats_once(os.path.join(run_dir, "proprio_stats.json"),
                       lambda: windows.proprio_stats(datasets, tuple(cfg.data.proprio), split="train"))


def _host_seed(seed: int, stage: str) -> int:
    return (seed * 1_000_003 + STAGES.index(stage) * 7919 + jax.process_index() * 104_729) % (2**31)


# -------------------------------------------------------------------- evaluation
def _grid(rows: list[np.ndarray]) -> np.ndarray:
    """Rows of (N, H, W, 3) images in [-1, 1] -> one uint8 image."""
    grid = np.concatenate([np.concatenate(list(np.asarray(images_to_unit(r))), axis=1) for r in rows], axis=0)
    return np.round(grid * 255.0).astype(np.uint8)


def valid_batch(cfg: TrainConfig, paths: tuple[str, ...], spec: windows.WindowSpec, stats: windows.ActionStats,
                size: int, actionless: bool, proprio_stats: windows.ActionStats | None = None) -> dict:
    """A fixed batch of held-out (mask/valid) windows for end-of-stage metrics and sample images."""
    sources = [Source(p, split="valid", actionless=True if actionless else None) for p in paths]
    with Loader(sources, spec, batch_size=size, seed=cfg.seed, action_stats=stats, prefetch=0,
                proprio_stats=proprio_stats) as loader:
        return loader.batch_at({"epoch": 0, "position": 0})


def _frames(batch: dict) -> np.ndarray:
    """Every history and future frame of a batch of windows, (N, H, W, 3)."""
    frames = np.concatenate([batch["history"], batch["future"]], axis=1)
    return frames.reshape((-1,) + frames.shape[2:])


def reconstruct(params: Any, frames: Array, v: vae_lib.VAEConfig) -> Array:
    return _reconstruct_program()(params, frames, v)


@functools.cache
def _reconstruct_program() -> Callable:
    return runtime.jit_model(lambda p, x, v: vae_lib.decode(p, vae_lib.encode(p, x, v)[0], v), static_argnums=2)


def vae_reconstructions(cfg: TrainConfig, ema: Any, batch: dict) -> tuple[np.ndarray, Array, np.ndarray, Array]:
    """A batch of windows' frames, their reconstructions, its trace images and theirs."""
    frames, trace = _frames(batch), batch["trace"]
    return frames, reconstruct(ema, frames, cfg.vae), trace, reconstruct(ema, trace, cfg.vae)


def vae_probe(cfg: TrainConfig, ema: Any, batch: dict) -> tuple[dict, np.ndarray]:
    """Held-out reconstruction PSNR of frames and of the windows' trace images (what SVA encodes with this
    VAE, whether or not it trained on them), and a grid of each over their reconstructions."""
    return vae_scores(*vae_reconstructions(cfg, ema, batch))


def vae_scores(frames: np.ndarray, recon: Array, trace: np.ndarray, trace_recon: Array) -> tuple[dict, np.ndarray]:
    """:func:`vae_probe`'s metrics and grid from :func:`vae_reconstructions`."""
    on_line = np.asarray(trace)[..., 0] > -1.0  # the line's pixels (traces are red on black)
    line_error = np.abs(np.asarray(images_to_unit(trace_recon)) - np.asarray(images_to_unit(trace)))[..., 0][on_line]
    metrics = {"valid_psnr": float(video_metrics.psnr(images_to_unit(recon), images_to_unit(frames))),
               "valid_frames": len(frames),
               "valid_trace_psnr": float(video_metrics.psnr(images_to_unit(trace_recon), images_to_unit(trace))),
               # mean |red error| in [0, 1] on the line's pixels alone: a reconstruction that drops the line
               # (all black) scores the line's mean brightness, however high its PSNR
               "valid_trace_line_error": float(line_error.mean()) if line_error.size else 0.0,
               "valid_traces": len(trace)}
    n = min(8, len(trace))  # as many images in each row of the grid
    return metrics, _grid([frames[:n], np.clip(recon[:n], -1, 1), trace[:n], np.clip(trace_recon[:n], -1, 1)])


def measure_latent_scale(cfg: TrainConfig, ema: Any, train_frames: np.ndarray) -> float:
    mean, logvar = runtime.jit_model(lambda p, x: vae_lib.encode(p, x, cfg.vae))(ema, train_frames)
    return vae_lib.measure_latent_scale(vae_lib.sample(jax.random.PRNGKey(cfg.seed), mean, logvar))


def evaluate_vae(cfg: TrainConfig, ema: Any, batch: dict, train_frames: np.ndarray) -> tuple[dict, dict]:
    """Held-out reconstruction PSNR, and the latent scale measured on training frames."""
    metrics, samples = vae_probe(cfg, ema, batch)
    return metrics, {"latent_scale": measure_latent_scale(cfg, ema, train_frames), "samples": samples}


def evaluate_policy(cfg: TrainConfig, program: programs.Program, act: Callable, video: Callable | None, ema: Any,
                    frozen: Any, batch: dict) -> tuple[dict, np.ndarray | None]:
    """Held-out action MSE (normalized) and, for video models, PSNR of predicted future frames.

    ``act`` / ``video``: :func:`sva_jax.train.policy.batch_predictor` of the program's setup without and with
    video (``video`` None for a family without a video head). ``valid_action_mse`` is the MSE of ``act``'s
    actions, the ones the evaluator executes (SVA's policy mode); a video model's jointly predicted actions
    (video and actions denoised together) are ``valid_joint_action_mse``, a different sampler whose error was
    6x the policy mode's on the `gpu` preset (BUILD_NOTES.md, "The `gpu` recipe").
    """
    lang = program.text[batch["language_id"]]
    proprio = (batch["proprio"],) if "proprio" in batch else ()  # only a policy with --data.proprio takes it
    key_act, key_video = jax.random.split(jax.random.PRNGKey(cfg.seed + 1))
    metrics: dict = {"valid_windows": len(batch["history"])}
    labelled = batch["action_mask"] & batch["has_actions"][:, None]

    def mse(actions) -> float:  # the evaluator's open-loop action MSE, on this batch's labelled steps
        return float(action_metrics.action_mse(actions, batch["actions"], labelled)["mse"])

    if labelled.any():
        metrics["valid_action_mse"] = mse(act(ema, frozen, batch["history"], batch["trace"], lang, key_act,
                                              *proprio)[0])
    if video is None:
        return metrics, None
    joint, future = video(ema, frozen, batch["history"], batch["trace"], lang, key_video, *proprio)
    if labelled.any():
        metrics["valid_joint_action_mse"] = mse(joint)
    future = np.asarray(future)
    metrics["valid_video_psnr"] = float(video_metrics.psnr(images_to_unit(future), images_to_unit(batch["future"])))
    n = min(4, len(future))
    image = _grid([batch["history"][:n, -1], *[np.clip(future[:n, k], -1, 1) for k in range(future.shape[1])],
                   *[batch["future"][:n, k] for k in range(future.shape[1])]])
    return metrics, image


# ------------------------------------------------------------------------ stages
@dataclasses.dataclass
class StageContext:
    cfg: TrainConfig
    run_dir: str
    mesh: Any
    files: programs.DataFiles
    stats: windows.ActionStats
    languages: tuple[str, ...]
    logger: McapLogger | None
    progress: bool
    proprio_stats: windows.ActionStats | None = None  # --data.proprio's statistics (None without it)
    started: float = dataclasses.field(default_factory=time.perf_counter)
    steps_run: int = 0  # optimizer steps taken by this invocation, all stages together
    precompiles: dict = dataclasses.field(default_factory=dict)  # stage -> (thread, info): _precompile_next

    def out_of_budget(self) -> bool:
        c = self.cfg
        return bool((c.max_steps_per_invocation and self.steps_run >= c.max_steps_per_invocation)
                    or (c.time_limit_s and time.perf_counter() - self.started >= c.time_limit_s))


def _frozen_for(ctx: StageContext, stage: str) -> tuple[dict, float | None]:
    """The family's frozen earlier stages (EMA weights) and, after the vae stage, its latent scale."""
    needed = frozen_stages(ctx.cfg, stage)
    for s in needed:
        if ckpt_lib.stage_done(ctx.run_dir, s) is None:
            raise ckpt_lib.RunFolderError(f"{ctx.run_dir}: stage {stage!r} needs a finished {s!r} stage "
                                          f"(run --stage {s}, or --stage all)")
    scale = ckpt_lib.vae_latent_scale(ctx.run_dir) if "vae" in needed else None
    return {s: ckpt_lib.final_ema(ctx.run_dir, s)[0] for s in needed}, scale


def frozen_stages(cfg: TrainConfig, stage: str) -> list[str]:
    """The stages before ``stage`` whose weights it uses frozen (the VAE's, for the latent families)."""
    return [s for s in cfg.family.frozen_stages if STAGES.index(s) < STAGES.index(stage)]


def frame_latents(ctx: StageContext, program: programs.Program, frozen: Any) -> list[dict]:
    """The latent cache of every source of ``program`` for the run's frozen VAE (encoded once, then reused)."""
    cfg = ctx.cfg
    hw = (cfg.data.image_size, cfg.data.image_size)
    vae_params = jax.device_get(frozen["vae"])
    key = latents_lib.fingerprint(vae_params, cfg.vae, hw)
    encode = runtime.jit_model(lambda p, x: jnp.concatenate(vae_lib.encode(p, images_to_float(x), cfg.vae), axis=-1))
    paths = sorted({s.path for s in program.sources})
    tables = None
    if jax.process_index() == 0:  # one host writes the cache; the others read it once it exists
        tables = latents_lib.ensure(paths, lambda x: encode(frozen["vae"], x), key, hw, progress=ctx.progress)
    sharding.sync_hosts("latent cache")
    if tables is None:
        tables = [latents_lib.load(latents_lib.cache_path(p, key)) for p in paths]
    by_path = dict(zip(paths, tables))
    return [by_path[s.path] for s in program.sources]


def _initial_params(ctx: StageContext, stage: str, program: programs.Program, key: Array) -> Any:
    """Fresh parameters, or (finetune of a family that pretrains) the pretrained EMA weights when pretraining ran."""
    pretrained = "pretrain" in ctx.cfg.family.stages and ckpt_lib.stage_done(ctx.run_dir, "pretrain")
    if stage == "finetune" and pretrained:
        params, _, _ = ckpt_lib.final_ema(ctx.run_dir, "pretrain")
        return params
    return program.init(key)


# Where the step loop's host waits, summed: "input" for the next batch (loader, then onto the device) while the
# device runs the step before; "dispatch" in the call that enqueues the step (on a GPU the host launches its
# kernels there, and waits for room in the device's queue, which a second training process on the GPU fills);
# "device" for the step before to finish (the finite-loss check, one step late). A loop whose input wait is most
# of its time and whose other waits are near zero is held up by its input.
WAITS = ("input", "dispatch", "device")


@dataclasses.dataclass
class _StageRun:
    """One stage within one invocation: what the steps of :func:`run_stage` hand each other."""

    ctx: StageContext
    stage: str
    program: programs.Program
    state: dict
    frozen: Any
    shardings: tuple  # (state, frozen)
    train_step: Callable
    loader: Loader
    ckpts: ckpt_lib.StageCheckpoints
    probe: Callable[[Any, Any], tuple[dict, np.ndarray | None]]  # (ema, frozen) -> held-out metrics, image
    start: int = 0
    compiled: Any = None
    first_batch: Any = None
    compile_s: float = 0.0
    flops: float | None = None
    last_logged: dict = dataclasses.field(default_factory=dict)
    window_start: float = 0.0  # the current logging window: its start time and steps
    window_steps: int = 0
    wall_s: dict = dataclasses.field(default_factory=dict)  # seconds of each phase of run_stage, this invocation
    prepare_s: dict = dataclasses.field(default_factory=dict)  # the prepare phase by part
    waits: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(WAITS, 0.0))  # in the step loop
    window_waits: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(WAITS, 0.0))
    warm: threading.Thread | None = None  # the closing probe's warm-up (:func:`_warm_probe`) and what it did
    warm_info: dict = dataclasses.field(default_factory=dict)
    precompiled: dict | None = None  # this stage's step compiled ahead by the stage before (_precompile_next)

    @property
    def steps(self) -> int:
        return self.ctx.cfg.stage_config(self.stage).steps

    def close(self) -> None:
        if self.warm is not None:
            self.warm.join()
        self.ckpts.close()
        self.loader.close()


def run_stage(ctx: StageContext, stage: str) -> dict:
    """Train one stage to its last step (resuming from its checkpoint), evaluate it and mark it done."""
    t = time.perf_counter()
    run = _prepare_stage(ctx, stage)
    run.wall_s["prepare"] = time.perf_counter() - t
    try:
        for name, phase in (("restore", _restore), ("compile", _compile), ("steps", _train_steps)):
            t = time.perf_counter()
            phase(run)
            run.wall_s[name] = time.perf_counter() - t
        return _finish_stage(run)
    finally:
        run.close()


def _prepare_stage(ctx: StageContext, stage: str) -> _StageRun:
    """Program, fresh (or pretrained) sharded state, frozen weights, loader and checkpoint manager; the seconds
    of each part in the run's ``prepare_s`` (done.json)."""
    cfg, mesh = ctx.cfg, ctx.mesh
    parts, t = {}, time.perf_counter()

    def part(name: str) -> None:
        nonlocal t
        parts[name], t = time.perf_counter() - t, time.perf_counter()

    frozen, scale = _frozen_for(ctx, stage)
    part("frozen")
    program = programs.build(cfg, stage, ctx.files, ctx.languages, scale)
    part("build")
    rows, n_dev, n_proc = program.windows_per_batch, mesh.devices.size, jax.process_count()
    if rows % n_dev or rows % n_proc:
        raise ValueError(f"{stage}: batch of {rows} windows does not split over {n_dev} devices / "
                         f"{n_proc} processes; choose a multiple of {n_dev}")
    stage_key, tx, lr = _stage_optimizer(cfg, stage)
    with runtime.on_host():  # fresh parameters and optimizer state built on the host, placed on the devices once
        key = jax.device_put(jax.random.fold_in(stage_key, 10**6), runtime.host_device())
        state = init_state(_initial_params(ctx, stage, program, key), tx)
    state_sh = sharding.state_sharding(state, mesh, cfg.fsdp)
    frozen_sh = sharding.state_sharding(frozen, mesh, False)
    state, frozen = jax.block_until_ready((jax.device_put(state, state_sh), jax.device_put(frozen, frozen_sh)))
    part("init")  # fresh parameters (the initializer compiled and run) or the pretrained ones, optimizer state
    if stage == "finetune":
        policy_lib.write_policy_json(ctx.run_dir, cfg, scale, ctx.stats, programs.window_spec(cfg), ctx.files.robot,
                                     ctx.files.video, ctx.languages, ctx.proprio_stats)
    tables = frame_latents(ctx, program, frozen) if program.cached_latents else None
    part("latent_cache")
    loader = stage_loader(cfg, program, ctx.stats, rows // n_proc, _host_seed(cfg.seed, stage), tables,
                          proprio_stats=ctx.proprio_stats)
    ckpts = ckpt_lib.StageCheckpoints(ctx.run_dir, stage, cfg.keep_checkpoints)
    part("loader")
    return _StageRun(ctx, stage, program, state, frozen, (state_sh, frozen_sh),
                     make_train_step(program.loss, tx, lr, cfg.optim, stage_key), loader, ckpts,
                     _held_out_probe(ctx, stage, program), prepare_s=parts)


def _stage_optimizer(cfg: TrainConfig, stage: str) -> tuple[Array, Any, Any]:
    """The stage's key (its train step's noise), optimizer and learning-rate schedule."""
    sc = cfg.stage_config(stage)
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), STAGES.index(stage))
    return key, optim.optimizer(sc, cfg.optim), optim.schedule(sc, cfg.optim)


def stage_loader(cfg: TrainConfig, program: programs.Program, stats: windows.ActionStats, batch_size: int,
                 seed: int, tables: list | None = None, **overrides: Any) -> Loader:
    """The loader a stage trains from: images left uint8 for the step to convert on the device, only the
    frames the program reads, ``tables`` its latent cache. ``overrides``: Loader arguments, for benchmarks."""
    kwargs = dict(action_stats=stats, num_workers=cfg.data.num_workers, prefetch=cfg.data.prefetch,
                  processes=cfg.data.worker_processes, float_images=False, frame_latents=tables, frames_read=program.frames_read)
    return Loader(program.sources, programs.window_spec(cfg), batch_size=batch_size, seed=seed,
                  **{**kwargs, **overrides})


def _held_out_probe(ctx: StageContext, stage: str, program: programs.Program) -> Callable:
    """``(ema, frozen) -> (metrics, image)`` on a fixed batch of held-out windows (loaded on first use)."""
    cfg, robot = ctx.cfg, stage == "finetune"
    paths = ctx.files.robot if robot else ctx.files.all
    batch = functools.cache(lambda: valid_batch(cfg, paths, programs.window_spec(cfg), ctx.stats,
                                                16 if stage == "vae" else 8, actionless=not robot,
                                                proprio_stats=ctx.proprio_stats))
    if stage == "vae":
        return lambda ema, frozen: vae_probe(cfg, ema, batch())
    act = policy_lib.batch_predictor(program.setup, with_video=False)
    video = policy_lib.batch_predictor(program.setup, with_video=True) if cfg.family.predict_video else None
    return lambda ema, frozen: evaluate_policy(cfg, program, act, video, ema, frozen, batch())


def _restore(run: _StageRun) -> None:
    """Continue from the stage's latest checkpoint (state and loader position), if there is one."""
    run.start = run.ckpts.latest_step() or 0
    if run.start:
        run.state, extra = run.ckpts.restore(run.start, run.state)
        run.loader.set_state({**extra["loader"], "seed": run.loader.seed})
        print(f"{run.stage}: resumed at step {run.start} from {run.ckpts.directory}", file=sys.stderr)


def _jit_step(train_step: Callable, shardings: tuple, mesh: Any) -> Any:
    """The jitted, sharded train step ``(state, frozen, batch) -> (state, metrics)``, the state donated."""
    state_sh, frozen_sh = shardings
    return runtime.jit_model(train_step, in_shardings=(state_sh, frozen_sh, sharding.batch_sharding(mesh)),
                             out_shardings=(state_sh, sharding.replicated(mesh)), donate_argnums=(0,))


def _compile(run: _StageRun) -> None:
    """Compile the sharded step on the first batch (from JAX's persistent cache where the stage before
    compiled it already: :func:`_precompile_next`); count its FLOPs."""
    mesh = run.ctx.mesh
    run.first_batch = sharding.global_batch(run.program.model_inputs(next(run.loader)), mesh)
    t0 = time.perf_counter()
    ahead = run.ctx.precompiles.pop(run.stage, None)
    if ahead is not None:
        ahead[0].join()
        run.precompiled = dict(ahead[1], waited_s=time.perf_counter() - t0)
    run.compiled = _jit_step(run.train_step, run.shardings, mesh).lower(run.state, run.frozen,
                                                                         run.first_batch).compile()
    run.compile_s = time.perf_counter() - t0
    run.flops = step_flops(run.train_step, run.state, run.frozen, run.first_batch)
    said = f"{run.stage}: step ready in {run.compile_s:.1f} s"  # now: a run cut short has no done.json to say it
    if (pre := run.precompiled) is not None:
        error = f"; {pre['error']}" if "error" in pre else ""
        said += (f" (compiled ahead in {pre['seconds']:.1f} s while {pre['while']} ran; "
                 f"waited {pre['waited_s']:.1f} s for it{error})")
    print(said, file=sys.stderr, flush=True)


def precompiles_next(cfg: TrainConfig, mesh: Any) -> bool:
    """Whether :func:`_precompile_next` runs: where the probe warm-up would (:func:`warms_probe`) and JAX's
    persistent cache is on (``runtime.cache_dir``), the one way the compiled step reaches the next stage."""
    return warms_probe(cfg, mesh) and runtime.cache_dir() is not None


def _precompile_next(run: _StageRun) -> None:
    """Compile the next stage's train step into JAX's persistent cache in a background thread while this
    stage's steps run, so that its own compile is a cache load. Only a next stage whose frozen stages are all
    done (pretrain -> finetune: the VAE's; the VAE -> pretrain step waits on the VAE's latent scale, a constant
    of its program). From the inputs' shapes and shardings alone: the state as ``program.init`` makes it, the
    first batch of a loader built as the stage will build it. Where the programs differ after all, the stage
    compiles as before; the result is never the precompile's, only its executable. The seconds and any error
    go into the next stage's done.json (``precompiled``)."""
    ctx, cfg = run.ctx, run.ctx.cfg
    later = [s for s in cfg.stages if STAGES.index(s) > STAGES.index(run.stage)]
    if not later or ckpt_lib.stage_done(ctx.run_dir, later[0]) is not None:
        return
    stage = later[0]
    if any(ckpt_lib.stage_done(ctx.run_dir, s) is None for s in frozen_stages(cfg, stage)):
        return
    info: dict = {"while": run.stage}

    def compile_next() -> None:
        t = time.perf_counter()
        try:
            frozen, scale = _frozen_for(ctx, stage)
            program = programs.build(cfg, stage, ctx.files, ctx.languages, scale)
            key, tx, lr = _stage_optimizer(cfg, stage)
            state = jax.eval_shape(lambda k: init_state(program.init(k), tx), key)
            shardings = (sharding.state_sharding(state, ctx.mesh, cfg.fsdp),
                         sharding.state_sharding(frozen, ctx.mesh, False))
            tables = frame_latents(ctx, program, frozen) if program.cached_latents else None
            with stage_loader(cfg, program, ctx.stats, program.windows_per_batch, _host_seed(cfg.seed, stage),
                              tables, proprio_stats=ctx.proprio_stats) as loader:
                batch = program.model_inputs(loader.batch_at({"epoch": 0, "position": 0}))
            abstract = lambda tree, sh: jax.tree.map(
                lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, sh)
            batch_sh = jax.tree.map(lambda _: sharding.batch_sharding(ctx.mesh), batch)
            step = _jit_step(make_train_step(program.loss, tx, lr, cfg.optim, key), shardings, ctx.mesh)
            step.lower(abstract(state, shardings[0]), abstract(frozen, shardings[1]),
                       abstract(batch, batch_sh)).compile()
        except Exception as err:  # noqa: BLE001 - recorded; the stage's own compile reports a real problem
            info["error"] = f"{type(err).__name__}: {err}"
        info["seconds"] = time.perf_counter() - t

    thread = threading.Thread(target=compile_next, name=f"precompile-{stage}", daemon=True)
    ctx.precompiles[stage] = (thread, info)
    thread.start()


def warms_probe(cfg: TrainConfig, mesh: Any) -> bool:
    """Whether :func:`_warm_probe` runs (``TrainConfig.warm_probe``): never on several devices, where the
    probe's programs and the steps', launched from two threads, could reach the devices in different orders
    and their collectives wait on each other."""
    if mesh.devices.size > 1 or jax.process_count() > 1:
        return False
    return cfg.warm_probe == "on" or (cfg.warm_probe == "auto" and jax.default_backend() != "cpu")


def _warm_probe(run: _StageRun) -> None:
    """Run the stage's closing probe once in a background thread while the steps run, on a copy of the
    starting EMA weights, so that its programs (a sampler each: 15-30 s of GPU compilation; the three stages'
    closing probes took 77 s of the H100 recipe's training) are compiled when the stage ends. The result is
    dropped; the warm-up's seconds and any error it met go into the stage's done.json (``warm_probe``): the
    closing call raises such an error again, where it belongs."""
    ema = jax.tree.map(jnp.copy, run.state["ema"])  # the steps donate the state's buffers

    def probe() -> None:
        t = time.perf_counter()
        try:
            run.probe(ema, run.frozen)
        except Exception as err:  # noqa: BLE001 - recorded; the closing probe reports it
            run.warm_info["error"] = f"{type(err).__name__}: {err}"
        run.warm_info["seconds"] = time.perf_counter() - t

    run.warm = threading.Thread(target=probe, name=f"warm-{run.stage}-probe", daemon=True)
    run.warm.start()


def _train_steps(run: _StageRun) -> None:
    """The loop: step, then log, sample, checkpoint and stop on budget as the config says."""
    ctx, cfg, ckpts = run.ctx, run.ctx.cfg, run.ckpts
    if run.start < run.steps:  # compile what comes next while the device trains, where that pays
        if warms_probe(cfg, ctx.mesh):
            _warm_probe(run)
        if precompiles_next(cfg, ctx.mesh):
            _precompile_next(run)
    bar = tqdm(total=run.steps, initial=run.start, desc=run.stage, unit="step", file=sys.stderr,
               disable=not ctx.progress or jax.process_index() != 0)
    pending = None  # metrics of the previous step, checked one step late so dispatch never stalls
    run.window_start, run.window_steps = time.perf_counter(), 0
    batch = run.first_batch
    try:
        for step in range(run.start, run.steps):
            if batch is None:
                t = time.perf_counter()
                batch = sharding.global_batch(run.program.model_inputs(next(run.loader)), ctx.mesh)
                _waited(run, "input", time.perf_counter() - t)
            t = time.perf_counter()
            run.state, metrics = run.compiled(run.state, run.frozen, batch)
            _waited(run, "dispatch", time.perf_counter() - t)
            batch, run.window_steps = None, run.window_steps + 1
            if pending is not None:
                t = time.perf_counter()
                _check_finite(pending, ckpts)
                _waited(run, "device", time.perf_counter() - t)
            pending, done = (step, metrics), step + 1
            if done % cfg.log_every == 0 or done == run.steps:
                _check_finite(pending, ckpts)
                _log_train(run, done, metrics, bar)
            if cfg.sample_every and done % cfg.sample_every == 0 and done < run.steps:
                _check_finite(pending, ckpts)
                _log_samples(run, done)
            bar.update(1)
            ctx.steps_run += 1
            stop = ctx.out_of_budget() and done < run.steps
            if done % cfg.checkpoint_every == 0 or done == run.steps or stop:
                _check_finite(pending, ckpts)
                ckpts.save(done, run.state, _extra(run, done))
            if stop:
                ckpts.wait()
                raise StoppedEarly(f"{run.stage}: stopped at step {done} of {run.steps} (invocation budget); "
                                   f"checkpoint in {ckpts.directory}; rerun with --resume to continue")
    finally:
        bar.close()
    ckpts.wait()


def _waited(run: _StageRun, kind: str, seconds: float) -> None:
    run.waits[kind] += seconds
    run.window_waits[kind] += seconds


def _log_train(run: _StageRun, step: int, metrics: dict, bar: Any) -> None:
    """Scalars of ``step`` and throughput since the last log line; starts a new logging window."""
    n_dev, rows = run.ctx.mesh.devices.size, run.program.windows_per_batch
    elapsed = time.perf_counter() - run.window_start
    rate = run.window_steps / elapsed
    scalars = {k: float(v) for k, v in jax.device_get(metrics).items() if k != "finite"}
    scalars.update(steps_per_s=rate, samples_per_s=rate * rows,
                   tokens_per_s=rate * rows * run.program.tokens_per_sample,
                   **{f"{k}_wait_frac": v / elapsed for k, v in run.window_waits.items()})
    peak = peak_flops(jax.devices()[0], run.ctx.cfg.bf16)
    if run.flops and peak:
        scalars["mfu"] = run.flops * rate / (peak * n_dev)
    if run.ctx.logger:
        run.ctx.logger.log_scalars(f"train/{run.stage}", step, scalars)
    bar.set_postfix(loss=f"{scalars['loss']:.4f}", lr=f"{scalars['lr']:.1e}", refresh=False)
    run.last_logged = scalars
    run.window_start, run.window_steps = time.perf_counter(), 0
    run.window_waits = dict.fromkeys(WAITS, 0.0)


def _log_samples(run: _StageRun, step: int) -> None:
    """Sample images of the current EMA weights on the held-out batch (models that decode images)."""
    if run.ctx.logger and (run.stage == "vae" or run.ctx.cfg.family.predict_video is not None):
        _, image = run.probe(run.state["ema"], run.frozen)
        if image is not None:
            run.ctx.logger.log_image(f"samples/{run.stage}", image, step=step)


def _extra(run: _StageRun, step: int) -> dict:
    """The JSON item of a checkpoint: enough to continue it (loader position) and to say what made it."""
    cfg = run.ctx.cfg
    return {"stage": run.stage, "step": step, "loader": run.loader.get_state(),
            "action_stats": run.ctx.stats.to_json(), "model": cfg.model, "config": config_lib.to_json(cfg)}


def _finish_stage(run: _StageRun) -> dict:
    """Held-out metrics and samples of the final EMA weights, logged and written to the stage's done.json."""
    ctx, stage = run.ctx, run.stage
    t = time.perf_counter()
    if run.warm is not None:  # still compiling: wait for it rather than compile the same programs again
        run.warm.join()
    metrics, samples = run.probe(run.state["ema"], run.frozen)
    info: dict = {"step": run.steps, "compile_s": run.compile_s, "train": run.last_logged, "metrics": metrics,
                  "flops_per_step": run.flops, "devices": ctx.mesh.devices.size,
                  "state_bytes_per_device": sharding.bytes_per_device(run.state)}
    if stage == "vae":
        info["latent_scale"] = measure_latent_scale(ctx.cfg, run.state["ema"], _train_frames(run.loader))
    # This invocation's wall time by phase (a resumed stage: its last invocation's) and the step loop's waits.
    info["wall_s"] = {**run.wall_s, "finish": time.perf_counter() - t}
    info["prepare_s"] = dict(run.prepare_s)
    if run.warm is not None:
        info["warm_probe"] = dict(run.warm_info)
    if run.precompiled is not None:
        info["precompiled"] = run.precompiled
    info["wait_s"] = dict(run.waits)
    if ctx.logger:
        ctx.logger.log_json(f"stage/{stage}", info, step=run.steps)
        if samples is not None:
            ctx.logger.log_image(f"samples/{stage}", samples, step=run.steps)
    ckpt_lib.mark_stage_done(ctx.run_dir, stage, info)
    return info


def _train_frames(loader: Loader) -> np.ndarray:
    """Up to 256 training frames (the loader's first batch, in [-1, 1]) on which the latent scale is measured."""
    frames = _frames(loader.batch_at({"epoch": 0, "position": 0}))[:256]
    return images_to_float(frames) if frames.dtype == np.uint8 else frames


def _check_finite(pending: tuple[int, dict], ckpts: ckpt_lib.StageCheckpoints) -> None:
    step, metrics = pending
    if not bool(metrics["finite"]):
        loss, gnorm = float(metrics["loss"]), float(metrics["grad_norm"])
        last = ckpts.latest_step()
        where = f"step {last} in {ckpts.directory}" if last is not None else "none written yet"
        raise NonFiniteLoss(f"loss {loss} / gradient norm {gnorm} at step {step + 1}: stopped without applying "
                            f"it; last good checkpoint: {where}")


# -------------------------------------------------------------------------- run
def train(cfg: TrainConfig, progress: bool = True, devices: list | None = None) -> dict:
    """Run every stage of ``cfg`` that is not done yet; returns each stage's done.json contents.

    When the invocation budget (max_steps_per_invocation / time_limit_s) runs out, the
    result has ``stopped_early`` set to the message and the unfinished stages are absent.
    """
    cfg.check()
    sharding.maybe_initialize_distributed()
    # Every input is checked before the run folder is made, so a refused start leaves nothing behind.
    ensure_dataset(cfg)
    files = programs.data_files(cfg)
    datasets = open_datasets(files, cfg.data.after_success)
    try:
        run_dir = ckpt_lib.prepare_run_dir(cfg)
        stats, languages = dataset_facts(cfg, files, datasets, run_dir)
        proprio_stats = proprio_facts(cfg, datasets, run_dir)
    finally:
        for d in datasets:
            d.close()
    mesh = sharding.make_mesh(devices)
    results: dict = {}
    log_path = None
    if jax.process_index() == 0:
        for k in itertools.count():
            log_path = os.path.join(run_dir, "train.mcap" if k == 0 else f"train-{k}.mcap")
            if not os.path.exists(log_path):
                break
    logger = McapLogger(log_path) if log_path else None
    try:
        if logger:
            logger.add_metadata("config", {"json": json.dumps(config_lib.to_json(cfg))})
        ctx = StageContext(cfg, run_dir, mesh, files, stats, languages, logger, progress, proprio_stats)
        for stage in cfg.stages:
            done = ckpt_lib.stage_done(run_dir, stage)
            if done is not None:
                results[stage] = done
                continue
            try:
                if ctx.out_of_budget():  # the previous stage ended exactly on the budget: not one step more
                    raise StoppedEarly(f"{stage}: not started (invocation budget spent); rerun with --resume "
                                       "to continue")
                results[stage] = run_stage(ctx, stage)
            except StoppedEarly as e:
                print(str(e), file=sys.stderr)
                results["stopped_early"] = str(e)
                break
            m = results[stage].get("metrics", {})
            print(f"{stage}: done at step {results[stage]['step']}  " +
                  "  ".join(f"{k}={v:.4g}" for k, v in m.items() if isinstance(v, float)), file=sys.stderr)
        for thread, _ in ctx.precompiles.values():  # a stage stopped early: its next one's precompile
            thread.join()
    except BaseException:
        if logger:
            logger.close()  # keep what was logged up to the failure: it explains the failure
        raise
    if logger:
        logger.close()
    return results
