"""Training windows (history frames, future frames, action chunk, trace image) and action normalization.

A window is anchored at control step ``t`` (the current frame):
  history frames  t-(h'-1)*stride, ..., t-stride, t      (h' frames, oldest first)
  future frames   t+stride, ..., t+h*stride              (h frames)
  actions         t, t+1, ..., t+chunk-1                 (the chunk starts at the current frame)
  trace           ee_pixel over a span from traces.sample_span, rendered at the image size
Frame indices outside the episode are clamped (the first / last frame
repeats) and flagged in ``history_mask`` / ``future_mask``; actions past the
end are flagged in ``action_mask`` and either repeat the last action
(``action_pad="repeat"``, the default, as Diffusion Policy pads) or hold still
(``"hold"``: no pose delta, the last gripper command, ``control.hold_action``,
which is what the repeated last frame shows). An episode is cut at its first
success, often mid-motion, so "repeat" teaches a chunk to keep moving past the
goal and "hold" to stop where the demo was cut (BUILD_NOTES.md has both
measured).

Action normalization is defined here and nowhere else: :class:`ActionStats`
(per-dimension min / max over the training split -> [-1, 1]), saved as JSON
next to the dataset and with checkpoints.

With ``WindowSpec.proprio`` (LIBERO's low-dimensional observation keys,
:data:`PROPRIO_KEYS`), a window also carries the robot's own state at the
current step, ``proprio`` (the keys' values concatenated, in the file's
units), normalized like actions by min / max over the training split
(:func:`proprio_stats`, an :class:`ActionStats` of that width) when the
caller gives the statistics. The evaluator reads the same keys from the
simulator's observation (``sim.env``), so training and evaluation agree.

Windows of an actionless dataset carry zero actions, an all-False
``action_mask`` and ``has_actions=False``, and are cut without touching the
file's ``actions`` key (the reader never loads it either).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Iterable, Sequence

import cv2
import numpy as np

from sva_jax.data import hdf5, traces
from sva_jax.io import write_json
from sva_jax.sim import camera as camera_lib
from sva_jax.sim import control

STATS_FORMAT = "sva_jax.action_stats/1"


ACTION_PADS = ("repeat", "hold")
# LIBERO's low-dimensional observations (obs/<key> in the files, State.obs[<key>] in the simulator) a policy may
# be given as its own state, and their widths
PROPRIO_KEYS = {"ee_pos": 3, "ee_ori": 3, "gripper_states": 2, "joint_states": 7}


@dataclasses.dataclass(frozen=True)
class WindowSpec:
    """How windows are cut; defaults follow UVA / SVA (4 + 4 frames, stride 4, chunk 16)."""

    history: int = 4  # h': history frames, the last one is the current frame t
    future: int = 4  # h: future frames to predict
    stride: int = 4  # control steps between frames
    chunk: int = 16  # actions per window, starting at t
    trace_span: str = "variable"  # "variable" (paper default) or "fixed" (ablation), see traces.sample_span
    image_hw: tuple[int, int] | None = None  # resize frames and traces to this; None = as stored
    trace_thickness: int | None = None  # None = traces.default_thickness at the image size
    pad_start: bool = True  # anchors whose history starts before step 0 (first frame repeats)
    pad_end: bool = True  # anchors whose future / chunk runs past the end (last frame repeats)
    action_pad: str = "repeat"  # actions past the end: "repeat" (the last one) or "hold" (stay still, gripper kept)
    proprio: tuple[str, ...] = ()  # PROPRIO_KEYS given to the policy at the current step, in this order (): none

    def __post_init__(self):
        if min(self.history, self.future, self.stride, self.chunk) < 1:
            raise ValueError(f"history, future, stride and chunk must all be >= 1, got {self}")
        if self.trace_span not in ("variable", "fixed"):
            raise ValueError(f"trace_span must be 'variable' or 'fixed', got {self.trace_span!r}")
        if self.trace_thickness is not None and self.trace_thickness < 1:
            raise ValueError(f"trace_thickness must be >= 1 pixel (or None), got {self.trace_thickness}")
        if self.action_pad not in ACTION_PADS:
            raise ValueError(f"action_pad must be one of {ACTION_PADS}, got {self.action_pad!r}")
        bad = [k for k in self.proprio if k not in PROPRIO_KEYS]
        if bad or len(set(self.proprio)) != len(self.proprio):
            raise ValueError(f"proprio must be distinct keys of {tuple(PROPRIO_KEYS)}, got {list(self.proprio)}")

    @property
    def proprio_dim(self) -> int:
        """Width of a window's ``proprio`` vector (0: none)."""
        return sum(PROPRIO_KEYS[k] for k in self.proprio)


