"""Robot traces: 2D end-effector paths in the camera image, their sampling and their images.

The steering signal of SVA (paper, section 3.2) is the end effector's path in
pixels, rendered as an image that the VAE encodes like a camera frame. This
module is the one place that extracts, samples, validates, loads and renders
traces, and reads and writes trace files (:class:`TraceFile`); training
windows and evaluation both call it.

Conventions
  * Points are float arrays (N, 2) of pixel coordinates (x=column, y=row)
    in the convention of ``sva_jax.sim.camera`` (top-left pixel centre at
    (0, 0)), so they go to OpenCV unchanged.
  * Randomness: every sampler takes an explicit ``rng`` that
    :func:`make_rng` turns into a ``numpy.random.Generator``: an int seed, a
    sequence of ints, a Generator, or a JAX PRNG key (its key data seeds a
    ``numpy.random.SeedSequence``). Nothing reads global random state. NumPy
    rather than ``jax.random`` because this is host-side data code that runs
    per window, where JAX dispatch would dominate.
  * Fade: the red channel falls linearly with cumulative *arc length* from
    1.0 at the first point to 0.5 at the last (G = B = 0). Arc length, not
    point index, because hand-drawn traces (a PNG, a list of clicks) carry no
    timing; an index fade would make the same path look different depending
    on how densely the robot or the user sampled it.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import os
import warnings
from typing import Any, Sequence

import cv2
import jax
import numpy as np

from sva_jax.io import write_bytes, write_text
from sva_jax.sim import camera as camera_lib

FADE_START = 1.0
FADE_END = 0.5
_SHIFT = 4  # cv2 fixed-point fraction bits: coordinates are drawn to 1/16 pixel
_PIXEL_CHUNK = 1 << 21  # bound on (pixels x segments) per vectorized step of the fade


def make_rng(seed_or_key: Any) -> np.random.Generator:
    """An explicit NumPy Generator from an int / int sequence / Generator / JAX key."""
    if isinstance(seed_or_key, np.random.Generator):
        return seed_or_key
    if isinstance(seed_or_key, jax.Array):
        key = seed_or_key
        if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        return np.random.default_rng([int(v) for v in np.asarray(key).ravel()])
    if isinstance(seed_or_key, (int, np.integer)):
        return np.random.default_rng(int(seed_or_key))
    if isinstance(seed_or_key, Sequence) and all(isinstance(v, (int, np.integer)) for v in seed_or_key):
        return np.random.default_rng([int(v) for v in seed_or_key])
    raise TypeError(f"expected an int seed, int sequence, numpy Generator or JAX key, got {type(seed_or_key).__name__}")


def extract(cam: camera_lib.Camera, ee_pos: Any) -> np.ndarray:
    """End-effector world positions (T, 3) -> pixels (T, 2) float32.

    Points behind the camera have no pixel; they come back as NaN so that
    :func:`validate` rejects them instead of drawing a mirrored trace.
    """
    pixels, depth = camera_lib.project(cam, np.asarray(ee_pos, np.float32))
    pixels = np.array(pixels, dtype=np.float32)
    pixels[np.asarray(depth) <= 0] = np.nan
    return pixels


def sample_span(
    rng: Any,
    t: int,
    num_steps: int,
    history: int = 4,
    future: int = 4,
    stride: int = 4,
    mode: str = "variable",
) -> tuple[int, int]:
    """Inclusive control-step span [start, end] of the trace for the window at step ``t``.

    The window's first history frame is at ``t - (history-1)*stride`` and its
    last future frame at ``t + future*stride`` (the paper's t-h'+1 and t+h,
    counted in frames). ``variable`` (the paper's default) draws
    start ~ U{0..first_history} and end ~ U{last_future..T-1}, so the trace
    always covers the window and reaches up to the whole episode; ``fixed``
    (the ablation) returns exactly [first_history, last_future]. Frames that
    fall outside the episode are clamped to it, the same padding the windows
    use. A span always has at least two steps.
    """
    if num_steps < 2:
        raise ValueError(f"an episode needs at least 2 steps for a trace, got {num_steps}")
    if not 0 <= t < num_steps:
        raise ValueError(f"window step t={t} outside the episode [0, {num_steps - 1}]")
    first = max(0, t - (history - 1) * stride)
    last = min(num_steps - 1, t + future * stride)
    if mode == "fixed":
        start, end = first, last
    elif mode == "variable":
        gen = make_rng(rng)
        start = int(gen.integers(0, first + 1))
        end = int(gen.integers(last, num_steps))
    else:
        raise ValueError(f"unknown trace span {mode!r}; expected 'variable' or 'fixed'")
    if end == start:
        end = min(start + 1, num_steps - 1)
        start = end - 1
    return start, end


def validate(
    points: Any, height: int, width: int, source: str | None = None, warn: bool = True
) -> np.ndarray:
    """Checked trace points (N, 2) float32, clipped to the image.

    NaN / inf, fewer than two points, or a trace entirely outside the image
    raise ``ValueError`` naming ``source`` (a file or task). A trace partly
    outside is clipped to the border pixel centres, with a warning saying how
    many points moved (``warn=False`` for data pipelines that clip silently).
    """
    name = source or "trace"
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name}: trace points must have shape (N, 2), got {pts.shape}")
    if pts.shape[0] < 2:
        raise ValueError(f"{name}: trace has {pts.shape[0]} point(s); at least 2 are needed")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(
            f"{name}: trace has NaN/inf at {idx.size} of {pts.shape[0]} points (first at index {idx[0]}); "
            "a point behind the camera or a broken file?"
        )
    frame = camera_lib.Camera(pos=None, mat=None, fovy=None, height=height, width=width)  # in_image needs only the size
    inside = np.asarray(camera_lib.in_image(frame, pts))
    if not inside.any():
        raise ValueError(
            f"{name}: all {pts.shape[0]} trace points lie outside the {width}x{height} image "
            f"(x in [{pts[:, 0].min():.1f}, {pts[:, 0].max():.1f}], "
            f"y in [{pts[:, 1].min():.1f}, {pts[:, 1].max():.1f}])"
        )
    clipped = np.stack([np.clip(pts[:, 0], 0, width - 1), np.clip(pts[:, 1], 0, height - 1)], axis=1)
    if warn and not inside.all():
        warnings.warn(
            f"{name}: {int((~inside).sum())} of {pts.shape[0]} trace points lie outside the "
            f"{width}x{height} image and were clipped to its border",
            stacklevel=2,
        )
    return clipped.astype(np.float32)


def default_thickness(height: int, width: int) -> int:
    """Line thickness in pixels that scales with resolution (2 px up to 96, 3 px at 128, 5 px at 256)."""
    return max(2, int(round(min(height, width) / 48)))


def _dedupe(pts: np.ndarray, min_spacing: float = 0.25) -> np.ndarray:
    """Keep about one point per ``min_spacing`` of arc length (first and last always stay).

    Robot traces have a point per control step, many of them sub-pixel
    jitter while the arm dwells; they add segments but no shape.
    """
    step = np.hypot(*np.diff(pts, axis=0).T)
    bins = np.floor(np.concatenate([[0.0], np.cumsum(step)]) / min_spacing)
    keep = np.concatenate([[True], bins[1:] > bins[:-1], [False]])[: len(pts)]
    keep[-1] = True
    return np.asarray(pts[keep], np.float64)


def _fade_at(query: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Fade value of the nearest point on the polyline (by arc length) for each query pixel (M, 2)."""
    seg_a = polyline[:-1]
    seg_d = polyline[1:] - seg_a
    seg_len2 = np.sum(seg_d * seg_d, axis=1)
    seg_len = np.sqrt(seg_len2)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = cum[-1]
    if total <= 0:
        return np.full(len(query), FADE_START)
    out = np.empty(len(query))
    step = max(1, _PIXEL_CHUNK // max(1, len(seg_a)))
    for lo in range(0, len(query), step):
        q = query[lo : lo + step, None, :] - seg_a[None]  # (m, S, 2)
        u = np.clip(np.sum(q * seg_d[None], axis=2) / np.maximum(seg_len2, 1e-12)[None], 0.0, 1.0)
        r = q - u[..., None] * seg_d[None]
        nearest = np.argmin(np.sum(r * r, axis=2), axis=1)
        arc = cum[nearest] + u[np.arange(len(nearest)), nearest] * seg_len[nearest]
        out[lo : lo + step] = FADE_START + (FADE_END - FADE_START) * arc / total
    return out


def render(points: Any, height: int, width: int, thickness: int | None = None) -> np.ndarray:
    """Trace image float32 (H, W, 3) in [0, 1]: red polyline fading 1.0 -> 0.5 on black.

    Coverage comes from ``cv2.polylines`` with ``LINE_AA`` at 1/16-pixel
    precision (``shift``); the colour of each covered pixel is the fade value
    of its nearest point on the path, so the gradient is exact and does not
    depend on drawing order. Red = coverage * fade, G = B = 0. Points are
    drawn as given: call :func:`validate` first for untrusted input.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2 or not np.isfinite(pts).all():
        raise ValueError(f"render needs finite trace points of shape (N>=2, 2), got shape {pts.shape}")
    thickness = default_thickness(height, width) if thickness is None else int(thickness)
    # Douglas-Peucker at 0.1 px: the same curve with far fewer segments, so many
    # tiny per-control-step segments neither thicken the anti-aliased edge nor
    # slow the fade lookup; arc length changes by well under a pixel.
    path = cv2.approxPolyDP(_dedupe(pts).astype(np.float32).reshape(-1, 1, 2), 0.1, False)
    path = path.reshape(-1, 2).astype(np.float64)
    coverage = np.zeros((height, width), np.uint8)
    fixed = np.round(path * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
    if len(path) < 2 or np.all(fixed == fixed[0]):  # a trace that stays put is a dot at full intensity
        radius = max(1, int(round(0.5 * thickness * (1 << _SHIFT))))
        cv2.circle(coverage, tuple(int(v) for v in fixed[0, 0]), radius, 255, -1, cv2.LINE_AA, _SHIFT)
    else:
        cv2.polylines(coverage, [fixed], False, 255, thickness, cv2.LINE_AA, _SHIFT)
    rows, cols = np.nonzero(coverage)
    image = np.zeros((height, width, 3), np.float32)
    if rows.size:
        fade = _fade_at(np.stack([cols, rows], axis=1).astype(np.float64), path)
        image[rows, cols, 0] = coverage[rows, cols] / 255.0 * fade
    return image


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A float image in [0, 1] -> uint8 (rounded), the form windows store and batches carry."""
    return np.clip(np.round(np.asarray(image, np.float32) * 255.0), 0, 255).astype(np.uint8)


def render_uint8(points: Any, height: int, width: int, thickness: int | None = None) -> np.ndarray:
    """:func:`render` as uint8 (H, W, 3)."""
    return to_uint8(render(points, height, width, thickness))


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an RGB image (float [0, 1] or uint8) as PNG, atomically."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = to_uint8(img)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{path}: could not encode the image as PNG")
    write_bytes(path, buf.tobytes())


# ----------------------------------------------------------------------------- hand-drawn input


def from_points(
    points: Any,
    image_hw: tuple[int, int],
    target_hw: tuple[int, int],
    source: str | None = None,
) -> np.ndarray:
    """Hand-drawn points (N, 2) on an image of size ``image_hw`` -> validated points at ``target_hw``."""
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{source or 'trace'}: trace points must have shape (N, 2), got {pts.shape}")
    scaled = np.asarray(camera_lib.rescale_pixels(pts, tuple(image_hw), tuple(target_hw)), np.float32)
    return validate(scaled, target_hw[0], target_hw[1], source=source)


_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def _geodesic(pixels: set, start: tuple[int, int]) -> dict:
    """Dijkstra distances from ``start`` through 8-connected stroke pixels (steps 1 and sqrt 2)."""
    dist = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, node = heapq.heappop(heap)
        if d > dist[node]:
            continue
        for dy, dx in _NEIGHBOURS:
            nb = (node[0] + dy, node[1] + dx)
            if nb in pixels:
                nd = d + (1.4142135623730951 if dy and dx else 1.0)
                if nd < dist.get(nb, np.inf):
                    dist[nb] = nd
                    heapq.heappush(heap, (nd, nb))
    return dist


def _stroke_centreline(mask: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Ordered centre-line points (N, 2) as (row, col) of a stroke.

    The stroke's two tips are found by a double farthest-point search of
    geodesic distance inside the stroke; the stroke is then cut into
    one-pixel bands of geodesic distance from one tip, and each band's
    (``weight``-weighted) centroid is a centre-line point. Bands within the
    stroke's half-width of either tip lie in the round caps, beyond where
    the line was drawn, and are dropped. Unlike thinning, this keeps the
    ends and needs no spur pruning; a self-crossing stroke blends the two
    branches at the crossing (give such traces as point lists).
    """
    rows, cols = np.nonzero(mask)
    pixels = set(zip(rows.tolist(), cols.tolist()))
    dist = _geodesic(pixels, min(pixels))
    tip = max(dist, key=lambda p: (dist[p], p))
    dist = _geodesic(pixels, tip)
    along = np.array([dist[(r, c)] for r, c in zip(rows.tolist(), cols.tolist())])
    band = np.floor(along).astype(np.int64)
    w = weight[rows, cols].astype(np.float64) + 1e-9
    total = np.bincount(band, w)
    keep = total > 1e-6
    centre = np.stack([np.bincount(band, w * rows), np.bincount(band, w * cols)], axis=1)[keep] / total[keep, None]
    bands = np.flatnonzero(keep)
    depth = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    half_width = max(0.0, float(np.median(depth[rows, cols][depth[rows, cols] >= 0.5 * depth.max()])) - 0.5)
    inner = (bands >= half_width) & (bands <= bands.max() - half_width)
    return centre[inner] if inner.sum() >= 2 else centre


def from_png(
    path: str | os.PathLike,
    target_hw: tuple[int, int] | None = None,
    start_hint: Any = None,
) -> np.ndarray:
    """Points (N, 2) of the stroke drawn in a PNG, ordered from its start, at ``target_hw``.

    The stroke is every pixel that differs from the background (the median
    border colour; or the alpha channel when the PNG has transparency); the
    largest connected stroke is kept and reduced to its centre line (see
    :func:`_stroke_centreline`). Direction: if the stroke's intensity fades along it
    (a trace image saved by :func:`save_png`, red 1.0 -> 0.5) the brighter
    end is the start; otherwise the end nearest ``start_hint`` (x, y in the
    PNG's pixels, e.g. the current end-effector pixel); otherwise the end
    nearer the image top (then left). ``target_hw`` defaults to the PNG size.
    """
    name = os.fspath(path)
    raw = cv2.imread(name, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{name}: not a readable image file")
    raw = raw.astype(np.float32) / (65535.0 if raw.dtype == np.uint16 else 255.0)
    if raw.ndim == 2:
        raw = raw[..., None]
    colour = raw[..., :3] if raw.shape[2] >= 3 else np.repeat(raw[..., :1], 3, axis=2)
    height, width = colour.shape[:2]
    if raw.shape[2] == 4 and raw[..., 3].min() < 1.0:
        contrast = raw[..., 3]
        intensity = colour.max(axis=2) * raw[..., 3]
    else:
        border = np.concatenate([colour[0], colour[-1], colour[:, 0], colour[:, -1]])
        background = np.median(border, axis=0)
        contrast = np.abs(colour - background).max(axis=2)
        intensity = contrast
    if contrast.max() <= 0.05:
        raise ValueError(f"{name}: no stroke found (the image is uniform)")
    mask = (contrast >= max(0.05, 0.25 * contrast.max())).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = 1 + int(np.argmax(areas))
    dropped = int(np.sum(areas >= 0.05 * areas.max())) - 1
    if dropped > 0:
        warnings.warn(f"{name}: found {dropped + 1} separate strokes; using the largest", stacklevel=2)
    ordered = _stroke_centreline(labels == keep, contrast)  # (N, 2) as (row, col)
    if len(ordered) < 2:
        raise ValueError(f"{name}: the stroke is too small to give a trace")
    points = ordered[:, ::-1].astype(np.float32)  # -> (x, y)
    cells = np.round(ordered).astype(int)
    along = intensity[cells[:, 0], cells[:, 1]]
    k = max(1, len(along) // 10)
    head, tail = float(along[:k].mean()), float(along[-k:].mean())
    if abs(head - tail) > 0.1 * max(head, tail):
        reverse = tail > head
    elif start_hint is not None:
        hint = np.asarray(start_hint, np.float32)
        reverse = np.hypot(*(points[-1] - hint)) < np.hypot(*(points[0] - hint))
    else:
        reverse = (points[-1, 1], points[-1, 0]) < (points[0, 1], points[0, 0])
    if reverse:
        points = points[::-1]
    target_hw = (height, width) if target_hw is None else tuple(target_hw)
    return from_points(points, (height, width), target_hw, source=name)


# ----------------------------------------------------------------------------- trace files


TRACE_FIELDS = ("task", "seed", "init_state", "points")


class TraceFileError(ValueError):
    """A trace file (or document) that does not follow the format; the message names the file and field."""


@dataclasses.dataclass(frozen=True, eq=False)
class TraceRecord:
    """One trace of a trace file and the episode it steers."""

    task: str
    points: np.ndarray  # (N >= 2, 2) float64 finite pixels of the file's image_size, as drawn (not clipped)
    seed: int = 0  # initial state = env.reset(PRNGKey(seed)) unless init_state is given
    init_state: np.ndarray | None = None  # qpos (nq,) or flat (qpos, qvel, ctrl); overrides seed


@dataclasses.dataclass(frozen=True, eq=False)
class TraceFile:
    """The trace file format, read by ``python -m sva_jax.eval --traces FILE.json`` and the steering page::

        {"image_size": [H, W],
         "traces": [{"task": NAME, "seed": 0, "points": [[x, y], ...]},
                    {"task": NAME, "init_state": [...], "points": [[x, y], ...]}, ...]}

    Points are pixels (module conventions) of an H x W agentview image; an
    entry has ``seed`` (default 0) or ``init_state``, not both.
    """

    image_hw: tuple[int, int]
    traces: tuple[TraceRecord, ...]

    def to_json(self) -> dict:
        entries = []
        for r in self.traces:
            entry: dict[str, Any] = {"task": r.task}
            if r.init_state is None:
                entry["seed"] = int(r.seed)
            else:
                entry["init_state"] = np.asarray(r.init_state, np.float64).tolist()
            entry["points"] = [[_number(v) for v in p] for p in np.asarray(r.points, np.float64)]
            entries.append(entry)
        return {"image_size": [int(self.image_hw[0]), int(self.image_hw[1])], "traces": entries}


def _number(v: float) -> int | float:
    """A coordinate for JSON: whole pixels (clicks) stay integers."""
    return int(v) if float(v).is_integer() else float(v)


def format_trace_file(trace_file: TraceFile) -> str:
    """The file's text: one trace per line, readable and diff-friendly."""
    doc = trace_file.to_json()
    lines = [json.dumps(e, separators=(", ", ": ")) for e in doc["traces"]]
    return '{"image_size": %s,\n "traces": [\n  %s\n ]}\n' % (json.dumps(doc["image_size"]), ",\n  ".join(lines))


def write_trace_file(path: str | os.PathLike, trace_file: TraceFile) -> None:
    """Write a trace file (atomically)."""
    write_text(path, format_trace_file(trace_file))


def save_points_json(path: str | os.PathLike, points: Any, image_hw: tuple[int, int], task: str, seed: int = 0,
                     init_state: Any = None) -> None:
    """Write one drawn trace (pixels of an ``image_hw`` image) for ``task`` as a trace file."""
    record = TraceRecord(task=task, points=np.asarray(points, np.float64), seed=seed,
                         init_state=None if init_state is None else np.asarray(init_state, np.float64))
    write_trace_file(path, TraceFile(image_hw=(int(image_hw[0]), int(image_hw[1])), traces=(record,)))


def _parse_points(points: Any, where: str) -> np.ndarray:
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise TraceFileError(f"{where}: points must be a list of [x, y] numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise TraceFileError(f"{where}: points must be a list of [x, y] pairs, got shape {pts.shape}")
    if len(pts) < 2:
        raise TraceFileError(f"{where}: a trace needs at least 2 points, got {len(pts)}")
    if not np.isfinite(pts).all():
        raise TraceFileError(f"{where}: points contain NaN/inf")
    return pts


def _parse_record(entry: Any, where: str) -> TraceRecord:
    if not isinstance(entry, dict):
        raise TraceFileError(f"{where} must be an object with task, seed or init_state, and points")
    unknown = sorted(set(entry) - set(TRACE_FIELDS))
    if unknown:
        raise TraceFileError(f"{where}: unknown field(s) {unknown}")
    task = entry.get("task")
    if not isinstance(task, str) or not task:
        raise TraceFileError(f"{where}.task must be a task name, got {task!r}")
    if "points" not in entry:
        raise TraceFileError(f"{where}.points is missing")
    points = _parse_points(entry["points"], f"{where}.points")
    if "init_state" in entry:
        if "seed" in entry:
            raise TraceFileError(f"{where}: give either seed or init_state, not both")
        try:
            init_state = np.asarray(entry["init_state"], np.float64)
        except (TypeError, ValueError):
            init_state = None
        if init_state is None or init_state.ndim != 1 or not np.isfinite(init_state).all():
            raise TraceFileError(f"{where}.init_state must be a flat list of finite numbers")
        return TraceRecord(task=task, points=points, init_state=init_state)
    seed = entry.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise TraceFileError(f"{where}.seed must be a non-negative integer, got {seed!r}")
    return TraceRecord(task=task, points=points, seed=int(seed))


def parse_trace_file(doc: Any, source: str) -> TraceFile:
    """A decoded trace document -> :class:`TraceFile`; errors name ``source`` and the field."""
    if not isinstance(doc, dict):
        raise TraceFileError(f'{source}: expected a JSON object {{"image_size": [H, W], "traces": [...]}}')
    size = doc.get("image_size")
    if not isinstance(size, list) or len(size) != 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
        raise TraceFileError(f"{source}: image_size must be [H, W] with positive integers, got {size!r}")
    entries = doc.get("traces")
    if "traces" not in doc and "points" in doc:
        raise TraceFileError(f'{source}: traces is missing; a document {{"image_size", "points"}} is not a trace '
                             'file: put the points in "traces": [{"task": NAME, "seed": 0, "points": [...]}]')
    if not isinstance(entries, list) or not entries:
        raise TraceFileError(f"{source}: traces must be a non-empty list of {{task, seed | init_state, points}}")
    records = tuple(_parse_record(e, f"{source}: traces[{i}]") for i, e in enumerate(entries))
    return TraceFile(image_hw=(int(size[0]), int(size[1])), traces=records)


def read_trace_file(path: str | os.PathLike) -> TraceFile:
    """Read and check a trace file (see :class:`TraceFile`); errors name the file and field."""
    name = os.fspath(path)
    try:
        with open(name) as f:
            doc = json.load(f)
    except OSError as err:
        raise TraceFileError(f"{name}: cannot read the trace file ({err.strerror})") from None
    except ValueError as err:
        raise TraceFileError(f"{name}: not valid JSON ({err})") from None
    return parse_trace_file(doc, name)


def load(path: str | os.PathLike, target_hw: tuple[int, int], start_hint: Any = None) -> np.ndarray:
    """A ``.png`` drawing or a trace file holding one trace -> validated points (N, 2) at ``target_hw``."""
    name = os.fspath(path)
    if not os.path.exists(name):
        raise ValueError(f"{name}: no such trace file")
    if name.lower().endswith(".png"):
        return from_png(name, target_hw, start_hint=start_hint)
    if name.lower().endswith(".json"):
        trace_file = read_trace_file(name)
        if len(trace_file.traces) != 1:
            raise TraceFileError(f"{name}: traces holds {len(trace_file.traces)} traces; expected one "
                                 "(read_trace_file reads them all)")
        return from_points(trace_file.traces[0].points, trace_file.image_hw, target_hw, source=f"{name}: traces[0]")
    raise ValueError(f"{name}: unknown trace file type; expected .png or .json")
