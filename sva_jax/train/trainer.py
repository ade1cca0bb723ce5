"""The training loop: stages vae -> pretrain -> finetune, one generic loop for all of them.

Each step is one jit-compiled, sharded call ``(state, frozen, batch) -> (state, metrics)``;
the per-step PRNG key is ``fold_in(stage_key, step)``, so a run resumed from a
checkpoint (state + loader position) continues bit-for-bit like one that
never stopped. A step whose loss or gradient is not finite is not applied,
and the loop stops with the last good checkpoint untouched.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from sva_jax import config as config_lib
from sva_jax.config import STAGES, TrainConfig
from sva_jax.data import generate as generate_lib
from sva_jax.data import hdf5, windows
from sva_jax.data import latents as latents_lib
from sva_jax.data.loader import Loader, Source, images_to_float
from sva_jax.logging.mcap_log import McapLogger
from sva_jax.metrics import video as video_metrics
from sva_jax.models import vae as vae_lib
from sva_jax.suite import get_suite
from sva_jax.train import checkpoint as ckpt_lib
from sva_jax.train import flops as flops_lib
from sva_jax.train import optim, programs, sharding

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
    other unreadable file raises generate.DataFolderError. Process 0 writes; every process waits for it."""
    d = cfg.data
    if generate_lib.pending(d.resolved_dir(), [t.name for t in get_suite(d.suite)]):
        missing = [p for p in d.extra_video if not os.path.exists(p)]
        if missing:
            raise FileNotFoundError(f"data.extra_video: {missing} do not exist")
        print(f"generating the {d.suite!r} dataset in {d.resolved_dir()} ({d.demos} demos per task)", file=sys.stderr)
        if jax.process_index() == 0:
            generate_lib.generate(generate_lib.GenerateConfig(
                suite=d.suite, demos=d.demos, valid=d.valid, out=d.resolved_dir(), image_size=d.image_size,
                seed=cfg.seed, max_steps=d.max_episode_steps,
            ))
    sharding.sync_hosts("dataset ready")


def dataset_facts(cfg: TrainConfig, files: programs.DataFiles, run_dir: str) -> tuple[windows.ActionStats, tuple]:
    """Action statistics (computed once per run, then read back) and the sorted instruction list."""
    datasets = [hdf5.read_dataset(p, actionless=(p in files.video) or None) for p in files.all]
    try:
        languages = tuple(sorted({d.info.language for d in datasets}))
        stats_file = os.path.join(run_dir, "action_stats.json")
        if os.path.exists(stats_file):
            stats = windows.ActionStats.load(stats_file)
        else:
            stats = windows.ActionStats.from_datasets(datasets, split="train")
            if jax.process_index() == 0:
                stats.save(stats_file)
                ckpt_lib.write_json(os.path.join(run_dir, "data.json"), {
                    "robot": [os.path.abspath(p) for p in files.robot],
                    "video": [os.path.abspath(p) for p in files.video], "languages": list(languages)})
        return stats, languages
    finally:
        for d in datasets:
            d.close()


def _host_seed(seed: int, stage: str) -> int:
    return (seed * 1_000_003 + STAGES.index(stage) * 7919 + jax.process_index() * 104_729) % (2**31)


# -------------------------------------------------------------------- evaluation
def _unit(x: Array) -> Array:
    return jnp.clip((jnp.asarray(x, jnp.float32) + 1.0) * 0.5, 0.0, 1.0)


def _grid(rows: list[np.ndarray]) -> np.ndarray:
    """Rows of (N, H, W, 3) images in [-1, 1] -> one uint8 image."""
    grid = np.concatenate([np.concatenate(list(np.asarray(_unit(r))), axis=1) for r in rows], axis=0)
    return np.round(grid * 255.0).astype(np.uint8)


def valid_batch(cfg: TrainConfig, paths: tuple[str, ...], spec: windows.WindowSpec, stats: windows.ActionStats,
                size: int, actionless: bool) -> dict:
    """A fixed batch of held-out (mask/valid) windows for end-of-stage metrics and sample images."""
    sources = [Source(p, split="valid", actionless=True if actionless else None) for p in paths]
    with Loader(sources, spec, batch_size=size, seed=cfg.seed, action_stats=stats, prefetch=0) as loader:
        return loader.batch_at({"epoch": 0, "position": 0})


