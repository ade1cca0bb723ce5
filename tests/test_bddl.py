"""BDDL reader and the libero10 / libero90 suites: parsing, mapping, errors, coverage, scene builds."""

import dataclasses
import os
import re
import types

import jax
import mujoco
import numpy as np
import pytest

from sva_jax.sim import scene as scene_lib
from sva_jax.suite import Atom, bddl, categories, get_suite, libero, scenes
from sva_jax.suite.task import TaskSpecError, validate

STOVE_MOKA = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl"
WINE_RACK = "KITCHEN_SCENE4_put_the_wine_bottle_on_the_wine_rack"
CABINET = "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet_and_put_the_black_bowl_on_top_of_it.bddl"


def _bundled(suite: str, name: str) -> str:
    path = os.path.join(libero.BDDL_DIR, libero.SUITE_DIRS[suite], name)
    assert os.path.exists(path)
    return path


def _variant(tmp_path, old: str, new: str, name: str = STOVE_MOKA, suite: str = "libero10") -> str:
    text = open(_bundled(suite, name)).read()
    assert old in text
    path = tmp_path / name
    path.write_text(text.replace(old, new))
    return str(path)


# ---------------------------------------------------------------------- parse
def test_parse_stove_moka_pot():
    p = bddl.parse(_bundled("libero10", STOVE_MOKA))
    assert p.language == "turn on the stove and put the moka pot on it"
    assert p.fixtures == {"kitchen_table": "kitchen_table", "flat_stove_1": "flat_stove"}
    assert p.objects == {"chefmate_8_frypan_1": "chefmate_8_frypan", "moka_pot_1": "moka_pot"}
    assert set(p.regions) == {"kitchen_table_flat_stove_init_region", "kitchen_table_frypan_init_region",
                              "kitchen_table_moka_pot_init_region", "flat_stove_1_cook_region"}
    stove = p.regions["kitchen_table_flat_stove_init_region"]
    assert stove.target == "kitchen_table"
    np.testing.assert_allclose(stove.ranges, [(-0.21, 0.19, -0.19, 0.21)])
    assert stove.yaw == ((0.0, 0.0),)
    assert p.regions["flat_stove_1_cook_region"].ranges == ()
    assert p.obj_of_interest == ("moka_pot_1", "flat_stove_1")
    assert ("On", "moka_pot_1", "kitchen_table_moka_pot_init_region") in p.init
    assert p.goal == (("Turnon", "flat_stove_1"), ("On", "moka_pot_1", "flat_stove_1_cook_region"))


# -------------------------------------------------------------------- to_task
def test_to_task_stove_moka_pot():
    t = bddl.to_task(bddl.parse(_bundled("libero10", STOVE_MOKA)), max_steps=520)
    assert t.name == STOVE_MOKA[:-5] and t.scene == "KITCHEN_SCENE3" and t.max_steps == 520
    assert t.language == "turn on the stove and put the moka pot on it"
    assert [(e.name, e.category) for e in t.fixtures] == [("flat_stove_1", "flat_stove")]  # the table is not an entity
    assert {e.name: e.category for e in t.objects} == {"chefmate_8_frypan_1": "chefmate_8_frypan", "moka_pot_1": "moka_pot"}
    stove = t.entity("flat_stove_1")
    np.testing.assert_allclose(stove.region.x, (-0.21, -0.19))
    np.testing.assert_allclose(stove.region.y, (0.19, 0.21))
    assert stove.joint_init is None
    assert t.goal == (Atom("TurnOn", ("flat_stove_1",)), Atom("On", ("moka_pot_1", "flat_stove_1")))


def test_to_task_cabinet_yaw_joint_init_and_top_side():
    t = bddl.to_task(bddl.parse(_bundled("libero90", CABINET)))
    cab = t.entity("wooden_cabinet_1")
    # LIBERO turns its cabinet by pi to face the robot; our proxy faces the robot at yaw 0.
    np.testing.assert_allclose(cab.region.yaw, (0.0, 0.0), atol=1e-12)
    # Its three drawers are entities of their own, named like LIBERO's regions, where the cabinet stands.
    drawers = [f"wooden_cabinet_1_{level}_region" for level in ("top", "middle", "bottom")]
    assert [e.name for e in t.fixtures] == ["wooden_cabinet_1", *drawers]
    assert all(t.entity(n).region == cab.region and categories.is_part(t.entity(n).category) for n in drawers)
    top = t.entity(drawers[0])
    joint = categories.FIXTURES[top.category].joint
    assert joint.on_threshold <= top.joint_init <= joint.range[1]  # (Open wooden_cabinet_1_top_region)
    assert t.entity(drawers[2]).joint_init is None and cab.joint_init is None
    assert t.goal == (Atom("Close", (drawers[0],)), Atom("On", ("akita_black_bowl_1", "wooden_cabinet_1")))
    # LIBERO's white cabinet already faces the robot at yaw 0 (its files leave it at 0).
    white = bddl.to_task(bddl.parse(_bundled("libero90", "KITCHEN_SCENE5_close_the_top_drawer_of_the_cabinet.bddl")))
    np.testing.assert_allclose(white.entity("white_cabinet_1").region.yaw, (0.0, 0.0), atol=1e-12)


def test_to_task_shrinks_close_regions_about_their_centres():
    f = _bundled("libero90", "LIVING_ROOM_SCENE2_pick_up_the_milk_and_put_it_in_the_basket.bddl")
    p = bddl.parse(f)
    t = bddl.to_task(p)
    oj = t.entity("orange_juice_1").region
    x0, y0, x1, y1 = p.regions["living_room_table_orange_juice_init_region"].ranges[0]
    assert oj.center == pytest.approx((0.5 * (x0 + x1), 0.5 * (y0 + y1)))
    assert oj.x[1] - oj.x[0] < x1 - x0  # shrunk: LIBERO's region is too close to the cream cheese's
    validate(t)


# --------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "old, new, field, fragment",
    [
        ("(:goal", "(:notgoal", ":notgoal", "unknown section"),
        ("  (:goal\n    (And (Turnon flat_stove_1) (On moka_pot_1 flat_stove_1_cook_region))\n  )\n", "", ":goal", "missing"),
        ("(-0.21000000000000002 0.19 -0.19 0.21000000000000002)", "(-0.21 0.19 -0.19)", ":regions",
         "flat_stove_init_region: :ranges needs 4 numbers"),
        ("(-0.21000000000000002 0.19 -0.19 0.21000000000000002)", "(-0.21 0.19 -0.19 abc)", ":regions",
         "flat_stove_init_region: :ranges needs 4 numbers"),
        ("(Turnon flat_stove_1)", "(Levitate flat_stove_1)", ":goal", "unknown predicate 'Levitate'"),
        ("(On moka_pot_1 flat_stove_1_cook_region)", "(On moka_pot_1 oven_1)", ":goal", "'oven_1' is not a declared"),
        ("(On moka_pot_1 flat_stove_1_cook_region)", "(On moka_pot_1)", ":goal", "On takes 2 arguments"),
        ("    moka_pot_1 - moka_pot\n", "    moka_pot_1\n", ":objects", "moka_pot_1: no category"),
    ],
)
def test_malformed_file_names_file_and_field(tmp_path, old, new, field, fragment):
    path = _variant(tmp_path, old, new)
    with pytest.raises(bddl.BDDLError) as info:
        bddl.parse(path)
    assert not isinstance(info.value, bddl.UnsupportedTask)
    msg = str(info.value)
    assert msg.startswith(f"{STOVE_MOKA}: ({field})"), msg
    assert fragment in msg, msg


def test_unbalanced_parenthesis(tmp_path):
    with pytest.raises(bddl.BDDLError, match=r"\(syntax\) 1 unclosed"):
        bddl.parse(_variant(tmp_path, "(:obj_of_interest", "((:obj_of_interest"))


@pytest.mark.parametrize("suite", ["libero10", "libero90"])
def test_every_bundled_file_is_expressible(suite):
    """Every LIBERO-10 / LIBERO-90 file converts to a Task; what the suites still leave out is an expert
    limit with its reason (``libero.expert_limit``), never a file the reader cannot express."""
    for path in libero.files(suite):
        bddl.to_task(bddl.parse(path))


BASKET_PAIR = "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket.bddl"


