"""Frames of evaluation rollout videos as one image: a row per video, frames evenly spaced over time.

    python -m experiments.rollouts RUN/eval/held_out/videos/*.mp4 --out docs/rollouts.png [--frames 6]

The videos are the evaluator's (``python -m sva_jax.eval``, ``--videos-per-task``): the steering trace in
red and the executed end-effector path in cyan are drawn by it, so this only lays frames out
(``experiments.plots.rollout_figure``, the same grid the experiment runner writes).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import tyro

from experiments import plots
from sva_jax import cli


@dataclasses.dataclass(frozen=True)
class RolloutsConfig:
    videos: tyro.conf.Positional[tuple[str, ...]]  # mp4 files written by the evaluator
    out: str = "rollouts.png"  # the PNG to write
    frames: int = plots.FRAMES_PER_ROLLOUT  # frames per video, the first and the last included


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(RolloutsConfig, argv, prog="python -m experiments.rollouts")
    for path in cfg.videos:
        if not os.path.isfile(path):
            cli.fail(f"{path}: no such video file (videos)")
    if cfg.frames < 1:
        cli.fail(f"--frames: must be >= 1, got {cfg.frames}")
    entries = [(plots.video_label(p), p) for p in cfg.videos]
    print(plots.save_png(plots.rollout_figure(entries, cfg.frames), cfg.out))


if __name__ == "__main__":
    main()