def evaluate_vae(cfg: TrainConfig, ema: Any, batch: dict, train_frames: np.ndarray) -> tuple[dict, dict]:
    """Held-out reconstruction PSNR, and the latent scale measured on training frames."""
    v = cfg.vae
    frames = np.concatenate([batch["history"], batch["future"]], axis=1).reshape((-1,) + batch["history"].shape[2:])
    recon = jax.jit(lambda p, x: vae_lib.decode(p, vae_lib.encode(p, x, v)[0], v))(ema, frames)
    mean, logvar = jax.jit(lambda p, x: vae_lib.encode(p, x, v))(ema, train_frames)
    scale = vae_lib.measure_latent_scale(vae_lib.sample(jax.random.PRNGKey(cfg.seed), mean, logvar))
    metrics = {"valid_psnr": float(video_metrics.psnr(_unit(recon), _unit(frames))), "valid_frames": len(frames)}
    return metrics, {"latent_scale": scale, "samples": _grid([frames[:8], np.clip(recon[:8], -1, 1)])}


def evaluate_policy(cfg: TrainConfig, program: programs.Program, ema: Any, frozen: Any, batch: dict,
                    meta: dict) -> tuple[dict, np.ndarray | None]:
    """Held-out action MSE (normalized) and, for video models, PSNR of predicted future frames."""
    from sva_jax.train import policy as policy_lib

    inputs = jax.tree.map(jnp.asarray, program.model_inputs(batch))
    key = jax.random.PRNGKey(cfg.seed + 1)
    metrics: dict = {}
    actions, future = policy_lib.predict_batch(cfg, ema, frozen, meta, inputs, key, with_video=cfg.uses_vae)
    if batch["has_actions"].any():
        valid = batch["action_mask"] & batch["has_actions"][:, None]
        err = np.square(np.asarray(actions) - batch["actions"]).mean(-1)
        metrics["valid_action_mse"] = float((err * valid).sum() / max(valid.sum(), 1))
    image = None
    if future is not None:
        metrics["valid_video_psnr"] = float(video_metrics.psnr(_unit(future), _unit(batch["future"])))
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
    started: float = dataclasses.field(default_factory=time.perf_counter)
    steps_run: int = 0  # optimizer steps taken by this invocation, all stages together

    def out_of_budget(self) -> bool:
        c = self.cfg
        return bool((c.max_steps_per_invocation and self.steps_run >= c.max_steps_per_invocation)
                    or (c.time_limit_s and time.perf_counter() - self.started >= c.time_limit_s))


def _frozen_for(ctx: StageContext, stage: str) -> tuple[Any, dict]:
    """The frozen VAE (EMA weights) and what the VAE stage measured, for the latent stages."""
    if stage == "vae" or not ctx.cfg.uses_vae:
        return {}, {}
    done = ckpt_lib.stage_done(ctx.run_dir, "vae")
    if done is None:
        raise ckpt_lib.RunFolderError(f"{ctx.run_dir}: stage {stage!r} needs a finished 'vae' stage "
                                      "(run --stage vae, or --stage all)")
    vae_params, _, _ = ckpt_lib.final_ema(ctx.run_dir, "vae")
    return {"vae": vae_params}, dict(done["meta"])


def frame_latents(ctx: StageContext, program: programs.Program, frozen: Any) -> list[dict]:
    """The latent cache of every source of ``program`` for the run's frozen VAE (encoded once, then reused)."""
    cfg = ctx.cfg
    hw = (cfg.data.image_size, cfg.data.image_size)
    vae_params = jax.device_get(frozen["vae"])
    key = latents_lib.fingerprint(vae_params, cfg.vae, hw)
    encode = jax.jit(lambda p, x: jnp.concatenate(vae_lib.encode(p, images_to_float(x), cfg.vae), axis=-1))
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
    """Fresh parameters, or (finetune of a latent model) the pretrained EMA weights when pretraining ran."""
    if stage == "finetune" and ctx.cfg.uses_vae and ckpt_lib.stage_done(ctx.run_dir, "pretrain"):
        params, _, _ = ckpt_lib.final_ema(ctx.run_dir, "pretrain")
        return params
    return program.init(key)


