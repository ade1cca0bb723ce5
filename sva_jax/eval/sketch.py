"""The built-in "human" traces: sparse hand-drawn-style polylines sketched from the scene, per task and seed.

    python -m sva_jax.eval.sketch --suite tiny            # rewrite sva_jax/eval/human_traces/tiny.json
    python -m sva_jax.eval.sketch --suite tiny --check    # validate the shipped file and compare with a fresh sketch

How they are made (what a person does when asked to draw the gripper's path
on the first camera frame, with a few clicks):
  * the initial state is the one the harness starts from for that seed,
    ``env.reset(PRNGKey(seed))`` (objects sampled in their regions);
  * a handful of 3-D waypoints come from the scene geometry at that state:
    the gripper's start, the object / handle / lever positions (their sites)
    and the goal place, with rough heights ("above it", "at it", "lift",
    "over the target", "down into it"); for the drawer a straight pull or
    push along the slide, for the knob three clicks along the lever's arc;
  * each waypoint is projected into the 128x128 agentview image with
    ``camera.project``, moved by a hand jitter of at most one pixel per axis
    (NumPy generator seeded by the task name and seed, so the file is
    reproducible) and rounded to a whole pixel, like a click; the first
    click, on the gripper, is not jittered; repeated clicks are dropped.
No expert rollout is involved: the points are not an executed EE track, just
a coarse intent (4 to 7 clicks) that a policy has to turn into motion.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import zlib
from typing import Sequence

import jax
import mujoco
import numpy as np
import tyro

from sva_jax.data import traces
from sva_jax.sim import camera as camera_lib
from sva_jax.sim import env as env_lib
from sva_jax.suite import categories, get_suite, scenes
from sva_jax.suite.task import Task

IMAGE_HW = (128, 128)
SEEDS = (0, 1, 2)
MIN_POINTS, MAX_POINTS = 3, 8


def _positions(env: env_lib.TabletopEnv, qpos: np.ndarray) -> mujoco.MjData:
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(env.mj_model, d)
    return d


def _waypoints(env: env_lib.TabletopEnv, task: Task, d: mujoco.MjData) -> list[np.ndarray]:
    """Rough 3-D clicks for the task's goal atoms (world coordinates)."""
    sc = env.scene
    up = np.array([0.0, 0.0, 1.0])
    pts = [np.array(d.site_xpos[sc.ee_site])]
    for atom in task.goal:
        args = atom.args
        if atom.predicate in ("On", "In"):
            obj, target = sc.entities[args[0]], sc.entities[args[1]]
            o, tg = np.array(d.site_xpos[obj.site]), np.array(d.site_xpos[target.site])
            tc = categories.lookup(target.category)
            drop = (tc.rim_height if atom.predicate == "In" else tc.top_height) + 0.04
            pts += [o + 0.08 * up, o + 0.01 * up, o + 0.15 * up, tg + 0.15 * up, tg + drop * up]
        elif atom.predicate in ("Open", "Close"):
            h = np.array(d.site_xpos[sc.entities[args[0]].handle_site])
            x = np.array([1.0, 0.0, 0.0])
            if atom.predicate == "Open":  # hook the handle, pull towards the robot (-x)
                pts += [h + 0.08 * up, h, h - 0.14 * x]
            else:  # come in from the robot's side, push the drawer shut (+x)
                pts += [h - 0.04 * x + 0.08 * up, h - 0.04 * x, h + 0.12 * x]
        else:  # TurnOn / TurnOff: push the lever tip along its arc
            e = sc.entities[args[0]]
            pivot = np.array(d.site_xpos[e.pivot_site])
            angle = float(d.qpos[e.qpos_adr])
            sign = 1.0 if atom.predicate == "TurnOn" else -1.0
            r, z = categories.KNOB_LEVER_RADIUS, categories.KNOB_LEVER_HEIGHT

            def tip(theta: float) -> np.ndarray:
                return pivot + np.array([-r * math.sin(theta), r * math.cos(theta), z])

            pts += [tip(angle) + 0.08 * up, tip(angle)] + [tip(angle + sign * a) for a in (0.6, 1.2)]
    return pts


