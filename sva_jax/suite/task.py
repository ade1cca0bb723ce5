"""Task specifications: what a LIBERO-style tabletop task is, independent of physics.

A :class:`Task` names its scene, language instruction, objects and fixtures,
their initial placement regions (x/y ranges and yaw in table coordinates, as
LIBERO's BDDL files state them) and a goal that is a conjunction of
predicates. Tasks of one scene share one MuJoCo model, so they can be worlds
of one vectorized batch.

Every spec is validated on construction; errors name the task and the field.
"""

from __future__ import annotations

import dataclasses
import math

from sva_jax.suite import categories

PREDICATES = ("On", "In", "Open", "Close", "TurnOn", "TurnOff")
# Predicate -> number of arguments.
PREDICATE_ARITY = {"On": 2, "In": 2, "Open": 1, "Close": 1, "TurnOn": 1, "TurnOff": 1}

# The table's usable surface in table coordinates (metres), centred on the table.
TABLE_HALF_EXTENT = (0.40, 0.50)


class TaskSpecError(ValueError):
    """A malformed or impossible task specification."""

    def __init__(self, task: str, field: str, message: str):
        super().__init__(f"task {task!r}, field {field!r}: {message}")
        self.task, self.field = task, field


@dataclasses.dataclass(frozen=True)
class Region:
    """A placement region on the table: uniform x/y ranges and a yaw range (radians)."""

    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float] = (0.0, 0.0)

    @property
    def center(self) -> tuple[float, float]:
        return (0.5 * (self.x[0] + self.x[1]), 0.5 * (self.y[0] + self.y[1]))


@dataclasses.dataclass(frozen=True)
class Entity:
    """An object (free body) or a fixture (fixed body, possibly with an articulation)."""

    name: str
    category: str
    region: Region
    # Initial articulation value for fixtures with a joint (e.g. drawer opening in metres,
    # knob angle in radians); None = the category's default (closed / off).
    joint_init: float | None = None
    # The fixture whose top an object starts on (the microwave's roof), None = the table. Its
    # ``region`` is then where it stands on that top (table coordinates, x / y).
    support: str | None = None


@dataclasses.dataclass(frozen=True)
class Atom:
    """One goal predicate, e.g. ``Atom("On", ("bowl_1", "plate_1"))``."""

    predicate: str
    args: tuple[str, ...]

    def __str__(self) -> str:
        return f"({self.predicate} {' '.join(self.args)})"


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    scene: str
    language: str
    objects: tuple[Entity, ...]
    fixtures: tuple[Entity, ...]
    goal: tuple[Atom, ...]
    max_steps: int = 300  # control steps (20 Hz) before an episode is cut off

    def __post_init__(self):
        validate(self)

    @property
    def entities(self) -> tuple[Entity, ...]:
        return self.fixtures + self.objects

    def entity(self, name: str) -> Entity:
        for e in self.entities:
            if e.name == name:
                return e
        raise KeyError(name)


def placements(goal: tuple[Atom, ...] | list[Atom]) -> dict[str, list[Atom]]:
    """The On / In atoms of a goal grouped by their target, in goal order (a target with several
    objects holds them side by side: the scene pairs their contacts, the expert lays out the row)."""
    out: dict[str, list[Atom]] = {}
    for atom in goal:
        if atom.predicate in ("On", "In"):
            out.setdefault(atom.args[1], []).append(atom)
    return out


def support_height(task: Task, entity: Entity) -> float:
    """Height above the table top of the surface ``entity`` starts on: its support fixture's top, 0 on the table."""
    if entity.support is None:
        return 0.0
    return categories.FIXTURES[task.entity(entity.support).category].top_height


def region_distance(a: Entity, b: Entity) -> float:
    """Closest distance between two entities' placement regions (0 where they overlap)."""
    return _box_distance(a.region, b.region)


