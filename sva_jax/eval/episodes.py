"""Evaluation episodes: (task, initial state, steering trace) from held-out demos, JSON files or PNG drawings.

Every trace source ends as a list of :class:`Episode` whose trace is in pixels
of the *model's* image (``image_hw``), already rescaled with
``camera.rescale_pixels`` and validated. Bad input raises :class:`EvalInputError`
naming the file and field; the CLI turns it into exit code 2 before anything
is written.

The trace file format (``--traces FILE.json``) is ``data.traces.TraceFile``'s:
an image size and, per trace, a task, ``seed`` or ``init_state``, and points.
``seed`` picks the initial state ``env.reset(PRNGKey(seed))`` (the same rule
the built-in human traces were sketched from); ``init_state`` gives it
directly, as qpos or as the flat (qpos, qvel, ctrl) state of the datasets.
A PNG folder holds drawings named ``TASK.png`` (seed 0) or ``TASK_seed<K>.png``.
"""

from __future__ import annotations

import dataclasses
import os
import re
import warnings
from typing import Any, Sequence

import numpy as np

from sva_jax.data import hdf5, traces
from sva_jax.sim import camera as camera_lib
from sva_jax.suite.task import Task


class EvalInputError(ValueError):
    """Input the evaluation cannot use (trace file, task, run folder); the message names file and field."""


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One closed-loop rollout to run: a task, where it starts, and the trace that steers it."""

    task: str
    trace: np.ndarray  # (N, 2) float32 pixels at image_hw
    image_hw: tuple[int, int]
    seed: int = 0  # initial state = env.reset(PRNGKey(seed)) unless init_state is given
    init_state: np.ndarray | None = None  # qpos (nq,) or flat (qpos, qvel, ctrl); overrides seed
    trace_id: str = ""  # where the trace came from, e.g. "put_..._demo.hdf5:demo_45" or "tiny.json#3"
    repeat: int = 0  # index among rollouts of the same trace (policy sampling differs)


# Trace sets read from the run's demo files, and the filter key (split) each one takes its demos from:
# held_out = demos no model trained on; train = the policy's own training demos (their traces and initial
# states), which separates execution problems from generalization.
DEMO_TRACE_SETS = {"held_out": "valid", "train": "train"}


def trace_set_name(traces_arg: str) -> str:
    """Output folder name of a trace set: held_out, train, human, or the file / folder stem."""
    if traces_arg in ("human", *DEMO_TRACE_SETS):
        return traces_arg
    return os.path.splitext(os.path.basename(os.path.normpath(traces_arg)))[0] or "traces"


def _task_names(tasks: Sequence[Task]) -> list[str]:
    return [t.name for t in tasks]


def _check_task(name: Any, tasks: Sequence[Task], where: str) -> str:
    known = _task_names(tasks)
    if not isinstance(name, str) or name not in known:
        raise EvalInputError(f"{where}: unknown task {name!r}; the suite has {known}")
    return name


def limit_per_task(episodes: list[Episode], per_task: int | None) -> list[Episode]:
    """At most ``per_task`` episodes of each task, keeping the given order."""
    if per_task is None:
        return episodes
    counts: dict[str, int] = {}
    kept = []
    for e in episodes:
        if counts.get(e.task, 0) < per_task:
            counts[e.task] = counts.get(e.task, 0) + 1
            kept.append(e)
    return kept


def _strict_points(points: np.ndarray, image_hw: tuple[int, int], target_hw: tuple[int, int], where: str) -> np.ndarray:
    """Drawn points -> model pixels; unlike the data layer, a point outside the drawing is an error.

    A drawn trace that leaves its image almost always means a wrong
    ``image_size``, so it is refused rather than clipped.
    """
    frame = camera_lib.Camera(pos=None, mat=None, fovy=None, height=image_hw[0], width=image_hw[1])
    inside = np.asarray(camera_lib.in_image(frame, points))
    if not inside.all():
        i = int(np.flatnonzero(~inside)[0])
        raise EvalInputError(
            f"{where}[{i}] = {points[i].tolist()} lies outside the {image_hw[1]}x{image_hw[0]} image "
            f"(x in [-0.5, {image_hw[1] - 0.5}], y in [-0.5, {image_hw[0] - 0.5}]); check image_size"
        )
    try:
        return traces.from_points(points, image_hw, target_hw, source=where)
    except ValueError as err:
        raise EvalInputError(str(err)) from None


def episodes_of(trace_file: traces.TraceFile, tasks: Sequence[Task], target_hw: tuple[int, int],
                source: str) -> list[Episode]:
    """The episodes of a trace file (``data.traces.TraceFile``), traces at ``target_hw``."""
    out = []
    for i, record in enumerate(trace_file.traces):
        where = f"{source}: traces[{i}]"
        task = _check_task(record.task, tasks, f"{where}.task")
        points = _strict_points(record.points, trace_file.image_hw, target_hw, f"{where}.points")
        out.append(Episode(task=task, trace=points, image_hw=tuple(target_hw), seed=record.seed,
                           init_state=record.init_state, trace_id=f"{os.path.basename(source)}#{i}"))
    return out


def parse_trace_json(data: Any, tasks: Sequence[Task], target_hw: tuple[int, int], source: str) -> list[Episode]:
    """The episodes of a trace document (already decoded JSON); errors name ``source`` and the field."""
    try:
        trace_file = traces.parse_trace_file(data, source)
    except traces.TraceFileError as err:
        raise EvalInputError(str(err)) from None
    return episodes_of(trace_file, tasks, target_hw, source)


def load_trace_json(path: str, tasks: Sequence[Task], target_hw: tuple[int, int]) -> list[Episode]:
    """The episodes of a trace file (``--traces FILE.json``; written by ``data.traces.write_trace_file``)."""
    try:
        trace_file = traces.read_trace_file(path)
    except traces.TraceFileError as err:
        raise EvalInputError(str(err)) from None
    return episodes_of(trace_file, tasks, target_hw, path)


_PNG_NAME = re.compile(r"^(?P<task>.+?)(?:_seed(?P<seed>\d+))?\.png$", re.IGNORECASE)


def load_png_folder(folder: str, tasks: Sequence[Task], target_hw: tuple[int, int],
                    start_hint_at: Any = None) -> list[Episode]:
    """``TASK.png`` / ``TASK_seed<K>.png`` drawings -> episodes (sorted by file name).

    ``start_hint_at(task, (h, w))``: the pixel the stroke most likely starts
    at in a drawing of that size (the end effector's start), so a stroke
    without a fade is read in the right direction.
    """
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(".png"))
    if not names:
        raise EvalInputError(f"{folder}: no .png drawings (expected TASK.png or TASK_seed<K>.png)")
    out = []
    for name in names:
        match = _PNG_NAME.match(name)
        path = os.path.join(folder, name)
        task = _check_task(match.group("task") if match else None, tasks, f"{path} (file name)")
        seed = int(match.group("seed") or 0)
        raw = _png_size(path)
        hint = None if start_hint_at is None else start_hint_at(task, raw)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # several strokes: from_png keeps the largest, which is what we want
                points = traces.from_png(path, target_hw, start_hint=hint)
        except ValueError as err:
            raise EvalInputError(str(err)) from None
        out.append(Episode(task=task, trace=points, image_hw=tuple(target_hw), seed=seed, trace_id=name))
    return out


def _png_size(path: str) -> tuple[int, int]:
    import cv2

    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise EvalInputError(f"{path}: not a readable image file")
    return int(image.shape[0]), int(image.shape[1])


def human_traces_path(suite: str) -> str:
    """The built-in hand-drawn traces of a suite (package data)."""
    from importlib import resources

    path = resources.files("sva_jax.eval").joinpath("human_traces", f"{suite}.json")
    if not path.is_file():
        raise EvalInputError(f"--traces human: no built-in human traces for suite {suite!r} (have: tiny)")
    return os.fspath(path)


def held_out_episodes(
    data_dir: str,
    tasks: Sequence[Task],
    target_hw: tuple[int, int],
    per_task: int = 5,
    repeats: int = 3,
    split: str = "valid",
) -> list[Episode]:
    """Each held-out demo of each task gives its first state and its EE pixel track up to its first success
    (``Demo.until_done``), ``repeats`` times.

    Demos come from ``{data_dir}/{task}_demo.hdf5`` (``data.generate``'s
    layout), split ``mask/valid``; the track is rescaled from the file's image
    size to ``target_hw``.
    """
    from sva_jax.data import generate

    if not os.path.isdir(data_dir):
        raise EvalInputError(f"{data_dir}: no such data folder (held-out demos are read from it)")
    out = []
    for task in tasks:
        path = generate.task_path(data_dir, task.name)
        try:
            with hdf5.read_dataset(path) as ds:
                names = ds.split(split)[:per_task]
                if not names:
                    raise EvalInputError(f"{path}: mask/{split} is empty")
                for name in names:
                    demo = ds.demos[name]
                    where = f"{path}: data/{name}"
                    if demo.states is None:
                        raise EvalInputError(f"{where}/states is missing (needed to restore the initial state)")
                    # The track up to the success: what the demo does after it is not part of the task.
                    pts = traces.validate(demo.ee_pixel[: demo.until_done()], *ds.info.image_hw,
                                          source=f"{where}/obs/ee_pixel", warn=False)
                    pts = np.asarray(camera_lib.rescale_pixels(pts, ds.info.image_hw, tuple(target_hw)), np.float32)
                    for r in range(repeats):
                        out.append(Episode(task=task.name, trace=pts, image_hw=tuple(target_hw),
                                           init_state=np.asarray(demo.states[0], np.float64),
                                           trace_id=f"{os.path.basename(path)}:{name}", repeat=r))
        except hdf5.DatasetError as err:
            raise EvalInputError(str(err)) from None
        except ValueError as err:
            if isinstance(err, EvalInputError):
                raise
            raise EvalInputError(str(err)) from None
    return out


def held_out_datasets(data_dir: str, tasks: Sequence[Task]) -> list[str]:
    """Paths of the per-task demo files (for open-loop metrics)."""
    from sva_jax.data import generate

    return [generate.task_path(data_dir, t.name) for t in tasks]


def select_tasks(suite_tasks: Sequence[Task], names: Sequence[str]) -> tuple[Task, ...]:
    if not names:
        return tuple(suite_tasks)
    for n in names:
        _check_task(n, suite_tasks, "--tasks")
    return tuple(t for t in suite_tasks if t.name in names)