def run_stage(ctx: StageContext, stage: str) -> dict:
    cfg, mesh = ctx.cfg, ctx.mesh
    sc = cfg.stage_config(stage)
    n_dev, n_proc = mesh.devices.size, jax.process_count()
    frozen, meta = _frozen_for(ctx, stage)
    program = programs.build(cfg, stage, ctx.files, ctx.languages, meta)
    batch_rows = program.windows_per_batch
    if batch_rows % n_dev or batch_rows % n_proc:
        raise ValueError(f"{stage}: batch of {batch_rows} windows does not split over {n_dev} devices / "
                         f"{n_proc} processes; choose a multiple of {n_dev}")
    stage_key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), STAGES.index(stage))
    tx, lr = optim.optimizer(sc, cfg.optim), optim.schedule(sc, cfg.optim)

    params = _initial_params(ctx, stage, program, jax.random.fold_in(stage_key, 10**6))
    state = init_state(params, tx)
    state_sh = sharding.state_sharding(state, mesh, cfg.fsdp)
    state = jax.device_put(state, state_sh)
    frozen_sh = sharding.state_sharding(frozen, mesh, False)
    frozen = jax.device_put(frozen, frozen_sh)

    spec = programs.window_spec(cfg)
    tables = frame_latents(ctx, program, frozen) if program.cached_latents else None
    loader = Loader(program.sources, spec, batch_size=batch_rows // n_proc, seed=_host_seed(cfg.seed, stage),
                    action_stats=ctx.stats, num_workers=cfg.data.num_workers, prefetch=cfg.data.prefetch,
                    frame_latents=tables)
    ckpts = ckpt_lib.StageCheckpoints(ctx.run_dir, stage, cfg.keep_checkpoints)
    try:
        start = ckpts.latest_step() or 0
        if start:
            state, extra = ckpts.restore(start, state)
            loader.set_state({**extra["loader"], "seed": loader.seed})
            print(f"{stage}: resumed at step {start} from {ckpts.directory}", file=sys.stderr)

        train_step = make_train_step(program.loss, tx, lr, cfg.optim, stage_key)
        step_fn = jax.jit(
            train_step,
            in_shardings=(state_sh, frozen_sh, sharding.batch_sharding(mesh)),
            out_shardings=(state_sh, sharding.replicated(mesh)),
            donate_argnums=(0,),
        )
        first = sharding.global_batch(program.model_inputs(next(loader)), mesh)
        t0 = time.perf_counter()
        lowered = step_fn.lower(state, frozen, first)
        compiled = lowered.compile()
        compile_s = time.perf_counter() - t0
        flops = step_flops(train_step, state, frozen, first)
        peak = peak_flops(jax.devices()[0], cfg.bf16)

        config_json = config_lib.to_json(cfg)

        def extra_of(step: int) -> dict:
            return {"stage": stage, "step": step, "loader": loader.get_state(), "meta": meta,
                    "action_stats": ctx.stats.to_json(), "model": cfg.model, "config": config_json}

        bar = tqdm(total=sc.steps, initial=start, desc=stage, unit="step", file=sys.stderr,
                   disable=not ctx.progress or jax.process_index() != 0)
        pending = None  # metrics of the previous step, checked one step late so dispatch never stalls
        window_t, window_steps = time.perf_counter(), 0
        last_logged: dict = {}
        batch = first
        for step in range(start, sc.steps):
            if batch is None:
                batch = sharding.global_batch(program.model_inputs(next(loader)), mesh)
            state, metrics = compiled(state, frozen, batch)
            batch = None
            window_steps += 1
            if pending is not None:
                _check_finite(pending, ckpts)
            pending = (step, metrics)
            done_step = step + 1
            if done_step % cfg.log_every == 0 or done_step == sc.steps:
                _check_finite(pending, ckpts)
                host = jax.device_get(metrics)
                dt = time.perf_counter() - window_t
                rate = window_steps / dt
                scalars = {k: float(v) for k, v in host.items() if k != "finite"}
                scalars["steps_per_s"] = rate
                scalars["samples_per_s"] = rate * batch_rows
                scalars["tokens_per_s"] = rate * batch_rows * program.tokens_per_sample
                if flops and peak:
                    scalars["mfu"] = flops * rate / (peak * n_dev)
                if ctx.logger:
                    ctx.logger.log_scalars(f"train/{stage}", done_step, scalars)
                bar.set_postfix(loss=f"{scalars['loss']:.4f}", lr=f"{scalars['lr']:.1e}", refresh=False)
                last_logged = scalars
                window_t, window_steps = time.perf_counter(), 0
            bar.update(1)
            ctx.steps_run += 1
            stop = ctx.out_of_budget() and done_step < sc.steps
            if done_step % cfg.checkpoint_every == 0 or done_step == sc.steps or stop:
                _check_finite(pending, ckpts)
                ckpts.save(done_step, state, extra_of(done_step))
            if stop:
                bar.close()
                ckpts.wait()
                raise StoppedEarly(f"{stage}: stopped at step {done_step} of {sc.steps} (invocation budget); "
                                   f"checkpoint in {ckpts.directory}; rerun with --resume to continue")
        bar.close()
        ckpts.wait()

        info: dict = {"step": sc.steps, "compile_s": compile_s, "train": last_logged, "meta": meta,
                      "flops_per_step": flops, "devices": n_dev,
                      "state_bytes_per_device": sharding.bytes_per_device(state)}
        info.update(_end_of_stage(ctx, stage, program, state["ema"], frozen, meta, loader))
        if ctx.logger:
            ctx.logger.log_json(f"stage/{stage}", {k: v for k, v in info.items() if k != "samples"}, step=sc.steps)
            if info.get("samples") is not None:
                ctx.logger.log_image(f"samples/{stage}", info["samples"], step=sc.steps)
        info.pop("samples", None)
        ckpt_lib.mark_stage_done(ctx.run_dir, stage, info)
        return info
    finally:
        ckpts.close()
        loader.close()