def _box_distance(a: Region, b: Region) -> float:
    dx = max(0.0, max(a.x[0], b.x[0]) - min(a.x[1], b.x[1]))
    dy = max(0.0, max(a.y[0], b.y[0]) - min(a.y[1], b.y[1]))
    return math.hypot(dx, dy)


def _circles(e: Entity) -> list[tuple[Region, float]]:
    """An entity's bounding circles as (region of their centres, radius): an off-centre circle turned by
    the entity's yaw where that is fixed, else taken about the origin with its reach added."""
    out = []
    yaw = e.region.yaw[0]
    for x, y, r in categories.footprint_circles(categories.lookup(e.category)):
        if (x, y) == (0.0, 0.0) or e.region.yaw[1] != yaw:
            out.append((e.region, r + math.hypot(x, y)))
            continue
        dx, dy = math.cos(yaw) * x - math.sin(yaw) * y, math.sin(yaw) * x + math.cos(yaw) * y
        out.append((Region((e.region.x[0] + dx, e.region.x[1] + dx), (e.region.y[0] + dy, e.region.y[1] + dy)), r))
    return out


def footprint_gap(a: Entity, b: Entity) -> float:
    """Closest distance between two entities' footprints (their categories' bounding circles) anywhere in
    their placement regions; < 0 where they may overlap."""
    return min(_box_distance(ra, rb) - r1 - r2 for ra, r1 in _circles(a) for rb, r2 in _circles(b))


def _check_range(task: str, field: str, lo_hi, limit: float | None) -> None:
    if len(lo_hi) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in lo_hi):
        raise TaskSpecError(task, field, f"expected a (low, high) pair of finite numbers, got {lo_hi!r}")
    lo, hi = lo_hi
    if lo > hi:
        raise TaskSpecError(task, field, f"empty range: low {lo} > high {hi}")
    if limit is not None and (lo < -limit or hi > limit):
        raise TaskSpecError(task, field, f"range {lo_hi} leaves the table (|value| <= {limit} m)")


def validate(task: Task) -> None:
    """Raise :class:`TaskSpecError` naming the task and field of the first problem found."""
    name = task.name
    if not name or not isinstance(name, str):
        raise TaskSpecError(str(name), "name", "a task needs a non-empty name")
    for field in ("scene", "language"):
        if not isinstance(getattr(task, field), str) or not getattr(task, field):
            raise TaskSpecError(name, field, "must be a non-empty string")
    if not isinstance(task.max_steps, int) or task.max_steps <= 0:
        raise TaskSpecError(name, "max_steps", f"must be a positive integer, got {task.max_steps!r}")
    seen: set[str] = set()
    for kind, group, table in (
        ("objects", task.objects, categories.OBJECTS),
        ("fixtures", task.fixtures, categories.FIXTURES),
    ):
        for i, e in enumerate(group):
            where = f"{kind}[{i}]"
            if not isinstance(e, Entity):
                raise TaskSpecError(name, where, f"expected an Entity, got {type(e).__name__}")
            if e.name in seen:
                raise TaskSpecError(name, f"{where}.name", f"duplicate entity name {e.name!r}")
            seen.add(e.name)
            if e.category not in table:
                raise TaskSpecError(
                    name, f"{where}.category",
                    f"unknown {kind[:-1]} category {e.category!r}; known: {sorted(table)}",
                )
            if not isinstance(e.region, Region):
                raise TaskSpecError(name, f"{where}.region", "expected a Region")
            _check_range(name, f"{where}.region.x", e.region.x, TABLE_HALF_EXTENT[0])
            _check_range(name, f"{where}.region.y", e.region.y, TABLE_HALF_EXTENT[1])
            _check_range(name, f"{where}.region.yaw", e.region.yaw, None)
            if e.joint_init is not None:
                spec = table[e.category]
                joint = getattr(spec, "joint", None)
                if joint is None:
                    raise TaskSpecError(name, f"{where}.joint_init", f"{e.category!r} has no joint")
                lo, hi = joint.range
                if not lo <= e.joint_init <= hi:
                    raise TaskSpecError(
                        name, f"{where}.joint_init", f"{e.joint_init} outside the joint range {joint.range}"
                    )
    for i, e in enumerate(task.objects):
        _check_support(task, f"objects[{i}].support", e)
    for i, e in enumerate(task.fixtures):
        if e.support is not None:
            raise TaskSpecError(name, f"fixtures[{i}].support", "fixtures stand on the table")
    if not task.goal:
        raise TaskSpecError(name, "goal", "a goal needs at least one predicate")
    for i, atom in enumerate(task.goal):
        where = f"goal[{i}]"
        if not isinstance(atom, Atom) or atom.predicate not in PREDICATES:
            raise TaskSpecError(name, where, f"unknown predicate {getattr(atom, 'predicate', atom)!r}; known: {PREDICATES}")
        if len(atom.args) != PREDICATE_ARITY[atom.predicate]:
            raise TaskSpecError(
                name, where, f"{atom.predicate} takes {PREDICATE_ARITY[atom.predicate]} arguments, got {atom.args}"
            )
        for arg in atom.args:
            if arg not in seen:
                raise TaskSpecError(name, where, f"{arg!r} is not an object or fixture of the task")
        _check_atom_types(task, where, atom)
    _check_overlaps(task)


