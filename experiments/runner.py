"""The experiment runner: train every variant of an experiment, evaluate it, tabulate, log to MCAP.

An :class:`Experiment` is a question and a list of :class:`Variant` s, each a
change to the chosen preset's :class:`~sva_jax.config.TrainConfig`. Runs live
under ``runs/experiments/{preset}-{suite}/{variant key}``, where the key is
made from the training config itself, so two experiments that need the same
model (SVA with spatial alignment and actionless video is in all three)
train it once. Training resumes and evaluation is skipped where its
``metrics.json`` is newer than the checkpoint, so a cut-short run continues
where it stopped. The table is rewritten after every variant.

Generalization follows the paper: a set of *unseen* tasks (LIBERO-90's role)
gives no actions to any model; SVA / UVA see their videos (actionless), and
every policy is evaluated on their held-out traces.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Literal

from sva_jax import config as config_lib
from sva_jax import io as atomic_io
from sva_jax.config import TrainConfig
from sva_jax.eval.config import EvalConfig
from sva_jax.logging import McapLogger
from sva_jax.suite import SUITES, task_names
from sva_jax.train import checkpoint as ckpt_lib

# Tasks whose actions no model sees, per suite (a suite name stands for its tasks). In `tiny` each
# unseen task is the reverse of a seen one (put-in vs put-on, close vs open, off vs on).
UNSEEN_TASKS = {
    "tiny": ("put_the_cube_in_the_basket", "close_the_drawer_of_the_cabinet", "turn_off_the_stove"),
    "libero": ("libero90",),
}


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    description: str
    configure: Callable[[TrainConfig, tuple[str, ...], tuple[str, ...]], TrainConfig]  # (base, unseen, extra video)
    needs_extra_video: bool = False


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    question: str  # what the paper's figure asks
    variants: tuple[Variant, ...]


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """``python -m experiments.run --experiment steerability|actionless|trace_encoding [--preset demo]``."""

    experiment: Literal["steerability", "actionless", "trace_encoding"] = "steerability"
    preset: str = "demo"  # training preset of every variant (see sva_jax.config)
    suite: str | None = None  # default: the preset's suite
    out: str = "runs/experiments"  # runs under OUT/{preset}-{suite}/, tables as OUT/{preset}-{suite}/{experiment}.*
    variants: tuple[str, ...] = ()  # only these variants (default: all)
    unseen_tasks: tuple[str, ...] | None = None  # default: UNSEEN_TASKS of the suite
    extra_video: tuple[str, ...] = ()  # cross-embodiment video files (human hands in the paper) for `actionless`
    traces_per_task: int | None = None  # held-out traces per unseen task (default 5)
    eval_seeds: int = 3  # rollouts per trace
    seed: int = 0
    progress: bool = True


def variant_key(cfg: TrainConfig) -> str:
    """A run-folder name that is a function of what the variant trains."""
    d = cfg.data
    parts = [cfg.family.run_name(cfg), d.trace_span]
    if d.actionless_tasks:
        parts.append("actionless")
    if d.exclude_tasks:
        parts.append("excluded")
    if d.extra_video:
        parts.append(f"video{len(d.extra_video)}")
    parts += [f"{e}video" for e in d.embodiment_video]
    return "-".join(parts)


def _trained(cfg: TrainConfig) -> bool:
    return all(ckpt_lib.stage_done(cfg.resolved_run_dir(), s) is not None for s in cfg.stages)


def _evaluated(metrics_path: str, run_dir: str, stages: tuple[str, ...]) -> bool:
    if not os.path.exists(metrics_path):
        return False
    done = [ckpt_lib.stage_done_path(run_dir, s) for s in stages]
    return os.path.getmtime(metrics_path) >= max(os.path.getmtime(p) for p in done)


def row(variant: Variant, key: str, metrics_doc: dict) -> dict:
    """One table row from an evaluation's metrics.json."""
    m = metrics_doc["metrics"]
    ol = m.get("open_loop") or {}
    fvd = ol.get("fvd") or {}
    s = m["success"]["overall"]
    return {
        "variant": variant.name, "run": key, "episodes": m["episodes"],
        "success": s["rate"], "success_ci": [s["ci_low"], s["ci_high"]], "successes": s["successes"],
        "trace_error_px": m["trace_error"], "action_mse": ol.get("action_mse"), "psnr_db": ol.get("psnr_db"),
        "ssim": ol.get("ssim"), "fvd_metric": fvd.get("metric"), "fvd": fvd.get("value"),
        "rollout_s": metrics_doc.get("timing", {}).get("run_s"),
    }


