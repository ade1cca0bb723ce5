"""Benchmarks: ``python -m sva_jax.bench {sim,models,vae,loader} [options] [--out results.json]``.

``sim`` measures, on whatever JAX backend is active, for each scene of a suite (one MuJoCo model each;
``--scenes`` picks some):
  * control steps/s of the vmapped env (physics substeps included) per batch size,
  * rendered frames/s of the pure-JAX renderer (agentview RGB) at one batch size,
  * compile times of each,
  * the scripted expert's success rate over randomized initial states per task.
``models`` measures, for a training preset (default ``gpu``), with freshly initialized weights:
  * train step time, samples/s, FLOPs per step (XLA cost analysis) and MFU of the SVA finetune step
    (VAE encoding of all frames included) at the preset's batch size,
  * ``predict_actions`` latency at batch 1 with 100 DDPM steps,
  * ``predict_video_and_actions`` latency at batch 1 (MaskGIT iterations x diffusion steps, VAE decode),
  * with ``--profile-steps N``, where the train step's time goes: N steps traced with ``jax.profiler``
    and the device's time per step summed by HLO op, by kernel and by kind of work (matmul / attention /
    other fusions / copies), next to the step's wall time (the rest is the device waiting).
``vae`` trains the preset's VAE stage for a wall-clock budget on the preset's dataset (generated
first if missing) and reports held-out reconstruction PSNR.
``loader`` measures a stage's training input on the preset's dataset, for one model (default DP-Tr's
finetune): the host's time per batch on one thread, the copy of its model inputs to the device, their
bytes, and batches/s with the loader's threads; with ``--before`` (default) also the loader as it was
(float images made on the host, every window frame read). SVA / UVA read a stand-in latent cache. With
``--steps N``, the stage's train step in the trainer's loop on one fixed batch, beside the loader's threads,
and fed by them (:func:`step_loop`): what the input pipeline costs a training step.
Numbers are printed and written as JSON.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import re
import shlex
import sys
import threading
import time
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sva_jax import cli, io, runtime


@dataclasses.dataclass(frozen=True)
class SimBench:
    suite: str = "tiny"
    scenes: tuple[str, ...] = ()  # scenes of the suite to measure, one model each (default: every scene)
    batch_sizes: tuple[int, ...] = (256, 1024, 4096)
    steps: int = 20  # control steps per timed call (one lax.scan)
    render_batch: int = 256
    image_size: int = 128
    render_repeats: int = 5
    expert_episodes: int = 50  # randomized initial states per task (0: no expert run)
    expert_max_steps: int | None = None  # step limit of the expert run (default: the scene's longest task limit)
    seed: int = 0
    out: str | None = None


def _timed(fn, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def _write_json(path: str | None, results: dict) -> None:
    """Atomically (re)write the results so far: a run cut short still leaves what it measured."""
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        io.write_json(path, results, indent=2)


def sim_scenes(cfg: SimBench) -> dict:
    """The chosen scenes' tasks ({scene: tasks}); a KeyError / ValueError names a bad --suite / --scenes."""
    from sva_jax.suite import get_suite, scenes

    try:
        by_scene = scenes(get_suite(cfg.suite))
    except KeyError as e:
        raise KeyError(f"--suite: {cli.message(e)}") from None
    unknown = [s for s in cfg.scenes if s not in by_scene]
    if unknown:
        raise ValueError(f"--scenes: {unknown} not in suite {cfg.suite!r}; known: {list(by_scene)}")
    return {name: by_scene[name] for name in cfg.scenes} if cfg.scenes else by_scene


def bench_sim(cfg: SimBench) -> dict:
    """Every chosen scene measured in turn; ``results["scenes"][scene]`` holds its numbers (the JSON at
    ``--out`` is rewritten after each measurement, so an interrupted run keeps what it measured)."""
    from sva_jax.sim import env as env_lib

    by_scene = sim_scenes(cfg)
    physics = env_lib.EnvConfig().physics
    results: dict = {
        "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "jax": jax.__version__,
        "python": platform.python_version(), "suite": cfg.suite, "substeps": physics.substeps,
        "timestep": physics.timestep, "scenes": {},
    }
    for name in by_scene:
        print(f"scene {name} ({len(by_scene[name])} tasks)", flush=True)
        results["scenes"][name] = row = {"tasks": len(by_scene[name]), "physics": {}, "render": {}, "expert": {}}
        _bench_scene(cfg, by_scene[name], row, lambda: _write_json(cfg.out, results))
    return results


