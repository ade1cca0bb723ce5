"""LIBERO BDDL task files -> :class:`sva_jax.suite.Task`.

:func:`parse` reads what a ``.bddl`` file says into a :class:`BDDLProblem`
(no interpretation); :func:`to_task` maps it onto our tabletop. Two kinds of
error, both naming the file and the field:

* :class:`BDDLError`: the file is malformed (a missing section, a bad
  ``:ranges``, an unknown predicate, an undeclared name);
* :class:`UnsupportedTask`: the file is well formed but asks for something our
  simulator cannot express (a category with no proxy, a region of a fixture
  that is not modelled). No goal atom is ever dropped.

A goal On a region of the table ("to the right of the plate") targets an
area entity named like the region (category ``table_area``: no geoms, its box
is the region's ``:ranges``). A stack (On an object that is itself placed) is
solved bottom first by the expert. A region that is a part of a fixture with
its own joint or box (a cabinet's drawer, a caddy's compartment, a shelf's layer;
:data:`PARTS`) is an entity of its own named like the region
(``wooden_cabinet_1_top_region``), standing where its fixture stands.

Frames. LIBERO samples a region ``(:ranges ((x_min y_min x_max y_max)))``
relative to the workspace offset, which for its kitchen table is (0, 0, 0.90):
the centre of the table top, x pointing away from the robot towards the
agentview camera, y to the robot's left, yaw about z (LIBERO's
``libero_kitchen_tabletop_manipulation.py``; its agentview camera sits at
x = +0.66, looking back at the robot, whose base is at x = -0.66). Our table
is centred on the world origin with its top at ``scene.TABLE_Z`` = 0.90, the
same axes, and the same agentview orientation (``sim/camera.py``, camera at
x = +0.59, robot base at x = -0.50), so x/y ranges and yaw ranges pass through
unchanged. ``tiny.py`` follows the same convention (e.g. its stove at +y, its
cabinet at -y, as in LIBERO's KITCHEN scenes); it only pulls its layout
towards the robot by hand. What differs is a model's own front: LIBERO's
wooden cabinet faces +x at yaw 0 and its files turn it by pi to face the
robot, while our cabinet proxies face the robot (-x) at yaw 0, hence
:data:`YAW_OFFSET` (found when the expert failed to close a drawer that faced
away from it).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

from sva_jax.suite import categories
from sva_jax.suite.task import Atom, Entity, Region, Task, TaskSpecError, footprint_gap, placements


class BDDLError(ValueError):
    """A malformed BDDL file."""

    def __init__(self, file: str, field: str, message: str):
        super().__init__(f"{file}: ({field}) {message}")
        self.file, self.field, self.reason = file, field, message


class UnsupportedTask(ValueError):
    """A well-formed BDDL task that our simulator cannot express."""

    def __init__(self, file: str, field: str, reason: str):
        super().__init__(f"{file}: ({field}) {reason}")
        self.file, self.field, self.reason = file, field, reason


# ------------------------------------------------------------------ the file
# LIBERO's predicate vocabulary (case-insensitive in LIBERO) -> arity.
BDDL_PREDICATES = {"on": 2, "in": 2, "up": 1, "open": 1, "close": 1, "turnon": 1, "turnoff": 1}
SECTIONS = (":domain", ":language", ":regions", ":fixtures", ":objects", ":obj_of_interest", ":init", ":goal")
REQUIRED = (":language", ":fixtures", ":objects", ":init", ":goal")


@dataclasses.dataclass
class BDDLRegion:
    name: str  # as declared, e.g. "flat_stove_init_region"
    target: str  # the table or entity it belongs to, e.g. "kitchen_table"
    ranges: tuple[tuple[float, float, float, float], ...] = ()  # (x_min, y_min, x_max, y_max) each
    yaw: tuple[tuple[float, float], ...] = ()  # (low, high) each

    @property
    def full_name(self) -> str:
        """The name atoms use: target + "_" + name (LIBERO's rule)."""
        return f"{self.target}_{self.name}"


@dataclasses.dataclass
class BDDLProblem:
    """What a BDDL file says, uninterpreted (goal = the atoms of its conjunction)."""

    file: str  # base name, for messages
    problem: str
    domain: str
    language: str
    regions: dict[str, BDDLRegion]  # by full name
    fixtures: dict[str, str]  # instance -> LIBERO category
    objects: dict[str, str]
    obj_of_interest: tuple[str, ...]
    init: tuple[tuple[str, ...], ...]  # (predicate, *args), predicate as written
    goal: tuple[tuple[str, ...], ...]


def _tokens(text: str) -> list[str]:
    text = re.sub(r";[^\n]*", "", text)  # comments
    return re.findall(r"\(|\)|[^\s()]+", text)


def _sexpr(tokens: list[str], file: str):
    """Nested lists from tokens; the whole file must be one expression."""
    stack: list[list] = [[]]
    for tok in tokens:
        if tok == "(":
            stack.append([])
        elif tok == ")":
            if len(stack) == 1:
                raise BDDLError(file, "syntax", "unbalanced ')'")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok)
    if len(stack) != 1:
        raise BDDLError(file, "syntax", f"{len(stack) - 1} unclosed '('")
    if len(stack[0]) != 1 or not isinstance(stack[0][0], list) or stack[0][0][:1] != ["define"]:
        raise BDDLError(file, "syntax", "expected one (define (problem ...) ...) expression")
    return stack[0][0]


