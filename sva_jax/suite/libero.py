"""The ``libero10`` and ``libero90`` suites: LIBERO's task files rebuilt on our tabletop.

The task files are LIBERO's own (MIT, bundled in ``bddl_files/``). A file
becomes a task when :func:`sva_jax.suite.bddl.to_task` can express it and the
scripted expert can solve it (:func:`expert_limit`); :func:`coverage` gives,
for every bundled file, "ok" or the reason it is left out.

    python -m sva_jax.suite.libero [libero10|libero90]   # the coverage table
"""

from __future__ import annotations

import functools
import os
import sys

from sva_jax.sim import expert as expert_lib
from sva_jax.suite import bddl, categories
from sva_jax.suite.task import Task

BDDL_DIR = os.path.join(os.path.dirname(__file__), "bddl_files")
SUITE_DIRS = {"libero10": "libero_10", "libero90": "libero_90"}
# Episode limits (20 Hz control steps) of LIBERO's usual evaluation: longer for the
# two-stage libero10 tasks.
MAX_STEPS = {"libero10": 520, "libero90": 400}


def files(suite: str) -> list[str]:
    """The bundled ``.bddl`` files of a suite, sorted by name."""
    if suite not in SUITE_DIRS:
        raise KeyError(f"unknown LIBERO suite {suite!r}; known: {sorted(SUITE_DIRS)}")
    d = os.path.join(BDDL_DIR, SUITE_DIRS[suite])
    return sorted(os.path.join(d, f) for f in os.listdir(d) if f.endswith(".bddl"))


def expert_limit(task: Task) -> str | None:
    """Why the scripted expert (``sim/expert.py``) cannot solve ``task``, or None."""
    for atom in task.goal:
        why = expert_lib.compartment_limit(task, atom)
        if why is not None:
            return f"{atom.args[1]}: {why} (BUILD_NOTES.md: desk caddy)"
        obj_category = categories.OBJECTS.get(task.entity(atom.args[0]).category)
        if atom.predicate in ("On", "In"):
            width = expert_lib.grasp_span(obj_category)
            if width > expert_lib.MAX_GRASP_SPAN:
                return (f"{atom.args[0]}: {width * 100:.0f} cm wide, the expert's centred top-down grasp spans at most "
                        f"{expert_lib.MAX_GRASP_SPAN * 100:.0f} cm")
    return None


@functools.lru_cache(maxsize=None)
def _convert(path: str, max_steps: int) -> Task | str:
    """The task of one file, or the reason it is unsupported (malformed files raise)."""
    try:
        task = bddl.to_task(bddl.parse(path), max_steps=max_steps)
    except bddl.UnsupportedTask as e:
        return str(e).split(": ", 1)[1]
    reason = expert_limit(task)
    return task if reason is None else f"(expert) {reason}"


def tasks(suite: str) -> tuple[Task, ...]:
    out = (_convert(p, MAX_STEPS[suite]) for p in files(suite))
    return tuple(t for t in out if isinstance(t, Task))


def libero10() -> tuple[Task, ...]:
    return tasks("libero10")


def libero90() -> tuple[Task, ...]:
    return tasks("libero90")


def coverage(suite: str) -> dict[str, str]:
    """Bundled file name -> "ok" or the reason the task is not in the suite."""
    out = {}
    for p in files(suite):
        t = _convert(p, MAX_STEPS[suite])
        out[os.path.basename(p)] = "ok" if isinstance(t, Task) else t
    return out


def main(argv: list[str] | None = None) -> int:
    suites = (argv if argv is not None else sys.argv[1:]) or list(SUITE_DIRS)
    for suite in suites:
        cov = coverage(suite)
        print(f"# {suite}")
        print("| task | scene | status |")
        print("| --- | --- | --- |")
        for f, status in cov.items():
            scene, instruction = bddl.split_name(f)
            print(f"| {instruction} | {scene} | {status} |")
        ok = sum(s == "ok" for s in cov.values())
        print(f"\n{suite}: {ok} / {len(cov)} supported\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
