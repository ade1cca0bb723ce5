"""An experiment's table as bar charts with 95 % intervals (paper Fig. 3, 5, 6, 7), and a grid of its rollouts.

    python -m experiments.plots runs/experiments/demo-tiny/steerability.json   # re-plot a finished (or partial) run

writes ``steerability.png`` (one panel per metric, one bar per variant) and
``steerability_rollouts.png`` (frames of each variant's first rollout video,
trace in red and executed path in cyan as the evaluator drew them) beside
the JSON; the runner writes the chart whenever it writes the table, the
grid when all variants are done.

Intervals: success rates carry the Wilson interval the evaluator computed
(``sva_jax.metrics.wilson_interval``); trace errors a percentile bootstrap
over episodes and open-loop action MSE, PSNR, SSIM and FVD one over the
held-out windows (``sva_jax.metrics.bootstrap``, computed by the runner and
the evaluator). A panel none of whose bars has an interval (a table from
before the evaluator kept per-window values) says "(no interval)".
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import textwrap
import warnings
from typing import Sequence

import numpy as np
import tyro
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from experiments.tables import OPEN_LOOP_INTERVALS, ResultsError, load_table
from sva_jax import cli
from sva_jax import io as atomic_io

FRAMES_PER_ROLLOUT = 6
COLORS = ("#c0392b", "#2e86c1", "#7f8c8d", "#d68910", "#27ae60", "#8e44ad")  # by variant, in table order


@dataclasses.dataclass(frozen=True)
class Metric:
    field: str  # a row's field (or its nested trace set's)
    label: str
    interval: str | None  # the field holding [low, high]; None: the metric has no interval
    trace_set: str | None = None  # None: the row's own (first) trace set


@dataclasses.dataclass(frozen=True)
class Bar:
    variant: str
    value: float
    interval: tuple[float, float] | None


@dataclasses.dataclass(frozen=True)
class Panel:
    title: str
    bars: tuple[Bar, ...]
    unit_range: bool = False  # a rate: the axis spans [0, 1]


def metrics_of(doc: dict) -> tuple[Metric, ...]:
    """The metrics a table holds: closed loop on every trace set, open loop on the first."""
    first, *nested = doc.get("trace_sets") or ["held_out"]
    out = [Metric("success", f"success rate, {first} traces", "success_ci"),
           Metric("trace_error_px", f"trace error (px), {first} traces", "trace_error_ci")]
    for name in nested:
        out += [Metric("success", f"success rate, {name} traces", "success_ci", name),
                Metric("trace_error_px", f"trace error (px), {name} traces", "trace_error_ci", name)]
    fvd_names = sorted({r["fvd_metric"] for r in doc["rows"] if r.get("fvd_metric")}) or ["FVD"]
    out += [Metric("action_mse", "action MSE, open loop", OPEN_LOOP_INTERVALS["action_mse"]),
            Metric("fvd", " / ".join(fvd_names), OPEN_LOOP_INTERVALS["fvd"]),
            Metric("psnr_db", "PSNR (dB), open loop", OPEN_LOOP_INTERVALS["psnr_db"]),
            Metric("ssim", "SSIM, open loop", OPEN_LOOP_INTERVALS["ssim"])]
    return tuple(out)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _bar(row: dict, metric: Metric) -> Bar | None:
    src = row if metric.trace_set is None else row.get(metric.trace_set)
    if not isinstance(src, dict) or "skipped" in src or not _finite(src.get(metric.field)):
        return None
    ci = src.get(metric.interval) if metric.interval else None
    return Bar(row["variant"], float(src[metric.field]), None if ci is None else (float(ci[0]), float(ci[1])))


def panels(doc: dict) -> tuple[Panel, ...]:
    """One panel per metric that any variant has, one bar per variant that has it (skipped ones have none)."""
    out = []
    for metric in metrics_of(doc):
        bars = tuple(b for b in (_bar(r, metric) for r in doc["rows"] if "skipped" not in r) if b is not None)
        if bars:
            note = "" if any(b.interval for b in bars) else " (no interval)"
            out.append(Panel(metric.label + note, bars, unit_range=metric.field == "success"))
    return tuple(out)


def bar_figure(doc: dict) -> tuple[Figure, tuple[Panel, ...]]:
    """The bar chart of a table and the panels drawn (in subplot order)."""
    ps = panels(doc)
    variants = [r["variant"] for r in doc["rows"]]
    color = {v: COLORS[i % len(COLORS)] for i, v in enumerate(variants)}
    cols = min(3, max(1, len(ps)))
    nrows = max(1, math.ceil(len(ps) / cols))
    height = 3.4 * nrows + 1.0
    fig = Figure(figsize=(4.2 * cols, height))
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=1.0 / height, top=1.0 - 1.0 / height, wspace=0.3,
                        hspace=0.65)
    header = doc.get("header") or {}
    fig.suptitle(f"{doc['experiment']}: {doc.get('question', '')}\n"
                 f"preset {header.get('preset', '?')}, suite {header.get('suite', '?')}; error bars: 95 % intervals",
                 fontsize=9)
    skipped = [r["variant"] for r in doc["rows"] if "skipped" in r]
    if not ps:
        ax = fig.add_subplot(1, 1, 1)
        ax.set_axis_off()
        ax.text(0.5, 0.5, "nothing measured yet", ha="center", va="center")
    for i, p in enumerate(ps):
        ax = fig.add_subplot(nrows, cols, i + 1)
        x = np.arange(len(p.bars))
        values = np.array([b.value for b in p.bars])
        yerr = np.array([[b.value - b.interval[0], b.interval[1] - b.value] if b.interval else [0.0, 0.0]
                         for b in p.bars]).T
        has_err = any(b.interval for b in p.bars)
        ax.bar(x, values, color=[color[b.variant] for b in p.bars], yerr=np.maximum(yerr, 0.0) if has_err else None,
               capsize=4, ecolor="black")
        for xi, b in zip(x, p.bars):
            top = b.interval[1] if b.interval else b.value
            ax.annotate(f"{b.value:.3g}", (xi, top), textcoords="offset points", xytext=(0, 3), ha="center",
                        fontsize=7)
        ax.set_xticks(x, [b.variant for b in p.bars], rotation=20, ha="right", fontsize=8)
        ax.set_title(textwrap.fill(p.title, 46), fontsize=9)  # FVD names can be long (the VAE surrogate's)
        if p.unit_range:
            ax.set_ylim(0.0, 1.08)
        else:
            low = min([0.0] + [b.interval[0] if b.interval else b.value for b in p.bars])
            high = max([b.interval[1] if b.interval else b.value for b in p.bars])
            ax.set_ylim(low * 1.18, high * 1.18 if high > 0 else 1.0)
        ax.tick_params(axis="y", labelsize=8)
    if skipped:
        fig.text(0.01, 0.005, "skipped: " + ", ".join(skipped), fontsize=7)
    return fig, ps


def rollout_entries(doc: dict, root: str) -> list[tuple[str, str]]:
    """(label, mp4 path) of each variant's first rollout per trace set, where the video is under ``root``."""
    first, *nested = doc.get("trace_sets") or ["held_out"]
    out = []
    for r in doc["rows"]:
        for name, src in ((first, r), *((n, r.get(n)) for n in nested)):
            video = src.get("video") if isinstance(src, dict) and "skipped" not in src else None
            if video and os.path.isfile(os.path.join(root, video)):
                out.append((f"{r['variant']}, {name} traces\n{video_label(video)}", os.path.join(root, video)))
    return out