def test_shared_target_converts_into_a_row():
    """Two objects In one basket: the task converts, the scene pairs them, the expert releases them apart."""
    from sva_jax.sim import expert as expert_lib

    t = bddl.to_task(bddl.parse(_bundled("libero10", BASKET_PAIR)))
    assert t.goal == (Atom("In", ("cream_cheese_1", "basket_1")), Atom("In", ("butter_1", "basket_1")))
    sc = scene_lib.build_scene([t])
    m = sc.mj_model
    geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    pairs = {frozenset((int(a), int(b))) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    assert frozenset((geom("cream_cheese_1_geom0"), geom("butter_1_geom0"))) in pairs  # they meet in the basket
    slots = expert_lib.row_slots(t)
    (x1, y1, yaw1), (x2, y2, yaw2) = slots["cream_cheese_1"], slots["butter_1"]
    inner = categories.OBJECTS["basket"].inner_half
    assert yaw1 == yaw2 and max(abs(x1), abs(x2)) < 1e-9  # a row along the basket's y, the jaw across it
    assert abs(y1) <= inner[1] and abs(y2) <= inner[1]  # both centres inside: In holds for both
    short = [min(categories.half_extents(categories.OBJECTS[c])) for c in ("cream_cheese", "butter")]
    assert y2 - y1 >= short[0] + short[1] + categories.ROW_GAP - 1e-9  # side by side, not overlapping
    single = bddl.to_task(bddl.parse(_bundled("libero90", "LIVING_ROOM_SCENE2_pick_up_the_butter_and_put_it_in_the_basket.bddl")))
    assert expert_lib.row_slots(single) == {}  # one object per target: released at the centre, as before


def test_shared_target_that_does_not_fit_is_refused(tmp_path):
    path = _variant(tmp_path, "(In cream_cheese_1 basket_1_contain_region) (In butter_1 basket_1_contain_region)",
                    "(In cream_cheese_1 basket_1_contain_region) (In butter_1 basket_1_contain_region) "
                    "(In milk_1 basket_1_contain_region) (In orange_juice_1 basket_1_contain_region)", name=BASKET_PAIR)
    with pytest.raises(bddl.UnsupportedTask, match=r"\(:goal\) cream_cheese_1 and butter_1 and milk_1 and orange_juice_1 "
                       r"all go In basket_1, but do not fit side by side: .*the basket's inside is 12.0 cm"):
        bddl.to_task(bddl.parse(path))


def test_unsupported_in_a_well_formed_variant(tmp_path):
    """An init atom we cannot express is refused, never dropped."""
    path = _variant(tmp_path, "(On moka_pot_1 kitchen_table_moka_pot_init_region)",
                    "(On moka_pot_1 kitchen_table_moka_pot_init_region) (In moka_pot_1 chefmate_8_frypan_1)")
    with pytest.raises(bddl.UnsupportedTask, match=r"\(:init\) \(In moka_pot_1 chefmate_8_frypan_1\)"):
        bddl.to_task(bddl.parse(path))


MICROWAVE_TOP = "KITCHEN_SCENE7_put_the_white_bowl_on_the_plate.bddl"


def test_bowl_starts_on_the_microwave_top():
    """(On white_bowl_1 microwave_1_top_side) in :init: the bowl stands on the microwave's roof, x / y in a
    square about its centre, its start height from the support (the env's and the checker's), paired with
    the roof only, and it stays there (MuJoCo C, 1 s)."""
    from sva_jax.sim import env as env_lib
    from sva_jax.suite import check, task as task_lib

    t = bddl.to_task(bddl.parse(_bundled("libero90", MICROWAVE_TOP)))
    bowl, mw, plate = t.entity("white_bowl_1"), t.entity("microwave_1"), t.entity("plate_1")
    assert bowl.support == "microwave_1" and plate.support is None
    microwave = categories.FIXTURES["microwave"]
    half = bddl.SUPPORT_START_HALF * microwave.support_radius
    np.testing.assert_allclose(bowl.region.center, mw.region.center, atol=1e-9)
    np.testing.assert_allclose([bowl.region.x[1] - bowl.region.x[0], bowl.region.y[1] - bowl.region.y[0]], [2 * half] * 2)
    assert task_lib.support_height(t, bowl) == microwave.top_height and task_lib.support_height(t, plate) == 0.0
    sc = scene_lib.build_scene([t])
    m = sc.mj_model
    geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    pairs = {frozenset(p) for p in zip(m.pair_geom1, m.pair_geom2)}
    roof = [k for k, p in enumerate(microwave.parts) if p.pos[2] + p.size[2] == pytest.approx(microwave.top_height)]
    assert pairs == {frozenset((geom("white_bowl_1_geom0"), geom(f"microwave_1_geom{k}"))) for k in roof} | {
        frozenset((geom("white_bowl_1_geom0"), geom("plate_1_geom0")))}
    env = env_lib.TabletopEnv([t], env_lib.EnvConfig(render=False))
    ta = env.task_arrays_list[0]
    i = env.object_names.index("white_bowl_1")
    np.testing.assert_allclose(ta.support_z, [microwave.top_height if n == "white_bowl_1" else 0.0 for n in env.object_names])
    z = scene_lib.TABLE_Z + microwave.top_height + categories.OBJECTS["white_bowl"].base_offset
    adr = sc.entities["white_bowl_1"].qpos_adr
    for q in (np.asarray(env.initial_qpos(jax.random.PRNGKey(3), ta)), check.sample_qpos(sc, t, np.random.default_rng(3))):
        assert q[adr + 2] == pytest.approx(z, abs=1e-6)
        assert ta.region_lo[i, 0] <= q[adr] <= ta.region_hi[i, 0] and ta.region_lo[i, 1] <= q[adr + 1] <= ta.region_hi[i, 1]
    d = mujoco.MjData(m)
    d.qpos[:] = q
    for _ in range(200):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.qpos[adr : adr + 3], q[adr : adr + 3], atol=2e-3)


@pytest.mark.parametrize("old, new, reason", [
    ("(On white_bowl_1 microwave_1_top_side)", "(On white_bowl_1 microwave_1_heating_region)",
     "(On white_bowl_1 microwave_1_heating_region): an object starts on the table or a fixture's top, "
     "microwave_1_heating_region is a container of microwave_1"),
    ("(On white_bowl_1 microwave_1_top_side)", "(On white_bowl_1 microwave_1_top_side) (On plate_1 microwave_1_top_side)",
     "(On plate_1 kitchen_table_plate_init_region): plate_1 is placed twice"),
])
def test_start_on_a_fixture_refusals(tmp_path, old, new, reason):
    path = _variant(tmp_path, old, new, name=MICROWAVE_TOP, suite="libero90")
    with pytest.raises(bddl.UnsupportedTask) as info:
        bddl.to_task(bddl.parse(path))
    assert info.value.field == ":init" and info.value.reason == reason


def test_start_support_must_be_a_fixture_top():
    t = bddl.to_task(bddl.parse(_bundled("libero90", MICROWAVE_TOP)))
    for support, fragment in (("plate_1", "'plate_1' is not a fixture of the task"), ("nothing", "'nothing' is not a fixture")):
        objects = tuple(dataclasses.replace(e, support=support) if e.name == "white_bowl_1" else e for e in t.objects)
        field = f"objects[{[e.name for e in t.objects].index('white_bowl_1')}].support"
        with pytest.raises(TaskSpecError, match=rf"field '{re.escape(field)}': {fragment}"):
            dataclasses.replace(t, objects=objects)


RIGHT_OF_PLATE = "LIVING_ROOM_SCENE6_put_the_chocolate_pudding_to_the_right_of_the_plate.bddl"
STACK_IN_TRAY = "LIVING_ROOM_SCENE4_stack_the_left_bowl_on_the_right_bowl_and_place_them_in_the_tray.bddl"


def _forward(sc, placed: dict[str, tuple[float, float, float]]):
    """The fields the predicates read, from MuJoCo C with the named objects at (x, y, z) (the rest parked)."""
    d = mujoco.MjData(sc.mj_model)
    d.qpos[:] = sc.home_qpos
    for name, pos in placed.items():
        adr = sc.entities[name].qpos_adr
        d.qpos[adr : adr + 7] = (*pos, 1.0, 0.0, 0.0, 0.0)
    mujoco.mj_forward(sc.mj_model, d)
    return types.SimpleNamespace(**{k: jax.numpy.asarray(getattr(d, k)) for k in ("xpos", "xmat", "qpos", "qvel")})


