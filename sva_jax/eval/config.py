"""The evaluation config: one frozen dataclass for the CLI (tyro) and for :func:`sva_jax.eval.evaluate`."""

from __future__ import annotations

import dataclasses
from typing import Literal

from sva_jax.metrics.video import FVD_RESAMPLES
from sva_jax.sim.render import RenderDevice


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """``python -m sva_jax.eval --traces held_out|train|human|FILE.json|PNG_FOLDER [options]``."""

    traces: str = "held_out"  # held_out (the run's mask/valid demos), train (its mask/train demos), human (built-in drawings), a .json file or a folder of TASK.png
    policy: Literal["run", "expert"] = "run"  # run: the trained policy of --run-dir; expert: the scripted expert (needs --suite)
    run_dir: str | None = None  # training run folder; default: the latest run under --runs-root
    runs_root: str = "runs"
    suite: str | None = None  # default: the run's suite
    data_dir: str | None = None  # held-out demos ({task}_demo.hdf5); default: the run's data_dir
    out: str | None = None  # output folder; default RUN/eval/NAME, or runs/expert_eval/NAME for --policy expert
    tasks: tuple[str, ...] = ()  # only these tasks (default: the whole suite)
    traces_per_task: int | None = None  # at most this many traces per task (held_out / train default: 5; files: all)
    seeds: int = 3  # held_out / train: rollouts per demo trace (they differ in policy sampling noise)
    execute_steps: int = 8  # actions of each predicted chunk executed before replanning
    max_steps: int | None = None  # cap on every task's step limit (default: the task's own max_steps)
    image_size: int = 128  # --policy expert only: render size (a trained policy fixes its own)
    seed: int = 0  # policy sampling key and window sampling
    videos_per_task: int = 1  # rollouts per task saved as mp4 (and camera frames in the MCAP); 0: none
    video_size: int = 256  # mp4 frames are upscaled (nearest) to at least this many pixels on the short side
    mcap_every: int = 2  # log every k-th control step's camera frame of the sampled rollouts
    trace_resample: int = 64  # trace error: query points spaced by arc length along each curve
    open_loop: bool = True  # held_out with a trained policy: action MSE (+ PSNR/SSIM/FVD) on held-out windows
    windows: int = 256  # held-out windows for the open-loop metrics (paper: 256)
    window_batch: int = 32  # windows per policy call (the last batch is padded: one compiled shape)
    window_traces: Literal["policy", "beyond"] = "policy"  # open-loop traces: the policy's own span, or (beyond) variable spans ending after the last predicted frame, the same for every policy
    fvd_resamples: int = FVD_RESAMPLES  # bootstrap replicates of the open-loop FVD over windows (0: no FVD interval)
    i3d_weights: str | None = None  # Kinetics-400 I3D checkpoint (.npz / .pt) for FVD; without it the VAE surrogate
    shadows: bool = True  # renderer shadow rays
    # where the frames are rendered: the default backend, or the host CPU (no minutes-long GPU compile of
    # the renderer; an evaluation renders a few thousand frames: sim/render.py, RenderDevice)
    render_device: RenderDevice = "default"
    progress: bool = True  # tqdm bar over replanning steps

    def __post_init__(self):
        if self.execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {self.execute_steps}")
        if self.seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if self.traces_per_task is not None and self.traces_per_task < 1:
            raise ValueError(f"traces_per_task must be >= 1, got {self.traces_per_task}")
        if self.videos_per_task < 0:
            raise ValueError(f"videos_per_task must be >= 0, got {self.videos_per_task}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if min(self.mcap_every, self.trace_resample, self.windows, self.window_batch, self.image_size) < 1:
            raise ValueError("mcap_every, trace_resample, windows, window_batch and image_size must be >= 1")
        if self.fvd_resamples < 0:
            raise ValueError(f"fvd_resamples must be >= 0, got {self.fvd_resamples}")