def sketch_task(env: env_lib.TabletopEnv, task: Task, seed: int, image_hw: tuple[int, int] = IMAGE_HW) -> list[list[int]]:
    """The clicks (x, y) for one task and seed, in pixels of an ``image_hw`` agentview image."""
    tid = env.task_index(task.name)
    qpos = np.asarray(env.initial_qpos(jax.random.PRNGKey(seed), env.task_arrays_list[tid]), np.float64)
    d = _positions(env, qpos)
    cam = env.camera_static().resized(*image_hw)
    pixels, depth = camera_lib.project(cam, np.stack(_waypoints(env, task, d)).astype(np.float32))
    jitter = np.random.default_rng([zlib.crc32(task.name.encode()), seed]).integers(-1, 2, (len(pixels), 2))
    jitter[0] = 0
    clicks = (np.round(np.asarray(pixels, np.float64)).astype(int) + jitter).tolist()
    out = [clicks[0]]
    for c in clicks[1:]:
        if c != out[-1]:
            out.append(c)
    return out


def sketch_traces(suite: str = "tiny", seeds: Sequence[int] = SEEDS,
                  image_hw: tuple[int, int] = IMAGE_HW) -> traces.TraceFile:
    """The whole trace file (the ``--traces FILE`` format) for a suite."""
    records = []
    for _, scene_tasks in scenes(get_suite(suite)).items():
        env = env_lib.TabletopEnv(scene_tasks, env_lib.EnvConfig(image_size=tuple(image_hw), render=False))
        for task in scene_tasks:
            for seed in seeds:
                points = np.asarray(sketch_task(env, task, seed, image_hw), np.float64)
                records.append(traces.TraceRecord(task=task.name, points=points, seed=int(seed)))
    return traces.TraceFile(image_hw=(int(image_hw[0]), int(image_hw[1])), traces=tuple(records))


def default_path(suite: str) -> str:
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "human_traces", f"{suite}.json")


def check_human_traces(path: str, suite: str = "tiny", seeds: Sequence[int] = SEEDS) -> list[str]:
    """Problems with a human-trace file (empty = fine): parse errors, coverage of tasks x seeds, click counts."""
    from sva_jax.eval.episodes import EvalInputError, episodes_of

    tasks = get_suite(suite)
    try:
        trace_file = traces.read_trace_file(path)
        episodes = episodes_of(trace_file, tasks, trace_file.image_hw, path)
    except (traces.TraceFileError, EvalInputError) as err:
        return [str(err)]
    problems = []
    have = {(e.task, e.seed) for e in episodes}
    for t in tasks:
        for s in seeds:
            if (t.name, s) not in have:
                problems.append(f"{path}: no trace for task {t.name!r} seed {s}")
    for i, record in enumerate(trace_file.traces):
        n = len(record.points)
        if not MIN_POINTS <= n <= MAX_POINTS:
            problems.append(f"{path}: traces[{i}] has {n} points; a sketch has {MIN_POINTS} to {MAX_POINTS} clicks")
    return problems


@dataclasses.dataclass(frozen=True)
class SketchConfig:
    suite: str = "tiny"
    out: str | None = None  # default: the package's human_traces/SUITE.json
    check: bool = False  # validate the file and compare it with a fresh sketch instead of writing


def main(argv: Sequence[str] | None = None) -> None:
    cfg = tyro.cli(SketchConfig, args=argv, prog="python -m sva_jax.eval.sketch")
    path = cfg.out or default_path(cfg.suite)
    fresh = sketch_traces(cfg.suite)
    if cfg.check:
        problems = check_human_traces(path, cfg.suite)
        if not problems and traces.read_trace_file(path).to_json() != fresh.to_json():
            problems.append(f"{path}: differs from a fresh sketch (rerun without --check to rewrite it)")
        for p in problems:
            print(p, file=sys.stderr)
        raise SystemExit(1 if problems else 0)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    traces.write_trace_file(path, fresh)
    print(f"wrote {len(fresh.traces)} traces to {path}")


if __name__ == "__main__":
    main()