def _check_support(task: Task, where: str, e: Entity) -> None:
    """An object's initial support is a fixture of the task with a top to stand on (not a drawer or an area)."""
    if e.support is None:
        return
    spec = next((categories.FIXTURES[f.category] for f in task.fixtures if f.name == e.support), None)
    if spec is None:
        raise TaskSpecError(task.name, where, f"{e.support!r} is not a fixture of the task")
    if not spec.support or spec.area or spec.part:
        raise TaskSpecError(task.name, where, f"{e.support!r} ({spec.name}) has no top to start on")


def _check_atom_types(task: Task, where: str, atom: Atom) -> None:
    """Each predicate applies only to entities that have the property it tests."""
    kinds = {e.name: categories.lookup(e.category) for e in task.entities}
    p, args = atom.predicate, atom.args
    if p in ("On", "In"):
        if not isinstance(kinds[args[0]], categories.ObjectCategory):
            raise TaskSpecError(task.name, where, f"{p} moves an object, {args[0]!r} is a fixture")
        target = kinds[args[1]]
        role = "support" if p == "On" else "container"
        if not getattr(target, role, False):
            raise TaskSpecError(task.name, where, f"{args[1]!r} ({target.name}) is not a {role}")
    else:
        spec = kinds[args[0]]
        joint = getattr(spec, "joint", None)
        wanted = "slide_or_hinge" if p in ("Open", "Close") else "knob"
        if joint is None or (wanted == "knob") != (joint.role == "knob"):
            raise TaskSpecError(task.name, where, f"{p} needs a {'knob' if wanted == 'knob' else 'door or drawer'}; {args[0]!r} has none")


def _check_overlaps(task: Task) -> None:
    """Regions whose worst-case footprints intersect could spawn interpenetrating bodies."""
    ents = task.entities
    for i in range(len(ents)):
        for j in range(i + 1, len(ents)):
            a, b = ents[i], ents[j]
            if categories.is_area(a.category) or categories.is_area(b.category):
                continue  # an area is a box on the table, not a body: objects may start inside it
            if categories.is_part(a.category) or categories.is_part(b.category):
                continue  # a drawer lies within its cabinet's footprint
            if a.support == b.name or b.support == a.name:
                continue  # an object on a fixture's top stands within its footprint
            gap = footprint_gap(a, b)
            if gap < 0.0:
                raise TaskSpecError(
                    task.name, f"{b.name}.region",
                    f"placement region can overlap {a.name!r} (bounding circles {-gap:.3f} m too close)",
                )
