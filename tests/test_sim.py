"""Simulator tests: task validation, scene, predicates, env batch, camera, expert."""

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sva_jax.sim import camera as camera_lib
from sva_jax.sim import env as env_lib
from sva_jax.sim import expert as expert_lib
from sva_jax.sim import predicates
from sva_jax.sim import rollout
from sva_jax.sim import scene as scene_lib
from sva_jax.suite import Atom, Entity, Region, Task, TaskSpecError, get_suite
from sva_jax.suite import tiny

IMAGE = (32, 32)


@pytest.fixture(scope="module")
def env():
    return env_lib.TabletopEnv(get_suite("tiny"), env_lib.EnvConfig(image_size=IMAGE, render=True))


@pytest.fixture(scope="module")
def batch2(env):
    """A reset + one step of a batch of 2 worlds with different tasks (compiled once)."""
    tb = env.task_batch([0, 2])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    state = jax.jit(jax.vmap(env.reset))(keys, tb)
    action = jnp.array([[0.3, 0.0, -0.2, 0.0, 0.0, 0.1, -1.0], [0.0, 0.4, 0.0, 0.0, 0.0, 0.0, 1.0]])
    stepped = jax.jit(jax.vmap(env.step))(state, action)
    return state, stepped


# ------------------------------------------------------------------ task specs
def _base_task(**kw):
    t = tiny.tasks()[0]
    fields = dict(name=t.name, scene=t.scene, language=t.language, objects=t.objects, fixtures=t.fixtures, goal=t.goal)
    fields.update(kw)
    return Task(**fields)


def test_tiny_suite_covers_every_predicate():
    preds = {a.predicate for t in get_suite("tiny") for a in t.goal}
    assert preds == {"On", "In", "Open", "Close", "TurnOn", "TurnOff"}
    assert len({t.scene for t in get_suite("tiny")}) == 1


def test_unknown_category_names_task_and_field():
    objs = list(tiny.tasks()[0].objects)
    objs[1] = Entity("plate_1", "flying_saucer", objs[1].region)
    with pytest.raises(TaskSpecError, match=r"put_the_black_bowl_on_the_plate.*objects\[1\]\.category.*flying_saucer"):
        _base_task(objects=tuple(objs))


@pytest.mark.parametrize(
    "region, field",
    [
        (Region((0.1, -0.1), (0.0, 0.0)), "objects[0].region.x"),  # empty range
        (Region((0.0, 0.0), (0.7, 0.8)), "objects[0].region.y"),  # off the table
        (Region((-0.2, -0.2), (0.07, 0.07)), "plate_1.region"),  # overlaps the plate
    ],
)
def test_impossible_region_names_field(region, field):
    objs = list(tiny.tasks()[0].objects)
    objs[0] = dataclasses.replace(objs[0], region=region)
    with pytest.raises(TaskSpecError) as err:
        _base_task(objects=tuple(objs))
    assert err.value.task == "put_the_black_bowl_on_the_plate"
    assert err.value.field == field


@pytest.mark.parametrize(
    "goal, fragment",
    [
        ((Atom("Hover", ("cube_1",)),), "unknown predicate"),
        ((Atom("On", ("cube_1",)),), "takes 2 arguments"),
        ((Atom("On", ("cube_1", "ghost_1")),), "not an object or fixture"),
        ((Atom("TurnOn", ("wooden_cabinet_1",)),), "needs a knob"),
        ((Atom("On", ("akita_black_bowl_1", "cube_1")),), "not a support"),
        ((), "at least one predicate"),
    ],
)
def test_malformed_goal(goal, fragment):
    with pytest.raises(TaskSpecError, match=fragment) as err:
        _base_task(goal=goal)
    assert "goal" in err.value.field


# ----------------------------------------------------------------------- scene
def test_scene_kinematics_and_contact_filter(env):
    m = env.mj_model
    assert m.nu == 9 and len(env.scene.arm_qpos_adr) == 7
    # Published Panda joint limits (radians).
    np.testing.assert_allclose(env.scene.joint_low[[1, 3, 5]], [-1.7628, -3.0718, -0.0175])
    # Home pose: TCP at HOME_EE pointing down.
    d = mujoco.MjData(m)
    d.qpos[:] = env.scene.home_qpos
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.site_xpos[env.scene.ee_site], scene_lib.HOME_EE, atol=1e-3)
    np.testing.assert_allclose(d.site_xmat[env.scene.ee_site].reshape(3, 3), scene_lib.down_rotation(), atol=1e-3)
    # Arm links never collide; round objects are meshes (MJX has no cylinder-box).
    arm_bodies = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(1, 8)}
    for g in range(m.ngeom):
        if m.geom_bodyid[g] in arm_bodies:
            assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0
        if m.geom_contype[g] or m.geom_conaffinity[g]:
            assert m.geom_type[g] != mujoco.mjtGeom.mjGEOM_CYLINDER
    # Explicit pairs exist for every On / In goal pair.
    assert m.npair >= 2


