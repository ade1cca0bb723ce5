"""The experiment runner: train every variant of an experiment, evaluate it, tabulate, log to MCAP.

An :class:`Experiment` is a question and a list of :class:`Variant` s, each a
change to the chosen preset's :class:`~sva_jax.config.TrainConfig`. Runs live
under ``runs/experiments/{preset}-{suite}/{variant key}``, where the key is
made from the training config itself, so two experiments that need the same
model (SVA with spatial alignment and actionless video is in all three)
train it once. Training resumes and evaluation is skipped where its
``metrics.json`` is newer than the checkpoint, so a cut-short run continues
where it stopped. The table (``.md``), its JSON and the bar chart of every
metric (``.png``, :mod:`experiments.plots`) are rewritten after every
variant; the grid of one rollout per variant (``_rollouts.png``) at the end.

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
from sva_jax.data import traces as trace_files
from sva_jax.eval import episodes as episodes_lib
from sva_jax.eval.config import EvalConfig
from sva_jax.logging import McapLogger
from sva_jax.metrics.bootstrap import bootstrap_ci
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
    # --traces sets every variant is evaluated on; the first fills the row, the others (e.g. "human")
    # are nested in it under their trace-set name
    trace_sets: tuple[str, ...] = ("held_out",)
    # open-loop windows (EvalConfig.window_traces): "policy" (each variant's own trace spans) or "beyond"
    # (variable spans ending after the last predicted frame: the same windows and traces for every variant)
    window_traces: Literal["policy", "beyond"] = "policy"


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
    windows: int = EvalConfig.windows  # held-out windows for the open-loop metrics (all when fewer exist; paper: 256)
    i3d_weights: str | None = None  # Kinetics-400 I3D checkpoint for FVD; without it the named VAE surrogate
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


def eval_folder(experiment: Experiment, traces: str) -> str:
    """The evaluation's folder under ``RUN/eval/``: the trace set's name, with ``_beyond`` for held-out
    evaluations whose open-loop windows take traces beyond the prediction window (a run shared by two
    experiments keeps both evaluations)."""
    name = episodes_lib.trace_set_name(traces)
    return f"{name}_beyond" if traces == "held_out" and experiment.window_traces == "beyond" else name


def _evaluated(metrics_path: str, run_dir: str, stages: tuple[str, ...], open_loop: bool = False) -> bool:
    """metrics.json is newer than the checkpoint (and, for ``open_loop``, has per-window intervals)."""
    if not os.path.exists(metrics_path):
        return False
    done = [ckpt_lib.stage_done_path(run_dir, s) for s in stages]
    if os.path.getmtime(metrics_path) < max(os.path.getmtime(p) for p in done):
        return False
    if not open_loop:
        return True
    with open(metrics_path) as f:
        ol = json.load(f)["metrics"].get("open_loop")
    return ol is None or "window_selection" in ol  # None: the policy has no open loop (nothing to redo)


def closed_loop(metrics_doc: dict, video_dir: str) -> dict:
    """Success (Wilson interval, from metrics.json), trace error (``metrics.bootstrap_ci`` over episodes),
    device and the first rollout video (a path under ``video_dir``) of one evaluation."""
    m = metrics_doc["metrics"]
    s = m["success"]["overall"]
    ci = bootstrap_ci([e.get("trace_error") for e in metrics_doc.get("episodes") or ()])
    videos = metrics_doc.get("videos") or []
    return {
        "episodes": m["episodes"], "success": s["rate"], "success_ci": [s["ci_low"], s["ci_high"]],
        "successes": s["successes"], "trace_error_px": m["trace_error"],
        "trace_error_ci": None if ci is None else list(ci),
        "device": (metrics_doc.get("header") or {}).get("device"),
        "video": os.path.join(video_dir, "videos", videos[0]) if videos else None,
    }


def row(variant: Variant, key: str, metrics_doc: dict, trace_set: str = "held_out", folder: str | None = None) -> dict:
    """One table row from an evaluation's metrics.json (``key``: the run folder, under the table's folder;
    ``folder``: the evaluation's, under ``key/eval``, default the trace set's name)."""
    m = metrics_doc["metrics"]
    ol = m.get("open_loop") or {}
    fvd = ol.get("fvd") or {}
    selection = ol.get("window_selection") or {}
    return {
        "variant": variant.name, "run": key,
        **closed_loop(metrics_doc, os.path.join(key, "eval", folder or episodes_lib.trace_set_name(trace_set))),
        "action_mse": ol.get("action_mse"), "action_mse_ci": ol.get("action_mse_ci"),
        "psnr_db": ol.get("psnr_db"), "psnr_db_ci": ol.get("psnr_db_ci"),
        "ssim": ol.get("ssim"), "ssim_ci": ol.get("ssim_ci"),
        "fvd_metric": fvd.get("metric"), "fvd": fvd.get("value"), "fvd_ci": fvd.get("ci"),
        "windows": ol.get("windows"), "window_traces": selection.get("traces"),
        "windows_digest": selection.get("digest"),
        "rollout_s": metrics_doc.get("timing", {}).get("run_s"),
    }


def _num(x, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def _success_cell(r: dict) -> str:
    lo, hi = r["success_ci"]
    return f"{r['successes']}/{r['episodes']} ({r['success'] * 100:.0f} %) [{lo:.2f}, {hi:.2f}]"


def _trace_cell(r: dict) -> str:
    ci = r.get("trace_error_ci")
    return _num(r["trace_error_px"], ".2f") + ("" if ci is None else f" [{ci[0]:.2f}, {ci[1]:.2f}]")


def extra_trace_sets(experiment: Experiment) -> tuple[str, ...]:
    """The trace sets nested in each row (every one but the first), by their output-folder name."""
    return tuple(episodes_lib.trace_set_name(t) for t in experiment.trace_sets[1:])


def _interval_cell(r: dict, field: str, fmt: str) -> str:
    ci = r.get(f"{field}_ci")
    return _num(r.get(field), fmt) + ("" if ci is None or r.get(field) is None else
                                      f" [{ci[0]:{fmt}}, {ci[1]:{fmt}}]")


_WINDOW_TRACES = {"policy": "each variant's own trace spans",
                  "beyond": "traces that end after the last predicted frame"}


def windows_note(rows: list[dict]) -> str | None:
    """Which open-loop windows the rows were scored on, and whether every variant had the same ones."""
    measured = [r for r in rows if "skipped" not in r and r.get("windows_digest")]
    if not measured:
        return None
    counts = sorted({r["windows"] for r in measured})
    kinds = sorted({r.get("window_traces") or "policy" for r in measured})
    digests = {r["windows_digest"] for r in measured}
    same = (f"the same windows for every variant (digest {next(iter(digests))})" if len(digests) == 1 else
            "DIFFERENT windows: " + ", ".join(f"{r['variant']} {r['windows_digest']}" for r in measured))
    return (f"Open loop on {' / '.join(map(str, counts))} held-out windows, "
            f"{'; '.join(_WINDOW_TRACES.get(k, k) for k in kinds)}: {same}. Brackets: 95 % percentile-bootstrap "
            "intervals over windows (FVD: the distance recomputed on resampled windows).")


def format_table(experiment: Experiment, rows: list[dict], header: dict) -> str:
    lines = [f"# {experiment.name}: {experiment.question}", ""]
    lines += [f"- {k}: {v}" for k, v in header.items()]
    lines += ["", ("| variant | success (95 % CI) | trace error (px, 95 % CI) | action MSE (95 % CI) | PSNR (dB) | "
                   "SSIM | FVD |"), "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if "skipped" in r:
            lines.append(f"| {r['variant']} | skipped: {r['skipped']} | | | | | |")
            continue
        fvd = "n/a" if r["fvd"] is None else f"{_interval_cell(r, 'fvd', '.3f')} ({r['fvd_metric']})"
        lines.append(f"| {r['variant']} | {_success_cell(r)} | {_trace_cell(r)} | "
                     f"{_interval_cell(r, 'action_mse', '.4f')} | {_interval_cell(r, 'psnr_db', '.2f')} | "
                     f"{_interval_cell(r, 'ssim', '.3f')} | {fvd} |")
    note = windows_note(rows)
    if note:
        lines += ["", note]
    for name in extra_trace_sets(experiment):
        lines += ["", f"## --traces {name}", "", "| variant | success (95 % CI) | trace error (px, 95 % CI) |",
                  "| --- | --- | --- |"]
        for r in rows:
            sub = r.get(name) or {"skipped": r.get("skipped", "not evaluated")}
            cells = f"skipped: {sub['skipped']} |" if "skipped" in sub else f"{_success_cell(sub)} | {_trace_cell(sub)}"
            lines.append(f"| {r['variant']} | {cells} |")
    plots = (f"Plots: {experiment.name}.png (bars with 95 % intervals), {experiment.name}_rollouts.png "
             "(one rollout per variant, trace in red, executed path in cyan).")
    lines += ["", plots, "", "Variants:", ""] + [f"- {v.name}: {v.description}" for v in experiment.variants] + [""]
    return "\n".join(lines)


def _write(path: str, text: str) -> None:
    atomic_io.write_text(path, text)


def table_doc(experiment: Experiment, header: dict, rows: list[dict]) -> dict:
    """The ``{experiment}.json`` document (checked by :func:`experiments.tables.load_table`; plotted and judged
    by :mod:`experiments.plots` and :mod:`experiments.verdict`)."""
    return {"experiment": experiment.name, "question": experiment.question,
            "trace_sets": [episodes_lib.trace_set_name(t) for t in experiment.trace_sets],
            "header": header, "rows": rows}


def _save_table(root: str, experiment: Experiment, header: dict, rows: list[dict], rollouts: bool) -> None:
    """The table as JSON, markdown and bar chart; with ``rollouts`` also the grid of rollout frames."""
    from experiments import plots  # matplotlib is imported only when a table is written

    doc = table_doc(experiment, header, rows)
    _write(os.path.join(root, f"{experiment.name}.json"), json.dumps(doc, indent=2))
    _write(os.path.join(root, f"{experiment.name}.md"), format_table(experiment, rows, header))
    plots.write_plots(doc, root, rollouts=rollouts)


@dataclasses.dataclass(frozen=True)
class Plan:
    base: TrainConfig
    unseen: tuple[str, ...]
    root: str
    header: dict
    unavailable: dict  # trace set -> why it cannot be evaluated here (e.g. no built-in human traces)
    earlier: dict  # variant -> its row in the table an earlier invocation left in ``root`` (another GPU session)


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
    unavailable = {}
    for traces in experiment.trace_sets[1:]:
        reason = _unavailable(traces, suite, unseen)
        if reason:
            unavailable[traces] = reason
        header[f"--traces {traces}"] = reason or _TRACE_SET_NOTES.get(traces, traces)
    root = os.path.join(cfg.out, f"{cfg.preset}-{suite}")
    return Plan(base, unseen, root, header, unavailable, earlier_rows(root, experiment, header))


def earlier_rows(root: str, experiment: Experiment, header: dict) -> dict[str, dict]:
    """The rows of ``root/{experiment}.json`` by variant, so that variants run in different sessions (no run
    folder survives between them; the table is copied back) end in one table. A table written under another
    setup (preset, suite, unseen tasks, traces, seeds) is refused, naming the field that differs."""
    from experiments.tables import load_table

    path = os.path.join(root, f"{experiment.name}.json")
    if not os.path.exists(path):
        return {}
    doc = load_table(path)
    stored = json.loads(json.dumps(doc.get("header", {})))
    for field, value in json.loads(json.dumps(header)).items():
        if stored.get(field) != value:
            raise ValueError(f"{path}: header.{field}: {stored.get(field)!r} there, {value!r} here; the table "
                             f"is another setup's: move it away or rerun with its flags")
    return {r["variant"]: r for r in doc["rows"] if "skipped" not in r}


_TRACE_SET_NOTES = {"human": "the suite's built-in hand-drawn sketches of the unseen tasks, one rollout each"}


def _unavailable(traces: str, suite: str, unseen: tuple[str, ...]) -> str | None:
    """Why ``--traces human`` cannot run on the unseen tasks of ``suite`` (None when it can)."""
    if traces != "human":
        return None
    try:
        path = episodes_lib.human_traces_path(suite)
    except episodes_lib.EvalInputError as err:
        return str(err)
    drawn = {record.task for record in trace_files.read_trace_file(path).traces}
    return None if drawn & set(unseen) else f"{path}: no human traces of the unseen tasks {list(unseen)}"


def _kept(experiment: Experiment, row_: dict) -> dict:
    print(f"[{experiment.name}] {row_['variant']}: kept from {experiment.name}.json "
          f"(evaluated on {row_.get('device') or 'an unnamed device'})", flush=True)
    return row_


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
        selected = not cfg.variants or variant.name in cfg.variants
        earlier = plan.earlier.get(variant.name)
        if variant.needs_extra_video and not cfg.extra_video:
            if earlier is not None or selected:
                rows.append(_kept(experiment, earlier) if earlier is not None else
                            {"variant": variant.name, "skipped": "needs --extra-video FILE.hdf5 (e.g. human-hand videos)"})
            continue
        tcfg = variant.configure(plan.base, plan.unseen, tuple(cfg.extra_video))
        key = variant_key(tcfg)
        run_dir = os.path.join(root, key)
        if earlier is not None and earlier.get("run") != key:
            earlier = None  # the row is of another configuration of this variant: it runs again
        if not selected or (earlier is not None and not os.path.isdir(run_dir)):
            if earlier is not None:  # not run here: its row from the earlier session stays in the table
                rows.append(_kept(experiment, earlier))
            continue
        tcfg = dataclasses.replace(tcfg, run_dir=run_dir,
                                   resume=os.path.exists(os.path.join(run_dir, "config.json")))
        print(f"[{experiment.name}] {variant.name}: {run_dir}", flush=True)
        if not _trained(tcfg):
            result = train_fn(tcfg)
            if isinstance(result, dict) and result.get("stopped_early"):
                raise SystemExit(f"{variant.name}: training stopped early ({result['stopped_early']}); rerun to resume")
        docs = {}
        for traces in experiment.trace_sets:
            if traces in plan.unavailable:
                continue
            out = os.path.join(run_dir, "eval", eval_folder(experiment, traces))
            metrics_path = os.path.join(out, "metrics.json")
            if not _evaluated(metrics_path, run_dir, tcfg.stages, open_loop=traces == "held_out"):
                eval_fn(EvalConfig(traces=traces, run_dir=run_dir, tasks=plan.unseen, seeds=cfg.eval_seeds,
                                   traces_per_task=cfg.traces_per_task, seed=cfg.seed, progress=cfg.progress,
                                   out=out, windows=cfg.windows, window_traces=experiment.window_traces,
                                   i3d_weights=cfg.i3d_weights))
            with open(metrics_path) as f:
                docs[traces] = json.load(f)
        primary, *extra = experiment.trace_sets
        rows.append(row(variant, key, docs[primary], primary, eval_folder(experiment, primary)))
        for traces in extra:
            name = episodes_lib.trace_set_name(traces)
            rows[-1][name] = ({"skipped": plan.unavailable[traces]} if traces in plan.unavailable else
                              closed_loop(docs[traces], os.path.join(key, "eval", eval_folder(experiment, traces))))
        r = rows[-1]
        print(f"[{experiment.name}] {variant.name}: success {r['successes']}/{r['episodes']}, "
              f"trace error {_num(r['trace_error_px'], '.2f')} px", flush=True)
        _save_table(root, experiment, header, rows, rollouts=False)  # every variant: a cut-short run keeps its rows
    _save_table(root, experiment, header, rows, rollouts=True)
    print(format_table(experiment, rows, header))
    with McapLogger(os.path.join(root, f"{experiment.name}.mcap")) as log:
        log.add_metadata("experiment", {"name": experiment.name, "question": experiment.question,
                                        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                                        **{k: str(v) for k, v in header.items()}})
        for i, r in enumerate(rows):
            log.log_json(f"/experiment/{experiment.name}", r, step=i)
    return rows