def contact_counts(data) -> dict:
    """MJX's contacts in a batch of worlds: the fixed number of contact slots its collision pass fills every
    step (what a scene's geometry costs) and how many of them touch (distance <= 0), per world on average."""
    impl = getattr(data, "_impl", data)  # mujoco-mjx >= 3.3: the JAX implementation's fields
    dist = np.asarray(impl.contact.dist)
    return {"contact_slots": int(dist.shape[-1]), "contacts_touching": float((dist <= 0).sum(-1).mean())}


def _bench_scene(cfg: SimBench, tasks, row: dict, save) -> None:
    """One scene's physics, render and expert numbers into ``row``; ``save()`` after each."""
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import rollout

    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(image_size=(cfg.image_size, cfg.image_size)))
    key = jax.random.PRNGKey(cfg.seed)

    def world_batch(n):
        ids = [i % len(tasks) for i in range(n)]
        return env.task_batch(ids), jax.random.split(jax.random.fold_in(key, n), n)

    reset = jax.jit(jax.vmap(env.reset))

    @jax.jit
    def run_steps(state, actions):
        def body(s, a):
            return jax.vmap(env.step)(s, a), None

        return jax.lax.scan(body, state, actions)[0]

    for n in cfg.batch_sizes:
        tb, keys = world_batch(n)
        state, t_reset = _timed(reset, keys, tb)
        actions = 0.3 * jax.random.uniform(jax.random.fold_in(key, 1), (cfg.steps, n, 7), minval=-1, maxval=1)
        t = time.perf_counter()
        compiled = run_steps.lower(state, actions).compile()
        t_compile = time.perf_counter() - t
        _, t_run = _timed(compiled, state, actions)
        final, t_run = _timed(compiled, state, actions)  # second call: no first-call effects
        sps = n * cfg.steps / t_run
        row["physics"][str(n)] = {"steps_per_s": sps, "compile_s": t_compile, "reset_compile_and_run_s": t_reset,
                                  **contact_counts(final.data)}
        print(f"physics batch {n:5d}: {sps:12,.0f} control steps/s  (compile {t_compile:.1f} s)", flush=True)
        save()

    n = cfg.render_batch
    tb, keys = world_batch(n)
    state = reset(keys, tb)
    render = jax.jit(jax.vmap(env.render))
    t = time.perf_counter()
    compiled = render.lower(state.data).compile()
    t_compile = time.perf_counter() - t
    jax.block_until_ready(compiled(state.data))
    t = time.perf_counter()
    for _ in range(cfg.render_repeats):
        img = compiled(state.data)
    jax.block_until_ready(img)
    fps = n * cfg.render_repeats / (time.perf_counter() - t)
    row["render"] = {"batch": n, "image_size": cfg.image_size, "frames_per_s": fps, "compile_s": t_compile,
                     "shadows": env.config.shadows, "geoms": int(env.mj_model.ngeom)}
    print(f"render batch {n} at {cfg.image_size}x{cfg.image_size}: {fps:,.0f} frames/s (compile {t_compile:.1f} s)", flush=True)
    save()

    if cfg.expert_episodes < 1:
        return
    ids = [i for i in range(len(tasks)) for _ in range(cfg.expert_episodes)]
    tb = env.task_batch(ids)
    plans = expert_lib.plan_batch(env, ids)
    keys = jax.random.split(jax.random.fold_in(key, 2), len(ids))
    limit = cfg.expert_max_steps or max(t.max_steps for t in tasks)

    @jax.jit
    def expert_run(keys, tb, plans):
        st = jax.vmap(env.reset)(keys, tb)
        return rollout.run_expert_until_done(env, st, plans, limit)[0]

    t = time.perf_counter()
    compiled = expert_run.lower(keys, tb, plans).compile()
    t_compile = time.perf_counter() - t
    final, t_run = _timed(compiled, keys, tb, plans)
    success = np.asarray(final.success).reshape(len(tasks), cfg.expert_episodes)
    steps = np.asarray(final.step).reshape(len(tasks), cfg.expert_episodes)
    for i, task in enumerate(tasks):
        row["expert"][task.name] = {"success_rate": float(success[i].mean()), "episodes": cfg.expert_episodes,
                                    "mean_steps": float(steps[i].mean())}
        print(f"expert {task.name:40s} {success[i].mean() * 100:5.1f} %  ({steps[i].mean():.0f} steps)", flush=True)
    row["expert_run"] = {"worlds": len(ids), "compile_s": t_compile, "run_s": t_run, "max_steps": limit}
    print(f"expert batch of {len(ids)} worlds: {t_run:.1f} s after a {t_compile:.1f} s compile", flush=True)
    save()