def video_label(path: str) -> str:
    """"task words" and the outcome of an evaluator video (it names them INDEX_TASK_success|fail.mp4)."""
    stem = os.path.splitext(os.path.basename(path))[0]
    task, _, outcome = stem.partition("_")[2].rpartition("_")
    return f"{task.replace('_', ' ')}\n{outcome}" if outcome in ("success", "fail") else stem


def video_frames(path: str, count: int = FRAMES_PER_ROLLOUT) -> tuple[np.ndarray, np.ndarray]:
    """``count`` frames evenly spaced over an mp4, first and last included, and their indices."""
    import imageio.v2 as imageio

    with warnings.catch_warnings():
        # ffmpeg is started with fork+exec (subprocess), which is safe; JAX's fork warning is noise here.
        warnings.filterwarnings("ignore", message="os.fork\\(\\) was called", category=RuntimeWarning)
        with imageio.get_reader(path, format="FFMPEG") as reader:
            frames = np.stack([np.asarray(f) for f in reader])
    idx = np.unique(np.round(np.linspace(0, len(frames) - 1, count)).astype(int))
    return frames[idx], idx


def rollout_figure(entries: Sequence[tuple[str, str]], count: int = FRAMES_PER_ROLLOUT) -> Figure:
    """Rows: the entries' rollouts; columns: frames over time (the step under each), as one image."""
    strips = [(label, *video_frames(path, count)) for label, path in entries]
    h = max(f.shape[1] for _, f, _ in strips)
    w = max(f.shape[2] for _, f, _ in strips)
    gap = max(2, h // 16)
    cols = max(len(idx) for _, _, idx in strips)
    cell_h, cell_w = h + 3 * gap, w + gap
    canvas = np.full((len(strips) * cell_h, cols * cell_w, 3), 255, np.uint8)
    for i, (_, frames, _) in enumerate(strips):
        for j, frame in enumerate(frames):
            canvas[i * cell_h : i * cell_h + frame.shape[0], j * cell_w : j * cell_w + frame.shape[1]] = frame
    scale = 1.4 / h  # inches per pixel: a frame 1.4 in tall
    label_w = 2.2
    fig = Figure(figsize=(label_w + canvas.shape[1] * scale, canvas.shape[0] * scale + 0.1))
    FigureCanvasAgg(fig)
    ax = fig.add_axes((label_w / fig.get_figwidth(), 0.0, 1.0 - label_w / fig.get_figwidth(), 1.0))
    ax.imshow(canvas, interpolation="antialiased")  # frames are shown smaller than the 256-px videos
    ax.set_axis_off()
    for i, (label, frames, idx) in enumerate(strips):
        ax.text(-gap, i * cell_h + frames.shape[1] / 2, label, ha="right", va="center", fontsize=7)
        for j, step in enumerate(idx):
            ax.text(j * cell_w + frames.shape[2] / 2, i * cell_h + frames.shape[1] + 1.5 * gap, f"step {step}",
                    ha="center", va="center", fontsize=6)
    return fig


def save_png(fig: Figure, path: str) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_io.write_bytes(path, buf.getvalue())
    return path


def write_plots(doc: dict, root: str, out: str | None = None, rollouts: bool = True) -> dict[str, str]:
    """``{experiment}.png`` and (with ``rollouts``, when any rollout video is under ``root``, the table's
    folder) ``{experiment}_rollouts.png``, written into ``out`` (default ``root``); returns kind -> path."""
    name, out = doc["experiment"], out or root
    written = {"bars": save_png(bar_figure(doc)[0], os.path.join(out, f"{name}.png"))}
    entries = rollout_entries(doc, root) if rollouts else []
    if entries:
        written["rollouts"] = save_png(rollout_figure(entries), os.path.join(out, f"{name}_rollouts.png"))
    return written


@dataclasses.dataclass(frozen=True)
class PlotsConfig:
    """``python -m experiments.plots RESULTS.json [--out DIR]``."""

    results: tyro.conf.Positional[str]  # an {experiment}.json the runner wrote
    out: str | None = None  # folder for the PNGs (default: beside RESULTS.json; rollout videos are looked up there)


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(PlotsConfig, argv, prog="python -m experiments.plots")
    with cli.exits_on(ResultsError):
        doc = load_table(cfg.results)
    if cfg.out is not None:
        os.makedirs(cfg.out, exist_ok=True)
    written = write_plots(doc, os.path.dirname(os.path.abspath(cfg.results)), cfg.out)
    for kind, path in written.items():
        print(f"{kind}: {path}")


if __name__ == "__main__":
    main()
