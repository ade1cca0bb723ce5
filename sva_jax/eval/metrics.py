"""Evaluation metrics assembled from sva_jax.metrics: trace errors of variable-length paths, summaries.

Nothing here re-derives a metric: trace following is
``metrics.trace.trace_errors`` (arc-length query points, both directions), success rates
are ``metrics.success`` (Wilson intervals). This module pads, batches and
aggregates them over episodes.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import jax.numpy as jnp
import numpy as np

from sva_jax import metrics as metrics_lib
from sva_jax import runtime


def _pad(curves: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack (N_i, 2) curves into (B, max N, 2) with a validity mask; a pad repeats the last point."""
    n = max(2, max(len(c) for c in curves))
    out = np.zeros((len(curves), n, 2), np.float32)
    mask = np.zeros((len(curves), n), bool)
    for i, c in enumerate(curves):
        c = np.asarray(c, np.float32).reshape(-1, 2)
        out[i, : len(c)] = c
        out[i, len(c):] = c[-1]
        mask[i, : len(c)] = True
    return out, mask


def trace_errors(paths: Sequence[np.ndarray], traces: Sequence[np.ndarray], num_resample: int = 64) -> dict[str, np.ndarray]:
    """Per-episode ``metrics.trace_errors`` of variable-length curves, in pixels.

    ``trace_error``, ``path_to_trace`` and ``trace_to_path`` (B,) float64 are
    the fields of :func:`sva_jax.metrics.trace_errors` with ``num_resample``
    query points per direction; this only pads the curves into one batch.
    A path that stops halfway has a large ``trace_to_path``; one that never
    moves is a single point.
    """
    if len(paths) != len(traces):
        raise ValueError(f"{len(paths)} paths but {len(traces)} traces")
    if not paths:
        return {k: np.zeros((0,)) for k in metrics_lib.TraceErrors._fields}
    p, pm = _pad(paths)
    t, tm = _pad(traces)
    errors = metrics_lib.batched_trace_errors(p, t, pm, tm, num_resample=num_resample)
    return {k: np.asarray(v, np.float64) for k, v in errors._asdict().items()}


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def summarize(episodes: Sequence[Any], confidence: float = 0.95) -> dict:
    """Success per task and overall (Wilson intervals), trace errors and episode lengths per task."""
    tasks = [e.task for e in episodes]
    report = metrics_lib.success_report(tasks, [e.success for e in episodes], confidence)
    per_task: dict[str, dict] = {}
    for name in sorted(set(tasks)):
        eps = [e for e in episodes if e.task == name]
        per_task[name] = {
            "success": report.per_task[name].to_dict(),
            "trace_error": _mean([e.trace_error for e in eps]),
            "path_to_trace": _mean([e.path_to_trace for e in eps]),
            "trace_to_path": _mean([e.trace_to_path for e in eps]),
            "mean_steps": float(np.mean([e.steps for e in eps])),
            "episodes": len(eps),
        }
    return {
        "episodes": len(episodes),
        "success": {"overall": report.overall.to_dict(), "mean_over_tasks": report.mean_over_tasks},
        "trace_error": _mean([e.trace_error for e in episodes]),
        "path_to_trace": _mean([e.path_to_trace for e in episodes]),
        "trace_to_path": _mean([e.trace_to_path for e in episodes]),
        "per_task": per_task,
    }


# ------------------------------------------------------------------ video features for the FVD surrogate


def vae_video_features(encode_frames: Callable[[Any], Any], grid: int = 2) -> Callable[[Any], np.ndarray]:
    """Spatio-temporal features of videos from a frozen frame encoder, for ``metrics.fvd_surrogate``.

    videos (B, T, H, W, 3) in [0, 1] -> encode each frame (in [-1, 1]) ->
    latents (B*T, h, w, c) average-pooled to a ``grid`` x ``grid`` map ->
    concatenated over time: (B, T * grid * grid * c). Pooling keeps the
    Fréchet covariance small enough to estimate from a few hundred windows;
    concatenating over time keeps motion in the features.
    """
    encode = runtime.jit_model(encode_frames)

    def features(videos: Any) -> np.ndarray:
        v = jnp.asarray(videos, jnp.float32)
        b, t = v.shape[:2]
        lat = encode(v.reshape((b * t,) + v.shape[2:]) * 2.0 - 1.0)
        lat = jnp.asarray(lat, jnp.float32)
        if lat.ndim == 4 and lat.shape[1] % grid == 0 and lat.shape[2] % grid == 0:
            n, h, w, c = lat.shape
            lat = lat.reshape(n, grid, h // grid, grid, w // grid, c).mean(axis=(2, 4))
        elif lat.ndim >= 3:  # tokens (n, N, c) or an odd map: pool everything but channels
            lat = lat.reshape(lat.shape[0], -1, lat.shape[-1]).mean(axis=1)
        return np.asarray(lat.reshape(b, -1), np.float64)

    return features
