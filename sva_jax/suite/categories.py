"""Object and fixture categories: the primitive-shape proxies the scenes are built from.

This table is the single source of geometric facts about categories: the
scene builder turns it into geoms, the predicates read support and container
extents from it, the expert reads grasp heights and handle positions from it.

MJX has no cylinder-box collision, so round things are convex prisms
(``Part("prism", ...)``: an n-sided prism or frustum given as a convex mesh).
Coordinates are in the body frame: x forward (towards the camera), y left,
z up; the body origin sits ``base_offset`` above the surface it rests on.

The first entries serve the ``tiny`` suite; those after them are LIBERO's
categories for ``libero10`` / ``libero90`` (``suite/bddl.py`` maps LIBERO's
names onto them). What they approximate is said where they are defined.
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Part:
    """One geom of a category. ``kind``: box | sphere | capsule | ellipsoid | prism."""

    kind: str
    size: tuple[float, ...]  # box/ellipsoid: half extents; sphere: (r,); capsule: (r, half_len); prism: (r_bottom, r_top, half_height, sides)
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    collide: bool = True  # visual-only parts are skipped by the contact filter
    pairs_only: bool = False  # collides only through explicit goal pairs (e.g. basket walls)


@dataclasses.dataclass(frozen=True)
class ObjectCategory:
    name: str
    parts: tuple[Part, ...]
    mass: float
    base_offset: float  # body origin height above its resting surface
    top_height: float  # height of its top above the body origin
    footprint_radius: float  # bounding radius on the table (for region overlap checks)
    grasp_height: float = 0.0  # TCP height above the body origin for a top-down grasp
    # Where the top-down grasp holds it, (x, y) in the body frame: the centre, or a handle along the
    # body's x axis, which the jaw closes across (along the body's y); sim/expert.py turns it by the yaw.
    grasp_point: tuple[float, float] = (0.0, 0.0)
    # A centred grasp: the jaw's yaw in the body frame (0: it closes along the body's y). A prism of an even
    # number of sides n has vertices on its y axis, so at 0 the flat pads meet two vertex edges; pi / n puts
    # them on two opposite faces (sim/expert.py: grasp_yaw).
    grasp_yaw: float = 0.0
    # More bounding circles (x, y, radius) in the body frame beside the ``footprint_radius`` one about
    # the origin (a pan's handle), for region overlap checks (suite/task.py: footprint_gap).
    footprint_extra: tuple[tuple[float, float, float], ...] = ()
    support: bool = False  # something can be put On it
    support_radius: float = 0.0  # On: the supported object's centre must lie within this radius
    container: bool = False  # something can be put In it
    inner_half: tuple[float, float] = (0.0, 0.0)  # In: inner x/y half extents
    rim_height: float = 0.0  # In: rim height above the floor top
    rim_slack: float = 0.02  # In: how far above the rim the object's centre may be (see FixtureCategory)
    friction: float = 1.0
    # > 0: the contacts of the parts it is gripped by (grasp_parts) also resist turning about their
    # normal (condim 4) with this torsional friction (m), a contact patch's grip: the jaw holds a pan
    # level by its handle
    torsional_friction: float = 0.0


@dataclasses.dataclass(frozen=True)
class Joint:
    """The articulation of a fixture."""

    kind: str  # "slide" | "hinge"
    role: str  # "drawer" | "door" | "knob"
    axis: tuple[float, float, float]
    pos: tuple[float, float, float]  # joint anchor in the fixture frame
    range: tuple[float, float]
    default: float  # closed / off value
    on_threshold: float  # Open / TurnOn hold when value >= this
    off_threshold: float  # Close / TurnOff hold when value <= this
    damping: float
    moving_parts: tuple[Part, ...]  # geoms of the moving body (frame = fixture frame at value 0)
    handle: tuple[float, float, float]  # grasp / push point on the moving body (at value 0)
    # Where the moving body's origin sits in the fixture frame at value 0 (parts, handle and anchor
    # stay given in the fixture frame). A drawer that holds things has it at its floor's top centre:
    # In is tested in that frame (sim/predicates.py).
    body_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class FixtureCategory:
    name: str
    parts: tuple[Part, ...]
    footprint_radius: float
    joint: Joint | None = None
    support: bool = False
    support_radius: float = 0.0
    top_height: float = 0.0
    container: bool = False
    inner_half: tuple[float, float] = (0.0, 0.0)
    rim_height: float = 0.0
    # In: how far above the rim the object's centre may be (a bowl in a 3 cm tray stands above its
    # rim). A caddy's compartment: none, the centre below its rim (a book lying flat across the wall
    # tops has its centre 1.5 cm above them; a standing one 1 cm below).
    rim_slack: float = 0.02
    # A goal area (LIBERO's table regions, "to the right of the plate"): no geoms and no footprint;
    # On holds inside the box of the task entity's region, at rest on the table (see TABLE_AREA).
    area: bool = False
    # A part of another fixture, an entity of its own (a cabinet's drawer, with its own joint; a
    # caddy's compartment): no footprint of its own, its body at ``part_pos`` in the frame of the
    # fixture it belongs to, its parts in its own frame. A drawer (a joint, no parts on its fixed
    # body) holds things In its moving body (``inner_half`` about the body's origin, which is the
    # floor's top centre), dropped at ``drop`` (moving-body frame) after clearing ``clearance``
    # above that origin (the top of the cabinet around it); a compartment holds them about its
    # body's origin (its floor's top centre).
    part: bool = False
    part_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drop: tuple[float, float, float] = (0.0, 0.0, 0.0)
    clearance: float = 0.0
    # A container closed above (the microwave's cavity): things go In it horizontally through its
    # open -y side, at ``floor`` (its floor's top above the body origin).
    front_entry: bool = False
    floor: float = 0.0
    # A support reached over an open front or walls (the shelf's top, the rack's socket): the expert
    # carries things up until their bottom is ``carry_over`` above the body origin, then across (0: a
    # straight carry from the lift).
    carry_over: float = 0.0


DARK = (0.12, 0.12, 0.13, 1.0)
WHITE = (0.92, 0.92, 0.9, 1.0)
WOOD = (0.55, 0.38, 0.22, 1.0)
STEEL = (0.6, 0.62, 0.65, 1.0)


def _basket_parts(half: float, wall: float, height: float, rgba) -> tuple[Part, ...]:
    floor = Part("box", (half, half, 0.004), (0.0, 0.0, 0.004), rgba)
    zc = 0.004 + 0.5 * height
    walls = (  # the walls only meet what is put In the basket: no table or finger contacts to pay for
        Part("box", (wall, half, 0.5 * height), (half - wall, 0.0, zc), rgba, pairs_only=True),
        Part("box", (wall, half, 0.5 * height), (-half + wall, 0.0, zc), rgba, pairs_only=True),
        Part("box", (half, wall, 0.5 * height), (0.0, half - wall, zc), rgba, pairs_only=True),
        Part("box", (half, wall, 0.5 * height), (0.0, -half + wall, zc), rgba, pairs_only=True),
    )
    return (floor,) + walls


OBJECTS: dict[str, ObjectCategory] = {
    c.name: c
    for c in (
        # Bowls are solid frustums: one stacks on another's flat top (LIBERO's "stack the bowls").
        ObjectCategory(
            "akita_black_bowl", (Part("prism", (0.024, 0.033, 0.02, 12), rgba=DARK),), mass=0.12,
            base_offset=0.02, top_height=0.02, footprint_radius=0.035, grasp_height=0.002,
            support=True, support_radius=0.02,
        ),
        ObjectCategory(
            "white_bowl", (Part("prism", (0.024, 0.033, 0.02, 12), rgba=WHITE),), mass=0.12,
            base_offset=0.02, top_height=0.02, footprint_radius=0.035, grasp_height=0.002,
            support=True, support_radius=0.02,
        ),
        ObjectCategory(
            "plate", (Part("prism", (0.058, 0.064, 0.006, 16), rgba=WHITE),), mass=0.25,
            base_offset=0.006, top_height=0.006, footprint_radius=0.065, support=True,
            support_radius=0.045, grasp_height=0.0,
        ),
        ObjectCategory(
            "cube", (Part("box", (0.02, 0.02, 0.02), rgba=(0.8, 0.15, 0.12, 1.0)),), mass=0.06,
            base_offset=0.02, top_height=0.02, footprint_radius=0.03, grasp_height=0.0,
        ),
        ObjectCategory(
            "butter", (Part("box", (0.03, 0.018, 0.014), rgba=(0.95, 0.85, 0.35, 1.0)),), mass=0.06,
            base_offset=0.014, top_height=0.014, footprint_radius=0.035, grasp_height=0.0,
        ),
        ObjectCategory(
            "cream_cheese", (Part("box", (0.032, 0.02, 0.016), rgba=(0.85, 0.88, 0.95, 1.0)),), mass=0.06,
            base_offset=0.016, top_height=0.016, footprint_radius=0.038, grasp_height=0.0,
        ),
        ObjectCategory(
            "alphabet_soup", (Part("prism", (0.022, 0.022, 0.035, 12), rgba=(0.85, 0.2, 0.15, 1.0)),),
            mass=0.1, base_offset=0.035, top_height=0.035, footprint_radius=0.025, grasp_height=0.01,
        ),
        ObjectCategory(
            "tomato_sauce", (Part("prism", (0.022, 0.022, 0.035, 12), rgba=(0.75, 0.1, 0.1, 1.0)),),
            mass=0.1, base_offset=0.035, top_height=0.035, footprint_radius=0.025, grasp_height=0.01,
        ),
        ObjectCategory(
            "white_mug", (Part("prism", (0.026, 0.028, 0.03, 12), rgba=WHITE),), mass=0.1,
            base_offset=0.03, top_height=0.03, footprint_radius=0.032, grasp_height=0.008,
        ),
        ObjectCategory(
            "basket", _basket_parts(0.07, 0.005, 0.05, (0.65, 0.5, 0.3, 1.0)), mass=0.6,
            base_offset=0.0, top_height=0.054, footprint_radius=0.1, container=True,
            inner_half=(0.06, 0.06), rim_height=0.05, grasp_height=0.03,
        ),
        ObjectCategory(
            "tray", _basket_parts(0.08, 0.005, 0.02, (0.4, 0.3, 0.2, 1.0)), mass=0.5,
            base_offset=0.0, top_height=0.024, footprint_radius=0.115, container=True, support=True,
            support_radius=0.06, inner_half=(0.07, 0.07), rim_height=0.02, grasp_height=0.015,
        ),
    )
}

# LIBERO's objects (libero90 / libero10), approximated by primitives of about their real size.
# Mugs lose their handles, bottles and cartons are upright prisms / boxes, the frying pan is a
# disc with a box for a handle. Boxes keep their short side along y, across the gripper's jaw at yaw 0.
RED = (0.78, 0.12, 0.1, 1.0)
YELLOW = (0.95, 0.8, 0.2, 1.0)
OBJECTS.update({
    c.name: c
    for c in (
        ObjectCategory(  # squeeze bottle, 8 cm tall
            "ketchup", (Part("box", (0.022, 0.028, 0.04), rgba=RED),), mass=0.12,
            base_offset=0.04, top_height=0.04, footprint_radius=0.038, grasp_height=0.015,
        ),
        ObjectCategory(  # small carton, 6 x 6 x 10 cm
            "milk", (Part("box", (0.03, 0.03, 0.05), rgba=WHITE),), mass=0.15,
            base_offset=0.05, top_height=0.05, footprint_radius=0.045, grasp_height=0.02,
        ),
        ObjectCategory(  # pudding-mix box, 6 x 4.4 x 3.2 cm
            "chocolate_pudding", (Part("box", (0.03, 0.022, 0.016), rgba=(0.4, 0.22, 0.12, 1.0)),), mass=0.06,
            base_offset=0.016, top_height=0.016, footprint_radius=0.038, grasp_height=0.0,
        ),
        ObjectCategory(  # dressing bottle, 8 cm tall, narrowing to the top
            "new_salad_dressing", (Part("prism", (0.022, 0.018, 0.04, 12), rgba=(0.85, 0.85, 0.6, 1.0)),),
            mass=0.1, base_offset=0.04, top_height=0.04, footprint_radius=0.025, grasp_height=0.012,
        ),
        ObjectCategory(  # stove-top coffee maker, 9 cm tall, octagonal, gripped on two of its faces: on two
            # vertex edges an off-centre grasp pushed it along the pads and it tipped out on the carry in MJX
            # (BUILD_NOTES.md: the moka pot)
            "moka_pot", (Part("prism", (0.032, 0.026, 0.045, 8), rgba=STEEL),), mass=0.3,
            base_offset=0.045, top_height=0.045, footprint_radius=0.036, grasp_height=0.015, grasp_yaw=math.pi / 8,
        ),
        ObjectCategory(  # 8-inch pan, 18 cm across, its handle a 3 x 3 cm bar along +x (towards the
            # agentview camera at LIBERO's yaw 0) up to the rim's top, gripped across 2 cm from the rim,
            # 11 cm from the centre. The mass is split evenly over the parts (sim/scene.py), the cooking
            # surface (visual) included: a third in the handle. A light pan (0.25 kg) whose handle's contacts
            # have torsional friction: the jaw's grip on the handle must hold it level, 6.5 cm from its centre
            # of mass (without, the first runs found it tipping 50 degrees in the jaw and flipping over).
            "chefmate_8_frypan",
            (Part("prism", (0.075, 0.09, 0.02, 16), rgba=DARK),
             Part("prism", (0.07, 0.07, 0.001, 16), (0.0, 0.0, 0.02), (0.3, 0.3, 0.32, 1.0), collide=False),
             Part("box", (0.05, 0.015, 0.015), (0.135, 0.0, 0.005), rgba=DARK)),
            mass=0.25, base_offset=0.02, top_height=0.02, footprint_radius=0.092, grasp_height=0.005,
            grasp_point=(0.11, 0.0), footprint_extra=((0.135, 0.0, 0.055),), torsional_friction=0.05,
        ),
        ObjectCategory(  # a book standing on its bottom edge: 10 cm wide, 3 cm thick, 14 cm tall,
            # gripped near its top across its thickness (sim/expert.py: long_grasp)
            "black_book", (Part("box", (0.05, 0.015, 0.07), rgba=DARK),), mass=0.15,
            base_offset=0.07, top_height=0.07, footprint_radius=0.053, grasp_height=0.045,
        ),
        ObjectCategory(  # wine bottle, 22 cm tall, narrowing to the neck, gripped on two of its faces: held
            # on two vertex edges, it walked along the pads and tilted in the jaw, and in MJX it slipped out
            # on the carry over the wine rack (BUILD_NOTES.md: wine rack)
            "wine_bottle", (Part("prism", (0.034, 0.015, 0.11, 12), rgba=(0.2, 0.3, 0.15, 1.0)),), mass=0.4,
            base_offset=0.11, top_height=0.11, footprint_radius=0.036, grasp_height=0.03, grasp_yaw=math.pi / 12,
        ),
        ObjectCategory(  # shallow tray, 3 cm walls
            "wooden_tray", _basket_parts(0.09, 0.006, 0.03, WOOD), mass=0.5,
            base_offset=0.0, top_height=0.034, footprint_radius=0.13, container=True, support=True,
            support_radius=0.07, inner_half=(0.08, 0.08), rim_height=0.03, grasp_height=0.02,
        ),
    )
})


def _recoloured(base: str, name: str, rgba, extra: tuple[Part, ...] = ()) -> ObjectCategory:
    """Same shape as ``base`` in another colour (plus visual-only parts)."""
    c = OBJECTS[base]
    return dataclasses.replace(c, name=name, parts=tuple(dataclasses.replace(p, rgba=rgba) for p in c.parts) + extra)


OBJECTS.update({
    c.name: c
    for c in (
        _recoloured("milk", "orange_juice", (0.95, 0.55, 0.1, 1.0)),
        _recoloured("black_book", "yellow_book", YELLOW),
        _recoloured("white_mug", "porcelain_mug", WHITE),  # LIBERO's "white mug"
        _recoloured("white_mug", "red_coffee_mug", RED),
        _recoloured("white_mug", "white_yellow_mug", WHITE,  # a yellow band, visual only
                    (Part("prism", (0.0285, 0.0285, 0.008, 12), (0.0, 0.0, 0.012), YELLOW, collide=False),)),
    )
})

_DRAWER = Joint(
    kind="slide", role="drawer", axis=(-1.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0), range=(0.0, 0.16),
    default=0.0, on_threshold=0.10, off_threshold=0.02, damping=8.0,
    moving_parts=(
        Part("box", (0.008, 0.1, 0.035), (-0.108, 0.0, 0.055), WOOD),  # front panel
        Part("box", (0.007, 0.05, 0.007), (-0.16, 0.0, 0.062), STEEL),  # handle bar, 37 mm in front of the panel
        Part("box", (0.022, 0.006, 0.006), (-0.138, 0.044, 0.062), STEEL, collide=False),  # posts
        Part("box", (0.022, 0.006, 0.006), (-0.138, -0.044, 0.062), STEEL, collide=False),
    ),
    handle=(-0.16, 0.0, 0.062),
)
DRAWER_GAP_CENTER = 0.0255  # handle bar -> centre of the gap between bar and panel, along +x

# A knob with a lever: hinge about z, the lever pointing along +y at 0 rad.
_KNOB = Joint(
    kind="hinge", role="knob", axis=(0.0, 0.0, 1.0), pos=(-0.06, 0.0, 0.02), range=(-0.1, 1.57),
    default=0.0, on_threshold=0.6, off_threshold=0.15, damping=0.6,
    moving_parts=(
        Part("prism", (0.014, 0.014, 0.015, 10), (-0.06, 0.0, 0.035), STEEL, collide=False),  # hub
        Part("box", (0.006, 0.03, 0.012), (-0.06, 0.03, 0.045), (0.85, 0.1, 0.1, 1.0)),  # lever
    ),
    handle=(-0.06, 0.045, 0.045),
)
KNOB_LEVER_RADIUS = 0.045  # pivot -> push point along the lever
KNOB_LEVER_HEIGHT = 0.025  # push height above the pivot site

FIXTURES: dict[str, FixtureCategory] = {
    c.name: c
    for c in (
        FixtureCategory(
            "wooden_cabinet",
            (Part("box", (0.1, 0.12, 0.08), (0.0, 0.0, 0.08), WOOD),),
            footprint_radius=0.17, joint=_DRAWER, support=True, support_radius=0.06, top_height=0.16,
        ),
        FixtureCategory(
            "flat_stove",
            (Part("box", (0.09, 0.09, 0.01), (0.0, 0.0, 0.01), DARK),
             Part("prism", (0.04, 0.04, 0.001, 16), (0.01, 0.0, 0.021), (0.3, 0.3, 0.32, 1.0), collide=False)),
            footprint_radius=0.13, joint=_KNOB, support=True, support_radius=0.05, top_height=0.02,
        ),
    )
}
FIXTURES["white_cabinet"] = dataclasses.replace(  # LIBERO's white cabinet: the wooden one's proxy, painted
    FIXTURES["wooden_cabinet"], name="white_cabinet",
    parts=tuple(dataclasses.replace(p, rgba=WHITE) for p in FIXTURES["wooden_cabinet"].parts),
)

# LIBERO's cabinets (wooden and white): a 27 cm tall shell (a solid box: it meets only the fingers)
# with three drawers in front of it, each an entity of its own (``part``: bddl.py names it like
# LIBERO's region, "wooden_cabinet_1_top_region") with a slide joint, a front panel and handle bar
# like the tiny cabinet's drawer, and an open box behind the panel (floor and walls, meeting only
# what a goal puts In the drawer) that slides out of the shell. The bottom drawer is the deep one
# (a wine bottle stands in it). The tiny suite keeps its one-drawer ``wooden_cabinet``.
CABINET3_TOP = 0.27
CABINET3_SLOTS = {"top": (0.195, 0.265), "middle": (0.125, 0.195), "bottom": (0.01, 0.125)}  # z of each drawer
_INNER3 = (0.075, 0.09)  # inner half extents of a drawer box; its inside spans x -0.095 .. 0.055
_INNER3_X = -0.02  # the inside's centre (x, fixture frame, closed)


def _cabinet3_drawer(slot: tuple[float, float], rgba) -> tuple[Joint, float, float]:
    """A drawer of the three-drawer cabinet at ``slot`` (z range): its joint, floor-top height and rim."""
    lo, hi = slot
    mid = 0.5 * (lo + hi)
    floor_top = lo + 0.01
    rim = hi - lo - 0.025  # the walls end 1.5 cm under the slot's top
    wz = floor_top + 0.5 * rim
    ix, iy = _INNER3
    parts = (
        Part("box", (0.008, 0.1, 0.5 * (hi - lo) - 0.004), (-0.108, 0.0, mid), rgba),  # front panel
        Part("box", (0.007, 0.05, 0.007), (-0.16, 0.0, mid + 0.007), STEEL),  # handle bar, as the tiny drawer's
        Part("box", (0.022, 0.006, 0.006), (-0.138, 0.044, mid + 0.007), STEEL, collide=False),  # posts
        Part("box", (0.022, 0.006, 0.006), (-0.138, -0.044, mid + 0.007), STEEL, collide=False),
        # the box: floor, back and side walls (only what goes In the drawer meets them)
        Part("box", (ix + 0.005, iy + 0.01, 0.004), (_INNER3_X, 0.0, floor_top - 0.004), rgba, pairs_only=True),
        Part("box", (0.005, iy + 0.01, 0.5 * rim), (_INNER3_X + ix + 0.005, 0.0, wz), rgba, pairs_only=True),
        Part("box", (ix + 0.005, 0.005, 0.5 * rim), (_INNER3_X, iy + 0.005, wz), rgba, pairs_only=True),
        Part("box", (ix + 0.005, 0.005, 0.5 * rim), (_INNER3_X, -iy - 0.005, wz), rgba, pairs_only=True),
    )
    joint = Joint(
        kind="slide", role="drawer", axis=(-1.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0), range=(0.0, 0.18),
        default=0.0, on_threshold=0.10, off_threshold=0.02, damping=8.0, moving_parts=parts,
        handle=(-0.16, 0.0, mid + 0.007), body_pos=(_INNER3_X, 0.0, floor_top),
    )
    return joint, floor_top, rim


for _colour, _rgba in (("wooden", WOOD), ("white", WHITE)):
    FIXTURES[f"{_colour}_cabinet3"] = FixtureCategory(
        f"{_colour}_cabinet3", (Part("box", (0.1, 0.12, 0.5 * CABINET3_TOP), (0.0, 0.0, 0.5 * CABINET3_TOP), _rgba),),
        footprint_radius=0.17, support=True, support_radius=0.06, top_height=CABINET3_TOP,
    )
    for _level, _slot in CABINET3_SLOTS.items():
        _joint, _floor, _rim = _cabinet3_drawer(_slot, _rgba)
        FIXTURES[f"{_colour}_cabinet3_{_level}_drawer"] = FixtureCategory(
            f"{_colour}_cabinet3_{_level}_drawer", (), footprint_radius=0.0, joint=_joint, part=True,
            container=True, inner_half=_INNER3, rim_height=_rim,
            # dropped 4 cm behind the front panel (clear of the closed drawers' bars above it)
            drop=(-_INNER3[0] + 0.04, 0.0, 0.0), clearance=CABINET3_TOP - _floor,
        )

# LIBERO's two-layer shelf, open towards -y at yaw 0 (LIBERO's files turn it to face the table's
# centre: yaw 0 at +y, pi at -y): 24 cm wide, 18 cm deep, three 1 cm boards 17 cm apart inside (a
# standing book, 14 cm, goes in upright with room to be carried 1.5 cm above the board), two side
# walls and a back (the shell meets only the fingers). Its two layers are entities of their own
# (``part``: "wooden_two_layer_shelf_1_top_region" on the middle board, "..._bottom_region" on the
# bottom one), each owning the board it stands on (what goes In it meets that board); things go in
# horizontally through the open front (``front_entry``). The top board is the shelf's own, a support
# ("top_side"): things are carried up before across to it (``carry_over``: the open front and the
# side walls would catch a diagonal carry, and a carry as high as other supports' is out of reach).
SHELF_BOARDS = (0.0, 0.18, 0.36)  # bottom of each board above the table
SHELF_BOARD = 0.01  # board thickness
SHELF_TOP = SHELF_BOARDS[-1] + SHELF_BOARD
_SHELF_HALF = (0.12, 0.09)  # outer half extents (x, y); the open front is at -y
FIXTURES["wooden_two_layer_shelf"] = FixtureCategory(
    "wooden_two_layer_shelf",
    (Part("box", (_SHELF_HALF[0], _SHELF_HALF[1], 0.5 * SHELF_BOARD), (0.0, 0.0, SHELF_TOP - 0.5 * SHELF_BOARD), WOOD),
     Part("box", (0.005, _SHELF_HALF[1], 0.5 * SHELF_TOP), (_SHELF_HALF[0] - 0.005, 0.0, 0.5 * SHELF_TOP), WOOD),
     Part("box", (0.005, _SHELF_HALF[1], 0.5 * SHELF_TOP), (-_SHELF_HALF[0] + 0.005, 0.0, 0.5 * SHELF_TOP), WOOD),
     Part("box", (_SHELF_HALF[0] - 0.01, 0.005, 0.5 * SHELF_TOP), (0.0, _SHELF_HALF[1] - 0.005, 0.5 * SHELF_TOP), WOOD)),
    footprint_radius=math.hypot(*_SHELF_HALF), support=True, support_radius=0.06, top_height=SHELF_TOP,
    carry_over=SHELF_TOP + 0.04,
)
SHELF_LAYERS = {"bottom": SHELF_BOARDS[0], "top": SHELF_BOARDS[1]}  # layer -> the board it stands on
for _level, _board in SHELF_LAYERS.items():
    _iy = _SHELF_HALF[1] - 0.005  # inside: from the open front to the back wall's inner face
    FIXTURES[f"wooden_two_layer_shelf_{_level}_layer"] = FixtureCategory(
        f"wooden_two_layer_shelf_{_level}_layer",
        (Part("box", (_SHELF_HALF[0] - 0.01, _iy, 0.5 * SHELF_BOARD), (0.0, 0.0, -0.5 * SHELF_BOARD), WOOD),),  # its board
        footprint_radius=0.0, part=True, part_pos=(0.0, -0.005, _board + SHELF_BOARD), container=True,
        inner_half=(_SHELF_HALF[0] - 0.01, _iy), rim_height=SHELF_BOARDS[1] - SHELF_BOARDS[0] - SHELF_BOARD,
        front_entry=True,
    )

# LIBERO's wine rack, 18 x 24 x 16 cm: a block with a square socket sunk 6 cm into its top (its
# "top_region"), where the wine bottle stands upright on the socket's floor (LIBERO lays the bottle in
# a slanted slot; the expert keeps the gripper pointing down, so here it stands). The socket is
# 10 cm square (the 6.8 cm bottle has 1.6 cm each side), its floor the support (``top_height``), its
# walls four boxes around it; the rack meets the fingers and, through the goal's pairs, the bottle.
WINE_RACK_TOP = 0.16
WINE_RACK_SOCKET = (0.05, 0.10)  # (inner half width, floor top above the table)
_RACK_HALF = (0.09, 0.12)


def _wine_rack_parts() -> tuple[Part, ...]:
    (hx, hy), (s, floor) = _RACK_HALF, WINE_RACK_SOCKET
    wz, wh = 0.5 * (floor + WINE_RACK_TOP), 0.5 * (WINE_RACK_TOP - floor)
    return (
        Part("box", (hx, hy, 0.5 * floor), (0.0, 0.0, 0.5 * floor), WOOD),  # under the socket
        Part("box", (0.5 * (hx - s), hy, wh), (0.5 * (hx + s), 0.0, wz), WOOD),  # walls along y
        Part("box", (0.5 * (hx - s), hy, wh), (-0.5 * (hx + s), 0.0, wz), WOOD),
        Part("box", (s, 0.5 * (hy - s), wh), (0.0, 0.5 * (hy + s), wz), WOOD),  # walls along x
        Part("box", (s, 0.5 * (hy - s), wh), (0.0, -0.5 * (hy + s), wz), WOOD),
    )


FIXTURES["wine_rack"] = FixtureCategory(
    "wine_rack", _wine_rack_parts(), footprint_radius=math.hypot(*_RACK_HALF) + 0.002,
    support=True, support_radius=0.03, top_height=WINE_RACK_SOCKET[1], carry_over=WINE_RACK_TOP + 0.04,
)

# LIBERO's microwave (26 x 20 x 18 cm), facing -y at yaw 0 as LIBERO's does: a shell of boxes (floor,
# roof, back, a side wall and a control panel) around a cavity (In: ``inner_half`` about the body's
# origin, below the roof), and a door hinged about z at the front's -x edge that swings out towards
# -y (joint value = opening angle, radians), with a horizontal handle bar standing 3.7 cm off its
# outer face near the free end (the drawer handle's profile, turned to the door). The roof is a
# support ("top_side").
MICROWAVE_HINGE = (-0.13, -0.105, 0.09)  # the door's hinge line (and the pivot site) at mid height
MICROWAVE_FLOOR = 0.02  # the cavity's floor top above the table
_GREY = (0.85, 0.85, 0.85, 1.0)
_DOOR = Joint(
    kind="hinge", role="door", axis=(0.0, 0.0, -1.0), pos=MICROWAVE_HINGE, range=(0.0, 1.9),
    default=0.0, on_threshold=0.9, off_threshold=0.1, damping=1.5,
    moving_parts=(
        Part("box", (0.115, 0.005, 0.085), (-0.015, -0.105, 0.09), (0.3, 0.32, 0.35, 1.0)),  # door, x -0.13 .. 0.10
        Part("box", (0.03, 0.007, 0.007), (0.06, -0.154, 0.09), STEEL),  # handle bar
        Part("box", (0.006, 0.022, 0.006), (0.035, -0.132, 0.09), STEEL, collide=False),  # posts
        Part("box", (0.006, 0.022, 0.006), (0.085, -0.132, 0.09), STEEL, collide=False),
    ),
    handle=(0.06, -0.154, 0.09),
)
FIXTURES["microwave"] = FixtureCategory(
    "microwave",
    (Part("box", (0.13, 0.1, 0.5 * MICROWAVE_FLOOR), (0.0, 0.0, 0.5 * MICROWAVE_FLOOR), _GREY),  # floor
     Part("box", (0.13, 0.1, 0.01), (0.0, 0.0, 0.17), _GREY),  # roof
     Part("box", (0.13, 0.005, 0.07), (0.0, 0.095, 0.09), _GREY),  # back
     Part("box", (0.005, 0.095, 0.07), (-0.125, -0.005, 0.09), _GREY),  # side wall (the hinge side)
     Part("box", (0.015, 0.095, 0.07), (0.115, -0.005, 0.09), DARK)),  # control panel; the cavity: x -0.12 .. 0.10
    footprint_radius=math.hypot(0.13, 0.1) + 0.002, joint=_DOOR, support=True, support_radius=0.06,
    top_height=0.18, container=True, inner_half=(0.1, 0.09), rim_height=0.14, front_entry=True, floor=MICROWAVE_FLOOR,
)

# LIBERO's desk caddy: four open boxes (compartments) of 5 x 11.5 cm inside and 8 cm walls laid as
# a pinwheel around a 6.5 cm pen block, 18.5 cm square in all (LIBERO's scenes leave no more room
# beside it). Named as seen from its front, which faces -x in its frame (LIBERO's files turn it by
# pi, to face the agentview camera; "the right of the caddy" is then at +y): "front" (-x) and
# "back" run along y, "left" (+y) and "right" along x, so a standing book (10 x 3 cm) fits each
# with its face along the compartment. Each compartment is an entity of its own (``part``: bddl.py
# names it like LIBERO's region, "desk_caddy_1_back_contain_region"); its floor and walls meet only
# what a goal puts In it, the pen block meets the fingers.
CADDY_COMPARTMENTS = {  # side -> (centre x, centre y, inner half x, inner half y) in the caddy frame
    "front": (-0.0625, 0.03, 0.025, 0.0575), "back": (0.0625, -0.03, 0.025, 0.0575),
    "left": (0.03, 0.0625, 0.0575, 0.025), "right": (-0.03, -0.0625, 0.0575, 0.025),
}
CADDY_RIM = 0.08
_CADDY_FLOOR = 0.008  # floor top above the table
FIXTURES["desk_caddy"] = FixtureCategory(
    "desk_caddy", (Part("box", (0.0325, 0.0325, 0.04), (0.0, 0.0, 0.04), WOOD),),
    footprint_radius=math.hypot(0.0925, 0.0925) + 0.002,
)
for _side, (_cx, _cy, _ix, _iy) in CADDY_COMPARTMENTS.items():
    _wz = 0.5 * CADDY_RIM - 0.004  # wall centre above the floor's top (walls stand on the table)
    FIXTURES[f"desk_caddy_{_side}_compartment"] = FixtureCategory(
        f"desk_caddy_{_side}_compartment",
        tuple(Part("box", size, pos, WOOD, pairs_only=True) for size, pos in (
            ((_ix + 0.005, _iy + 0.005, 0.004), (0.0, 0.0, -0.004)),  # floor
            ((0.0025, _iy + 0.005, 0.5 * CADDY_RIM + 0.004), (_ix + 0.0025, 0.0, _wz)),  # walls, 5 mm
            ((0.0025, _iy + 0.005, 0.5 * CADDY_RIM + 0.004), (-_ix - 0.0025, 0.0, _wz)),
            ((_ix + 0.005, 0.0025, 0.5 * CADDY_RIM + 0.004), (0.0, _iy + 0.0025, _wz)),
            ((_ix + 0.005, 0.0025, 0.5 * CADDY_RIM + 0.004), (0.0, -_iy - 0.0025, _wz)),
        )),
        footprint_radius=0.0, part=True, part_pos=(_cx, _cy, _CADDY_FLOOR), container=True,
        inner_half=(_ix, _iy), rim_height=CADDY_RIM, rim_slack=0.0,
    )

# The category of goal areas on the table: an entity of it is a region box of the task, its body
# (at the box centre, on the table top) has no geoms, nothing collides with it.
TABLE_AREA = "table_area"
FIXTURES[TABLE_AREA] = FixtureCategory(TABLE_AREA, (), footprint_radius=0.0, support=True, area=True)


def grasp_parts(category: ObjectCategory) -> tuple[int, ...]:
    """Indices of the colliding boxes of ``category`` that hold its off-centre ``grasp_point`` (a pan's
    handle); () for a centred grasp."""
    if category.grasp_point == (0.0, 0.0):
        return ()
    x, y = category.grasp_point
    return tuple(k for k, p in enumerate(category.parts) if p.kind == "box" and p.collide
                 and abs(x - p.pos[0]) <= p.size[0] and abs(y - p.pos[1]) <= p.size[1])


def footprint_circles(category: ObjectCategory | FixtureCategory) -> tuple[tuple[float, float, float], ...]:
    """Bounding circles (x, y, radius) of a category on the table, in its body frame."""
    return ((0.0, 0.0, category.footprint_radius),) + getattr(category, "footprint_extra", ())


def is_area(category: str) -> bool:
    """Whether ``category`` is a goal area (no body to collide with or to overlap)."""
    return bool(getattr(FIXTURES.get(category), "area", False))


def is_part(category: str) -> bool:
    """Whether ``category`` is a part of another fixture (a drawer of a cabinet: no footprint of its own)."""
    return bool(getattr(FIXTURES.get(category), "part", False))


def lookup(category: str) -> ObjectCategory | FixtureCategory:
    if category in OBJECTS:
        return OBJECTS[category]
    if category in FIXTURES:
        return FIXTURES[category]
    raise KeyError(f"unknown category {category!r}; known objects: {sorted(OBJECTS)}, fixtures: {sorted(FIXTURES)}")


# ------------------------------------------------ several objects in one target
# Where two or more objects go On / In one target, they stand in a row along the target's
# longer usable axis (ties: its y axis, across the robot's reach, which keeps a row on the
# stove clear of the knob at its front). The expert holds every object with its jaw across
# the row, so opening the fingers never reaches a neighbour, and grips a box across its
# long side, so the box's short side lies along the row.
ROW_GAP = 0.01  # clearance between neighbours in a row, and between an object and a container wall
ROW_ON_MARGIN = 0.01  # On: row centres stay this far inside the support radius


def half_extents(category: ObjectCategory) -> tuple[float, float]:
    """Half extents (x, y) in the body frame of an object's colliding parts."""
    hx = hy = 0.0
    for p in category.parts:
        if not p.collide:
            continue
        if p.kind in ("box", "ellipsoid"):
            ex, ey = p.size[0], p.size[1]
        elif p.kind == "prism":
            ex = ey = max(p.size[0], p.size[1])
        else:  # sphere, capsule (upright)
            ex = ey = p.size[0]
        hx, hy = max(hx, abs(p.pos[0]) + ex), max(hy, abs(p.pos[1]) + ey)
    return hx, hy