@dataclasses.dataclass(frozen=True)
class ModelBench:
    preset: str = "gpu"
    model: Literal["sva", "uva", "dp", "dp_tr"] = "sva"
    batch_size: int | None = None  # train batch (default: the preset's finetune batch)
    train_steps: int = 20  # timed train steps (after 3 warm-up steps)
    latency_repeats: int = 20
    # windows per call of the predictors timed after the step: 1 (a robot's), 90 (the held-out evaluation's
    # scene batch), 32 (its open-loop batches)
    predict_batch: int = 1
    inference_steps: int = 100  # DDPM steps of the action (and video) diffusion at inference
    latent_cache: bool = True  # SVA / UVA: history / future as cached VAE moments (False: encoded every step)
    # SVA / UVA: the video head on every window, as if any window could lack actions (the step's cost before
    # sample_modes put the video modes first), for a before / after on one machine
    full_video_head: bool = False
    # training flags on top of the preset, as `python -m sva_jax.train` takes them, for a before / after of a
    # model option in one call; given with "=" (the value starts with "--"):
    # --train-flags="--sva.transformer.attention cudnn"
    train_flags: str = ""
    profile_steps: int = 0  # train steps traced with jax.profiler, summarized into the JSON's "profile" (0: none)
    profile_dir: str | None = None  # where the raw trace goes (default: a temporary folder, removed after)
    top_ops: int = 40  # rows of the profile's per-op and per-kernel tables
    seed: int = 0
    out: str | None = None

    def __post_init__(self):
        if self.profile_steps < 0 or self.top_ops < 1:
            raise ValueError("--profile-steps must be >= 0 and --top-ops >= 1")
        if self.predict_batch < 1:
            raise ValueError(f"--predict-batch must be >= 1, got {self.predict_batch}")