def _check_finite(pending: tuple[int, dict], ckpts: ckpt_lib.StageCheckpoints) -> None:
    step, metrics = pending
    if not bool(metrics["finite"]):
        loss, gnorm = float(metrics["loss"]), float(metrics["grad_norm"])
        last = ckpts.latest_step()
        where = f"step {last} in {ckpts.directory}" if last is not None else "none written yet"
        raise NonFiniteLoss(f"loss {loss} / gradient norm {gnorm} at step {step + 1}: stopped without applying "
                            f"it; last good checkpoint: {where}")


def _end_of_stage(ctx: StageContext, stage: str, program: programs.Program, ema: Any, frozen: Any, meta: dict,
                  loader: Loader) -> dict:
    cfg = ctx.cfg
    spec = programs.window_spec(cfg)
    if stage == "vae":
        vb = valid_batch(cfg, ctx.files.all, spec, ctx.stats, 16, actionless=True)
        train = loader.batch_at({"epoch": 0, "position": 0})
        train_frames = np.concatenate([train["history"], train["future"]], axis=1)
        train_frames = train_frames.reshape((-1,) + train_frames.shape[2:])[:256]
        metrics, out = evaluate_vae(cfg, ema, vb, train_frames)
        meta.update(latent_scale=out["latent_scale"])
        return {"metrics": metrics, "meta": dict(meta), "samples": out["samples"]}
    robot = stage == "finetune"
    paths = ctx.files.robot if robot else ctx.files.all
    vb = valid_batch(cfg, paths, spec, ctx.stats, 8, actionless=not robot)
    metrics, image = evaluate_policy(cfg, program, ema, frozen, vb, meta)
    return {"metrics": metrics, "samples": image}


# -------------------------------------------------------------------------- run
def train(cfg: TrainConfig, progress: bool = True, devices: list | None = None) -> dict:
    """Run every stage of ``cfg`` that is not done yet; returns each stage's done.json contents.

    When the invocation budget (max_steps_per_invocation / time_limit_s) runs out, the
    result has ``stopped_early`` set to the message and the unfinished stages are absent.
    """
    cfg.check()
    sharding.maybe_initialize_distributed()
    ensure_dataset(cfg)  # first: a data folder it refuses leaves no run folder behind
    run_dir = ckpt_lib.prepare_run_dir(cfg)
    files = programs.data_files(cfg)
    stats, languages = dataset_facts(cfg, files, run_dir)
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
        ctx = StageContext(cfg, run_dir, mesh, files, stats, languages, logger, progress)
        for stage in cfg.stages:
            done = ckpt_lib.stage_done(run_dir, stage)
            if done is not None:
                results[stage] = done
                continue
            try:
                results[stage] = run_stage(ctx, stage)
            except StoppedEarly as e:
                print(str(e), file=sys.stderr)
                results["stopped_early"] = str(e)
                break
            m = results[stage].get("metrics", {})
            print(f"{stage}: done at step {results[stage]['step']}  " +
                  "  ".join(f"{k}={v:.4g}" for k, v in m.items() if isinstance(v, float)), file=sys.stderr)
    except BaseException:
        if logger:
            logger.close()  # keep what was logged up to the failure: it explains the failure
        raise
    if logger:
        logger.close()
    return results
