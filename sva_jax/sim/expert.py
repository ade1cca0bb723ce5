"""Scripted expert: a jit-able waypoint policy that solves every tiny-suite task.

A task becomes a :class:`Plan`: a fixed-size table of phases. Each phase
names an anchor (a site: an object, a drawer handle, a knob pivot) whose
world position is latched when the phase starts, an offset from it, a
gripper command, a speed limit and a tolerance. The policy moves the TCP
towards ``latched + offset`` with LIBERO-scaled 7-D actions while keeping
the gripper pointing down, and advances when the waypoint is reached (and
the phase's minimum duration has passed) or the phase times out. Because
plans are arrays, worlds with different tasks are one vmapped batch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sva_jax.sim import control as control_lib
from sva_jax.sim import geometry
from sva_jax.sim import scene as scene_lib
from sva_jax.suite import categories
from sva_jax.suite.task import Task, placements

Array = Any

MAX_PHASES = 24  # three pick-and-places, or a knob turn and two pick-and-places
OPEN, CLOSE = -1.0, 1.0


@dataclasses.dataclass(frozen=True)
class Phase:
    anchor: int  # site id whose position is latched at phase entry
    offset: tuple[float, float, float]  # waypoint = latched anchor + offset (world frame)
    grip: float = OPEN
    speed: float = 0.6  # max |action| for the position part
    tol: float = 0.008  # metres
    min_steps: int = 0
    max_steps: int = 60
    align_yaw: bool = False  # take the gripper yaw from the anchor's frame (boxes), else ``yaw``
    yaw: float = 0.0  # gripper yaw when not align_yaw; with long_grasp, the yaw to stay nearest to
    long_grasp: bool = False  # align_yaw with the jaw across the box's long side (its x side if turn = pi/2)
    turn: float = 0.0  # long_grasp: pi/2 if the box's long side is its x side, 0 if its y side
    held: int = -1  # site of the held object: the waypoint's x, y are for it instead of the TCP
    # With ``held``: the point servoed lies this far below the held site along the object's own z axis (a tilted
    # object's bottom centre, which stays where it is set down while the object rights itself), 0: the site
    held_below: float = 0.0
    grasp: tuple[float, float] = (0.0, 0.0)  # a point (x, y) in the anchor's frame, turned by its yaw when latched (a handle)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plan:
    anchor: Array  # (P,) int32
    offset: Array  # (P, 3)
    grip: Array  # (P,)
    speed: Array  # (P,)
    tol: Array  # (P,)
    min_steps: Array  # (P,) int32
    max_steps: Array  # (P,) int32
    align_yaw: Array  # (P,) bool
    yaw: Array  # (P,)
    long_grasp: Array  # (P,) bool
    turn: Array  # (P,)
    held: Array  # (P,) int32, -1 = none
    held_below: Array  # (P,)
    grasp: Array  # (P, 2)
    num_phases: Array  # () int32


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ExpertState:
    phase: Array  # () int32
    t: Array  # () int32, steps spent in the phase
    latched: Array  # (3,)
    latched_yaw: Array  # ()
    entered: Array  # () bool: whether the current phase has latched its anchor


ROW_CLEARANCE = 0.05  # extra height above a target that already holds a row-mate
ENTRY_GAP = 0.015  # a compartment: the held object's bottom stops this far above the rim, to be centred again
# (at most 20 steps: the first runs found a held book creeping down and tilting in the jaw while the arm
# stalled within a few mm of a tighter tolerance)
CARRY_SPEED = 0.4  # a compartment: the speed limit of the carry over it (the first runs found the book swung 15 degrees)
ENTRY_SPEED = 0.15  # a compartment: the speed limit of the way in from there (drift across the way stays small)
GRASP_CLEARANCE = 0.01  # the jaw must open this much wider than what it spans
MAX_GRASP_SPAN = 2 * scene_lib.FINGER_MAX - GRASP_CLEARANCE
# A round object whose region's centre is this close to the robot's base (horizontally) is out of reach
# straight down from above at the usual wrist yaw: over the salad dressing 23-28 cm from the base the elbow
# (joint 4) is at its limit and the TCP stops 2-8 cm short (BUILD_NOTES.md: the expert at 10 initial states).
# It is gripped with the wrist turned to NEAR_BASE_YAW (any yaw grips a round object alike), from which the
# arm reaches the grasp height within a centimetre, coming in sideways along the open jaw (_side_pick).
NEAR_BASE = 0.28
NEAR_BASE_YAW = -2.8  # the jaw's x axis points back towards the robot; joint 7 ends 0.2-0.5 rad from its limit
SIDE_ENTRY = 0.05  # the way in starts this far along the jaw's -x axis (away from the base), at the grasp height


def grasp_span(category: categories.ObjectCategory) -> float:
    """What a top-down grasp of ``category`` spans: at an off-centre grasp point (a pan's handle), the
    y extent of the boxes there (the jaw closes along the body's y); centred, a box too long for the
    jaw (a standing book) is gripped across its short side (:func:`long_grasp`), anything else across
    its widest horizontal extent (the expert turns the jaw only to a box's frame)."""
    if category.grasp_point != (0.0, 0.0):
        return max((2 * category.parts[k].size[1] for k in categories.grasp_parts(category)), default=math.inf)
    hx, hy = categories.half_extents(category)
    return 2 * min(hx, hy) if long_grasp(category) else 2 * max(hx, hy)


def long_grasp(category: categories.ObjectCategory) -> bool:
    """Whether a box's long side does not fit the jaw, so it is always gripped across its short
    side whatever its yaw (``Phase.long_grasp``); other boxes keep the jaw nearest their frame."""
    hx, hy = categories.half_extents(category)
    return any(p.kind == "box" and p.collide for p in category.parts) and 2 * max(hx, hy) > MAX_GRASP_SPAN


def grasp_yaw(task: Task, obj: str, near: float | None = None) -> float | None:
    """The jaw's world yaw at a centred grasp of ``obj`` whose category sets ``grasp_yaw`` (the wine bottle,
    the moka pot: gripped on two faces of their prisms, at the middle of their start yaws), else None (the
    usual grasp: a box in its frame, a round object at yaw 0). Lift and carry turn the jaw back to their own
    yaw, the held object with it. ``near``: a row's slot yaw (:func:`row_slots`, the jaw across the row), for
    which the face grasp nearest it is taken (the faces repeat every 2 pi / sides, so it is at most half a
    face's pitch away; of two as near, the one nearer yaw 0, the wrist's home), unfolded so that the lift's
    turn to the slot yaw is that short way."""
    e = task.entity(obj)
    c = categories.OBJECTS[e.category]
    if not c.grasp_yaw:
        return None
    base = _yaw_of(task, obj) + c.grasp_yaw
    if near is None:
        return _fold(base)
    pitch = 2 * math.pi / next(int(p.size[3]) for p in c.parts if p.kind == "prism" and p.collide)
    k = round((near - base) / pitch)
    return min((base + (k + j) * pitch for j in (-1, 0, 1)), key=lambda y: (round(abs(y - near), 9), abs(y)))


def tapered(category: categories.ObjectCategory) -> bool:
    """Whether ``category`` is a prism narrowing upwards (the moka pot, the bottles): the flat pads touch it only
    at their bottom edge, a pivot below its centre of mass that it tilts about in the jaw (BUILD_NOTES.md: both
    moka pots on the stove)."""
    return any(p.kind == "prism" and p.collide and p.size[1] < p.size[0] for p in category.parts)


def near_base(task: Task, obj: str) -> bool:
    """Whether ``obj`` is round (a prism gripped at its centre: the same grasp at any wrist yaw) and starts
    within ``NEAR_BASE`` of the robot's base, where it is picked from the side (:func:`_side_pick`)."""
    e = task.entity(obj)
    c = categories.OBJECTS[e.category]
    round_ = c.grasp_point == (0.0, 0.0) and all(p.kind == "prism" for p in c.parts if p.collide)
    (x, y), (bx, by) = e.region.center, scene_lib.ROBOT_BASE[:2]
    return round_ and math.hypot(x - bx, y - by) < NEAR_BASE


def _side_pick(o, g: float) -> list[Phase]:
    """The pick of a round object near the robot's base (:func:`near_base`): the wrist at ``NEAR_BASE_YAW``
    down to the grasp height ``SIDE_ENTRY`` beside the object along the jaw's -x axis (away from the
    base), in along that axis between the open fingers, which close on it there, and the lift back out
    along the way in (straight up, the elbow is at its limit again), the wrist turning back to yaw 0 on
    the way. Tolerances of 1 cm: so near the base the arm settles up to 9 mm from a waypoint (DLS with
    the posture pull). Tried and worse (MuJoCo C, 10 states): the lift or the whole carry with the wrist
    still turned (joint 7 at its limit: the lift stalled, the bottle slipped out on the carry)."""
    yaw = NEAR_BASE_YAW
    bx, by = -SIDE_ENTRY * math.cos(yaw), -SIDE_ENTRY * math.sin(yaw)
    return [
        Phase(o.site, (bx, by, g + 0.09), OPEN, speed=1.0, tol=0.012, yaw=yaw),
        Phase(o.site, (bx, by, g), OPEN, speed=0.5, tol=0.01, yaw=yaw),
        Phase(o.site, (0.0, 0.0, g), OPEN, speed=0.3, tol=0.01, min_steps=4, yaw=yaw),
        Phase(o.site, (0.0, 0.0, g), CLOSE, speed=0.3, tol=1.0, min_steps=8, yaw=yaw),
        Phase(o.site, (bx, by, g + 0.14), CLOSE, speed=0.6, tol=0.015),
    ]


def _pick_and_place(scene, obj: str, target: str, into: bool, slot: tuple[float, float, float] | None = None,
                    settle: bool = False, pick_yaw: float | None = None, side: bool = False) -> list[Phase]:
    """Pick ``obj`` and release it On / In ``target``: at the target's centre, or with ``slot`` =
    (dx, dy, yaw) at that world offset with the gripper at that yaw (a row, see :func:`row_slots`):
    the jaw across the row, so that opening it never reaches a neighbour, and a box gripped
    across its long side, so that its short side lies along the row. ``side``: a round object near
    the robot's base, picked from the side (:func:`_side_pick`; without a slot only). ``pick_yaw``: the
    jaw's yaw at the grasp, into a compartment (:func:`compartment_pick_yaw`) or for a category with a
    ``grasp_yaw`` (:func:`grasp_yaw`; in a row, the face grasp nearest the slot's yaw, which the lift turns
    back to)."""
    o, t = scene.entities[obj], scene.entities[target]
    oc, tc = categories.lookup(o.category), categories.lookup(t.category)
    g = oc.grasp_height
    boxy = any(p.kind == "box" for p in oc.parts)
    if into:
        release = tc.rim_height * 0.3 + oc.base_offset + g + 0.01
        above = tc.rim_height + 2 * oc.base_offset + g + 0.05
        # a drawer: carried in over the cabinet's top (``clearance`` above the drawer's floor)
        above = max(above, getattr(tc, "clearance", 0.0) + oc.base_offset + g + 0.03)
    else:
        release, above = _on_heights(oc, tc)
    if slot is None:
        hx, hy = categories.half_extents(oc)
        pick = dict(align_yaw=boxy)
        if long_grasp(oc):  # the jaw (the gripper's y) across the box's thickness: turn 0 if its long side is x
            pick = dict(align_yaw=True, long_grasp=True, turn=0.0 if hx >= hy else 0.5 * math.pi)
        if pick_yaw is not None:  # a prism gripped on two faces (grasp_yaw)
            pick = dict(yaw=pick_yaw)
        lift = _side_pick(o, g) if side else [
            Phase(o.site, (0.0, 0.0, g + 0.09), OPEN, speed=1.0, tol=0.012, **pick),
            Phase(o.site, (0.0, 0.0, g), OPEN, speed=0.5, tol=0.006, **pick),
            Phase(o.site, (0.0, 0.0, g), CLOSE, speed=0.3, tol=1.0, min_steps=8, **pick),
            Phase(o.site, (0.0, 0.0, g + 0.14), CLOSE, speed=0.6, tol=0.015),
        ]
        if getattr(tc, "carry_over", 0.0) and not into:
            return lift + _carry_over(scene, o, t, oc, tc, release)
        return lift + [
            Phase(t.site, (0.0, 0.0, max(above, g + 0.14)), CLOSE, speed=0.8, tol=0.012),
            Phase(t.site, (0.0, 0.0, release), CLOSE, speed=0.4, tol=0.008),
            Phase(t.site, (0.0, 0.0, release), OPEN, speed=0.2, tol=1.0, min_steps=6),
            Phase(t.site, (0.0, 0.0, release + 0.12), OPEN, speed=0.6, tol=0.02),
        ]
    dx, dy, yaw = slot
    hx, hy = categories.half_extents(oc)
    grip = dict(align_yaw=boxy, long_grasp=boxy, turn=0.5 * math.pi if hx >= hy else 0.0, yaw=yaw)
    carry_speed = 0.8
    if pick_yaw is not None and not settle:  # a prism gripped on two faces, the face grasp nearest the row's yaw
        grip["yaw"] = pick_yaw
    if settle and long_grasp(oc):  # into a compartment: the jaw across the book's thickness (compartment_slot)
        grip["turn"] = 0.0 if hx >= hy else 0.5 * math.pi
        if pick_yaw is not None:  # the grasp nearest the book's own start yaw, not the slot's (a quarter turn away: a tie)
            grip["yaw"] = pick_yaw
        carry_speed = CARRY_SPEED  # a fast carry swings the held book about the jaw's axis
    high = max(above + ROW_CLEARANCE, g + 0.14)
    # settle: the held object's centre brought over the slot before going down, and again with its bottom
    # ENTRY_GAP above the rim (a compartment is only 1 cm wider than a book each way; the first runs found
    # books off-centre in the jaw landing on a wall, then books drifting 1.5 cm sideways on the way down)
    entry = tc.rim_height + oc.base_offset + g + ENTRY_GAP
    over = [Phase(t.site, (dx, dy, high), CLOSE, speed=0.3, tol=0.003, min_steps=6, yaw=yaw, held=o.site),
            Phase(t.site, (dx, dy, entry), CLOSE, speed=0.3, tol=0.005, min_steps=6, max_steps=20, yaw=yaw,
                  held=o.site)] if settle else []
    if settle:  # into a compartment: down to 1 cm above its floor (In holds there, the walls keep it upright)
        release = oc.base_offset + g + ENTRY_GAP - 0.005
    return [
        Phase(o.site, (0.0, 0.0, g + 0.09), OPEN, speed=1.0, tol=0.012, **grip),
        Phase(o.site, (0.0, 0.0, g), OPEN, speed=0.5, tol=0.006, **grip),
        Phase(o.site, (0.0, 0.0, g), CLOSE, speed=0.3, tol=1.0, min_steps=8, **grip),
        Phase(o.site, (0.0, 0.0, g + 0.14), CLOSE, speed=0.6, tol=0.015, yaw=yaw),
        Phase(t.site, (dx, dy, high), CLOSE, speed=carry_speed, tol=0.012, yaw=yaw),
        *over,
        # The held object's centre, not the TCP, is brought over the slot (it may sit off-centre in the jaw).
        # A tapered object's bottom centre instead (:func:`tapered`): it hangs tilted and rights itself on it once
        # released, its centre moving over it (the first moka pot of a row settled 1.1-1.5 cm out, off the stove).
        Phase(t.site, (dx, dy, release), CLOSE, speed=ENTRY_SPEED if settle else 0.3, tol=0.004, min_steps=6, yaw=yaw,
              held=o.site, held_below=oc.base_offset if tapered(oc) and not settle else 0.0),
        Phase(t.site, (dx, dy, release), OPEN, speed=0.2, tol=1.0, min_steps=6, yaw=yaw),
        Phase(t.site, (dx, dy, release + 0.12), OPEN, speed=0.6, tol=0.02, yaw=yaw),
    ]


def _carry_over(scene, o, t, oc: categories.ObjectCategory, tc: categories.FixtureCategory,
                release: float) -> list[Phase]:
    """After the lift, On a fixture with ``carry_over`` (the shelf's top, the rack's socket): straight up
    until the object's bottom is ``carry_over`` above the fixture's origin (from the TCP, which the lift
    left ``base_offset + g + 0.14`` above the table), across at that height (slowly: a fast carry swung
    the 22 cm wine bottle 16 degrees in the jaw, and it came down on the socket's wall), its centre held
    over the support's until it hangs still, down, and a short rise after the release (the top of the
    shelf is near the arm's reach)."""
    high = tc.carry_over + oc.base_offset + oc.grasp_height
    lifted = oc.base_offset + oc.grasp_height + 0.14
    return [
        Phase(scene.ee_site, (0.0, 0.0, max(0.0, high - lifted)), CLOSE, speed=0.6, tol=0.015),
        Phase(t.site, (0.0, 0.0, high), CLOSE, speed=0.4, tol=0.012),
        Phase(t.site, (0.0, 0.0, high), CLOSE, speed=0.2, tol=0.004, min_steps=8, held=o.site),
        Phase(t.site, (0.0, 0.0, release), CLOSE, speed=0.3, tol=0.006, min_steps=6, held=o.site),
        Phase(t.site, (0.0, 0.0, release), OPEN, speed=0.2, tol=1.0, min_steps=6),
        Phase(t.site, (0.0, 0.0, release + 0.06), OPEN, speed=0.6, tol=0.02),
    ]


def _pick_at_point(scene, task: Task, obj: str, target: str) -> list[Phase]:
    """Pick ``obj`` at its category's off-centre ``grasp_point`` (a pan's handle: the jaw across it, at
    the object's yaw) and put it On ``target``: carried at that yaw to where the grasp point lies with
    the object's centre over the target's (its yaw as planned), then lowered servoing the held object's
    own centre (it may hang tilted in the jaw) and released there. It is lifted straight up to the
    carrying height first: a wide object swung up and across meets a high target's side (the shelf's top)."""
    o, t = scene.entities[obj], scene.entities[target]
    oc, tc = categories.OBJECTS[o.category], categories.lookup(t.category)
    g, point = oc.grasp_height, oc.grasp_point
    release, above = _on_heights(oc, tc)
    yaw = _yaw_of(task, obj)
    jaw, (px, py) = _fold(yaw), _rot(yaw, *point)
    high = max(above, g + 0.14)  # above the target's site; the object's origin starts base_offset above the table
    return _grip_at_point(o.site, g, jaw, point) + [
        Phase(o.site, (0.0, 0.0, max(g + 0.14, high - oc.base_offset)), CLOSE, speed=0.3, tol=0.015, yaw=jaw, grasp=point),
        Phase(t.site, (px, py, high), CLOSE, speed=0.4, tol=0.012, yaw=jaw),
        Phase(t.site, (0.0, 0.0, release), CLOSE, speed=0.25, tol=0.006, min_steps=6, yaw=jaw, held=o.site),
        Phase(t.site, (0.0, 0.0, release), OPEN, speed=0.2, tol=1.0, min_steps=6, yaw=jaw, held=o.site),
        Phase(t.site, (px, py, release + 0.12), OPEN, speed=0.6, tol=0.02, yaw=jaw),
    ]


def _grip_at_point(site: int, g: float, jaw: float, point: tuple[float, float]) -> list[Phase]:
    """Down to an object's off-centre grasp ``point`` (a pan's handle) with the jaw at ``jaw`` across it
    (along the body's y), and the close: the start of every plan that carries an object by its handle."""
    pick = dict(align_yaw=True, long_grasp=True, turn=0.0, yaw=jaw, grasp=point)
    return [
        Phase(site, (0.0, 0.0, g + 0.09), OPEN, speed=1.0, tol=0.012, **pick),
        Phase(site, (0.0, 0.0, g), OPEN, speed=0.5, tol=0.006, **pick),
        Phase(site, (0.0, 0.0, g), CLOSE, speed=0.3, tol=1.0, min_steps=8, **pick),
    ]


def handled(task: Task, obj: str) -> bool:
    """Whether ``obj`` is gripped at an off-centre grasp point (a pan's handle), not at its centre."""
    return categories.OBJECTS[task.entity(obj).category].grasp_point != (0.0, 0.0)


def _on_heights(oc: categories.ObjectCategory, tc) -> tuple[float, float]:
    """TCP heights above an On target's site: where ``oc`` is released, and the way over to it."""
    g = oc.grasp_height
    return tc.top_height + oc.base_offset + g + 0.012, tc.top_height + 2 * oc.base_offset + g + 0.06


def _fold(angle: float) -> float:
    """An angle modulo pi, in [-pi/2, pi/2) (a parallel jaw is symmetric under a half turn)."""
    return (angle + 0.5 * math.pi) % math.pi - 0.5 * math.pi


def row_slots(task: Task) -> dict[str, tuple[float, float, float]]:
    """Objects that share an On / In target -> (dx, dy, gripper yaw) of their release in the world.

    The row of :func:`sva_jax.suite.categories.row_slots`, in the target frame at the middle of
    its region's yaw range; the gripper yaw puts the jaw across the row. Objects alone on their
    target are absent (they go to its centre)."""
    out: dict[str, tuple[float, float, float]] = {}
    for target, atoms in placements(task.goal).items():
        if len(atoms) < 2:
            continue
        t = task.entity(target)
        angle, centres = categories.row_slots(categories.lookup(t.category), atoms[0].predicate,
                                              tuple(categories.OBJECTS[task.entity(a.args[0]).category] for a in atoms))
        tyaw = 0.5 * (t.region.yaw[0] + t.region.yaw[1])
        c, s = math.cos(tyaw), math.sin(tyaw)
        for a, (x, y) in zip(atoms, centres):
            out[a.args[0]] = (c * x - s * y, s * x + c * y, _fold(tyaw + angle))
    return out


def compartment_slot(task: Task, atom) -> tuple[float, float, float] | None:
    """Where ``atom`` (In a caddy's compartment) releases its object: (0, 0, gripper yaw) at the
    compartment's centre, the yaw putting a standing book with its long side along the compartment.
    Into a compartment the jaw closes across the book's thickness (``_pick_and_place`` with
    ``settle``), so its long side lies along the gripper's yaw (the gripper's x axis); the row
    code's grasp across a box's long side would close the 8 cm jaw on the book's 10 cm (a wedge
    that held only by MJX's soft contact; BUILD_NOTES.md: desk caddy). Of the two such yaws (a
    half turn apart, the same footprint) the one nearer the object's grasp at the middle of its
    start yaws, so that the carry turns it by at most a quarter turn. None for any other atom.
    Drawers are dropped into at their site like any container."""
    if atom.predicate != "In":
        return None
    t = task.entity(atom.args[1])
    c = categories.lookup(t.category)
    if not (getattr(c, "part", False) and c.joint is None and c.container):
        return None
    along = 0.0 if c.inner_half[0] >= c.inner_half[1] else 0.5 * math.pi
    carry = 0.5 * (t.region.yaw[0] + t.region.yaw[1]) + along
    grasp = compartment_pick_yaw(task, atom)
    return (0.0, 0.0, carry + math.pi * round((grasp - carry) / math.pi))


def compartment_pick_yaw(task: Task, atom) -> float:
    """The yaw the jaw is taken nearest at the grasp of what goes In a compartment: the grasp at the
    middle of the object's start yaws (the slot's yaw may be a quarter turn from the book's, a tie
    that the first runs saw broken towards joint 7's limit)."""
    o = task.entity(atom.args[0])
    hx, hy = categories.half_extents(categories.OBJECTS[o.category])
    return 0.5 * (o.region.yaw[0] + o.region.yaw[1]) + (0.0 if hx >= hy else 0.5 * math.pi)


# Compartments the expert does not yet put a book In, by category -> why (libero.expert_limit refuses their
# tasks; measured: BUILD_NOTES.md, desk caddy). None today: the back one, 26 cm from the robot's base, has the
# elbow (joint 4) at its limit with the held book 2.5 cm above the floor, from where it is released (4 / 4).
UNSOLVED_COMPARTMENTS: dict[str, str] = {}


def compartment_limit(task: Task, atom) -> str | None:
    """Why the expert does not put ``atom``'s object In its compartment (None: it does, or not a compartment)."""
    if compartment_slot(task, atom) is None:
        return None
    return UNSOLVED_COMPARTMENTS.get(task.entity(atom.args[1]).category)


def _drawer(scene, fixture: str, open_: bool, start: float = 0.0) -> list[Phase]:
    """Open: hook the gap behind the handle bar and pull. Close: push the bar from the robot's side,
    further where the drawer starts open beyond 14 cm (``start``, its initial opening)."""
    f = scene.entities[fixture]
    h = f.handle_site
    push = 0.14 + max(0.0, start - 0.14)
    cat = categories.FIXTURES[f.category]
    # A cabinet's drawer (a part) is left 12 cm above its cabinet's top, so that the way to what is
    # picked next does not sweep the open drawer's front shut.
    rise = 0.10
    if cat.part:
        rise = max(rise, cat.clearance + cat.joint.body_pos[2] - cat.joint.handle[2] + 0.12)
    if open_:
        dx = categories.DRAWER_GAP_CENTER  # fingers go into the gap between bar and panel, then pull the bar
        return [
            Phase(h, (dx, 0.0, 0.10), CLOSE, speed=1.0, tol=0.012),
            Phase(h, (dx, 0.0, 0.0), CLOSE, speed=0.4, tol=0.006),
            Phase(h, (dx - 0.15, 0.0, 0.0), CLOSE, speed=0.35, tol=0.01, max_steps=50),
            Phase(h, (dx - 0.15, 0.0, rise), CLOSE, speed=0.6, tol=0.015),
        ]
    return [  # push the bar from the robot's side
        Phase(h, (-0.035, 0.0, 0.10), CLOSE, speed=1.0, tol=0.012),
        Phase(h, (-0.035, 0.0, 0.0), CLOSE, speed=0.4, tol=0.006),
        Phase(h, (push, 0.0, 0.0), CLOSE, speed=0.35, tol=0.01, max_steps=50),
        Phase(h, (push - 0.03, 0.0, 0.10), CLOSE, speed=0.6, tol=0.015),
    ]


def _yaw_of(task: Task, name: str) -> float:
    r = task.entity(name).region
    return 0.5 * (r.yaw[0] + r.yaw[1])


def _rot(yaw: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


TURN_STEPS = 8  # a held book's quarter turn to the carry yaw takes about 9 control steps (MuJoCo C), mostly on the way
DOOR_PULL = (0.3, 0.6, 0.9, 1.2)  # radians: where the hooked handle is led along its arc
DOOR_PUSH_RADIUS = 0.15  # hinge -> where the closing push meets the door's outer face


def _door(scene, task: Task, fixture: str, open_: bool, start: float) -> list[Phase]:
    """A hinged door (the microwave's), from its pivot site on the hinge line, every offset turned by
    the fixture's yaw. Open: the closed fingers go down into the gap behind the handle bar (the
    drawer's hook, the jaw along the door) and lead it along its arc. Close: the fingers press the
    door's outer face at ``DOOR_PUSH_RADIUS`` and sweep it shut from ``start``."""
    j = categories.FIXTURES[task.entity(fixture).category].joint
    p = scene.entities[fixture].pivot_site
    yaw = _yaw_of(task, fixture)
    hx, hy = j.pos[0], j.pos[1]

    def at(theta: float, x: float, y: float, dz: float) -> tuple[float, float, float]:
        """A point given in the closed door's frame (fixture frame, relative to the hinge) with the door at ``theta``."""
        wx, wy = _rot(yaw - theta, x, y)  # the door turns about -z
        return (wx, wy, dz)

    grip_yaw = lambda theta: _fold(yaw + 0.5 * math.pi - theta)  # the jaw along the door
    if open_:
        gx, gy = j.handle[0] - hx, j.handle[1] + categories.DRAWER_GAP_CENTER - hy  # the gap behind the bar
        phases = [
            Phase(p, at(0.0, gx, gy, 0.10), CLOSE, speed=1.0, tol=0.012, yaw=grip_yaw(0.0)),
            Phase(p, at(0.0, gx, gy, 0.0), CLOSE, speed=0.4, tol=0.006, yaw=grip_yaw(0.0)),
        ]
        phases += [Phase(p, at(t, gx, gy, 0.0), CLOSE, speed=0.3, tol=0.01, max_steps=30, yaw=grip_yaw(t)) for t in DOOR_PULL]
        return phases + [Phase(p, at(DOOR_PULL[-1], gx, gy - 0.03, 0.10), CLOSE, speed=0.6, tol=0.015, yaw=grip_yaw(DOOR_PULL[-1]))]
    face = j.moving_parts[0].size[1]  # the door's half thickness: its outer face is this far out of the hinge line
    # come down beside the door from above its top edge (the hand may come from inside the cavity)
    over = j.moving_parts[0].pos[2] + j.moving_parts[0].size[2] - j.pos[2] + 0.065
    r = DOOR_PUSH_RADIUS
    angles = [start - k * 0.3 for k in range(1, 20) if start - k * 0.3 > 0.0] + [0.0]
    phases = [
        Phase(p, at(start, r, -face - 0.05, over), CLOSE, speed=1.0, tol=0.012, yaw=grip_yaw(start)),
        Phase(p, at(start, r, -face - 0.03, 0.0), CLOSE, speed=0.4, tol=0.008, yaw=grip_yaw(start)),
    ]
    phases += [Phase(p, at(t, r, -face + 0.004, 0.0), CLOSE, speed=0.3, tol=0.01, max_steps=30, yaw=grip_yaw(t))
               for t in angles]
    return phases + [Phase(p, at(0.0, r, -face - 0.04, 0.10), CLOSE, speed=0.6, tol=0.015, yaw=grip_yaw(0.0))]


def _into_cavity(scene, task: Task, obj: str, target: str) -> list[Phase]:
    """Pick ``obj`` and put it In a container closed above (``front_entry``: the microwave's cavity, a
    shelf's layer): picked from above the container's top (an open door stands beside it), carried to
    12 cm in front of the opening, lowered to just above the floor, slid in horizontally to the centre,
    released, and the hand backs out (only the finger pads collide, so the hand may pass a roof or a
    board). The jaw lies across the opening, so the opened pads slide out past what they held; a box
    too long for the jaw (a standing book) is gripped across its short side, so it goes in edge first,
    its face along the way in (with the jaw along the way in, the far pad would drag it back out)."""
    o, t = scene.entities[obj], scene.entities[target]
    oc, tc = categories.OBJECTS[o.category], categories.FIXTURES[t.category]
    g, yaw = oc.grasp_height, _yaw_of(task, target)
    front = -tc.inner_half[1]  # the opening (fixture frame: the open side is -y)
    # a book 2.2 cm above the floor: in MJX it slid 1 cm down the jaw and caught the shelf board's edge
    z = tc.floor + oc.base_offset + g + (0.022 if long_grasp(oc) else 0.008)
    out = lambda dz: (*_rot(yaw, 0.0, front - 0.12), dz)
    inside = (*_rot(yaw, 0.0, 0.0), z)
    jaw = _fold(yaw + 0.5 * math.pi)
    pick = dict(yaw=jaw)
    if long_grasp(oc):
        jaw = jaw % math.pi  # of the two jaw yaws, +pi/2 for a book at yaw 0: -pi/2 ran the wrist into its limit
        hx, hy = categories.half_extents(oc)
        # The jaw closes along the gripper's y, so turn 0 (for a long x side) closes it across the thickness
        # (the other turn closed it along the 10 cm face, the pads pressed into its ends). Of the two grasps,
        # the one nearest a quarter turn short of the carry yaw: at the carry yaw itself they tie, and float
        # noise chose a half turn of the wrist that brought a pad down on the book.
        pick = dict(align_yaw=True, long_grasp=True, turn=0.0 if hx >= hy else 0.5 * math.pi, yaw=jaw - 0.25 * math.pi)
    high = max(g + 0.09, tc.top_height + 0.05 - oc.base_offset)  # the first run found the way down brushing the open door shut
    return [
        Phase(o.site, (0.0, 0.0, high), OPEN, speed=1.0, tol=0.012, **pick),
        Phase(o.site, (0.0, 0.0, g), OPEN, speed=0.5, tol=0.006, **pick),
        Phase(o.site, (0.0, 0.0, g), CLOSE, speed=0.3, tol=1.0, min_steps=8, **pick),
        Phase(o.site, (0.0, 0.0, g + 0.14), CLOSE, speed=0.6, tol=0.015, yaw=jaw),
        Phase(t.site, out(z + 0.12), CLOSE, speed=0.8, tol=0.012, yaw=jaw),
        # a book turns a quarter turn from its grasp to the carry yaw: it waits in front of the opening
        Phase(t.site, out(z), CLOSE, speed=0.4, tol=0.008, min_steps=TURN_STEPS if long_grasp(oc) else 0, yaw=jaw),
        Phase(t.site, inside, CLOSE, speed=0.3, tol=0.008, yaw=jaw),
        Phase(t.site, inside, OPEN, speed=0.2, tol=1.0, min_steps=6, yaw=jaw),
        Phase(t.site, out(z), OPEN, speed=0.4, tol=0.012, yaw=jaw),
        # up above the container's top: the way on (to its door) must pass over the open door
        Phase(t.site, out(max(z + 0.12, tc.top_height + 0.05)), OPEN, speed=0.6, tol=0.02, yaw=jaw),
    ]


POINT_ENTRY_RISE = 0.14  # a handled object into a layer: the grip this far above the floor on the way in
POINT_ENTRY_OVER = 0.045  # its centre this far out of the inner box's front when set down on the floor's edge
POINT_ENTRY_PRESS = 0.004  # the grip's height above the object's grasp height over the floor while slid in
POINT_ENTRY_DEPTH = 0.015  # its centre this far in front of the inner box's centre (clear of the back wall)
POINT_ENTRY_OUT = 0.22  # in front of the opening: its centre this far out of the inner box's centre


def _into_cavity_at_point(scene, task: Task, obj: str, target: str) -> list[Phase]:
    """Pick ``obj`` at its off-centre ``grasp_point`` (a pan's handle, as :func:`_pick_at_point`) and put
    it In a ``front_entry`` container (a shelf's layer), disc first: lifted straight up, carried (the
    wrist turning so that the handle points out of the opening) to where its centre lies
    ``POINT_ENTRY_OUT`` in front of the inner box's centre, the grip ``POINT_ENTRY_RISE`` above the
    floor, its centre held there until it hangs still; slid in until its far edge is over the floor
    (the disc hangs tilted in the jaw, its far edge lowest, and the tilt grows while it hangs), set down
    there (the far edge meets the floor and the disc levels), slid in on the floor servoing its centre
    to ``POINT_ENTRY_DEPTH`` in front of the box's centre (the 18 cm disc in a 17 cm deep layer
    overhangs the open front; In asks only for the centre inside), released, and the open hand rises
    clear (the grip stays in front of the opening) and backs out along the handle. Slid in hanging
    all the way, the disc's far edge met the floor at 40 degrees and dug in (MuJoCo C and MJX traces)."""
    o, t = scene.entities[obj], scene.entities[target]
    oc, tc = categories.OBJECTS[o.category], categories.FIXTURES[t.category]
    g, point = oc.grasp_height, oc.grasp_point
    yaw_o, yaw_t = _yaw_of(task, obj), _yaw_of(task, target)
    jaw = _fold(yaw_o)
    out_dir = yaw_t - 0.5 * math.pi  # the opening faces the fixture frame's -y
    # the handle (along the object's grasp point) pointing out of the opening: the wrist turns by as much
    carry = math.remainder(jaw + out_dir - (yaw_o + math.atan2(point[1], point[0])), 2 * math.pi)
    reach = math.hypot(*point)
    hx, hy = reach * math.cos(out_dir), reach * math.sin(out_dir)  # centre -> grip, carried
    c = lambda depth: _rot(yaw_t, 0.0, depth)  # the object's centre on the layer's axis
    fx, fy = c(-POINT_ENTRY_OUT)
    ex, ey = c(-tc.inner_half[1] - POINT_ENTRY_OVER)
    ix, iy = c(-POINT_ENTRY_DEPTH)
    z = tc.floor + POINT_ENTRY_RISE
    low = tc.floor + oc.base_offset + g + POINT_ENTRY_PRESS
    return _grip_at_point(o.site, g, jaw, point) + [
        Phase(o.site, (0.0, 0.0, g + 0.14), CLOSE, speed=0.3, tol=0.015, yaw=jaw, grasp=point),
        Phase(t.site, (fx + hx, fy + hy, z), CLOSE, speed=0.4, tol=0.012, max_steps=80, yaw=carry),
        Phase(t.site, (fx, fy, z), CLOSE, speed=0.2, tol=0.006, min_steps=4, yaw=carry, held=o.site),
        Phase(t.site, (ex, ey, z), CLOSE, speed=0.3, tol=0.008, max_steps=30, yaw=carry, held=o.site),
        Phase(t.site, (ex, ey, low), CLOSE, speed=0.3, tol=0.006, max_steps=30, yaw=carry, held=o.site),
        Phase(t.site, (ix, iy, low), CLOSE, speed=0.2, tol=0.006, yaw=carry, held=o.site),
        Phase(t.site, (ix, iy, low), OPEN, speed=0.2, tol=1.0, min_steps=6, yaw=carry, held=o.site),
        Phase(scene.ee_site, (0.0, 0.0, 0.06), OPEN, speed=0.4, tol=0.012, yaw=carry),
        Phase(scene.ee_site, (0.6 * hx, 0.6 * hy, 0.0), OPEN, speed=0.6, tol=0.02, yaw=carry),
    ]


def _knob(scene, fixture: str, turn_on: bool, start: float) -> list[Phase]:
    """Push the lever along its arc: on = increasing angle (tip moves towards -x at 0 rad)."""
    p = scene.entities[fixture].pivot_site
    r, z = categories.KNOB_LEVER_RADIUS, categories.KNOB_LEVER_HEIGHT
    sign = 1.0 if turn_on else -1.0
    angles = [start + sign * a for a in (0.0, 0.35, 0.7, 1.05, 1.3)]

    def contact(theta: float, behind: float) -> tuple[float, float, float]:
        lever = (-math.sin(theta), math.cos(theta))
        tangent = (-sign * math.cos(theta), -sign * math.sin(theta))  # direction the tip moves
        return (r * lever[0] - behind * tangent[0], r * lever[1] - behind * tangent[1], z)

    start_pt = contact(angles[0], 0.03)
    phases = [
        Phase(p, (start_pt[0], start_pt[1], z + 0.09), CLOSE, speed=1.0, tol=0.012),
        Phase(p, start_pt, CLOSE, speed=0.4, tol=0.006),
    ]
    phases += [Phase(p, contact(a, 0.012), CLOSE, speed=0.3, tol=0.008, max_steps=30) for a in angles[1:]]
    last = contact(angles[-1], 0.03)
    phases.append(Phase(p, (last[0], last[1], z + 0.1), CLOSE, speed=0.6, tol=0.015))
    return phases


def stack_level(task: Task, atom) -> int:
    """How many objects that the goal itself moves lie below where ``atom`` puts its object (0 for
    any other atom): a stack is built bottom first ("stack the left bowl on the right bowl and
    place them in the tray" puts the right bowl in the tray first)."""
    if atom.predicate not in ("On", "In"):
        return 0
    moved = {a.args[0]: a.args[1] for a in task.goal if a.predicate in ("On", "In")}
    level, below = 0, atom.args[1]
    while below in moved and level <= len(moved):  # bddl.to_task refuses cycles; the bound guards others
        level, below = level + 1, moved[below]
    return level


def holds_at_start(task: Task, atom) -> bool:
    """Whether a fixture's joint atom (Open / Close / TurnOn / TurnOff) already holds at the episode's
    start, so that its plan has nothing to do: LIBERO's "put both moka pots on the stove" starts with
    the stove on and asks for it on, and the knob's plan, pushing on from 1.09 rad to 2.4 against
    the 1.57 stop, timed out phase after phase (246 of the 520 steps, before the pots were moved)."""
    if atom.predicate not in ("Open", "Close", "TurnOn", "TurnOff"):
        return False
    joint, start = _joint_start(task, atom.args[0])
    return start >= joint.on_threshold if atom.predicate in ("Open", "TurnOn") else start <= joint.off_threshold


def _joint_start(task: Task, fixture: str) -> tuple[categories.Joint, float]:
    """A fixture's joint and its value at the episode's start (its closed / off default, or the task's own)."""
    e = task.entity(fixture)
    joint = categories.FIXTURES[e.category].joint
    return joint, joint.default if e.joint_init is None else e.joint_init


def phases_for(scene, task: Task) -> list[Phase]:
    """The phase list that solves ``task`` (goal atoms are solved in order, except that a fixture
    receiving a row of objects is worked first: the row would stand in its lever's way; that a
    drawer is closed only after what goes In it ("close the drawer" may come first in a goal); and
    that a stack is built bottom first, :func:`stack_level`); a joint atom that holds from the start is
    left alone (:func:`holds_at_start`)."""
    slots = row_slots(task)
    row_targets = {a.args[1] for a in task.goal if a.predicate in ("On", "In") and a.args[0] in slots}
    filled = {a.args[1] for a in task.goal if a.predicate == "In"}  # a drawer is closed after things go In it
    goal = sorted(task.goal, key=lambda a: (not (a.predicate not in ("On", "In") and a.args[0] in row_targets),
                                            a.predicate == "Close" and a.args[0] in filled,
                                            stack_level(task, a)))
    phases: list[Phase] = []
    for atom in goal:
        pred, args = atom.predicate, atom.args
        if holds_at_start(task, atom):
            continue
        if pred == "In" and getattr(categories.lookup(task.entity(args[1]).category), "front_entry", False):
            into = _into_cavity_at_point if handled(task, args[0]) else _into_cavity
            phases += into(scene, task, args[0], args[1])
        elif pred == "On" and handled(task, args[0]):
            phases += _pick_at_point(scene, task, args[0], args[1])
        elif pred in ("On", "In"):
            compartment = compartment_slot(task, atom)
            slot = slots.get(args[0]) or compartment
            phases += _pick_and_place(scene, args[0], args[1], into=pred == "In", slot=slot, settle=compartment is not None,
                                      pick_yaw=compartment_pick_yaw(task, atom) if compartment is not None
                                      else grasp_yaw(task, args[0], near=slot[2] if slot else None),
                                      side=slot is None and near_base(task, args[0]))
        elif pred in ("Open", "Close"):
            joint, start = _joint_start(task, args[0])
            if joint.role == "door":
                phases += _door(scene, task, args[0], open_=pred == "Open", start=start)
            else:
                phases += _drawer(scene, args[0], open_=pred == "Open", start=start)
        else:
            _, start = _joint_start(task, args[0])
            phases += _knob(scene, args[0], turn_on=pred == "TurnOn", start=start)
    if len(phases) > MAX_PHASES:
        raise ValueError(f"task {task.name!r}: expert plan has {len(phases)} phases, at most {MAX_PHASES}")
    return phases


def make_plan(scene, task: Task) -> Plan:
    phases = phases_for(scene, task)
    n = len(phases)
    pad = phases + [phases[-1]] * (MAX_PHASES - n)
    arr = lambda f, dt: np.array([f(p) for p in pad], dt)
    return Plan(
        anchor=arr(lambda p: p.anchor, np.int32), offset=arr(lambda p: p.offset, np.float32),
        grip=arr(lambda p: p.grip, np.float32), speed=arr(lambda p: p.speed, np.float32),
        tol=arr(lambda p: p.tol, np.float32), min_steps=arr(lambda p: p.min_steps, np.int32),
        max_steps=arr(lambda p: p.max_steps, np.int32), align_yaw=arr(lambda p: p.align_yaw, bool),
        yaw=arr(lambda p: p.yaw, np.float32), long_grasp=arr(lambda p: p.long_grasp, bool),
        turn=arr(lambda p: p.turn, np.float32), held=arr(lambda p: p.held, np.int32),
        held_below=arr(lambda p: p.held_below, np.float32),
        grasp=arr(lambda p: p.grasp, np.float32), num_phases=np.int32(n),
    )


def plan_batch(env, task_ids) -> Plan:
    """Plans of the env's tasks, stacked over worlds."""
    plans = [make_plan(env.scene, env.tasks[i]) for i in task_ids]
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *plans)


def init_state() -> ExpertState:
    return ExpertState(phase=jnp.int32(0), t=jnp.int32(0), latched=jnp.zeros(3), latched_yaw=jnp.float32(0.0),
                       entered=jnp.array(False))


def _box_yaw(mat: Array) -> Array:
    """Yaw of a frame about z, folded to [-pi/4, pi/4] (a box grasp is symmetric every 90 degrees)."""
    yaw = jnp.arctan2(mat[1, 0], mat[0, 0])
    return jnp.mod(yaw + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def act(env, plan: Plan, es: ExpertState, data) -> tuple[Array, ExpertState]:
    """The expert's 7-D action for one world, and its next state."""
    k = jnp.minimum(es.phase, plan.num_phases - 1)
    anchor = plan.anchor[k]
    mat = data.site_xmat[anchor].reshape(3, 3)
    anchor_yaw = jnp.arctan2(mat[1, 0], mat[0, 0])
    # Latch the anchor (and the grasp point in its frame, turned by its yaw) the first step of a phase.
    gx, gy = plan.grasp[k, 0], plan.grasp[k, 1]
    c0, s0 = jnp.cos(anchor_yaw), jnp.sin(anchor_yaw)
    point = data.site_xpos[anchor] + jnp.stack([c0 * gx - s0 * gy, s0 * gx + c0 * gy, jnp.zeros_like(gx)])
    latched = jnp.where(es.entered, es.latched, point)
    # long_grasp: the jaw (along the gripper's y) across the box's long side, the solution nearest plan.yaw.
    across = anchor_yaw + plan.turn[k] - plan.yaw[k]
    long_yaw = plan.yaw[k] + jnp.mod(across + jnp.pi / 2, jnp.pi) - jnp.pi / 2
    aligned = jnp.where(plan.long_grasp[k], long_yaw, _box_yaw(mat))
    yaw_now = jnp.where(plan.align_yaw[k], aligned, plan.yaw[k])
    latched_yaw = jnp.where(es.entered, es.latched_yaw, yaw_now)
    target = latched + plan.offset[k]
    pos, rot = control_lib.ee_pose(env.arm, data)
    h = jnp.maximum(plan.held[k], 0)
    held = data.site_xpos[h] - plan.held_below[k] * data.site_xmat[h].reshape(3, 3)[:, 2]
    err = target - jnp.where(plan.held[k] >= 0, jnp.stack([held[0], held[1], pos[2]]), pos)
    cfg = env.config.control
    a_pos = err / cfg.pos_scale
    a_pos = a_pos * jnp.minimum(1.0, plan.speed[k] / (jnp.max(jnp.abs(a_pos)) + 1e-9))
    desired = jnp.asarray(scene_lib.down_rotation(0.0), jnp.float32)
    c, s = jnp.cos(latched_yaw), jnp.sin(latched_yaw)
    rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    a_rot = jnp.clip(geometry.rotation_error(rz @ desired, rot) / cfg.rot_scale, -1.0, 1.0)
    finished = es.phase >= plan.num_phases
    action = jnp.concatenate([jnp.where(finished, 0.0, a_pos), jnp.where(finished, 0.0, a_rot), plan.grip[k][None]])
    reached = (jnp.linalg.norm(err) < plan.tol[k]) & (es.t + 1 >= plan.min_steps[k])
    advance = (reached | (es.t + 1 >= plan.max_steps[k])) & ~finished
    nxt = ExpertState(
        phase=es.phase + advance.astype(jnp.int32), t=jnp.where(advance, 0, es.t + 1),
        latched=latched, latched_yaw=latched_yaw, entered=~advance,
    )
    return action, nxt