def row_half_widths(category: ObjectCategory) -> tuple[float, float]:
    """(along the row, across it): a box lies with its short side along the row, anything
    else is taken at its widest both ways (the expert does not align to its frame)."""
    hx, hy = half_extents(category)
    if any(p.kind == "box" and p.collide for p in category.parts):
        return min(hx, hy), max(hx, hy)
    return max(hx, hy), max(hx, hy)


def row_slots(target: ObjectCategory | FixtureCategory, predicate: str,
              objects: tuple[ObjectCategory, ...]) -> tuple[float, tuple[tuple[float, float], ...]]:
    """The row of ``objects`` (in order) going ``predicate`` (On / In) ``target``.

    Returns (row angle in the target frame: 0 = along x, pi/2 = along y, and each object's
    centre (x, y) in the target frame). Raises ValueError with the reason where they do not
    fit side by side: In, the objects and ``ROW_GAP`` between them and to the walls must fit
    the inner box (``inner_half``); On, centres ``ROW_ON_MARGIN`` inside ``support_radius``
    must leave ``ROW_GAP`` between neighbours.
    """
    if predicate == "In":
        usable = target.inner_half
    elif predicate == "On":
        usable = (target.support_radius, target.support_radius)
    else:
        raise ValueError(f"a row is for On / In, not {predicate}")
    axis = 1 if usable[1] >= usable[0] else 0
    length, across = usable[axis], usable[1 - axis]
    widths = [row_half_widths(c) for c in objects]
    names = " and ".join(c.name for c in objects)
    need = sum(2 * w for w, _ in widths)
    if predicate == "In":
        gap = (2 * length - need) / (len(objects) + 1)
        if gap < ROW_GAP:
            raise ValueError(f"{names} side by side need {100 * (need + (len(objects) + 1) * ROW_GAP):.1f} cm, "
                             f"the {target.name}'s inside is {200 * length:.1f} cm")
        wide = [c.name for c, (_, w) in zip(objects, widths) if w > across - ROW_GAP]
        if wide:
            raise ValueError(f"{', '.join(wide)} too wide for the {target.name}'s inside across the row")
        centres, edge = [], -length + gap
        for w, _ in widths:
            centres.append(edge + w)
            edge += 2 * w + gap
    else:
        span = length - ROW_ON_MARGIN  # evenly spaced centres from -span to +span
        step = 2 * span / (len(objects) - 1)
        need_step = max(widths[i][0] + widths[i + 1][0] + ROW_GAP for i in range(len(objects) - 1))
        if need_step > step + 1e-9:
            raise ValueError(f"{names} side by side need {100 * need_step:.1f} cm between neighbouring centres, "
                             f"the {target.name}'s support allows {100 * step:.1f} cm")
        centres = [-span + i * step for i in range(len(objects))]
    angle = 0.5 * math.pi if axis == 1 else 0.0
    return angle, tuple((c, 0.0) if axis == 0 else (0.0, c) for c in centres)
