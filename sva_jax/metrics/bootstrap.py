"""Percentile-bootstrap intervals over evaluation units (episodes, open-loop windows).

One resampling scheme for every interval of a mean in the project: draw
``resamples`` sets of ``n`` unit indices with replacement from
``numpy.random.default_rng(seed)``, recompute the statistic on each set, and
take the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` percentiles.
The seed is fixed, so an interval is a function of the values alone; two
evaluations of the same units with the same seed use the same index sets
(:func:`bootstrap_indices`), which keeps their intervals comparable.

A mean may be weighted: an open-loop window's action MSE is a mean over its
valid chunk steps, and the reported MSE pools every valid step, so window
``i`` enters with weight ``n_i`` (its valid steps) and the resampled
statistic is ``sum(w v) / sum(w)`` over the drawn windows, the pooled mean
of those windows. Units with a non-finite value or zero weight carry no
information and are dropped first (a window with no valid future frame has
no PSNR). Fewer than two units left: no interval (None), because one value
resamples to a zero-width interval that would look certain.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

RESAMPLES = 2000  # for means: percentiles 2.5 / 97.5 rest on 50 resamples each
CONFIDENCE = 0.95


def bootstrap_indices(n: int, resamples: int = RESAMPLES, seed: int = 0) -> np.ndarray:
    """(resamples, n) unit indices drawn with replacement, a function of (n, resamples, seed) only."""
    if n < 1 or resamples < 1:
        raise ValueError(f"need n >= 1 and resamples >= 1, got n={n}, resamples={resamples}")
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def percentile_interval(samples: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The central ``confidence`` percentile interval of bootstrap replicates."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    tail = 50.0 * (1.0 - confidence)
    low, high = np.percentile(np.asarray(samples, np.float64), [tail, 100.0 - tail])
    return float(low), float(high)


def _units(values: Sequence[float | None], weights: Sequence[float] | None) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray([np.nan if x is None else float(x) for x in values], np.float64)
    w = np.ones_like(v) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape != v.shape:
        raise ValueError(f"{len(v)} values but {len(w)} weights")
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite and >= 0")
    keep = np.isfinite(v) & (w > 0)
    return v[keep], w[keep]


def weighted_mean(values: Sequence[float | None], weights: Sequence[float] | None = None) -> float:
    """``sum(w v) / sum(w)`` over the units :func:`bootstrap_ci` keeps (NaN when none is left)."""
    v, w = _units(values, weights)
    return float(np.sum(w * v) / np.sum(w)) if len(v) else float("nan")


def bootstrap_ci(values: Sequence[float | None], weights: Sequence[float] | None = None,
                 confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                 seed: int = 0) -> tuple[float, float] | None:
    """Percentile-bootstrap interval of the (weighted) mean of ``values`` over units; None for fewer than two."""
    v, w = _units(values, weights)
    if len(v) < 2:
        return None
    idx = bootstrap_indices(len(v), resamples, seed)
    if weights is None:
        means = v[idx].mean(axis=1)
    else:
        means = (w[idx] * v[idx]).sum(axis=1) / w[idx].sum(axis=1)
    return percentile_interval(means, confidence)


def bootstrap_statistic_ci(n: int, statistic: Callable[[np.ndarray], float], confidence: float = CONFIDENCE,
                           resamples: int = RESAMPLES, seed: int = 0) -> tuple[float, float] | None:
    """Percentile interval of ``statistic(indices)`` over resampled unit index sets (None for n < 2).

    For statistics that are not a mean over units (a Fréchet distance between
    two feature sets resampled in pairs); ``statistic`` gets one (n,) index set.
    """
    if n < 2:
        return None
    return percentile_interval([statistic(i) for i in bootstrap_indices(n, resamples, seed)], confidence)