# Kinds of device work, by the kernel's (or, on CPU, the HLO op's) name; the first pattern that matches wins.
WORK_KINDS = (
    ("attention", re.compile(r"fmha|flash|attention|sdpa|softmax", re.I)),
    # cuBLAS's nvjet_* and *gemm* kernels, cuDNN's convolutions (implicit_gemm); not "convert" fusions
    ("matmul", re.compile(r"gemm|xmma|nvjet|cublas|cutlass|matmul|wgmma|dot|conv(?!ert)", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy|transpose", re.I)),
)


def work_kind(name: str) -> str:
    return next((kind for kind, pattern in WORK_KINDS if pattern.search(name)), "other")


def summarize_trace(trace_dir: str, steps: int, top: int = 25) -> dict:
    """Device time per step in a ``jax.profiler`` trace (its ``perfetto_trace.json.gz``) of ``steps`` steps.

    On a GPU the device's stream lines hold the kernels (named by CUDA, each with its HLO op in ``args``);
    the device's "XLA Ops" line, where there is one, repeats them per op and is left out so nothing counts
    twice. On a CPU the host's XLA threads hold the ops. Returns totals per kernel, per HLO op and per kind
    of work (:data:`WORK_KINDS`), in milliseconds per step, largest first.
    """
    import glob
    import gzip
    import json as json_lib

    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not paths:
        raise FileNotFoundError(f"{trace_dir}: no perfetto_trace.json.gz (jax.profiler wrote no trace)")
    with gzip.open(paths[-1]) as f:
        doc = json_lib.load(f)
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    devices = {pid for pid, name in procs.items() if name.startswith("/device:")}
    kernels: dict[str, list] = {}
    ops: dict[str, float] = {}
    for e in events:
        if e.get("ph") != "X" or "hlo_op" not in e.get("args", {}):
            continue
        if devices and e["pid"] not in devices:
            continue
        if threads.get((e["pid"], e.get("tid")), "") in ("XLA Ops", "XLA Modules"):
            continue
        ms = e.get("dur", 0.0) / 1e3 / steps
        row = kernels.setdefault(e["name"], [0.0, 0])
        row[0] += ms
        row[1] += 1
        ops[e["args"]["hlo_op"]] = ops.get(e["args"]["hlo_op"], 0.0) + ms
    kinds: dict[str, float] = {}
    for name, (ms, _) in kernels.items():
        kinds[work_kind(name)] = kinds.get(work_kind(name), 0.0) + ms
    ranked = sorted(kernels.items(), key=lambda kv: -kv[1][0])
    return {
        "steps": steps, "source": "device" if devices else "host",
        "busy_ms_per_step": sum(ms for ms, _ in kernels.values()),
        "by_kind_ms": dict(sorted(kinds.items(), key=lambda kv: -kv[1])),
        "kernels": [{"name": n[:200], "kind": work_kind(n), "ms": ms, "calls_per_step": c / steps}
                    for n, (ms, c) in ranked[:top]],
        "hlo_ops": [{"op": n, "ms": ms} for n, ms in sorted(ops.items(), key=lambda kv: -kv[1])[:top]],
    }


def _median_latency(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


class StepInputs(NamedTuple):
    """What one train step of a preset's model takes at one stage (the finetune's by default), on a random
    batch of the loader's shapes."""

    cfg: Any
    program: Any
    key: Any
    frozen: dict
    batch: dict  # as the step sees it (cached latents where the program reads them)
    images: dict  # the same batch as images (what a policy sees)
    state: dict
    train_step: Any  # trainer.make_train_step's step, not jitted
    stage: str = "finetune"

    @property
    def batch_size(self) -> int:
        return self.cfg.stage_config(self.stage).batch_size

    def jit(self, compiler_options: dict | None = None):
        return jit_step(self.train_step, compiler_options)


def jit_step(train_step, compiler_options: dict | None = None):
    """A train step as the benchmarks compile it: ``runtime.jit_model`` (the networks' compiler options, the
    caller's on top), the state donated as the trainer donates it."""
    return runtime.jit_model(train_step, compiler_options=compiler_options, donate_argnums=(0,))


def step_inputs(b: ModelBench, stage: str = "finetune") -> StepInputs:
    """``b``'s model at ``stage`` (``b.batch_size``, when given, is that stage's batch): a fresh state, the
    frozen stages' fresh weights and one random batch."""
    from sva_jax import config as config_lib
    from sva_jax.train import programs

    cfg = config_lib.preset(b.preset, model=b.model, latent_cache=b.latent_cache)
    if b.train_flags:
        cfg = cli.parse(config_lib.TrainConfig, shlex.split(b.train_flags), default=cfg, prog="--train-flags")
    inf = {"num_inference_steps": b.inference_steps}
    cfg = dataclasses.replace(
        cfg,
        sva=dataclasses.replace(cfg.sva, diffusion=dataclasses.replace(cfg.sva.diffusion, **inf),
                                action_diffusion=dataclasses.replace(cfg.sva.action_diffusion, **inf)),
        dp=dataclasses.replace(cfg.dp, diffusion=dataclasses.replace(cfg.dp.diffusion, **inf)),
    )
    if b.batch_size is not None:
        cfg = cfg.with_stage_config(stage, batch_size=b.batch_size)
    d, key = cfg.data, jax.random.PRNGKey(b.seed)
    program = programs.build(cfg, stage, programs.DataFiles((), ()), ("a task",), latent_scale=1.0,
                             actionless_windows=b.full_video_head if stage == "finetune" else True)
    frozen = fresh_frozen(cfg, stage, key)
    n, hw = program.windows_per_batch, (d.image_size, d.image_size, 3)
    rng = np.random.default_rng(b.seed)
    fake = {
        "history": rng.uniform(-1, 1, (n, d.history) + hw).astype(np.float32),
        "future": rng.uniform(-1, 1, (n, d.future) + hw).astype(np.float32),
        "trace": rng.uniform(-1, 1, (n,) + hw).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, d.chunk, 7)).astype(np.float32),
        "has_actions": np.ones((n,), bool),
        "language_id": np.zeros((n,), np.int32),
    }
    images = dict(fake)
    if program.cached_latents:  # what the loader hands the step: posterior moments of each frame
        lat = (cfg.vae.latent_size, cfg.vae.latent_size, 2 * cfg.vae.latent_channels)
        fake["history"] = rng.normal(size=(n, d.history) + lat).astype(np.float32)
        fake["future"] = rng.normal(size=(n, d.future) + lat).astype(np.float32)
    batch = jax.tree.map(jnp.asarray, program.model_inputs(fake))
    state, train_step = fresh_step(cfg, program, stage, key)
    return StepInputs(cfg, program, key, frozen, batch, images, state, train_step, stage)


def fresh_step(cfg, program, stage: str, key):
    """(state, train step not jitted) of ``program`` at ``stage`` as the trainer makes them, fresh weights."""
    from sva_jax.train import optim, trainer

    sc = cfg.stage_config(stage)
    tx, lr = optim.optimizer(sc, cfg.optim), optim.schedule(sc, cfg.optim)
    return trainer.init_state(program.init(key), tx), trainer.make_train_step(program.loss, tx, lr, cfg.optim, key)


def fresh_frozen(cfg, stage: str, key) -> dict:
    """Fresh weights of the stages ``stage`` keeps frozen (SVA's finetune: the VAE)."""
    from sva_jax.train import programs, trainer

    return {s: programs.build(cfg, s, programs.DataFiles((), ()), ()).init(key)
            for s in trainer.frozen_stages(cfg, stage)}


def predictor_inputs(images: dict, text: Any, k: int) -> tuple:
    """(history, trace, lang) of ``k`` windows for the predictors: the bench's random batch repeated or cut
    to ``k`` rows, the instruction of each row looked up in the program's text table."""
    rows = np.resize(np.arange(len(images["history"])), k)
    return (jnp.asarray(images["history"][rows]), jnp.asarray(images["trace"][rows]),
            text[images["language_id"][rows]])


def bench_models(b: ModelBench) -> dict:
    from sva_jax.train import policy as policy_lib
    from sva_jax.train import trainer

    inputs = step_inputs(b)
    cfg, program, key, frozen, batch, images, state, train_step, _ = inputs
    params, n = state["params"], inputs.batch_size
    flops = trainer.step_flops(train_step, state, frozen, batch)
    step = inputs.jit()
    t = time.perf_counter()
    lowered = step.lower(state, frozen, batch)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    for _ in range(3):
        state, m = compiled(state, frozen, batch)
    jax.block_until_ready(m)
    t = time.perf_counter()
    for _ in range(b.train_steps):
        state, m = compiled(state, frozen, batch)
    jax.block_until_ready(m)
    step_s = (time.perf_counter() - t) / b.train_steps
    peak = trainer.peak_flops(jax.devices()[0], cfg.bf16)
    n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
    results: dict = {
        "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "jax": jax.__version__,
        "preset": b.preset, "model": b.model, "bf16": cfg.bf16, "params": n_params,
        "latent_cache": program.cached_latents, "full_video_head": b.full_video_head, "train_flags": b.train_flags,
        "train": {"batch_size": n, "step_s": step_s, "samples_per_s": n / step_s, "compile_s": compile_s,
                  "flops_per_step": flops, "mfu": (flops / step_s / peak) if flops and peak else None,
                  "loss": float(m["loss"])},
    }
    print(f"{b.model} ({n_params / 1e6:.1f} M params) train step at batch {n}: {step_s * 1e3:.1f} ms, "
          f"{n / step_s:,.0f} samples/s, MFU {results['train']['mfu']}", flush=True)
    _write_json(b.out, results)
    if b.profile_steps:
        state = _profile_steps(b, compiled, state, frozen, batch, results)
        _write_json(b.out, results)

    k = b.predict_batch
    args = (state["ema"], frozen, *predictor_inputs(images, program.text, k), key)
    t = time.perf_counter()
    act_c = policy_lib.batch_predictor(program.setup, with_video=False).lower(*args).compile()
    act_compile = time.perf_counter() - t
    results["predict_actions"] = {"batch": k, "ddpm_steps": b.inference_steps, "compile_s": act_compile,
                                  "latency_s": _median_latency(act_c, args, b.latency_repeats)}
    print(f"predict_actions batch {k}, {b.inference_steps} DDPM steps: "
          f"{results['predict_actions']['latency_s'] * 1e3:.2f} ms", flush=True)
    _write_json(b.out, results)
    if cfg.family.predict_video is not None:
        t = time.perf_counter()
        vid_c = policy_lib.batch_predictor(program.setup, with_video=True).lower(*args).compile()
        vid_compile = time.perf_counter() - t
        results["predict_video_and_actions"] = {
            "batch": k, "ddpm_steps": b.inference_steps, "maskgit_iters": cfg.model_config().num_video_iters,
            "compile_s": vid_compile, "latency_s": _median_latency(vid_c, args, max(3, b.latency_repeats // 4))}
        print(f"predict_video_and_actions batch {k}: {results['predict_video_and_actions']['latency_s']:.3f} s",
              flush=True)
        _write_json(b.out, results)
    return results


def _profile_steps(b: ModelBench, compiled, state, frozen, batch, results: dict):
    """Trace ``b.profile_steps`` train steps; their summary goes into ``results["profile"]``."""
    import shutil
    import tempfile

    trace_dir = b.profile_dir or tempfile.mkdtemp(prefix="sva_jax_profile_")
    try:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            for _ in range(b.profile_steps):
                state, m = compiled(state, frozen, batch)
            jax.block_until_ready(m)
        prof = summarize_trace(trace_dir, b.profile_steps, b.top_ops)
    finally:
        if b.profile_dir is None:
            shutil.rmtree(trace_dir, ignore_errors=True)
    step_ms = results["train"]["step_s"] * 1e3
    prof["step_ms"] = step_ms
    prof["busy_share"] = prof["busy_ms_per_step"] / step_ms
    results["profile"] = prof
    kinds = ", ".join(f"{k} {v:.1f}" for k, v in prof["by_kind_ms"].items())
    print(f"profile ({prof['source']}, {b.profile_steps} steps): busy {prof['busy_ms_per_step']:.1f} of "
          f"{step_ms:.1f} ms a step; ms by kind: {kinds}", flush=True)
    for row in prof["kernels"][:10]:
        print(f"  {row['ms']:8.2f} ms  x{row['calls_per_step']:<5.0f} {row['kind']:9s} {row['name'][:90]}", flush=True)
    return state


@dataclasses.dataclass(frozen=True)
class VAEBench:
    preset: str = "gpu"
    minutes: float = 6.0  # wall-clock training budget (compilation included)
    max_steps: int = 100_000
    run_dir: str = "runs/bench-vae"
    data_dir: str | None = None  # default: the preset's
    out: str | None = None


def bench_vae(b: VAEBench) -> dict:
    from sva_jax import config as config_lib
    from sva_jax.data.windows import ActionStats
    from sva_jax.train import checkpoint, programs, trainer

    cfg = config_lib.preset(b.preset, stage="vae", run_dir=b.run_dir, overwrite=True, time_limit_s=60 * b.minutes)
    cfg = dataclasses.replace(cfg, vae_stage=dataclasses.replace(cfg.vae_stage, steps=b.max_steps),
                              data=dataclasses.replace(cfg.data, data_dir=b.data_dir or cfg.data.data_dir))
    t = time.perf_counter()
    out = trainer.train(cfg)
    wall = time.perf_counter() - t
    ema, extra, step = checkpoint.final_ema(cfg.resolved_run_dir(), "vae")
    files = programs.data_files(cfg)
    stats = ActionStats.from_json(extra["action_stats"])
    spec = programs.window_spec(cfg)
    vb = trainer.valid_batch(cfg, files.all, spec, stats, 32, actionless=True)  # held-out demos only
    frames = np.concatenate([vb["history"], vb["future"]], axis=1)
    metrics, _ = trainer.evaluate_vae(cfg, ema, vb, frames.reshape((-1,) + frames.shape[2:]))
    results = {"device": str(jax.devices()[0].device_kind), "preset": b.preset, "steps": step, "wall_s": wall,
               "image_size": cfg.vae.image_size, "latent": [cfg.vae.latent_size, cfg.vae.latent_channels],
               "batch_size": cfg.vae_stage.batch_size, "stopped_early": "stopped_early" in out, **metrics}
    print(f"VAE {cfg.vae.image_size}px after {step} steps ({wall / 60:.1f} min): held-out PSNR "
          f"{metrics['valid_psnr']:.2f} dB on {metrics['valid_frames']} frames", flush=True)
    return results


@dataclasses.dataclass(frozen=True)
class LoaderBench:
    preset: str = "gpu"
    model: Literal["sva", "uva", "dp", "dp_tr"] = "dp_tr"
    stage: Literal["vae", "pretrain", "finetune"] = "finetune"
    data_dir: str | None = None  # default: the preset's (generated first if missing)
    batches: int = 30  # timed batches of each measurement, after the warm-up ones
    warmup: int = 4
    workers: tuple[int, ...] = ()  # loader workers to measure with (default: the preset's data.num_workers)
    processes: bool | None = None  # the workers are processes / threads (default: the preset's data.worker_processes)
    before: bool = True  # also the loader as it was: float images made on the host, every window frame read
    # train steps timed in the trainer's loop three ways (:func:`step_loop`), after 3 warm-up steps (0: none)
    steps: int = 0
    # also the time to launch a small compiled program from the main thread, alone and while another thread
    # takes batches as fast as the loader makes them (:func:`launch_ms`): what the workers cost the step's launch
    launch_probe: bool = False
    seed: int = 0
    out: str | None = None

    def __post_init__(self):
        if self.batches < 1 or self.warmup < 0 or any(w < 1 for w in self.workers) or self.steps < 0:
            raise ValueError("--batches must be >= 1, --warmup >= 0, every --workers >= 1 and --steps >= 0")
        from sva_jax.models import families

        stages = families.get(self.model).stages
        if self.stage not in stages:
            raise ValueError(f"--stage {self.stage}: --model {self.model} trains only the stages {list(stages)}")


def _latent_tables(cfg, program) -> list[dict]:
    """Stand-in latent caches (zeros of the VAE's moment shape for every frame): the loader's work on a
    latent cache is indexing it, whatever the values."""
    from sva_jax.data import hdf5

    shape = (cfg.vae.latent_size, cfg.vae.latent_size, 2 * cfg.vae.latent_channels)
    tables = []
    for src in program.sources:
        with hdf5.read_dataset(src.path) as d:
            tables.append({name: np.zeros((demo.num_samples,) + shape, np.float32) for name, demo in d.demos.items()})
    return tables


def bench_loader(b: LoaderBench) -> dict:
    from sva_jax import config as config_lib
    from sva_jax.data import hdf5, windows
    from sva_jax.data import loader as loader_lib
    from sva_jax.train import programs, trainer

    cfg = config_lib.preset(b.preset, model=b.model)
    processes = cfg.data.worker_processes if b.processes is None else b.processes
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=b.data_dir or cfg.data.data_dir,
                                                            worker_processes=processes))
    trainer.ensure_dataset(cfg)
    files = programs.data_files(cfg)
    datasets = trainer.open_datasets(files, cfg.data.after_success)
    try:
        languages = hdf5.languages(datasets)
        stats = windows.ActionStats.from_datasets(datasets, split="train")
    finally:
        for d in datasets:
            d.close()
    program = programs.build(cfg, b.stage, files, languages, latent_scale=1.0)
    tables = _latent_tables(cfg, program) if program.cached_latents else None
    rows, device = program.windows_per_batch, jax.devices()[0]
    variants = {"now": {}}
    if b.before:
        variants["before"] = {"float_images": True, "frames_read": None}
    results = {"device": str(device.device_kind), "host_cores": os.cpu_count(), "preset": b.preset,
               "model": b.model, "stage": b.stage, "data_dir": cfg.data.resolved_dir(),
               "batch_size": rows, "image_size": cfg.data.image_size, "worker_processes": processes,
               "latent_cache": tables is not None, "frames_read": program.frames_read, "variants": {}}
    for name, over in variants.items():
        row: dict = {}
        with trainer.stage_loader(cfg, program, stats, rows, b.seed, tables, num_workers=1, prefetch=0,
                                  **over) as loader:
            results["epoch_windows"] = loader.epoch_size  # the training windows of the data
            for _ in range(b.warmup):
                next(loader)
            host, put = 0.0, 0.0
            for _ in range(b.batches):
                t0 = time.perf_counter()
                inputs = program.model_inputs(next(loader))
                t1 = time.perf_counter()
                jax.block_until_ready(jax.device_put(inputs, device))
                host, put = host + t1 - t0, put + time.perf_counter() - t1
            row["host_ms_per_batch"] = 1000 * host / b.batches  # one thread: the host work of a batch
            row["to_device_ms_per_batch"] = 1000 * put / b.batches
            row["bytes_per_batch"] = int(sum(np.asarray(v).nbytes for v in inputs.values()))
            # the same bytes as one buffer, and one tiny array: a copy's bandwidth against its fixed cost
            row["to_device_ms_one_buffer"] = _put_ms(np.ones(row["bytes_per_batch"], np.uint8), device, b.batches)
            row["to_device_ms_small_array"] = _put_ms(np.ones(16, np.float32), device, b.batches)
            row["arrays_per_batch"] = len(inputs)
        for w in b.workers or (cfg.data.num_workers,):
            with trainer.stage_loader(cfg, program, stats, rows, b.seed, tables, num_workers=w, **over) as loader:
                row[f"batches_per_s_{w}_workers"] = loader_lib.measure_throughput(loader, b.batches, b.warmup)[
                    "batches_per_s"]
                if b.launch_probe:
                    row[f"launch_ms_{w}_workers"] = launch_ms(loader)
        if b.launch_probe:
            row["launch_ms_alone"] = launch_ms()
        results["variants"][name] = row
        print(f"{name}: " + ", ".join(f"{k} {v:.4g}" for k, v in row.items()), flush=True)
    if b.steps:
        results["step_loop"] = step_loop(cfg, program, stats, tables, b.stage, b.steps, b.seed)
    return results


def _put_ms(array: np.ndarray, device, repeats: int) -> float:
    """Mean ms to copy ``array`` to ``device`` and wait for it (a fresh host array each time)."""
    total = 0.0
    for _ in range(repeats):
        host = array.copy()
        t = time.perf_counter()
        jax.block_until_ready(jax.device_put(host, device))
        total += time.perf_counter() - t
    return 1000 * total / repeats


def launch_ms(loader=None, launches: int = 200, leaves: int = 400) -> float:
    """Mean ms to launch (and run) a compiled program over ``leaves`` small arrays, donated, from this thread;
    with ``loader``, while another thread takes its batches as fast as they come. The program's device work is
    negligible, so the time is the launch's host work and its waits for the interpreter lock."""
    step = jax.jit(lambda xs: [x + 1 for x in xs], donate_argnums=0)
    state = step([jnp.zeros((8, 8)) for _ in range(leaves)])
    jax.block_until_ready(state)
    stop, taker = threading.Event(), None

    def take():
        while not stop.is_set():
            next(loader)

    if loader is not None:
        next(loader)  # workers started, the first batches on their way
        taker = threading.Thread(target=take, daemon=True)
        taker.start()
    t = time.perf_counter()
    for _ in range(launches):
        state = step(state)
    jax.block_until_ready(state)
    seconds = time.perf_counter() - t
    stop.set()
    if taker is not None:
        taker.join()
    return 1000 * seconds / launches


STEP_FEEDS = ("fixed", "loader_beside", "loader")


def step_loop(cfg, program, stats, tables, stage: str, steps: int, seed: int = 0) -> dict:
    """The stage's train step (fresh weights) run ``steps`` times in the trainer's loop (enqueue a step, then
    wait for the one before to check its loss) fed three ways: ``fixed``, one batch left on the device (the
    models bench's number); ``loader_beside``, the same while each step also takes a batch from the loader,
    whose workers then work at the step's pace as in training (what threads take from the host that launches
    the step); ``loader``, each step's batch from the loader through ``model_inputs`` and onto the device as
    the trainer puts it. Per feed: ms per step and the loop's waits (trainer.WAITS) in ms per step."""
    from sva_jax.train import sharding, trainer

    key = jax.random.PRNGKey(seed)
    state, train_step = fresh_step(cfg, program, stage, key)
    frozen = fresh_frozen(cfg, stage, key)
    step = jit_step(train_step)
    mesh = sharding.make_mesh(jax.devices()[:1])
    out: dict = {"steps": steps, "batch_size": program.windows_per_batch, "workers": cfg.data.num_workers}
    with trainer.stage_loader(cfg, program, stats, program.windows_per_batch, seed, tables) as loader:
        def from_loader():
            return sharding.global_batch(program.model_inputs(next(loader)), mesh)

        fixed = from_loader()
        t = time.perf_counter()
        compiled = step.lower(state, frozen, fixed).compile()
        out["compile_s"] = time.perf_counter() - t
        feeds = {"fixed": lambda: fixed, "loader_beside": lambda: (next(loader), fixed)[1], "loader": from_loader}
        for name in STEP_FEEDS:
            waits, pending = dict.fromkeys(trainer.WAITS, 0.0), None
            for i in range(3 + steps):
                if i == 3:  # warm-up done: the device drained, the clocks start
                    jax.block_until_ready(pending)
                    waits, pending, start = dict.fromkeys(trainer.WAITS, 0.0), None, time.perf_counter()
                t = time.perf_counter()
                batch = feeds[name]()
                t1 = time.perf_counter()
                state, metrics = compiled(state, frozen, batch)
                t2 = time.perf_counter()
                if pending is not None:
                    float(pending["loss"])
                waits["input"] += t1 - t
                waits["dispatch"] += t2 - t1
                waits["device"] += time.perf_counter() - t2
                pending = metrics
            jax.block_until_ready(pending)
            out[name] = {"ms_per_step": 1000 * (time.perf_counter() - start) / steps,
                         **{f"{k}_ms": 1000 * v / steps for k, v in waits.items()}}
            print(f"step loop, {name}: {out[name]['ms_per_step']:.1f} ms a step (waits: "
                  + ", ".join(f"{k} {out[name][f'{k}_ms']:.1f}" for k in trainer.WAITS) + " ms)", flush=True)
    return out


BENCHES = {"sim": (SimBench, bench_sim), "models": (ModelBench, bench_models), "vae": (VAEBench, bench_vae),
           "loader": (LoaderBench, bench_loader)}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in BENCHES:
        cli.fail(f"usage: python -m sva_jax.bench {{{','.join(BENCHES)}}} [options]   (--help for options)")
    cls, fn = BENCHES[argv[0]]
    cfg = cli.parse(cls, argv[1:], prog=f"python -m sva_jax.bench {argv[0]}")
    if isinstance(cfg, SimBench):
        with cli.exits_on(ValueError, KeyError):
            sim_scenes(cfg)  # a bad --suite / --scenes is refused before anything compiles
    runtime.configure()
    _write_json(cfg.out, fn(cfg))


if __name__ == "__main__":
    main()
