"""Task suites: specifications of LIBERO-style tabletop tasks."""

from __future__ import annotations

from sva_jax.suite.task import Atom, Entity, Region, Task, TaskSpecError


# "libero": the paper's setup, libero10 (with actions) plus libero90 (use as actionless video with
# --data.actionless-tasks libero90).
SUITES = ("tiny", "libero10", "libero90", "libero")


def get_suite(name: str) -> tuple[Task, ...]:
    """The tasks of a named suite."""
    if name == "tiny":
        from sva_jax.suite import tiny

        return tiny.tasks()
    if name in ("libero10", "libero90", "libero"):
        from sva_jax.suite import libero

        return libero.tasks("libero10") + libero.tasks("libero90") if name == "libero" else libero.tasks(name)
    raise KeyError(f"unknown suite {name!r}; known: {list(SUITES)}")


def task_names(suite: str, entries) -> tuple[str, ...]:
    """Task names of ``suite`` for ``entries``, where an entry is a task name or a whole suite ("libero90"),
    in order without repeats; ValueError lists the names that are not in ``suite``."""
    names: list[str] = []
    for entry in entries:
        for name in ([t.name for t in get_suite(entry)] if entry in SUITES else [entry]):
            if name not in names:
                names.append(name)
    known = [t.name for t in get_suite(suite)]
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ValueError(f"{unknown} not in suite {suite!r}; known: {sorted(known)}")
    return tuple(names)


def scenes(tasks) -> dict[str, tuple[Task, ...]]:
    """Group tasks by scene (one MuJoCo model per scene)."""
    out: dict[str, list[Task]] = {}
    for t in tasks:
        out.setdefault(t.scene, []).append(t)
    return {k: tuple(v) for k, v in out.items()}


__all__ = ["Atom", "Entity", "Region", "Task", "TaskSpecError", "SUITES", "get_suite", "scenes", "task_names"]
