"""Check LIBERO task files: can the MJX tabletop express them?

    python -m sva_jax.suite check FILE.bddl [FILE ...]

For each file: parse it (:func:`sva_jax.suite.bddl.parse`), map it onto our
tabletop (:func:`sva_jax.suite.bddl.to_task`), build its scene (MjSpec ->
compiled MuJoCo model, no MJX compile), compile its goal and expert plan
tables, and sample one initial state (MuJoCo C forward pass). One line per
file, in the order given:

    OK KITCHEN_SCENE3_turn_on_the_stove: 2 objects, 1 fixture, goal (TurnOn flat_stove_1)
    error: path/x.bddl: (:objects) foo_1: unknown object category 'foo_bar'

An error line names the file (as given), the BDDL section (or ``file`` /
``syntax`` / ``file name``) and what is unknown or unsupported. Exit 0 when
every file is OK, 2 when any is not; never a traceback.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import mujoco
import numpy as np

from sva_jax.sim import scene as scene_lib
from sva_jax.suite import bddl, categories
from sva_jax.suite.task import Task, TaskSpecError, support_height

USAGE = "usage: python -m sva_jax.suite check FILE.bddl [FILE ...]"
PENETRATION_TOLERANCE = 0.002  # m: a sampled initial state may not sink an object deeper into what it touches


@dataclasses.dataclass(frozen=True)
class CheckResult:
    path: str  # as given
    task: Task | None  # None when the file cannot be expressed
    field: str = ""  # the BDDL section (or "file", "syntax", ...) of the problem
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.task is not None

    def line(self) -> str:
        if self.task is None:
            return f"error: {self.path}: ({self.field}) {self.reason}"
        t = self.task
        n = lambda k, word: f"{k} {word}{'' if k == 1 else 's'}"
        goal = " ".join(str(a) for a in t.goal)
        # a goal area is no fixture, a drawer is part of its cabinet
        fixtures = [e for e in t.fixtures if not (categories.is_area(e.category) or categories.is_part(e.category))]
        return f"OK {t.name}: {n(len(t.objects), 'object')}, {n(len(fixtures), 'fixture')}, goal {goal}"


def sample_qpos(scene: scene_lib.Scene, task: Task, rng: np.random.Generator) -> np.ndarray:
    """One initial configuration of ``task`` with NumPy (the rule of ``TabletopEnv.initial_qpos``: robot
    at home, each object uniform in its region at rest on the table or its fixture's top, fixtures at their
    initial values)."""
    q = np.array(scene.home_qpos)
    for e in task.objects:
        idx = scene.entities[e.name]
        x, y, yaw = (rng.uniform(lo, hi) for lo, hi in (e.region.x, e.region.y, e.region.yaw))
        z = scene_lib.TABLE_Z + support_height(task, e) + categories.OBJECTS[e.category].base_offset
        q[idx.qpos_adr : idx.qpos_adr + 7] = (x, y, z, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    for e in task.fixtures:
        idx = scene.entities[e.name]
        joint = categories.FIXTURES[e.category].joint
        if joint is not None:
            q[idx.qpos_adr] = joint.default if e.joint_init is None else e.joint_init
    return q


def _initial_state_problem(scene: scene_lib.Scene, task: Task, seed: int) -> str | None:
    """Why a sampled initial state of ``task`` is not usable (non-finite, interpenetrating), or None."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = sample_qpos(scene, task, np.random.default_rng(seed))
    mujoco.mj_forward(m, d)
    if not (np.isfinite(d.qpos).all() and np.isfinite(d.qacc).all()):
        return "the sampled initial state is not finite"
    for c in d.contact[: d.ncon]:
        if c.dist < -PENETRATION_TOLERANCE:
            names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}" for g in (c.geom1, c.geom2)]
            return f"the sampled initial state has {names[0]} {1000 * -c.dist:.0f} mm inside {names[1]}"
    return None


def check_file(path: str, seed: int = 0) -> CheckResult:
    """Everything the batch needs from one task file, short of an MJX compile."""
    from sva_jax.sim import expert as expert_lib  # the expert and predicates import JAX (no computation)
    from sva_jax.sim import predicates

    fail = lambda field, reason: CheckResult(path, None, field, reason)
    try:
        task = bddl.to_task(bddl.parse(path))
    except (bddl.BDDLError, bddl.UnsupportedTask) as e:
        return fail(e.field, e.reason)
    except IsADirectoryError:
        return fail("file", "is a directory, not a .bddl file")
    except FileNotFoundError:
        return fail("file", "no such file")
    except UnicodeDecodeError as e:
        return fail("file", f"not a text file ({e.reason} at byte {e.start})")
    except OSError as e:
        return fail("file", f"cannot be read ({e.strerror or e})")
    try:
        scene = scene_lib.build_scene([task])
        predicates.goal_arrays(scene, task)
        expert_lib.make_plan(scene, task)
    except TaskSpecError as e:
        return fail(e.field, str(e).split(": ", 1)[-1])
    except ValueError as e:  # the goal / plan tables' size limits
        return fail(":goal", str(e).split(": ", 1)[-1])
    problem = _initial_state_problem(scene, task, seed)
    if problem is not None:
        return fail(":init", problem)
    return CheckResult(path, task)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or any(a in ("-h", "--help") for a in args):
        print(__doc__ if args else f"error: {USAGE}", file=sys.stdout if args else sys.stderr)
        return 0 if args else 2
    bad = 0
    for path in args:
        result = check_file(os.fspath(path))
        print(result.line(), file=sys.stdout if result.ok else sys.stderr, flush=True)
        bad += not result.ok
    return 2 if bad else 0