def test_table_region_goal_is_an_area_with_its_box():
    from sva_jax.sim import predicates

    t = bddl.to_task(bddl.parse(_bundled("libero90", RIGHT_OF_PLATE)))
    area = "living_room_table_plate_right_region"
    assert t.goal == (Atom("On", ("chocolate_pudding_1", area)),)
    e = t.entity(area)
    assert e.category == categories.TABLE_AREA and categories.is_area(e.category)
    np.testing.assert_allclose((e.region.x, e.region.y), ((0.1, 0.2), (0.05, 0.15)))
    sc = scene_lib.build_scene([t])
    assert sc.entities[area].geoms == ()  # nothing to collide with
    goal = predicates.goal_arrays(sc, t)
    assert int(goal.code[0]) == predicates.ON_AREA
    np.testing.assert_allclose(goal.params[0, :2], (0.05, 0.05), atol=1e-6)
    z = scene_lib.TABLE_Z + categories.OBJECTS["chocolate_pudding"].base_offset
    holds = lambda x, y, z: bool(predicates.atom_values(goal, _forward(sc, {"chocolate_pudding_1": (x, y, z)}))[0])
    assert holds(0.17, 0.12, z)  # inside the box, on the table
    assert not holds(0.17, -0.1, z)  # to the left of the plate
    assert not holds(0.25, 0.1, z)  # behind the box
    assert not holds(0.15, 0.1, z + 0.08)  # above it, not on the table
    # Objects may start inside an area: it is no body (the plate's region touches this one).
    validate(t)


def test_stack_is_built_bottom_first_and_bowls_support():
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    t = bddl.to_task(bddl.parse(_bundled("libero90", STACK_IN_TRAY)))
    assert t.goal == (Atom("On", ("akita_black_bowl_1", "akita_black_bowl_2")),
                      Atom("In", ("akita_black_bowl_2", "wooden_tray_1")))
    assert [expert_lib.stack_level(t, a) for a in t.goal] == [1, 0]
    sc = scene_lib.build_scene([t])
    phases = expert_lib.phases_for(sc, t)
    site = lambda n: sc.entities[n].site
    assert phases[0].anchor == site("akita_black_bowl_2") and phases[4].anchor == site("wooden_tray_1")  # lower bowl first
    assert phases[8].anchor == site("akita_black_bowl_1") and phases[12].anchor == site("akita_black_bowl_2")
    goal = predicates.goal_arrays(sc, t)
    bowl = categories.OBJECTS["akita_black_bowl"]
    z0 = scene_lib.TABLE_Z + bowl.base_offset
    d = _forward(sc, {"akita_black_bowl_2": (0.0, 0.0, z0), "akita_black_bowl_1": (0.005, 0.0, z0 + 2 * bowl.top_height)})
    assert bool(predicates.atom_values(goal, d)[0])  # on the lower bowl's top
    d = _forward(sc, {"akita_black_bowl_2": (0.0, 0.0, z0), "akita_black_bowl_1": (0.1, 0.0, z0)})
    assert not bool(predicates.atom_values(goal, d)[0])  # beside it


BOTTOM_DRAWER = "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it.bddl"


def test_drawer_holds_what_is_put_in_it_and_opens_on_its_own():
    """A cabinet's drawer: In is tested in its moving box (so a closed drawer carries what it holds),
    each drawer has its own joint, what goes In is paired with the drawer's box, and the expert drops
    into the open drawer's front part and pushes it shut from its (wider) initial opening."""
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    t = bddl.to_task(bddl.parse(_bundled("libero10", BOTTOM_DRAWER)))
    drawer = "white_cabinet_1_bottom_region"
    assert t.goal == (Atom("Close", (drawer,)), Atom("In", ("akita_black_bowl_1", drawer)))
    assert t.entity(drawer).joint_init == pytest.approx(0.14)  # (Open white_cabinet_1_bottom_region)
    sc = scene_lib.build_scene([t])
    m, e = sc.mj_model, sc.entities[drawer]
    others = [sc.entities[f"white_cabinet_1_{lv}_region"] for lv in ("top", "middle")]
    assert len({e.qpos_adr, *(o.qpos_adr for o in others)}) == 3  # three joints
    geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    pairs = {frozenset((int(a), int(b))) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    floor = next(k for k, p in enumerate(categories.FIXTURES[t.entity(drawer).category].joint.moving_parts) if p.pairs_only)
    assert frozenset((geom("akita_black_bowl_1_geom0"), geom(f"{drawer}_moving{floor}"))) in pairs
    goal = predicates.goal_arrays(sc, t)
    bowl = categories.OBJECTS["akita_black_bowl"]

    def values(opening, dx=0.0, dz=0.0, drop_at=0.14):
        d = mujoco.MjData(m)
        d.qpos[:] = sc.home_qpos
        d.qpos[e.qpos_adr] = drop_at
        mujoco.mj_kinematics(m, d)
        drop = np.array(d.site_xpos[e.site])  # where the expert releases, with the drawer at drop_at
        d.qpos[e.qpos_adr] = opening
        adr = sc.entities["akita_black_bowl_1"].qpos_adr
        d.qpos[adr : adr + 7] = (drop[0] - (opening - drop_at) + dx, drop[1], drop[2] + bowl.base_offset + dz, 1, 0, 0, 0)
        mujoco.mj_forward(m, d)
        fields = {k: jax.numpy.asarray(getattr(d, k)) for k in ("xpos", "xmat", "qpos", "qvel")}
        return [bool(v) for v in predicates.atom_values(goal, types.SimpleNamespace(**fields))[:2]]

    cab_x = sc.mj_model.body_pos[sc.entities["white_cabinet_1"].body][0]
    assert values(0.14) == [False, True]  # in the open drawer: In, not Close
    assert values(0.0) == [True, True]  # carried in as it closed
    assert values(0.14, dx=-0.12) == [False, False]  # in front of the drawer
    assert values(0.14, dz=0.1) == [False, False]  # above it
    # The drop point lies in front of the cabinet and of the closed drawers' handle bars above it.
    d = mujoco.MjData(m)
    d.qpos[:] = sc.home_qpos
    d.qpos[e.qpos_adr] = 0.14
    mujoco.mj_kinematics(m, d)
    bars = min(d.site_xpos[o.handle_site][0] for o in others)
    assert d.site_xpos[e.site][0] < bars - 0.02 and d.site_xpos[e.site][0] < cab_x - 0.1
    phases = expert_lib.phases_for(sc, t)
    assert phases[0].anchor == sc.entities["akita_black_bowl_1"].site and phases[4].anchor == e.site  # In first
    assert phases[8].anchor == e.handle_site and phases[10].offset[0] == pytest.approx(0.14)  # then push it shut


CADDY_BACK = "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy.bddl"


def test_caddy_compartments_hold_a_standing_book_along_them():
    """A desk caddy's four compartments are entities of their own beside one another; In holds for
    a book standing in one (not in its neighbour, not above it), its walls are paired with the book,
    and the expert carries the book with its face along the compartment (the jaw across it)."""
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    t = bddl.to_task(bddl.parse(_bundled("libero10", CADDY_BACK)))
    sides = ("front", "back", "left", "right")
    assert [e.name for e in t.fixtures] == ["desk_caddy_1"] + [f"desk_caddy_1_{s}_contain_region" for s in sides]
    back = "desk_caddy_1_back_contain_region"
    assert t.goal == (Atom("In", ("black_book_1", back)),)
    sc = scene_lib.build_scene([t])
    m = sc.mj_model
    geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    pairs = {frozenset((int(a), int(b))) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    assert all(frozenset((geom("black_book_1_geom0"), geom(f"{back}_geom{k}"))) in pairs for k in range(5))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    centre = {s: np.array(d.xpos[sc.entities[f"desk_caddy_1_{s}_contain_region"].body]) for s in sides}
    caddy = np.array(d.xpos[sc.entities["desk_caddy_1"].body])
    # LIBERO turns the caddy by pi: its front faces the camera (+x), its right is at +y, where
    # LIBERO's "to the right of the caddy" region lies.
    assert centre["front"][0] > caddy[0] > centre["back"][0] and centre["right"][1] > caddy[1] > centre["left"][1]
    goal = predicates.goal_arrays(sc, t)
    book = categories.OBJECTS["black_book"]
    holds = lambda p, yaw: bool(predicates.atom_values(goal, _forward_yaw(sc, "black_book_1", p, yaw))[0])
    up = np.array([0.0, 0.0, book.base_offset])
    assert holds(centre["back"] + up, 0.5 * np.pi)  # standing in it, its face along the compartment (world y)
    assert not holds(centre["front"] + up, 0.5 * np.pi)  # in another compartment
    assert not holds(centre["back"] + up + [0.0, 0.0, 0.1], 0.5 * np.pi)  # above it
    slot = expert_lib.compartment_slot(t, t.goal[0])
    # the back compartment runs along world y: the book's long side along the gripper's yaw (its x
    # axis), the jaw closing across the book's 3 cm thickness, so yaw -pi/2 (not pi/2: LIBERO's book
    # starts at -90..-45 degrees, gripped at the same yaw)
    assert slot == (0.0, 0.0, pytest.approx(-0.5 * np.pi))
    left = Atom("In", ("black_book_1", "desk_caddy_1_left_contain_region"))
    assert expert_lib.compartment_slot(t, left)[2] == pytest.approx(0.0, abs=1e-9)  # along x: a quarter turn
    phases = expert_lib.phases_for(sc, t)
    assert phases[4].anchor == sc.entities[back].site and all(p.yaw == slot[2] for p in phases[3:9])
    # into a compartment the jaw closes across the book's thickness (turn 0: its short side is body y);
    # LIBERO's 10 cm book does not fit the 8 cm jaw the other way
    assert all(p.long_grasp and p.turn == 0.0 for p in phases[:3])
    # ... nearest the book's own start yaw (the middle of -90..-45 degrees), carried at CARRY_SPEED
    assert all(p.yaw == pytest.approx(-0.375 * np.pi) for p in phases[:3])
    assert phases[4].speed == expert_lib.CARRY_SPEED
    book_site = sc.entities["black_book_1"].site
    assert phases[5].held == book_site and phases[5].offset == phases[4].offset  # centred over it before going down
    # centred again with its bottom ENTRY_GAP above the rim, then in, down to 1 cm above the floor
    comp = categories.FIXTURES["desk_caddy_back_compartment"]
    assert phases[6].held == book_site
    assert phases[6].offset[2] == pytest.approx(comp.rim_height + book.base_offset + book.grasp_height + expert_lib.ENTRY_GAP)
    assert phases[7].held == book_site and phases[7].speed == expert_lib.ENTRY_SPEED
    assert phases[7].offset[2] == pytest.approx(book.base_offset + book.grasp_height + 0.01)


def test_caddy_compartment_in_needs_the_book_below_the_rim():
    """A book lying flat across a compartment's wall tops (its centre 1.5 cm above the 8 cm rim:
    inside the old rim + 2 cm bound) is not In it; one standing on its floor is. The other
    containers keep their 2 cm above the rim (a bowl stands above a 3 cm tray's rim)."""
    from sva_jax.sim import predicates

    t = bddl.to_task(bddl.parse(_bundled("libero10", CADDY_BACK)))
    sc = scene_lib.build_scene([t])
    goal = predicates.goal_arrays(sc, t)
    back = sc.entities["desk_caddy_1_back_contain_region"]
    comp = categories.FIXTURES["desk_caddy_back_compartment"]
    book = categories.OBJECTS["black_book"]
    assert goal.params[0, 2] == pytest.approx(comp.rim_height)
    d = mujoco.MjData(sc.mj_model)
    mujoco.mj_kinematics(sc.mj_model, d)
    centre = np.array(d.xpos[back.body])
    holds = lambda p, quat: bool(predicates.atom_values(goal, _forward_pose(sc, "black_book_1", p, quat))[0])
    standing = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))  # its face along the compartment (world y)
    assert holds(centre + [0.0, 0.0, book.base_offset], standing)
    # flat on its face across the compartment: its 14 cm height along world x over both walls, its
    # 3 cm thickness upright (body x, y, z -> world y, z, x), resting on the wall tops
    flat = (0.5, 0.5, 0.5, 0.5)
    lying = centre + [0.0, 0.0, comp.rim_height + 0.015]
    assert lying[2] - centre[2] < comp.rim_height + 0.02  # within the old bound
    assert not holds(lying, flat)
    for c in ("basket", "wooden_tray"):
        assert categories.OBJECTS[c].rim_slack == pytest.approx(0.02)