def _typed_names(items: list, file: str, field: str) -> dict[str, str]:
    """``a b - cat c - cat2`` -> {a: cat, b: cat, c: cat2}."""
    out: dict[str, str] = {}
    pending: list[str] = []
    i = 0
    while i < len(items):
        tok = items[i]
        if not isinstance(tok, str):
            raise BDDLError(file, field, f"unexpected list {tok!r}")
        if tok == "-":
            if not pending or i + 1 >= len(items) or not isinstance(items[i + 1], str):
                raise BDDLError(file, field, "'-' needs names before it and a category after it")
            for n in pending:
                if n in out:
                    raise BDDLError(file, field, f"{n} declared twice")
                out[n] = items[i + 1]
            pending = []
            i += 2
            continue
        pending.append(tok)
        i += 1
    if pending:
        raise BDDLError(file, field, f"{' '.join(pending)}: no category (expected 'name - category')")
    return out


def _numbers(block, n: int) -> tuple[tuple[float, ...], ...]:
    """``((a b c d) ...)`` -> tuples of n floats; ValueError says what is wrong."""
    if len(block) != 1 or not isinstance(block[0], list) or not block[0]:
        raise ValueError(f"expected ((n1 .. n{n}) ...), got {block!r}")
    rows = []
    for row in block[0]:
        try:
            if not isinstance(row, list) or len(row) != n:
                raise ValueError
            vals = tuple(float(v) for v in row)
        except (TypeError, ValueError):
            raise ValueError(f"needs {n} numbers, got {row!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"needs {n} finite numbers, got {row!r}")
        rows.append(vals)
    return tuple(rows)


def _region(decl, file: str) -> BDDLRegion:
    if not isinstance(decl, list) or not decl or not isinstance(decl[0], str):
        raise BDDLError(file, ":regions", f"expected (name (:target ...) ...), got {decl!r}")
    name = decl[0]
    props: dict[str, list] = {}
    for prop in decl[1:]:
        if not isinstance(prop, list) or not prop or not isinstance(prop[0], str) or not prop[0].startswith(":"):
            raise BDDLError(file, ":regions", f"{name}: expected (:property ...), got {prop!r}")
        props[prop[0]] = prop[1:]
    if ":target" not in props or len(props[":target"]) != 1 or not isinstance(props[":target"][0], str):
        raise BDDLError(file, ":regions", f"{name}: needs (:target NAME)")
    values = {}
    for key, n in ((":ranges", 4), (":yaw_rotation", 2)):
        try:
            values[key] = _numbers(props[key], n) if key in props else ()
        except ValueError as e:
            raise BDDLError(file, ":regions", f"{name}: {key} {e}") from None
    for x0, y0, x1, y1 in values[":ranges"]:
        if x1 < x0 or y1 < y0:
            raise BDDLError(file, ":regions", f"{name}: :ranges must be (x_min y_min x_max y_max), got {(x0, y0, x1, y1)}")
    return BDDLRegion(name=name, target=props[":target"][0], ranges=values[":ranges"], yaw=values[":yaw_rotation"])


def _atom(expr, file: str, field: str) -> tuple[str, ...]:
    if not isinstance(expr, list) or not expr or not all(isinstance(t, str) for t in expr):
        raise BDDLError(file, field, f"expected (Predicate arg ...), got {expr!r}")
    pred = expr[0].lower()
    if pred not in BDDL_PREDICATES:
        raise BDDLError(file, field, f"unknown predicate {expr[0]!r}; known: {sorted(BDDL_PREDICATES)}")
    if len(expr) - 1 != BDDL_PREDICATES[pred]:
        raise BDDLError(file, field, f"{expr[0]} takes {BDDL_PREDICATES[pred]} arguments, got {expr[1:]}")
    return tuple(expr)


def parse(path: str | os.PathLike) -> BDDLProblem:
    """Read a LIBERO ``.bddl`` file; :class:`BDDLError` names the file and field of a problem."""
    file = os.path.basename(os.fspath(path))
    with open(path) as f:
        expr = _sexpr(_tokens(f.read()), file)
    problem = ""
    sections: dict[str, list] = {}
    for item in expr[1:]:
        if not isinstance(item, list) or not item or not isinstance(item[0], str):
            raise BDDLError(file, "define", f"expected a (:section ...), got {item!r}")
        key = item[0].lower()
        if key == "problem":
            problem = " ".join(t for t in item[1:] if isinstance(t, str))
            continue
        if key not in SECTIONS:
            raise BDDLError(file, key, f"unknown section; known: {SECTIONS}")
        if key in sections:
            raise BDDLError(file, key, "appears twice")
        sections[key] = item[1:]
    for key in REQUIRED:
        if key not in sections:
            raise BDDLError(file, key, "missing")

    language = " ".join(t for t in sections[":language"] if isinstance(t, str))
    if not language or len(language.split()) != len(sections[":language"]):
        raise BDDLError(file, ":language", "expected plain words")
    regions = {}
    for decl in sections.get(":regions", []):
        r = _region(decl, file)
        if r.full_name in regions:
            raise BDDLError(file, ":regions", f"{r.name} (target {r.target}) declared twice")
        regions[r.full_name] = r
    fixtures = _typed_names(sections[":fixtures"], file, ":fixtures")
    objects = _typed_names(sections[":objects"], file, ":objects")
    both = set(fixtures) & set(objects)
    if both:
        raise BDDLError(file, ":objects", f"{sorted(both)} also declared as fixtures")
    known = set(fixtures) | set(objects) | set(regions)
    for r in regions.values():
        if r.target not in fixtures and r.target not in objects:
            raise BDDLError(file, ":regions", f"{r.name}: target {r.target!r} is not a declared fixture or object")
    interest = tuple(sections.get(":obj_of_interest", []))
    for n in interest:
        if not isinstance(n, str) or n not in known:
            raise BDDLError(file, ":obj_of_interest", f"{n!r} is not declared")

    def atoms(field: str, exprs) -> tuple[tuple[str, ...], ...]:
        out = tuple(_atom(e, file, field) for e in exprs)
        for a in out:
            for arg in a[1:]:
                if arg not in known:
                    raise BDDLError(file, field, f"{' '.join(a)}: {arg!r} is not a declared fixture, object or region")
        return out

    init = atoms(":init", sections[":init"])
    goal_items = sections[":goal"]
    if len(goal_items) != 1 or not isinstance(goal_items[0], list) or not goal_items[0]:
        raise BDDLError(file, ":goal", "expected one (And ...) or one atom")
    head = goal_items[0][0]
    if isinstance(head, str) and head.lower() == "and":
        conj = goal_items[0][1:]
    elif isinstance(head, str) and head.lower() in ("or", "not", "sequence"):
        raise UnsupportedTask(file, ":goal", f"({head} ...) goals are not modelled; goals are conjunctions")
    else:
        conj = goal_items
    goal = atoms(":goal", conj)
    if not goal:
        raise BDDLError(file, ":goal", "empty conjunction")
    return BDDLProblem(
        file=file, problem=problem, domain=" ".join(t for t in sections.get(":domain", []) if isinstance(t, str)),
        language=language, regions=regions, fixtures=fixtures, objects=objects, obj_of_interest=interest,
        init=init, goal=goal,
    )


# ------------------------------------------------------------- the mapping
# LIBERO's workspaces: the table itself, not an entity of ours.
TABLES = ("kitchen_table", "living_room_table", "study_table")

# LIBERO category -> our proxy category (sva_jax.suite.categories). Same name where we
# added the proxy for LIBERO; a category missing here has no proxy.
PROXY = {
    name: name
    for name in (
        "akita_black_bowl", "white_bowl", "plate", "basket", "butter", "cream_cheese", "alphabet_soup",
        "tomato_sauce", "ketchup", "milk", "orange_juice", "chocolate_pudding", "new_salad_dressing",
        "porcelain_mug", "red_coffee_mug", "white_yellow_mug", "wooden_tray", "moka_pot", "chefmate_8_frypan",
        "flat_stove", "wooden_two_layer_shelf", "black_book", "yellow_book",
        "microwave", "wine_rack", "desk_caddy", "wine_bottle",
    )
}
PROXY.update({"wooden_cabinet": "wooden_cabinet3", "white_cabinet": "white_cabinet3"})  # three drawers each
# Categories we know we cannot model, with the reason (better than "unknown").
NOT_MODELLED: dict[str, str] = {}

# Yaw of our proxy = LIBERO yaw + offset (radians), for proxies whose front differs.
# LIBERO's wooden cabinet faces +x at yaw 0 (its files turn it by pi); its white cabinet
# faces the robot at yaw 0 already (its files leave it at 0), like our proxies.
YAW_OFFSET = {"wooden_cabinet3": -math.pi}

# A LIBERO region of an entity (by region name) -> what it is on our proxy:
#   "support": On X <region> means On X <entity>;  "container": In X <region> means In X <entity>;
#   "part": the region is a part of the proxy that is an entity of its own, named like the region
#   (PARTS: a cabinet's drawer, which Open / Close act on and things go In; a caddy's compartment;
#   a shelf's layer: LIBERO's "top_region" is the upper layer inside, its "top_side" the top board).
# Region names of a proxy missing here are unsupported, with the reason in REGION_UNSUPPORTED.
PARTS = {
    cabinet: {f"{level}_region": f"{cabinet}_{level}_drawer" for level in categories.CABINET3_SLOTS}
    for cabinet in ("wooden_cabinet3", "white_cabinet3")
}
PARTS["wooden_two_layer_shelf"] = {f"{lv}_region": f"wooden_two_layer_shelf_{lv}_layer" for lv in categories.SHELF_LAYERS}
PARTS["desk_caddy"] = {f"{side}_contain_region": f"desk_caddy_{side}_compartment" for side in categories.CADDY_COMPARTMENTS}
_CABINET_REGIONS = {"top_side": "support", **{r: "part" for r in PARTS["wooden_cabinet3"]}}
REGION_ROLES = {
    "flat_stove": {"cook_region": "support"},
    "basket": {"contain_region": "container"},
    "wooden_tray": {"contain_region": "container"},
    "plate": {},
    "wooden_cabinet3": _CABINET_REGIONS,
    "white_cabinet3": _CABINET_REGIONS,
    "wooden_two_layer_shelf": {"top_side": "support", **{r: "part" for r in PARTS["wooden_two_layer_shelf"]}},
    "microwave": {"top_side": "support", "heating_region": "container"}, "wine_rack": {"top_region": "support"}, "desk_caddy": {r: "part" for r in PARTS["desk_caddy"]},
}
REGION_UNSUPPORTED: dict[tuple[str, str], str] = {}

# An object that starts On a fixture's top (LIBERO's "microwave_1_top_side", a region without
# :ranges) is placed uniformly in a square about the fixture's centre, of this fraction of the
# fixture's support radius each way (so On the fixture holds at the start).
SUPPORT_START_HALF = 0.5

# LIBERO predicate -> ours.
PREDICATE = {"on": "On", "in": "In", "open": "Open", "close": "Close", "turnon": "TurnOn", "turnoff": "TurnOff"}


def _articulated_on(joint: categories.Joint) -> float:
    """Initial value for an init atom that starts a joint open / on: midway between the
    Open / TurnOn threshold and the joint's upper limit (clearly open, off the end stop)."""
    return 0.5 * (joint.on_threshold + joint.range[1])


def _gap(a: Entity, b: Entity) -> float:
    """Closest distance between two entities' footprints in their regions (< 0: may overlap)."""
    return footprint_gap(a, b)


def _scaled(e: Entity, s: float) -> Entity:
    (cx, cy), hx, hy = e.region.center, 0.5 * (e.region.x[1] - e.region.x[0]), 0.5 * (e.region.y[1] - e.region.y[0])
    return dataclasses.replace(e, region=dataclasses.replace(e.region, x=(cx - s * hx, cx + s * hx), y=(cy - s * hy, cy + s * hy)))


def _shrink_to_clear(fixtures: tuple[Entity, ...], objects: tuple[Entity, ...]) -> tuple[Entity, ...]:
    """Shrink object placement regions about their centres until bounding radii cannot overlap.

    LIBERO samples with rejection (its regions may overlap); we sample every object
    independently, so :func:`sva_jax.suite.task.validate` demands worst-case clearance. Where
    LIBERO's regions are too close for our bounding radii, the regions of the two objects
    shrink (in steps of 10 %, at worst to their centres); if even the centres are too close
    the task stays invalid and ``validate`` names the pair.
    """
    objs = list(objects)
    # an area has nothing to clear, a drawer lies within its cabinet's footprint
    bodies = [f for f in fixtures if not (categories.is_area(f.category) or categories.is_part(f.category))]
    for i in range(len(objs)):
        for other in bodies + objs[:i]:
            if objs[i].support == other.name:
                continue  # it stands on the fixture's top
            j = objs.index(other) if other in objs else None
            for s in [1.0 - 0.1 * k for k in range(11)]:
                a = _scaled(objs[i], s)
                b = _scaled(other, s) if j is not None else other
                if _gap(a, b) >= 0.0:
                    objs[i] = a
                    if j is not None:
                        objs[j] = b
                    break
    return tuple(objs)


def _start_support(problem: BDDLProblem, proxy: dict[str, str], resolve, args, text: str, placed: set[str]) -> str:
    """The fixture an ``(On obj fixture_region)`` init atom starts ``obj`` on (a support region of a
    fixture that stands on the table: its top); UnsupportedTask names what else it is."""
    obj, region = args
    file = problem.file
    if obj not in problem.objects or obj not in proxy:
        raise UnsupportedTask(file, ":init", f"{text}: only objects start on a fixture's top")
    if obj in placed:
        raise UnsupportedTask(file, ":init", f"{text}: {obj} is placed twice")
    target, role = resolve(region, ":init", text)
    if role != "support" or target not in problem.fixtures:
        raise UnsupportedTask(file, ":init", f"{text}: an object starts on the table or a fixture's top, "
                              f"{region} is a {role} of {'an object' if target in problem.objects else target}")
    return target


def _support_region(problem: BDDLProblem, category: str, fixture_region: Region | None, fixture: str) -> Region:
    """Where an object that starts on ``fixture``'s top is sampled: a square about the fixture's
    centre (:data:`SUPPORT_START_HALF` of its support radius each way), yaw 0."""
    if fixture_region is None:
        raise UnsupportedTask(problem.file, ":init", f"{fixture} has no (On {fixture} <table region>) placement")
    half = SUPPORT_START_HALF * categories.FIXTURES[category].support_radius
    cx, cy = fixture_region.center
    return Region((cx - half, cx + half), (cy - half, cy + half))


def split_name(file: str) -> tuple[str, str]:
    """``KITCHEN_SCENE3_turn_on_the_stove.bddl`` -> (``KITCHEN_SCENE3``, ``turn_on_the_stove``)."""
    stem = os.path.splitext(os.path.basename(file))[0]
    m = re.match(r"^([A-Z][A-Z_]*_SCENE\d+)_(.+)$", stem)
    if not m:
        raise BDDLError(file, "file name", "expected SCENE_PREFIX_instruction.bddl, e.g. KITCHEN_SCENE3_turn_on_the_stove.bddl")
    return m.group(1), m.group(2)


def to_task(problem: BDDLProblem, max_steps: int = 300) -> Task:
    """Our :class:`Task` for a parsed file; :class:`UnsupportedTask` says what cannot be expressed."""
    file = problem.file
    scene, _ = split_name(file)
    name = os.path.splitext(file)[0]

    # Entity categories.
    proxy: dict[str, str] = {}
    for field, group, table in ((":fixtures", problem.fixtures, categories.FIXTURES),
                                (":objects", problem.objects, categories.OBJECTS)):
        for inst, cat in group.items():
            if cat in TABLES:
                if field != ":fixtures":
                    raise UnsupportedTask(file, field, f"{inst}: a table ({cat}) must be a fixture")
                continue
            if cat in NOT_MODELLED:
                raise UnsupportedTask(file, field, f"{inst}: {NOT_MODELLED[cat]} (category {cat!r})")
            if cat not in PROXY:
                kind = "fixture" if field == ":fixtures" else "object"
                raise UnsupportedTask(file, field, f"{inst}: unknown {kind} category {cat!r}")
            if PROXY[cat] not in table:
                kind = "fixture" if field == ":fixtures" else "object"
                raise UnsupportedTask(file, field, f"{inst}: our proxy {PROXY[cat]!r} is not a {kind}")
            proxy[inst] = PROXY[cat]
    parts: dict[str, list[str]] = {}  # fixture -> its part entities (named like LIBERO's regions)
    for inst in problem.fixtures:
        for region, part_cat in PARTS.get(proxy.get(inst, ""), {}).items():
            parts.setdefault(inst, []).append(f"{inst}_{region}")
            proxy[f"{inst}_{region}"] = part_cat

    def is_table(inst: str) -> bool:
        return problem.fixtures.get(inst) in TABLES

    def resolve(region_name: str, field: str, atom: str) -> tuple[str, str]:
        """A region argument -> (entity, role); a "part" region is an entity of its own."""
        r = problem.regions[region_name]
        if is_table(r.target):
            raise UnsupportedTask(file, field, f"{atom}: placing at a table region ({region_name}) has no predicate here")
        cat = proxy[r.target]
        role = REGION_ROLES.get(cat, {}).get(r.name)
        if role is None:
            reason = REGION_UNSUPPORTED.get((cat, r.name), f"region {r.name!r} of a {cat} is not modelled")
            raise UnsupportedTask(file, field, f"{region_name}: {reason}")
        return (region_name if role == "part" else r.target), role

    # Placement regions and initial joint values from :init.
    regions: dict[str, Region] = {}
    joint_init: dict[str, float] = {}
    supports: dict[str, str] = {}  # object -> the fixture whose top it starts on
    for atom in problem.init:
        pred, args = atom[0].lower(), atom[1:]
        text = f"({' '.join(atom)})"
        if pred == "on" and args[1] in problem.regions and is_table(problem.regions[args[1]].target):
            ent, r = args[0], problem.regions[args[1]]
            if ent not in proxy:
                raise UnsupportedTask(file, ":init", f"{text}: {ent} is not an object or fixture")
            if ent in regions or ent in supports:
                raise UnsupportedTask(file, ":init", f"{text}: {ent} is placed twice")
            if len(r.ranges) != 1:
                raise UnsupportedTask(file, ":init", f"{text}: {r.name} needs exactly one :ranges box, has {len(r.ranges)}")
            if len(r.yaw) > 1:
                raise UnsupportedTask(file, ":init", f"{text}: {r.name} has {len(r.yaw)} yaw ranges, we sample one")
            x0, y0, x1, y1 = r.ranges[0]
            yaw = r.yaw[0] if r.yaw else (0.0, 0.0)
            off = YAW_OFFSET.get(proxy[ent], 0.0)
            regions[ent] = Region((x0, x1), (y0, y1), (yaw[0] + off, yaw[1] + off))
        elif pred == "on" and args[1] in problem.regions:
            supports[args[0]] = _start_support(problem, proxy, resolve, args, text, placed=set(regions) | set(supports))
        elif pred in ("open", "close", "turnon", "turnoff"):
            ent = args[0]
            if ent in problem.regions:
                ent, role = resolve(ent, ":init", text)
                if role != "part":
                    raise UnsupportedTask(file, ":init", f"{text}: {args[0]} is not an articulation")
            if ent not in proxy or proxy[ent] not in categories.FIXTURES or categories.FIXTURES[proxy[ent]].joint is None:
                raise UnsupportedTask(file, ":init", f"{text}: {ent} has no articulation in our proxy")
            joint = categories.FIXTURES[proxy[ent]].joint
            want = "knob" if pred in ("turnon", "turnoff") else "drawer"
            if (joint.role == "knob") != (want == "knob"):
                raise UnsupportedTask(file, ":init", f"{text}: {ent}'s articulation is a {joint.role}")
            joint_init[ent] = _articulated_on(joint) if pred in ("open", "turnon") else joint.default
        else:
            raise UnsupportedTask(file, ":init", f"{text}: only placements on the table or a fixture's top and "
                                  f"joint states are modelled")
    for obj, fixture in supports.items():  # after the loop: the fixture may be placed after what stands on it
        regions[obj] = _support_region(problem, proxy[fixture], regions.get(fixture), fixture)
    for inst, names in parts.items():  # a part stands where its fixture stands
        for n in names:
            if inst in regions:
                regions[n] = regions[inst]
    for ent in proxy:
        if ent not in regions:
            raise UnsupportedTask(file, ":init", f"{ent} has no (On {ent} <table region>) placement")

    # Goal atoms, with region arguments mapped to the entities they belong to; a region of the
    # table becomes an area entity of its own (categories.TABLE_AREA) named like the region.
    goal: list[Atom] = []
    areas: dict[str, Entity] = {}
    for atom in problem.goal:
        pred, args = atom[0].lower(), list(atom[1:])
        text = f"({' '.join(atom)})"
        if pred not in PREDICATE:
            raise UnsupportedTask(file, ":goal", f"{text}: predicate {atom[0]} is not modelled")
        if pred in ("on", "in"):
            if args[0] not in problem.objects:
                raise UnsupportedTask(file, ":goal", f"{text}: {args[0]} is not an object")
            region = problem.regions.get(args[1])
            if region is not None and is_table(region.target):
                if pred != "on":
                    raise UnsupportedTask(file, ":goal", f"{text}: a table region ({args[1]}) takes On, not {atom[0]}")
                if len(region.ranges) != 1:
                    raise UnsupportedTask(file, ":goal", f"{text}: {region.name} needs exactly one :ranges box, "
                                          f"has {len(region.ranges)}")
                x0, y0, x1, y1 = region.ranges[0]
                areas[args[1]] = Entity(args[1], categories.TABLE_AREA, Region((x0, x1), (y0, y1)))
                proxy[args[1]] = categories.TABLE_AREA
            elif args[1] in problem.regions:
                target, role = resolve(args[1], ":goal", text)
                wanted = "support" if pred == "on" else "container"
                if role == "part":  # what the part's own category is checked below
                    role = wanted
                if role != wanted:
                    raise UnsupportedTask(file, ":goal", f"{text}: {args[1]} is a {role}, not a {wanted}")
                args[1] = target
            if is_table(args[1]):
                raise UnsupportedTask(file, ":goal", f"{text}: the table is not an entity here (every object starts on it)")
            spec = categories.lookup(proxy[args[1]])
            role = "support" if pred == "on" else "container"
            if not getattr(spec, role):
                raise UnsupportedTask(file, ":goal", f"{text}: our {spec.name} proxy is not a {role}")
        else:
            if args[0] in problem.regions:
                ent, role = resolve(args[0], ":goal", text)
                if role != "part":
                    raise UnsupportedTask(file, ":goal", f"{text}: {args[0]} is not an articulation")
                args[0] = ent
            spec = categories.lookup(proxy.get(args[0], "")) if args[0] in proxy else None
            joint = getattr(spec, "joint", None)
            want = "knob" if pred in ("turnon", "turnoff") else "drawer"
            if joint is None or (joint.role == "knob") != (want == "knob"):
                raise UnsupportedTask(file, ":goal", f"{text}: {args[0]} has no {want} in our proxy")
        goal.append(Atom(PREDICATE[pred], tuple(args)))
    targets = placements(goal)
    for target, atoms in targets.items():  # several objects, one target: they must fit side by side
        if len(atoms) < 2:
            continue
        names = " and ".join(a.args[0] for a in atoms)
        if len({a.predicate for a in atoms}) > 1:
            raise UnsupportedTask(file, ":goal", f"{names} go both On and In {target}: one row per target is modelled")
        try:
            categories.row_slots(categories.lookup(proxy[target]), atoms[0].predicate,
                                 tuple(categories.OBJECTS[proxy[a.args[0]]] for a in atoms))
        except ValueError as e:
            raise UnsupportedTask(file, ":goal", f"{names} all go {atoms[0].predicate} {target}, but do not fit "
                                  f"side by side: {e}") from None
    moved = {a.args[0]: a.args[1] for a in goal if a.predicate in ("On", "In")}
    for a in goal:  # a stack: the expert moves the lower object first (sim/expert.py), so no cycles
        below, seen = a.args[0], [a.args[0]]
        while below in moved:
            below = moved[below]
            if below in seen:
                raise UnsupportedTask(file, ":goal", f"{' and '.join(seen)}: each is to go on another (a cycle)")
            seen.append(below)
        if a.predicate in ("On", "In") and a.args[0] in targets and len(targets[a.args[0]]) > 1:
            raise UnsupportedTask(file, ":goal", f"{a}: a row on an object that is itself moved is not modelled")

    def entity(inst: str) -> Entity:
        return Entity(inst, proxy[inst], regions[inst], joint_init=joint_init.get(inst), support=supports.get(inst))

    fixtures = tuple(entity(p) for n in problem.fixtures if n in proxy for p in [n] + parts.get(n, []))
    fixtures += tuple(areas.values())
    objects = _shrink_to_clear(fixtures, tuple(entity(n) for n in problem.objects))
    try:
        return Task(name=name, scene=scene, language=problem.language, objects=objects, fixtures=fixtures,
                    goal=tuple(goal), max_steps=max_steps)
    except TaskSpecError as e:  # well formed, but our proxies do not fit LIBERO's layout
        raise UnsupportedTask(file, e.field, str(e).split(": ", 1)[-1]) from e