def anchors(num_steps: int, spec: WindowSpec) -> np.ndarray:
    """Control steps ``t`` a window may be anchored at in an episode of ``num_steps`` steps."""
    if num_steps < 2:  # a trace needs two steps
        return np.zeros((0,), np.int64)
    lo = 0 if spec.pad_start else (spec.history - 1) * spec.stride
    reach = max(spec.future * spec.stride, spec.chunk - 1)
    hi = num_steps - 1 if spec.pad_end else num_steps - 1 - reach
    return np.arange(lo, hi + 1, dtype=np.int64)


def frame_indices(t: int, num_steps: int, spec: WindowSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(history indices, history valid, future indices, future valid), clamped to the episode."""
    hist = t - spec.stride * np.arange(spec.history - 1, -1, -1)
    fut = t + spec.stride * np.arange(1, spec.future + 1)
    return (np.clip(hist, 0, num_steps - 1), hist >= 0, np.clip(fut, 0, num_steps - 1), fut <= num_steps - 1)


def action_indices(t: int, num_steps: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(indices, valid) of the action chunk starting at ``t``; past the end the index stays at the last action."""
    idx = t + np.arange(chunk)
    return np.minimum(idx, num_steps - 1), idx <= num_steps - 1


def chunk_actions(actions: np.ndarray, t: int, chunk: int, pad: str = "repeat") -> tuple[np.ndarray, np.ndarray]:
    """(chunk actions, valid) of raw ``actions`` (T, 7) from step ``t``. Past the episode end the last
    action repeats (``pad="repeat"``) or the robot holds still (``"hold"``: ``control.hold_action`` of it)."""
    idx, valid = action_indices(t, len(actions), chunk)
    out = np.asarray(actions)[idx]  # fancy indexing returns a new array: safe to fill in place
    if pad == "hold" and not valid.all():
        out[~valid] = control.hold_action(out[~valid])
    return out, valid


# ----------------------------------------------------------------------------- action normalization


@dataclasses.dataclass(frozen=True, eq=False)
class ActionStats:
    """Per-dimension min / max of actions; maps them affinely to [-1, 1] and back.

    Dimensions with (almost) no range map to 0 and back to their constant,
    instead of dividing by zero. Values outside the training range (e.g. in
    the valid split) map outside [-1, 1]; nothing is clipped, so
    ``unnormalize(normalize(a)) == a``. Pure arithmetic, so it works on
    NumPy and JAX arrays alike (and under jit).
    """

    minimum: np.ndarray  # (D,)
    maximum: np.ndarray  # (D,)
    count: int = 0  # actions the statistics were computed from
    eps: float = 1e-6

    @property
    def _range(self) -> np.ndarray:
        return np.asarray(self.maximum, np.float64) - np.asarray(self.minimum, np.float64)

    @property
    def _flat(self) -> np.ndarray:
        return self._range <= self.eps

    @property
    def half_range(self) -> np.ndarray:
        """(D,) float64: one normalized unit in the data's units (0 for a flat dimension)."""
        return np.where(self._flat, 0.0, 0.5 * self._range)

    def normalize(self, actions: Any) -> Any:
        scale = np.where(self._flat, 0.0, 2.0 / np.where(self._flat, 1.0, self._range)).astype(np.float32)
        offset = np.where(self._flat, 0.0, -1.0).astype(np.float32)
        return (actions - np.asarray(self.minimum, np.float32)) * scale + offset

    def unnormalize(self, normalized: Any) -> Any:
        return (normalized + 1.0) * self.half_range.astype(np.float32) + np.asarray(self.minimum, np.float32)

    @classmethod
    def compute(cls, action_arrays: Iterable[np.ndarray]) -> "ActionStats":
        """Statistics of every action in ``action_arrays`` (each (T, D))."""
        arrays = [np.asarray(a, np.float64) for a in action_arrays]
        if not arrays:
            raise ValueError("no actions to compute action statistics from")
        stacked = np.concatenate(arrays, axis=0)
        if not np.isfinite(stacked).all():
            raise ValueError("actions contain NaN/inf; cannot compute action statistics")
        return cls(minimum=stacked.min(axis=0), maximum=stacked.max(axis=0), count=int(stacked.shape[0]))

    @classmethod
    def from_datasets(cls, datasets: Sequence[hdf5.Dataset], split: str = "train") -> "ActionStats":
        """Statistics over the ``split`` demos of the robot (not actionless) datasets."""
        robot = [d for d in datasets if not d.info.actionless]
        if not robot:
            raise ValueError("no robot (non-actionless) dataset to compute action statistics from")
        return cls.compute(d.demos[name].actions for d in robot for name in d.split(split))

    def to_json(self) -> dict:
        return {
            "format": STATS_FORMAT,
            "min": np.asarray(self.minimum, np.float64).tolist(),
            "max": np.asarray(self.maximum, np.float64).tolist(),
            "count": int(self.count),
            "eps": float(self.eps),
        }

    @classmethod
    def from_json(cls, data: dict, source: str = "action stats") -> "ActionStats":
        if data.get("format") != STATS_FORMAT:
            raise ValueError(f"{source}: format is {data.get('format')!r}, expected {STATS_FORMAT!r}")
        minimum, maximum = np.asarray(data["min"], np.float64), np.asarray(data["max"], np.float64)
        if minimum.shape != maximum.shape or minimum.ndim != 1 or np.any(maximum < minimum):
            raise ValueError(f"{source}: min / max must be equal-length vectors with min <= max")
        return cls(minimum=minimum, maximum=maximum, count=int(data.get("count", 0)), eps=float(data.get("eps", 1e-6)))

    def save(self, path: str | os.PathLike) -> None:
        write_json(path, self.to_json(), indent=1)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ActionStats":
        name = os.fspath(path)
        try:
            with open(name) as f:
                data = json.load(f)
        except (OSError, ValueError) as err:
            raise ValueError(f"{name}: cannot read action statistics ({err})") from None
        return cls.from_json(data, source=name)


def proprio_arrays(record: "hdf5.Demo", keys: Sequence[str], source: str, at: Any = slice(None)) -> np.ndarray:
    """float32: ``keys`` (at least one) of one demo's observations side by side at steps ``at`` ((T, D) for
    all of them, (D,) for one step); a missing key is named."""
    parts = []
    for key in keys:
        value = getattr(record, key)
        if value is None:
            raise ValueError(f"{source}: data/{record.name}/obs/{key}: missing (the policy's proprio reads it)")
        parts.append(np.asarray(value, np.float32).reshape(record.num_samples, PROPRIO_KEYS[key])[at])
    return np.concatenate(parts, axis=-1)


def proprio_stats(datasets: Sequence[hdf5.Dataset], keys: Sequence[str], split: str = "train") -> ActionStats:
    """Min / max of the ``keys`` over the ``split`` demos of the robot datasets (the policy's own state)."""
    robot = [d for d in datasets if not d.info.actionless]
    if not robot:
        raise ValueError("no robot (non-actionless) dataset to compute proprio statistics from")
    return ActionStats.compute(proprio_arrays(d.demos[n], keys, d.info.path) for d in robot for n in d.split(split))


def stats_path(dataset_path: str | os.PathLike) -> str:
    """Where a dataset's action statistics live: 'x/libero.hdf5' -> 'x/libero.action_stats.json'."""
    return os.path.splitext(os.fspath(dataset_path))[0] + ".action_stats.json"


# ----------------------------------------------------------------------------- windows


@dataclasses.dataclass
class Window:
    """One training example; images uint8 (converted to [-1, 1] floats only when batched)."""

    history: np.ndarray  # (h', H, W, 3) uint8, oldest first, last = current frame (or (h', n, n, 2C) latents)
    history_mask: np.ndarray  # (h',) bool, False where the index was clamped to step 0
    future: np.ndarray  # (h, H, W, 3) uint8
    future_mask: np.ndarray  # (h,) bool, False where clamped to the last step
    actions: np.ndarray  # (chunk, 7) float32, normalized when stats were given; zeros when actionless
    action_mask: np.ndarray  # (chunk,) bool, False past the episode end and for actionless data
    trace: np.ndarray  # (H, W, 3) uint8 trace image
    trace_span: tuple[int, int]  # inclusive control-step span of the trace
    proprio: np.ndarray  # (D,) float32: spec.proprio's keys at step t (normalized when stats were given); zeros
    # for actionless data; (0,) without keys
    language: str
    has_actions: bool
    demo: str
    t: int


def resize_frames(frames: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """uint8 frames (N, H, W, 3) -> (N, *hw, 3) by area interpolation (unchanged if already that size)."""
    if frames.shape[1:3] == tuple(hw):
        return frames
    return np.stack([cv2.resize(f, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) for f in frames])


def cut_window(
    dataset: hdf5.Dataset,
    demo: str,
    t: int,
    spec: WindowSpec,
    rng: Any,
    action_stats: ActionStats | None = None,
    frame_latents: dict[str, np.ndarray] | None = None,
    frames_read: tuple[int, int] | None = None,
    proprio_stats: ActionStats | None = None,
) -> Window:
    """The window of ``demo`` anchored at step ``t``; ``rng`` (see traces.make_rng) draws the trace span.

    ``frame_latents`` (demo -> per-frame VAE moments, :mod:`sva_jax.data.latents`): history and future
    are taken from it instead of the file's images (same indices, same clamping). ``frames_read`` =
    (k, m): only the last k >= 1 history frames and the first m future frames are read (with their masks),
    for a model that looks at no others; the anchor, trace span and actions are the full window's.
    ``proprio_stats``: normalize the window's proprio vector with them (else it is in the file's units).
    """
    info = dataset.info
    record = dataset.demos[demo]
    num_steps = record.num_samples
    hw = tuple(spec.image_hw) if spec.image_hw is not None else info.image_hw
    hist, hist_ok, fut, fut_ok = frame_indices(t, num_steps, spec)
    if frames_read is not None:
        k, m = frames_read
        if not (1 <= k <= spec.history and 0 <= m <= spec.future):
            raise ValueError(f"frames_read={frames_read}: 1 to {spec.history} history frames (the current one "
                             f"included) and 0 to {spec.future} future frames")
        hist, hist_ok, fut, fut_ok = hist[spec.history - k:], hist_ok[spec.history - k:], fut[:m], fut_ok[:m]
    if frame_latents is not None:
        frames = frame_latents[demo][np.concatenate([hist, fut])]
    else:
        frames = resize_frames(dataset.frames(demo, np.concatenate([hist, fut])), hw)

    start, end = traces.sample_span(rng, t, num_steps, spec.history, spec.future, spec.stride, spec.trace_span)
    source = f"{info.path}: data/{demo} steps {start}..{end}"
    points = traces.validate(record.ee_pixel[start : end + 1], *info.image_hw, source=source, warn=False)
    if hw != info.image_hw:
        points = np.asarray(camera_lib.rescale_pixels(points, info.image_hw, hw), np.float32)
    trace = traces.render_uint8(points, hw[0], hw[1], spec.trace_thickness)

    if info.actionless:
        actions = np.zeros((spec.chunk, hdf5.ACTION_DIM), np.float32)
        action_mask = np.zeros((spec.chunk,), bool)
    else:
        actions, action_mask = chunk_actions(record.actions, t, spec.chunk, spec.action_pad)
        if action_stats is not None:
            actions = action_stats.normalize(actions)
        actions = np.asarray(actions, np.float32)
    if spec.proprio and not info.actionless:
        proprio = proprio_arrays(record, spec.proprio, info.path, at=t)
        if proprio_stats is not None:
            proprio = np.asarray(proprio_stats.normalize(proprio), np.float32)
    else:  # no keys, or video without a robot state (another embodiment): zeros, the middle of the range
        proprio = np.zeros((spec.proprio_dim,), np.float32)
    return Window(
        history=frames[: len(hist)],
        history_mask=hist_ok,
        future=frames[len(hist) :],
        future_mask=fut_ok,
        actions=actions,
        action_mask=action_mask,
        trace=trace,
        trace_span=(start, end),
        proprio=proprio,
        language=info.language,
        has_actions=not info.actionless,
        demo=demo,
        t=int(t),
    )