def _forward_pose(sc, name, pos, quat):
    """The predicates' fields with object ``name`` at ``pos`` with orientation ``quat`` (w, x, y, z)."""
    d = mujoco.MjData(sc.mj_model)
    d.qpos[:] = sc.home_qpos
    adr = sc.entities[name].qpos_adr
    d.qpos[adr : adr + 7] = (*pos, *quat)
    mujoco.mj_forward(sc.mj_model, d)
    return types.SimpleNamespace(**{k: jax.numpy.asarray(getattr(d, k)) for k in ("xpos", "xmat", "qpos", "qvel")})


def _forward_yaw(sc, name, pos, yaw):
    """The predicates' fields with object ``name`` at ``pos`` turned by ``yaw`` (the rest parked)."""
    d = mujoco.MjData(sc.mj_model)
    d.qpos[:] = sc.home_qpos
    adr = sc.entities[name].qpos_adr
    d.qpos[adr : adr + 7] = (*pos, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    mujoco.mj_forward(sc.mj_model, d)
    return types.SimpleNamespace(**{k: jax.numpy.asarray(getattr(d, k)) for k in ("xpos", "xmat", "qpos", "qvel")})


MICROWAVE = "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it.bddl"


def test_microwave_door_opens_on_its_hinge_and_holds_what_is_put_inside():
    """The microwave: a hinged door (Open / Close on its angle, starting open as the file says), In
    its cavity under the roof (not on the table in front, not on the roof), the mug paired with the
    shell, and the expert's door waypoints on the handle's real arc for either yaw."""
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    t = bddl.to_task(bddl.parse(_bundled("libero10", MICROWAVE)))
    assert t.goal == (Atom("In", ("white_yellow_mug_1", "microwave_1")), Atom("Close", ("microwave_1",)))
    joint = categories.FIXTURES["microwave"].joint
    assert joint.kind == "hinge" and joint.on_threshold < t.entity("microwave_1").joint_init <= joint.range[1]
    sc = scene_lib.build_scene([t])
    m, mw = sc.mj_model, sc.entities["microwave_1"]
    goal = predicates.goal_arrays(sc, t)

    def values(angle, mug):
        d = mujoco.MjData(m)
        d.qpos[:] = sc.home_qpos
        d.qpos[mw.qpos_adr] = angle
        adr = sc.entities["white_yellow_mug_1"].qpos_adr
        d.qpos[adr : adr + 7] = (*mug, 1.0, 0.0, 0.0, 0.0)
        mujoco.mj_forward(m, d)
        fields = {k: jax.numpy.asarray(getattr(d, k)) for k in ("xpos", "xmat", "qpos", "qvel")}
        return [bool(v) for v in predicates.atom_values(goal, types.SimpleNamespace(**fields))[:2]]

    base = np.array(m.body_pos[mw.body])
    mug_z = categories.MICROWAVE_FLOOR + categories.OBJECTS["white_yellow_mug"].base_offset
    assert values(0.0, base + [0.0, 0.0, mug_z]) == [True, True]  # inside, door shut
    assert values(1.2, base + [0.0, 0.0, mug_z]) == [True, False]  # inside, door open
    assert values(0.0, base + [0.0, -0.2, categories.OBJECTS["white_yellow_mug"].base_offset])[0] is False  # in front
    assert values(0.0, base + [0.0, 0.0, 0.18 + 0.03])[0] is False  # on the roof
    # The expert's hook point follows the handle on its arc, for the yaw of scene 6 (0) and of scene 7 (pi).
    for yaw in (0.0, np.pi):
        ty = dataclasses.replace(t, fixtures=tuple(dataclasses.replace(e, region=dataclasses.replace(e.region, yaw=(yaw, yaw)))
                                                  for e in t.fixtures))
        sy = scene_lib.build_scene([ty])
        opening = expert_lib._door(sy, ty, "microwave_1", open_=True, start=0.0)
        d = mujoco.MjData(sy.mj_model)
        for k, angle in enumerate((0.0, *expert_lib.DOOR_PULL)):
            d.qpos[sy.entities["microwave_1"].qpos_adr] = angle
            mujoco.mj_kinematics(sy.mj_model, d)
            e = sy.entities["microwave_1"]
            handle, pivot = d.site_xpos[e.handle_site], d.site_xpos[e.pivot_site]
            towards_door = d.xmat[sy.entities["microwave_1"].moving_body].reshape(3, 3)[:, 1]  # the door's +y
            gap = handle + categories.DRAWER_GAP_CENTER * towards_door
            np.testing.assert_allclose(pivot + opening[1 + k].offset, gap, atol=1e-6)
    plan = expert_lib.phases_for(sc, t)
    assert plan[0].anchor == sc.entities["white_yellow_mug_1"].site and plan[10].anchor == mw.pivot_site  # in, then shut


SHELF_UNDER = "STUDY_SCENE4_pick_up_the_book_on_the_right_and_place_it_under_the_cabinet_shelf.bddl"


def test_shelf_layers_take_a_standing_book_through_the_front():
    """The two-layer shelf: two layers (entities named like LIBERO's regions) one above the other, open
    at the front; In holds on the right board only, the top board is a support, and the expert slides
    the book in edge first from the open side at the layer's height, the jaw across the opening."""
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    t = bddl.to_task(bddl.parse(_bundled("libero90", SHELF_UNDER)))
    bottom, top = "wooden_two_layer_shelf_1_bottom_region", "wooden_two_layer_shelf_1_top_region"
    assert t.goal == (Atom("In", ("yellow_book_1", bottom)),)
    assert {e.name for e in t.fixtures} == {"wooden_two_layer_shelf_1", top, bottom}
    sc = scene_lib.build_scene([t])
    d = mujoco.MjData(sc.mj_model)
    mujoco.mj_kinematics(sc.mj_model, d)
    floor = {n: np.array(d.xpos[sc.entities[n].body]) for n in (bottom, top)}
    assert floor[top][2] - floor[bottom][2] == pytest.approx(categories.SHELF_BOARDS[1] - categories.SHELF_BOARDS[0])
    assert floor[bottom][2] == pytest.approx(scene_lib.TABLE_Z + categories.SHELF_BOARD)
    goal = predicates.goal_arrays(sc, t)
    book = categories.OBJECTS["yellow_book"]
    up = np.array([0.0, 0.0, book.base_offset])
    holds = lambda p: bool(predicates.atom_values(goal, _forward_yaw(sc, "yellow_book_1", p, 0.5 * np.pi))[0])
    assert holds(floor[bottom] + up)
    assert not holds(floor[top] + up)  # the other layer
    assert not holds(floor[bottom] + up + [0.0, -0.15, 0.0])  # in front of the shelf (it opens towards -y)
    layer = categories.FIXTURES["wooden_two_layer_shelf_bottom_layer"]
    assert 2 * book.top_height + 0.022 < layer.rim_height - 0.005  # a standing book carried in 2.2 cm up clears the board above
    phases = expert_lib.phases_for(sc, t)
    site = sc.entities[bottom].site
    inside = next(p for p in phases if p.anchor == site and p.offset[:2] == (0.0, 0.0))
    outside = next(p for p in phases if p.anchor == site)
    assert outside.offset[1] < -0.15 and inside.offset[2] == pytest.approx(outside.offset[2] - 0.12)  # from the front (-y)
    bottom_edge = inside.offset[2] - book.grasp_height - book.base_offset  # the book's bottom above the board
    assert 0.0 < bottom_edge < 0.03
    assert phases[3].yaw == pytest.approx(0.5 * np.pi)  # carried with the jaw across the opening
    assert phases[0].long_grasp and phases[0].yaw == pytest.approx(0.25 * np.pi)  # grasped a quarter turn short of it


def test_shelf_top_and_wine_rack_are_reached_by_a_carry_up_then_across():
    """On the shelf's top (37 cm) and into the wine rack's socket: the expert lifts the object until it
    clears the fixture (``carry_over``) before carrying it across, so no diagonal carry meets a wall; the
    wine bottle stands in the socket (On holds there, not on the rack's wall, not on the table)."""
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    name = "STUDY_SCENE4_pick_up_the_book_on_the_left_and_place_it_on_top_of_the_shelf"
    t = next(t for t in get_suite("libero90") if t.name == name)
    sc = scene_lib.build_scene([t])
    phases = expert_lib.phases_for(sc, t)
    assert phases[4].anchor == sc.ee_site  # straight up from the lift
    shelf = categories.FIXTURES["wooden_two_layer_shelf"]
    book = categories.OBJECTS["yellow_book"]
    assert phases[5].offset[2] - book.grasp_height - book.base_offset == pytest.approx(shelf.carry_over)

    t = bddl.to_task(bddl.parse(_bundled("libero90", WINE_RACK + ".bddl")))
    assert t.goal == (Atom("On", ("wine_bottle_1", "wine_rack_1")),)
    sc = scene_lib.build_scene([t])
    d = mujoco.MjData(sc.mj_model)
    mujoco.mj_kinematics(sc.mj_model, d)
    rack = np.array(d.xpos[sc.entities["wine_rack_1"].body])
    bottle = categories.OBJECTS["wine_bottle"]
    goal = predicates.goal_arrays(sc, t)
    holds = lambda p: bool(predicates.atom_values(goal, _forward_yaw(sc, "wine_bottle_1", p, 0.0))[0])
    socket = rack + [0.0, 0.0, categories.WINE_RACK_SOCKET[1] + bottle.base_offset]
    assert holds(socket)
    assert not holds(rack + [0.07, 0.0, categories.WINE_RACK_TOP + bottle.base_offset])  # on a wall's top
    assert not holds(rack + [0.0, 0.2, bottle.base_offset])  # on the table beside it
    m = sc.mj_model
    geom = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    pairs = {frozenset((int(a), int(b))) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    assert all(frozenset((geom("wine_bottle_1_geom0"), geom(f"wine_rack_1_geom{k}"))) in pairs for k in range(5))


BOTH_MOKA_POTS = "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove"


def test_prisms_are_gripped_on_two_faces():
    """The wine bottle's 12-sided and the moka pot's 8-sided prism have vertex edges on their y axes, where the jaw
    closes at yaw 0: gripped on two of them, they walked along the pads and tipped out of the jaw in MJX. Their
    grasp turns the jaw by pi / sides, so the jaw closes along two faces' normals; the lift turns it back. In a
    row (both moka pots on the stove) the grasp is the face grasp nearest the slot's yaw, a face's half pitch
    from it, and the lift turns to the slot's yaw; the tapered pot, hanging tilted, is lowered by its bottom
    centre (``held_below``), on which it rights itself once released. No other moved object's grasp changes,
    and no other plan servoes a point below a held site."""
    from sva_jax.sim import expert as expert_lib

    def on_faces(category: str, yaw: float) -> bool:  # the jaw (closing along the gripper's y) square on two faces
        (rb, rt, hh, sides), = (p.size for p in categories.OBJECTS[category].parts)
        bottom = scene_lib._prism_vertices(rb, rt, hh, int(sides))[:int(sides), :2]  # the body frames are the world's
        normals = bottom + np.roll(bottom, -1, axis=0)  # each bottom edge's midpoint lies along its face's normal
        square_on = lambda points: np.max(np.abs(points @ [-np.sin(yaw), np.cos(yaw)]) / np.linalg.norm(points, axis=1))
        return square_on(normals) == pytest.approx(1.0) and square_on(bottom) < 0.999

    libero90, libero10 = ({t.name: t for t in get_suite(s)} for s in ("libero90", "libero10"))
    for task, obj, category in ((libero90[WINE_RACK], "wine_bottle_1", "wine_bottle"),
                                (libero90["KITCHEN_SCENE3_put_the_moka_pot_on_the_stove"], "moka_pot_1", "moka_pot")):
        sc = scene_lib.build_scene([task])
        phases, site = expert_lib.phases_for(sc, task), sc.entities[obj].site
        assert expert_lib._yaw_of(task, obj) == 0.0 and not on_faces(category, 0.0)  # at yaw 0: two vertex edges
        assert all(p.anchor == site and not p.align_yaw and on_faces(category, p.yaw) for p in phases[:3])
        assert phases[3].yaw == 0.0 and phases[2].grip == expert_lib.CLOSE

    task = libero10[BOTH_MOKA_POTS]
    sc, slots = scene_lib.build_scene([task]), expert_lib.row_slots(task)
    phases = expert_lib.phases_for(sc, task)
    for obj in ("moka_pot_1", "moka_pot_2"):
        k = next(i for i, p in enumerate(phases) if p.anchor == sc.entities[obj].site)
        slot_yaw = slots[obj][2]
        assert not on_faces("moka_pot", slot_yaw)  # the row's own yaw meets two vertex edges
        assert all(on_faces("moka_pot", p.yaw) and abs(p.yaw - slot_yaw) == pytest.approx(np.pi / 8) for p in phases[k:k + 3])
        assert phases[k + 2].grip == expert_lib.CLOSE and phases[k + 3].yaw == pytest.approx(slot_yaw)
        release = phases[k + 5]
        assert release.held == sc.entities[obj].site and release.offset[:2] == pytest.approx(slots[obj][:2])
        assert release.held_below == categories.OBJECTS["moka_pot"].base_offset and phases[k + 6].grip == expert_lib.OPEN
    assert expert_lib.tapered(categories.OBJECTS["moka_pot"]) and not expert_lib.tapered(categories.OBJECTS["cube"])
    below = set()
    for suite in ("tiny", "libero10", "libero90"):
        for scene_tasks in scenes(get_suite(suite)).values():
            sc = scene_lib.build_scene(list(scene_tasks))
            below |= {t.name for t in scene_tasks if any(p.held_below for p in expert_lib.phases_for(sc, t))}
    assert below == {BOTH_MOKA_POTS}
    turned = {(s, task.name, a.args[0]) for s in ("libero10", "libero90") for task in get_suite(s) for a in task.goal
              if a.predicate in ("On", "In") and expert_lib.grasp_yaw(task, a.args[0]) is not None}
    assert turned == {("libero90", WINE_RACK, "wine_bottle_1"),
                      ("libero90", "KITCHEN_SCENE4_put_the_wine_bottle_in_the_bottom_drawer_of_the_cabinet", "wine_bottle_1"),
                      ("libero90", "KITCHEN_SCENE3_put_the_moka_pot_on_the_stove", "moka_pot_1"),
                      ("libero90", "KITCHEN_SCENE8_put_the_right_moka_pot_on_the_stove", "moka_pot_1"),
                      ("libero10", STOVE_MOKA.removesuffix(".bddl"), "moka_pot_1"),
                      ("libero10", BOTH_MOKA_POTS, "moka_pot_1"), ("libero10", BOTH_MOKA_POTS, "moka_pot_2")}


def test_stack_cycle_is_refused(tmp_path):
    text = open(_bundled("libero90", STACK_IN_TRAY)).read()
    old = "(In akita_black_bowl_2 wooden_tray_1_contain_region)"
    assert old in text
    path = tmp_path / STACK_IN_TRAY
    path.write_text(text.replace(old, "(On akita_black_bowl_2 akita_black_bowl_1)"))
    with pytest.raises(bddl.UnsupportedTask, match=r"\(:goal\) akita_black_bowl_1 and akita_black_bowl_2: .*cycle"):
        bddl.to_task(bddl.parse(str(path)))


def test_standing_book_is_gripped_across_its_thickness():
    """A book is too wide for the jaw along its face: the expert grips it across its 3 cm thickness
    whatever its yaw (LIBERO turns books by up to -90 degrees), so it passes the expert's limit."""
    from sva_jax.sim import expert as expert_lib

    book = categories.OBJECTS["black_book"]
    assert 2 * max(categories.half_extents(book)) > expert_lib.MAX_GRASP_SPAN
    assert expert_lib.long_grasp(book) and expert_lib.grasp_span(book) == pytest.approx(0.03)
    assert not expert_lib.long_grasp(categories.OBJECTS["butter"])  # a box that fits keeps its old grasp
    t = bddl.to_task(bddl.parse(_bundled("libero90", "STUDY_SCENE4_pick_up_the_book_on_the_left_and_place_it_on_top_of_the_shelf.bddl")))
    assert libero.expert_limit(t) is None
    phases = expert_lib.phases_for(scene_lib.build_scene([t]), t)
    assert all(p.long_grasp and p.align_yaw for p in phases[:3]) and not phases[3].long_grasp


PAN_FILES = ("KITCHEN_SCENE3_put_the_frying_pan_on_the_stove.bddl", "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_frying_pan_on_it.bddl",
             "KITCHEN_SCENE9_put_the_frying_pan_on_top_of_the_cabinet.bddl",
             "KITCHEN_SCENE9_turn_on_the_stove_and_put_the_frying_pan_on_it.bddl")


def test_frying_pan_is_gripped_by_its_handle():
    """The pan's handle: its bounding circle counts in the overlap checks (turned with the pan), the jaw spans
    the handle's 3 cm at the category's grasp point, the handle's contacts have torsional friction, and the
    plan carries the pan by it at its yaw and lowers it servoing the pan's own centre."""
    from sva_jax.sim import expert as expert_lib
    from sva_jax.suite.task import Entity, Region, footprint_gap

    pan = categories.OBJECTS["chefmate_8_frypan"]
    assert expert_lib.grasp_span(pan) == pytest.approx(0.03) and pan.grasp_point != (0.0, 0.0)
    at = lambda name, cat, x, yaw=0.0: Entity(name, cat, Region((x, x), (0.0, 0.0), (yaw, yaw)))
    hx, hy, hr = pan.footprint_extra[0]
    x = hx + hr + categories.OBJECTS["cube"].footprint_radius - 0.005  # a cube 5 mm into the handle's circle
    assert x > pan.footprint_radius + categories.OBJECTS["cube"].footprint_radius  # (clear of the disc's)
    for yaw, sign in ((0.0, 1.0), (np.pi, -1.0)):
        assert footprint_gap(at("pan", pan.name, 0.0, yaw), at("cube", "cube", sign * x)) == pytest.approx(-0.005)
        assert footprint_gap(at("pan", pan.name, 0.0, yaw), at("cube", "cube", -sign * x)) > 0.0
    cov = libero.coverage("libero90")
    assert all(cov[f] == "ok" for f in PAN_FILES), [cov[f] for f in PAN_FILES]
    t = bddl.to_task(bddl.parse(_bundled("libero90", PAN_FILES[0])))
    sc = scene_lib.build_scene([t])
    condim = {k: int(sc.mj_model.geom_condim[mujoco.mj_name2id(sc.mj_model, mujoco.mjtObj.mjOBJ_GEOM, f"chefmate_8_frypan_1_geom{k}")])
              for k in range(len(pan.parts))}
    assert categories.grasp_parts(pan) == (2,) and condim == {0: 3, 1: 3, 2: 4}  # torsional friction on the handle only
    phases, site = expert_lib.phases_for(sc, t), sc.entities["chefmate_8_frypan_1"].site
    assert all(p.grasp == pan.grasp_point and p.long_grasp and p.turn == 0.0 and p.anchor == site for p in phases[:3])
    assert phases[5].held == site and phases[5].anchor == sc.entities["flat_stove_1"].site  # lowered by its centre
    plan = expert_lib.make_plan(sc, t)
    np.testing.assert_allclose(plan.grasp[:3], [pan.grasp_point] * 3)
    assert not plan.grasp[8:].any()  # padding


PAN_LAYER_FILES = ("KITCHEN_SCENE9_put_the_frying_pan_on_the_cabinet_shelf.bddl",
                   "KITCHEN_SCENE9_put_the_frying_pan_under_the_cabinet_shelf.bddl")


@pytest.mark.parametrize("name", PAN_LAYER_FILES)
def test_frying_pan_goes_into_a_shelf_layer_disc_first(name):
    """Into a shelf layer (front entry) the pan is gripped by its handle too, not at its centre: the wrist
    turns on the carry so that the handle points out of the open front, the disc is set down on the
    layer's board just past its front edge and slid in on it, its centre servoed to inside the inner
    box while the grip stays in front of the opening; a book's front entry is unchanged."""
    from sva_jax.sim import expert as expert_lib

    t = bddl.to_task(bddl.parse(_bundled("libero90", name)))
    (atom,) = t.goal
    sc = scene_lib.build_scene([t])
    pan, layer = categories.OBJECTS["chefmate_8_frypan"], categories.FIXTURES[t.entity(atom.args[1]).category]
    phases, site, target = expert_lib.phases_for(sc, t), sc.entities[atom.args[0]].site, sc.entities[atom.args[1]].site
    assert all(p.grasp == pan.grasp_point and p.long_grasp and p.anchor == site for p in phases[:3])
    yaw_t = expert_lib._yaw_of(t, atom.args[1])
    local = lambda p: expert_lib._rot(-yaw_t, *p.offset[:2])  # the offset in the layer's frame (open at -y)
    carry, set_down, inside = phases[4], phases[7], phases[8]
    assert expert_lib._yaw_of(t, atom.args[0]) == 0.0 and phases[0].yaw == 0.0  # gripped with the jaw at the pan's yaw
    assert carry.yaw == pytest.approx(np.remainder(yaw_t - 0.5 * np.pi + np.pi, 2 * np.pi) - np.pi)  # the handle (+x) out of the front
    assert local(carry)[1] < -layer.inner_half[1] - pan.grasp_point[0]  # the grip, and so the disc, in front of it
    assert -layer.inner_half[1] - pan.footprint_radius < local(set_down)[1] < -layer.inner_half[1]  # far edge over the board
    assert set_down.held == inside.held == site and set_down.anchor == inside.anchor == target
    assert set_down.offset[2] == inside.offset[2] < pan.base_offset + pan.grasp_height + 0.01  # on the board
    x, y = local(inside)
    assert abs(x) < 1e-9 and -layer.inner_half[1] < y < 0.0 and y + pan.footprint_radius < layer.inner_half[1] + 0.005
    assert y - pan.grasp_point[0] < -layer.inner_half[1]  # the grip stays out of the layer
    assert phases[9].grip == expert_lib.OPEN and len(phases) <= expert_lib.MAX_PHASES


SALAD_TRAY = "LIVING_ROOM_SCENE4_pick_up_the_salad_dressing_and_put_it_in_the_tray.bddl"


def test_round_object_near_the_base_is_picked_from_the_side():
    """The salad dressing starts 23-28 cm from the robot's base, where the arm cannot reach straight down over
    it: the plan turns the wrist, comes down beside it (away from the base) and slides in along the open jaw.
    Of every supported task's moved objects it is the only one so near (every other plan is unchanged)."""
    from sva_jax.sim import expert as expert_lib

    t = bddl.to_task(bddl.parse(_bundled("libero90", SALAD_TRAY)))
    sc = scene_lib.build_scene([t])
    phases, site = expert_lib.phases_for(sc, t), sc.entities["new_salad_dressing_1"].site
    assert all(p.anchor == site and p.yaw == expert_lib.NEAR_BASE_YAW for p in phases[:4])
    side, grasp = np.array(phases[1].offset), np.array(phases[2].offset)
    assert np.linalg.norm(side[:2]) == pytest.approx(expert_lib.SIDE_ENTRY) and side[0] > 0.0  # beside it, away from the base
    assert side[2] == grasp[2] == categories.OBJECTS["new_salad_dressing"].grasp_height and not grasp[:2].any()
    assert (phases[2].grip, phases[3].grip) == (expert_lib.OPEN, expert_lib.CLOSE) and phases[4].yaw == 0.0
    near = {(s, task.name, a.args[0]) for s in ("libero10", "libero90") for task in get_suite(s) for a in task.goal
            if a.predicate in ("On", "In") and expert_lib.near_base(task, a.args[0])}
    assert near == {("libero90", t.name, "new_salad_dressing_1")}


def test_joint_atom_that_holds_at_the_start_is_left_alone():
    """LIBERO's "put both moka pots on the stove" starts with the stove on: the plan moves the pots only (pushing
    the knob on from its stop timed out phase after phase); a stove that starts off is still turned on."""
    from sva_jax.sim import expert as expert_lib

    both = bddl.to_task(bddl.parse(_bundled("libero10", "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove.bddl")))
    off = bddl.to_task(bddl.parse(_bundled("libero10", STOVE_MOKA)))
    for t, on in ((both, True), (off, False)):
        sc = scene_lib.build_scene([t])
        knob = sc.entities["flat_stove_1"].pivot_site
        assert expert_lib.holds_at_start(t, Atom("TurnOn", ("flat_stove_1",))) == on
        assert any(p.anchor == knob for p in expert_lib.phases_for(sc, t)) != on


def test_expert_limit_reason_in_coverage(monkeypatch):
    # a pan gripped at its centre is too wide for the jaw
    pan = categories.OBJECTS["chefmate_8_frypan"]
    monkeypatch.setitem(categories.OBJECTS, pan.name, dataclasses.replace(pan, grasp_point=(0.0, 0.0)))
    t = bddl.to_task(bddl.parse(_bundled("libero90", PAN_FILES[0])))
    reason = libero.expert_limit(t)
    assert reason.startswith("chefmate_8_frypan_1: 18 cm wide") and "centred top-down grasp" in reason
    monkeypatch.undo()
    cov = libero.coverage("libero90")
    # the expert puts the book in every compartment of the caddy (expert.UNSOLVED_COMPARTMENTS is empty)
    caddy = "STUDY_SCENE{}_pick_up_the_book_and_place_it_in_the_{}_compartment_of_the_caddy.bddl"
    for scene in (1, 2, 3):
        assert cov[caddy.format(scene, "front")] == cov[caddy.format(scene, "left")] == "ok"
        assert cov[caddy.format(scene, "right")] == "ok"
    assert cov[caddy.format(2, "back")] == libero.coverage("libero10")[caddy.format(1, "back")] == "ok"
    assert cov["STUDY_SCENE1_pick_up_the_yellow_and_white_mug_and_place_it_to_the_right_of_the_caddy.bddl"] == "ok"
    # the pan by its handle onto a support and into the shelf's layers through the open front
    assert cov["KITCHEN_SCENE9_put_the_frying_pan_on_top_of_the_cabinet.bddl"] == "ok"
    assert all(cov[f] == "ok" for f in PAN_LAYER_FILES), [cov[f] for f in PAN_LAYER_FILES]
    # the wine bottle into the rack's socket, gripped on two faces of its prism (see the carry and grasp tests)
    assert cov[WINE_RACK + ".bddl"] == "ok"


# --------------------------------------------------------------------- suites
@pytest.mark.parametrize("suite", ["libero10", "libero90"])
def test_suite_tasks_valid_unique_and_scenes_build(suite):
    tasks = get_suite(suite)
    assert len(tasks) >= (2 if suite == "libero10" else 30)
    names = [t.name for t in tasks]
    assert len(set(names)) == len(names)
    for t in tasks:
        validate(t)
        assert t.max_steps == libero.MAX_STEPS[suite]
    for name, group in scenes(tasks).items():
        sc = scene_lib.build_scene(group)  # MuJoCo compile only
        assert sc.name == name
        assert {e.name for t in group for e in t.entities} == set(sc.entities)


@pytest.mark.parametrize("suite", ["libero10", "libero90"])
def test_coverage_covers_every_bundled_file_once(suite):
    cov = libero.coverage(suite)
    bundled = sorted(f for f in os.listdir(os.path.join(libero.BDDL_DIR, libero.SUITE_DIRS[suite])) if f.endswith(".bddl"))
    assert sorted(cov) == bundled and len(bundled) == (10 if suite == "libero10" else 90)
    ok = [f for f, s in cov.items() if s == "ok"]
    assert sorted(t.name + ".bddl" for t in get_suite(suite)) == sorted(ok)
    assert all(s == "ok" or len(s) > 10 for s in cov.values())


def test_coverage_cli_prints_summary(capsys):
    libero.main(["libero10"])
    out = capsys.readouterr().out
    ok = sum(s == "ok" for s in libero.coverage("libero10").values())
    assert f"libero10: {ok} / 10 supported" in out
    assert "| turn_on_the_stove_and_put_the_moka_pot_on_it | KITCHEN_SCENE3 | ok |" in out


def test_tiny_stays_default_and_unknown_suite_lists_known():
    assert get_suite("tiny")[0].scene == "TINY_KITCHEN"
    with pytest.raises(KeyError, match="libero90"):
        get_suite("libero100")


# ---------------------------------------------------------------------- expert
@pytest.mark.slow
def test_expert_puts_two_objects_in_one_basket_in_mjx():
    """Alphabet soup and cream cheese into one basket, side by side (~45 s on CPU, no rendering)."""
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates, rollout

    name = "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket"
    task = next(t for t in get_suite("libero10") if t.name == name)
    env = env_lib.TabletopEnv([task], env_lib.EnvConfig(render=False))
    tb, plans = env.task_batch([0, 0]), expert_lib.plan_batch(env, [0, 0])

    @jax.jit
    def run(keys, tb, plans):
        return rollout.run_expert_until_done(env, jax.vmap(env.reset)(keys, tb), plans, max_steps=task.max_steps)

    final, _ = run(jax.random.split(jax.random.PRNGKey(0), 2), tb, plans)
    assert np.asarray(final.success).all(), np.asarray(final.step)
    goal = predicates.goal_arrays(env.scene, task)
    for w in range(2):
        data = jax.tree.map(lambda x: x[w], final.data)
        assert np.asarray(predicates.atom_values(goal, data))[:2].all()  # both In the basket
        soup, cheese = (np.asarray(data.xpos[env.scene.entities[n].body]) for n in ("alphabet_soup_1", "cream_cheese_1"))
        assert np.linalg.norm(soup[:2] - cheese[:2]) > 0.04  # side by side, not one inside the other


@pytest.mark.slow
@pytest.mark.parametrize("suite, name, moved", [
    # a stack built bottom first: the right bowl into the tray, then the left bowl onto it. (Table-region goals:
    # the predicate is tested above, the expert's 12 / 12 is experiments/libero_expert.py's, README: one MJX
    # compile per scene is more than the CPU suite can spend on every case.)
    ("libero90", STACK_IN_TRAY[:-5], ("akita_black_bowl_2", "akita_black_bowl_1")),
    # the wine bottle over the rack's walls into its socket, gripped on two faces (on two vertex edges it
    # slipped out of the jaw on the carry in every MJX world)
    ("libero90", WINE_RACK, ("wine_bottle_1",)),
])
def test_expert_solves_new_libero_goals_in_mjx(suite, name, moved):
    """A stack, and the wine bottle into its rack, end to end in MJX, one world: a LIBERO task through the
    scene builder, the expert's plan and the goal predicates (one MJX compile each: the stack's 244 s on a
    2-core CPU shared with two other MJX jobs; the scene's run of libero_expert.py took 61-114 s). A
    conjunction of goals is the two-objects test's; the knob turn the tiny suite's (test_sim)."""
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates, rollout

    task = next(t for t in get_suite(suite) if t.name == name)
    env = env_lib.TabletopEnv([task], env_lib.EnvConfig(render=False))
    tb, plans = env.task_batch([0]), expert_lib.plan_batch(env, [0])

    @jax.jit
    def run(keys, tb, plans):
        return rollout.run_expert_until_done(env, jax.vmap(env.reset)(keys, tb), plans, max_steps=task.max_steps)

    keys = jax.random.split(jax.random.PRNGKey(1), 1)
    start = jax.vmap(env.reset)(keys, tb)
    final, _ = run(keys, tb, plans)
    assert bool(final.success[0]) and not bool(start.success[0]), int(final.step[0])
    data = jax.tree.map(lambda x: x[0], final.data)
    assert np.asarray(predicates.atom_values(predicates.goal_arrays(env.scene, task), data)).all()
    for obj in moved:  # every object the goal moves has left its placement region
        e, pos = task.entity(obj), np.asarray(data.xpos[env.scene.entities[obj].body])
        assert not (e.region.x[0] <= pos[0] <= e.region.x[1] and e.region.y[0] <= pos[1] <= e.region.y[1]), obj


@pytest.mark.slow
def test_expert_puts_a_bowl_in_the_bottom_drawer_and_closes_it_in_mjx():
    """A drawer end to end in MJX, one world: the bowl dropped into the open bottom drawer under the
    two closed ones, then the drawer pushed shut with the bowl in it (one MJX compile)."""
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates, rollout

    task = next(t for t in get_suite("libero10") if t.name == BOTTOM_DRAWER[:-5])
    env = env_lib.TabletopEnv([task], env_lib.EnvConfig(render=False))
    tb, plans = env.task_batch([0]), expert_lib.plan_batch(env, [0])

    @jax.jit
    def run(keys, tb, plans):
        return rollout.run_expert_until_done(env, jax.vmap(env.reset)(keys, tb), plans, max_steps=task.max_steps)

    final, _ = run(jax.random.split(jax.random.PRNGKey(0), 1), tb, plans)
    assert bool(final.success[0]), int(final.step[0])
    data = jax.tree.map(lambda x: x[0], final.data)
    assert np.asarray(predicates.atom_values(predicates.goal_arrays(env.scene, task), data))[:2].all()
    drawer = env.scene.entities["white_cabinet_1_bottom_region"]
    bowl = np.asarray(data.xpos[env.scene.entities["akita_black_bowl_1"].body])
    cabinet = np.asarray(data.xpos[env.scene.entities["white_cabinet_1"].body])
    assert float(data.qpos[drawer.qpos_adr]) < 0.03  # shut ...
    assert abs(bowl[0] - cabinet[0]) < 0.1 and abs(bowl[1] - cabinet[1]) < 0.12  # ... with the bowl inside the cabinet


CADDY_STEPS = 120  # the shelf and caddy tests' rollout cap


@pytest.mark.slow
def test_expert_puts_a_book_under_the_shelf_in_mjx():
    """A shelf layer end to end in MJX, one world: the standing book slid in edge first through the open
    front onto the bottom board, under the middle one (one MJX compile: 170 s on the 2-core CPU at load 10,
    37 s of it CPU time)."""
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates, rollout

    task = next(t for t in get_suite("libero90") if t.name == SHELF_UNDER[:-5])
    env = env_lib.TabletopEnv([task], env_lib.EnvConfig(render=False))
    tb, plans = env.task_batch([0]), expert_lib.plan_batch(env, [0])

    @jax.jit
    def run(keys, tb, plans):  # In holds after at most 61 steps (BUILD_NOTES.md): a failure stops at 120
        return rollout.run_expert_until_done(env, jax.vmap(env.reset)(keys, tb), plans, max_steps=CADDY_STEPS)

    final, _ = run(jax.random.split(jax.random.PRNGKey(0), 1), tb, plans)
    assert bool(final.success[0]), int(final.step[0])
    data = jax.tree.map(lambda x: x[0], final.data)
    assert np.asarray(predicates.atom_values(predicates.goal_arrays(env.scene, task), data))[0]
    book = np.asarray(data.xpos[env.scene.entities["yellow_book_1"].body])
    board = np.asarray(data.xpos[env.scene.entities["wooden_two_layer_shelf_1_bottom_region"].body])
    assert board[2] < book[2] < board[2] + categories.FIXTURES["wooden_two_layer_shelf_bottom_layer"].rim_height



@pytest.mark.slow
def test_expert_puts_the_book_in_the_caddys_front_compartment_in_mjx():
    """A caddy compartment end to end in MJX, one world: the book carried over the front compartment,
    centred again above its rim, lowered in standing (its face along the compartment) until In holds
    (one MJX compile; BUILD_NOTES.md: desk caddy has the measured episodes)."""
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import rollout

    name = "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_front_compartment_of_the_caddy"
    task = next(t for t in get_suite("libero90") if t.name == name)
    env = env_lib.TabletopEnv([task], env_lib.EnvConfig(render=False))
    tb, plans = env.task_batch([0]), expert_lib.plan_batch(env, [0])

    @jax.jit
    def run(keys, tb, plans):
        # In holds after 76-87 steps (BUILD_NOTES.md: desk caddy); a failure stops at 120, not at 400
        return rollout.run_expert_until_done(env, jax.vmap(env.reset)(keys, tb), plans, max_steps=CADDY_STEPS)

    final, _ = run(jax.random.split(jax.random.PRNGKey(0), 1), tb, plans)
    assert bool(final.success[0]), int(final.step[0])
    data = jax.tree.map(lambda x: x[0], final.data)
    book = np.asarray(data.xmat[env.scene.entities["black_book_1"].body]).reshape(3, 3)
    assert book[2, 2] > np.cos(np.radians(10.0))  # standing, not lying across the rim
    # still held, the jaw closed on the book's 3 cm thickness (not wedged open on its 10 cm width)
    assert np.asarray(data.qpos[env.scene.finger_qpos_adr]).max() < 0.025