def format_table(experiment: Experiment, rows: list[dict], header: dict) -> str:
    def num(x, fmt):
        return "n/a" if x is None else format(x, fmt)

    lines = [f"# {experiment.name}: {experiment.question}", ""]
    lines += [f"- {k}: {v}" for k, v in header.items()]
    lines += ["", "| variant | success (95 % CI) | trace error (px) | action MSE | PSNR (dB) | FVD |",
              "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if "skipped" in r:
            lines.append(f"| {r['variant']} | skipped: {r['skipped']} | | | | |")
            continue
        lo, hi = r["success_ci"]
        fvd = "n/a" if r["fvd"] is None else f"{r['fvd']:.3f} ({r['fvd_metric']})"
        lines.append(f"| {r['variant']} | {r['successes']}/{r['episodes']} ({r['success'] * 100:.0f} %) "
                     f"[{lo:.2f}, {hi:.2f}] | {r['trace_error_px']:.2f} | {num(r['action_mse'], '.4f')} | "
                     f"{num(r['psnr_db'], '.2f')} | {fvd} |")
    lines += ["", "Variants:", ""] + [f"- {v.name}: {v.description}" for v in experiment.variants] + [""]
    return "\n".join(lines)


def _write(path: str, text: str) -> None:
    atomic_io.write_text(path, text)


def _save_table(root: str, experiment: Experiment, header: dict, rows: list[dict]) -> None:
    _write(os.path.join(root, f"{experiment.name}.json"), json.dumps({"header": header, "rows": rows}, indent=2))
    _write(os.path.join(root, f"{experiment.name}.md"), format_table(experiment, rows, header))


@dataclasses.dataclass(frozen=True)
class Plan:
    base: TrainConfig
    unseen: tuple[str, ...]
    root: str
    header: dict


def prepare(cfg: ExperimentConfig, experiment: Experiment) -> Plan:
    """Check the request (ValueError names the flag) and resolve the base config and unseen tasks."""
    base = config_lib.preset(cfg.preset, seed=cfg.seed)
    if cfg.suite is not None:
        if cfg.suite not in SUITES:
            raise ValueError(f"--suite: unknown suite {cfg.suite!r}; known: {list(SUITES)}")
        base = dataclasses.replace(base, data=dataclasses.replace(base.data, suite=cfg.suite))
    suite = base.data.suite
    if cfg.unseen_tasks is None and suite not in UNSEEN_TASKS:
        raise ValueError(f"suite {suite!r} has no default unseen tasks: pass --unseen-tasks")
    try:
        unseen = task_names(suite, cfg.unseen_tasks if cfg.unseen_tasks is not None else UNSEEN_TASKS[suite])
    except ValueError as err:
        raise ValueError(f"--unseen-tasks: {err}") from None
    names = {v.name for v in experiment.variants}
    unknown = sorted(set(cfg.variants) - names)
    if unknown:
        raise ValueError(f"--variants: {unknown} not in {experiment.name!r}; known: {sorted(names)}")
    for path in cfg.extra_video:
        if not os.path.isfile(path):
            raise ValueError(f"--extra-video: {path}: no such file")
    header = {"preset": cfg.preset, "suite": suite, "unseen tasks (no actions; evaluated)": ", ".join(unseen),
              "traces per task": cfg.traces_per_task or 5, "seeds per trace": cfg.eval_seeds}
    return Plan(base, unseen, os.path.join(cfg.out, f"{cfg.preset}-{suite}"), header)


def run(cfg: ExperimentConfig, experiment: Experiment, train_fn: Callable | None = None,
        eval_fn: Callable | None = None) -> list[dict]:
    """Train and evaluate every selected variant; returns the table rows (also written to disk).

    ``train_fn(TrainConfig)`` / ``eval_fn(EvalConfig)`` default to ``sva_jax.train.trainer.train`` and
    ``sva_jax.eval.cli.run`` (tests pass stand-ins).
    """
    if train_fn is None:
        from sva_jax.train.trainer import train as train_fn
    if eval_fn is None:
        from sva_jax.eval.cli import run as eval_fn
    plan = prepare(cfg, experiment)
    root, header = plan.root, plan.header
    os.makedirs(root, exist_ok=True)
    rows: list[dict] = []
    for variant in experiment.variants:
        if cfg.variants and variant.name not in cfg.variants:
            continue
        if variant.needs_extra_video and not cfg.extra_video:
            rows.append({"variant": variant.name, "skipped": "needs --extra-video FILE.hdf5 (e.g. human-hand videos)"})
            continue
        tcfg = variant.configure(plan.base, plan.unseen, tuple(cfg.extra_video))
        key = variant_key(tcfg)
        run_dir = os.path.join(root, key)
        tcfg = dataclasses.replace(tcfg, run_dir=run_dir,
                                   resume=os.path.exists(os.path.join(run_dir, "config.json")))
        print(f"[{experiment.name}] {variant.name}: {run_dir}", flush=True)
        if not _trained(tcfg):
            result = train_fn(tcfg)
            if isinstance(result, dict) and result.get("stopped_early"):
                raise SystemExit(f"{variant.name}: training stopped early ({result['stopped_early']}); rerun to resume")
        metrics_path = os.path.join(run_dir, "eval", "held_out", "metrics.json")
        if not _evaluated(metrics_path, run_dir, tcfg.stages):
            eval_fn(EvalConfig(traces="held_out", run_dir=run_dir, tasks=plan.unseen, seeds=cfg.eval_seeds,
                               traces_per_task=cfg.traces_per_task, seed=cfg.seed, progress=cfg.progress))
        with open(metrics_path) as f:
            rows.append(row(variant, key, json.load(f)))
        r = rows[-1]
        print(f"[{experiment.name}] {variant.name}: success {r['successes']}/{r['episodes']}, "
              f"trace error {r['trace_error_px']:.2f} px", flush=True)
        _save_table(root, experiment, header, rows)  # after every variant: a cut-short run keeps its rows
    _save_table(root, experiment, header, rows)
    print(format_table(experiment, rows, header))
    with McapLogger(os.path.join(root, f"{experiment.name}.mcap")) as log:
        log.add_metadata("experiment", {"name": experiment.name, "question": experiment.question,
                                        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                                        **{k: str(v) for k, v in header.items()}})
        for i, r in enumerate(rows):
            log.log_json(f"/experiment/{experiment.name}", r, step=i)
    return rows
