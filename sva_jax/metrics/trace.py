"""Trace-following error: how far the executed end-effector path is from the steering trace.

Both curves are in image pixels (the caller projects the executed EE
positions with ``sva_jax.sim.camera``). The error is symmetric: the mean
distance from executed points to the trace polyline (did the robot stray?)
averaged with the mean distance from trace points to the executed polyline
(did it cover the whole trace?). The one-directional path->trace error alone
would score a path that stops halfway as perfect.

Distances are to polyline *segments*, not to vertices, so sparse traces are
not penalised for their sampling. This module is the one definition: the
evaluation harness reports :func:`trace_errors` (through
``eval.metrics.trace_errors``, which only pads variable-length curves). Padded inputs carry a validity mask; a
segment counts when both of its end points are valid (pad at the end, or
resample first if a mask has holes). Everything is jnp and jit-able.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

Array = Any


def _mask_or_ones(points: Array, mask: Optional[Array]) -> Array:
    if mask is None:
        return jnp.ones(points.shape[:-1], dtype=bool)
    return jnp.asarray(mask, dtype=bool)


@jax.jit
def point_to_polyline_distances(
    points: Array, polyline: Array, polyline_mask: Optional[Array] = None
) -> Array:
    """Distance (N,) from each point (N,2) to the nearest valid segment of a polyline (M,2).

    Valid vertices are also candidates, which covers a polyline with a single
    valid point; with no valid point at all the distance is +inf.
    """
    points = jnp.asarray(points, dtype=jnp.float32)
    polyline = jnp.asarray(polyline, dtype=jnp.float32)
    vmask = _mask_or_ones(polyline, polyline_mask)
    a, b = polyline[:-1], polyline[1:]
    ab = b - a  # (M-1, 2)
    ap = points[:, None, :] - a[None]  # (N, M-1, 2)
    len2 = jnp.sum(ab * ab, axis=-1)
    t = jnp.where(len2 > 0, jnp.sum(ap * ab[None], axis=-1) / jnp.where(len2 > 0, len2, 1.0), 0.0)
    t = jnp.clip(t, 0.0, 1.0)
    diff = ap - t[..., None] * ab[None]
    d_seg = jnp.sqrt(jnp.sum(diff * diff, axis=-1))
    seg_valid = vmask[:-1] & vmask[1:]
    d_seg_min = jnp.min(d_seg, axis=1, initial=jnp.inf, where=seg_valid[None])
    dv = points[:, None, :] - polyline[None]
    d_vert = jnp.sqrt(jnp.sum(dv * dv, axis=-1))
    d_vert_min = jnp.min(d_vert, axis=1, initial=jnp.inf, where=vmask[None])
    return jnp.minimum(d_seg_min, d_vert_min)


@functools.partial(jax.jit, static_argnames=("num",))
def resample_polyline(points: Array, mask: Optional[Array], num: int) -> tuple[Array, Array]:
    """``num`` points equally spaced by arc length along the valid part of a polyline.

    Use it to make the error geometric rather than weighted by how long the
    robot dwelt somewhere (executed paths are sampled per control step).
    Returns (points (num,2), mask (num,)); the mask is all False only when the
    input had no valid point.
    """
    points = jnp.asarray(points, dtype=jnp.float32)
    vmask = _mask_or_ones(points, mask)
    seg = points[1:] - points[:-1]
    seg_len = jnp.where(vmask[:-1] & vmask[1:], jnp.sqrt(jnp.sum(seg * seg, axis=-1)), 0.0)
    cum = jnp.concatenate([jnp.zeros((1,), seg_len.dtype), jnp.cumsum(seg_len)])
    total = cum[-1]
    s = jnp.linspace(0.0, 1.0, num) * total
    j = jnp.clip(jnp.searchsorted(cum, s, side="left") - 1, 0, max(points.shape[0] - 2, 0))
    if points.shape[0] == 1:
        out = jnp.broadcast_to(points[0], (num, 2))
    else:
        length = seg_len[j]
        t = jnp.where(length > 0, (s - cum[j]) / jnp.where(length > 0, length, 1.0), 0.0)
        interp = points[j] + jnp.clip(t, 0.0, 1.0)[:, None] * seg[j]
        first_valid = points[jnp.argmax(vmask)]
        out = jnp.where((length > 0)[:, None], interp, first_valid[None])
    any_valid = jnp.any(vmask)
    return out, jnp.broadcast_to(any_valid, (num,))


@jax.jit
def directed_trace_error(
    source: Array,
    target: Array,
    source_mask: Optional[Array] = None,
    target_mask: Optional[Array] = None,
) -> Array:
    """Mean distance from each valid ``source`` point to the ``target`` polyline (NaN if either is empty)."""
    smask = _mask_or_ones(jnp.asarray(source), source_mask)
    d = point_to_polyline_distances(source, target, target_mask)
    count = jnp.sum(smask)
    total = jnp.sum(jnp.where(smask, d, 0.0))
    ok = (count > 0) & jnp.all(jnp.where(smask, jnp.isfinite(d), True))
    return jnp.where(ok, total / jnp.maximum(count, 1), jnp.nan)


class TraceErrors(NamedTuple):
    """The trace-following error and its two directions, in pixels (NaN where a curve has no valid point)."""

    trace_error: Array  # 0.5 * (path_to_trace + trace_to_path)
    path_to_trace: Array  # how far the executed path strays from the trace
    trace_to_path: Array  # how much of the trace the path leaves uncovered


@functools.partial(jax.jit, static_argnames=("num_resample",))
def trace_errors(
    path: Array,
    trace: Array,
    path_mask: Optional[Array] = None,
    trace_mask: Optional[Array] = None,
    num_resample: Optional[int] = None,
) -> TraceErrors:
    """Symmetric trace-following error 0.5 * (path->trace + trace->path) and its two terms.

    ``num_resample``: if set, the query points of each direction are that
    many points equally spaced by arc length along the source curve (see
    ``resample_polyline``), so a place where the arm dwelt, or where a drawing
    was clicked densely, does not weigh more; distances still go to the
    original polylines, so a sparse trace's corners are not cut. Without it
    the query points are the curves' own points.
    """
    path_q, path_qm, trace_q, trace_qm = path, path_mask, trace, trace_mask
    if num_resample is not None:
        path_q, path_qm = resample_polyline(path, path_mask, num_resample)
        trace_q, trace_qm = resample_polyline(trace, trace_mask, num_resample)
    forward = directed_trace_error(path_q, trace, path_qm, trace_mask)
    backward = directed_trace_error(trace_q, path, trace_qm, path_mask)
    return TraceErrors(0.5 * (forward + backward), forward, backward)


def trace_following_error(
    path: Array,
    trace: Array,
    path_mask: Optional[Array] = None,
    trace_mask: Optional[Array] = None,
    num_resample: Optional[int] = None,
) -> Array:
    """Symmetric trace-following error in pixels: the ``trace_error`` of :func:`trace_errors`."""
    return trace_errors(path, trace, path_mask, trace_mask, num_resample).trace_error


@functools.partial(jax.jit, static_argnames=("num_resample",))
def batched_trace_errors(
    paths: Array,
    traces: Array,
    path_masks: Optional[Array] = None,
    trace_masks: Optional[Array] = None,
    num_resample: Optional[int] = None,
) -> TraceErrors:
    """:func:`trace_errors` per episode (each field (B,)) for padded paths (B,N,2), traces (B,M,2), masks (B,N), (B,M)."""
    paths = jnp.asarray(paths, dtype=jnp.float32)
    traces = jnp.asarray(traces, dtype=jnp.float32)
    if path_masks is None:
        path_masks = jnp.ones(paths.shape[:2], dtype=bool)
    if trace_masks is None:
        trace_masks = jnp.ones(traces.shape[:2], dtype=bool)
    fn = functools.partial(trace_errors, num_resample=num_resample)
    return jax.vmap(fn)(paths, traces, path_masks, trace_masks)


def batched_trace_following_error(
    paths: Array,
    traces: Array,
    path_masks: Optional[Array] = None,
    trace_masks: Optional[Array] = None,
    num_resample: Optional[int] = None,
) -> Array:
    """Per-episode symmetric error (B,): the ``trace_error`` of :func:`batched_trace_errors`."""
    return batched_trace_errors(paths, traces, path_masks, trace_masks, num_resample).trace_error


@jax.jit
def batched_directed_trace_error(
    sources: Array, targets: Array, source_masks: Array, target_masks: Array
) -> Array:
    """Per-episode one-directional error (B,) with masks; e.g. path->trace deviation alone."""
    return jax.vmap(directed_trace_error)(sources, targets, source_masks, target_masks)