# ------------------------------------------------------------------ predicates
def test_predicates_on_constructed_states(env):
    m = env.mj_model
    sc = env.scene

    def holds(task_name, edit):
        task = next(t for t in env.tasks if t.name == task_name)
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(env.initial_qpos(jax.random.PRNGKey(0), env.task_arrays(task)))
        edit(d)
        mujoco.mj_forward(m, d)
        fields = {k: jnp.asarray(getattr(d, k)) for k in ("xpos", "xmat", "qpos", "qvel")}
        return bool(predicates.goal_satisfied(predicates.goal_arrays(sc, task), SimpleNamespace(**fields)))

    def put(obj, xyz):
        def f(d):
            adr = sc.entities[obj].qpos_adr
            d.qpos[adr : adr + 3] = xyz
        return f

    plate = "put_the_black_bowl_on_the_plate"
    assert not holds(plate, lambda d: None)
    pxy = lambda d: d.qpos[sc.entities["plate_1"].qpos_adr : sc.entities["plate_1"].qpos_adr + 2]
    def bowl_on_plate(d, dz=0.0, dx=0.0):
        p = pxy(d).copy()
        put("akita_black_bowl_1", [p[0] + dx, p[1], scene_lib.TABLE_Z + 0.012 + 0.02 + dz])(d)
    assert holds(plate, bowl_on_plate)
    assert not holds(plate, lambda d: bowl_on_plate(d, dz=0.1))  # hovering above
    assert not holds(plate, lambda d: bowl_on_plate(d, dx=0.08))  # beside the plate

    basket = "put_the_cube_in_the_basket"
    bxy = lambda d: d.qpos[sc.entities["basket_1"].qpos_adr : sc.entities["basket_1"].qpos_adr + 2].copy()
    assert not holds(basket, lambda d: None)
    assert holds(basket, lambda d: put("cube_1", [*bxy(d), scene_lib.TABLE_Z + 0.03])(d))
    assert not holds(basket, lambda d: put("cube_1", [*(bxy(d) + [0.09, 0.0]), scene_lib.TABLE_Z + 0.03])(d))

    def joint(name, value):
        def f(d):
            d.qpos[sc.entities[name].qpos_adr] = value
        return f

    assert not holds("open_the_drawer_of_the_cabinet", lambda d: None)
    assert holds("open_the_drawer_of_the_cabinet", joint("wooden_cabinet_1", 0.12))
    assert not holds("close_the_drawer_of_the_cabinet", lambda d: None)  # starts open
    assert holds("close_the_drawer_of_the_cabinet", joint("wooden_cabinet_1", 0.0))
    assert holds("turn_on_the_stove", joint("flat_stove_1", 1.0))
    assert not holds("turn_on_the_stove", joint("flat_stove_1", 0.3))
    assert not holds("turn_off_the_stove", lambda d: None)  # starts on
    assert holds("turn_off_the_stove", joint("flat_stove_1", 0.05))


# ------------------------------------------------------------- env batch of 2
def test_reset_step_render_batch_of_two(env, batch2):
    state, stepped = batch2
    assert state.data.qpos.shape == (2, env.mj_model.nq)
    for key, shape in [("ee_pos", (2, 3)), ("ee_ori", (2, 3)), ("gripper_states", (2, 2)), ("joint_states", (2, 7)),
                       ("ee_pixel", (2, 2))]:
        assert stepped.obs[key].shape == shape, key
        assert np.all(np.isfinite(np.asarray(stepped.obs[key])))
    np.testing.assert_array_equal(np.asarray(stepped.step), [1, 1])
    # The action moved the TCP in its direction (+x for world 0, +y for world 1).
    dpos = np.asarray(stepped.obs["ee_pos"] - state.obs["ee_pos"])
    assert dpos[0, 0] > 0.005 and dpos[1, 1] > 0.005
    # Gripper: world 0 commanded open, world 1 closed.
    g = np.asarray(stepped.obs["gripper_states"])
    assert g[0].mean() > g[1].mean() + 0.005
    rgb = np.asarray(jax.jit(jax.vmap(env.render))(stepped.data))
    assert rgb.shape == (2, *IMAGE, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 5  # not a blank frame


def test_reset_is_deterministic_and_randomized(env):
    tb = env.task_arrays_list[1]
    q = lambda seed: np.asarray(env.initial_qpos(jax.random.PRNGKey(seed), tb))
    np.testing.assert_array_equal(q(3), q(3))
    cube = env.scene.entities["cube_1"].qpos_adr
    assert np.abs(q(3)[cube : cube + 2] - q(4)[cube : cube + 2]).max() > 1e-4
    lo, hi = tb.region_lo[env.object_names.index("cube_1")], tb.region_hi[env.object_names.index("cube_1")]
    for s in range(5):
        xy = q(s)[cube : cube + 2]
        assert np.all(xy >= lo[:2] - 1e-6) and np.all(xy <= hi[:2] + 1e-6)


def test_ee_pixel_matches_camera_projection(env, batch2):
    state, _ = batch2
    cam = camera_lib.from_mjx(env.mjx_model, jax.tree.map(lambda x: x[0], state.data), env.scene.camera_id, *IMAGE)
    px, depth = camera_lib.project(cam, state.obs["ee_pos"][0])
    np.testing.assert_allclose(np.asarray(px), np.asarray(state.obs["ee_pixel"][0]), atol=1e-4)
    assert float(depth) > 0


# ---------------------------------------------------------------------- expert
@pytest.mark.slow
def test_expert_solves_every_predicate_from_two_initial_states(env):
    ids = [i for i in range(len(env.tasks)) for _ in range(2)]
    tb = env.task_batch(ids)
    plans = expert_lib.plan_batch(env, ids)
    keys = jax.random.split(jax.random.PRNGKey(7), len(ids))

    @jax.jit
    def run(keys, tb, plans):
        state = jax.vmap(env.reset)(keys, tb)
        return rollout.run_expert_until_done(env, state, plans, max_steps=200)

    final, _ = run(keys, tb, plans)
    success = np.asarray(final.success)
    names = [env.tasks[i].name for i in ids]
    assert success.all(), [n for n, s in zip(names, success) if not s]
    assert np.all(np.asarray(final.step) <= 200)
