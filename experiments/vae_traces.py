"""How well trained runs' VAEs reconstruct held-out trace images, next to frames.

    python -m experiments.vae_traces RUN [RUN ...] [--windows 64] [--out vae_traces.json] [--png-dir DIR]

SVA encodes its trace image (a red line fading 1.0 -> 0.5 along its length, on black) with the run's own
VAE. Per run, on the same held-out windows: what the vae stage reports (``trainer.vae_scores``: frame PSNR,
trace PSNR, the red error on the line's pixels), plus the overlap of the line with its reconstruction (IoU
of pixels whose red is above 0.2) and how far the reconstruction's dim end, where the trace ends, lies from
the true one (the centroid of the line's dimmest 15 % of pixels, in pixels; NaN where nothing is left).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Sequence

import numpy as np
import tyro

from sva_jax import cli, runtime
from sva_jax import io as atomic_io

LINE = 0.2  # red above this (in [0, 1]) counts as the line


@dataclasses.dataclass(frozen=True)
class VAETracesConfig:
    runs: tyro.conf.Positional[tuple[str, ...]]  # training run folders with a finished vae stage
    windows: int = 64  # held-out windows: one trace image and history + future frames each
    out: str | None = None  # JSON of every run's numbers
    png_dir: str | None = None  # a grid per run: frames, their reconstructions, traces, theirs


def dim_end(red: np.ndarray) -> np.ndarray:
    """(N, H, W) red in [0, 1] -> (N, 2) x, y of the centroid of each line's dimmest 15 % of pixels."""
    out = np.full((len(red), 2), np.nan)
    for i, r in enumerate(red):
        ys, xs = np.nonzero(r > LINE)
        if len(ys):
            v = r[ys, xs]
            dim = v <= np.quantile(v, 0.15)
            out[i] = xs[dim].mean(), ys[dim].mean()
    return out


def line_scores(trace: np.ndarray, recon: np.ndarray) -> dict:
    """Traces and their reconstructions (N, H, W, 3) in [0, 1] -> line IoU and end distance."""
    true_red, recon_red = trace[..., 0], np.clip(recon[..., 0], 0.0, 1.0)
    a, b = true_red > LINE, recon_red > LINE
    iou = (a & b).sum((1, 2)) / np.maximum((a | b).sum((1, 2)), 1)
    end = np.hypot(*(dim_end(true_red) - dim_end(recon_red)).T)
    return {"line_iou": float(iou.mean()), "end_px_median": float(np.nanmedian(end)) if np.isfinite(end).any()
            else None, "ends_found": int(np.isfinite(end).sum())}


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(VAETracesConfig, argv, prog="python -m experiments.vae_traces")
    runtime.configure()
    from sva_jax.data import loader, windows
    from sva_jax.train import checkpoint as ckpt_lib
    from sva_jax.train import programs, trainer

    doc = []
    for run in cfg.runs:
        with cli.exits_on(ckpt_lib.RunFolderError, ValueError, KeyError, OSError, prefix=f"{run}: "):
            tcfg = ckpt_lib.load_config(run)
            if ckpt_lib.stage_done(run, "vae") is None:
                raise ckpt_lib.RunFolderError(f"no finished 'vae' stage ({ckpt_lib.stage_done_path(run, 'vae')})")
            ema, _, step = ckpt_lib.final_ema(run, "vae")
            stats = windows.ActionStats.load(os.path.join(run, "action_stats.json"))
            batch = trainer.valid_batch(tcfg, programs.data_files(tcfg).all, programs.window_spec(tcfg), stats,
                                        cfg.windows, actionless=True)
        frames, recon, trace, trace_recon = trainer.vae_reconstructions(tcfg, ema, batch)
        metrics, grid = trainer.vae_scores(frames, recon, trace, trace_recon)
        scores = line_scores(*(loader.images_to_unit(np.asarray(x)) for x in (trace, trace_recon)))
        row = {"run": run, "vae_steps": step, "trace_fraction": tcfg.vae.trace_fraction,
               "image_size": tcfg.vae.image_size, **metrics, **scores}
        print(json.dumps(row), flush=True)
        doc.append(row)
        if cfg.png_dir:
            from sva_jax.data.traces import save_png

            os.makedirs(cfg.png_dir, exist_ok=True)
            save_png(os.path.join(cfg.png_dir, os.path.basename(os.path.normpath(run)) + "_vae_traces.png"), grid)
    if cfg.out:
        atomic_io.write_text(cfg.out, json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
