"""Scene builder: tasks of one scene -> one MuJoCo model (mujoco.MjSpec) and its index tables.

The model holds a table, the union of the scene's objects and fixtures (the
category proxies of :mod:`sva_jax.suite.categories`), a 7-DoF arm with the
Franka Panda's published kinematics and joint limits (capsule links), a
parallel-jaw gripper (or, for another embodiment's video, the floating
two-finger hand of :mod:`sva_jax.sim.hand`), and LIBERO's agentview camera.

Contacts are filtered with contype/conaffinity bits so that MJX only tests
pairs that matter (MJX evaluates every candidate pair every step):

  ========  =======  ===========  =====================================
  group     contype  conaffinity  collides with
  ========  =======  ===========  =====================================
  table     1        2|4          fingers, objects
  shells    16       2            fingers (cabinet body, stove base)
  fingers   2        0            table, shells, objects, moving parts
  objects   4        1|2          table, fingers
  moving    8        2            fingers (drawer fronts, knob levers)
  arm/vis   0        0            nothing
  ========  =======  ===========  =====================================

Object-object contacts exist only as explicit pairs between the arguments
of the scene's On / In goals (what is placed and where it goes) and between
objects that one task puts On / In the same target (they meet there); parts
marked ``pairs_only`` (basket walls) collide only through those pairs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import mujoco
import numpy as np

from sva_jax.sim import camera as camera_lib
from sva_jax.suite import categories
from sva_jax.suite.task import Entity, Task, TaskSpecError, placements

TABLE_Z = 0.9  # table-top height in world coordinates
TABLE_HALF = (0.45, 0.6)
ROBOT_BASE = (-0.5, 0.0, TABLE_Z)
PARK_X = 3.0  # objects absent from a task are parked here, outside the camera's view

# Panda kinematics (link frames, joint limits): https://frankaemika.github.io/docs/control_parameters.html
PANDA_LINKS = (
    # name, pos in parent, quat (w, x, y, z) in parent, joint range, mass
    ("link1", (0.0, 0.0, 0.333), (1.0, 0.0, 0.0, 0.0), (-2.8973, 2.8973), 4.97),
    ("link2", (0.0, 0.0, 0.0), (1.0, -1.0, 0.0, 0.0), (-1.7628, 1.7628), 0.65),
    ("link3", (0.0, -0.316, 0.0), (1.0, 1.0, 0.0, 0.0), (-2.8973, 2.8973), 3.23),
    ("link4", (0.0825, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (-3.0718, -0.0698), 3.59),
    ("link5", (-0.0825, 0.384, 0.0), (1.0, -1.0, 0.0, 0.0), (-2.8973, 2.8973), 1.23),
    ("link6", (0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (-0.0175, 3.7525), 1.67),
    ("link7", (0.088, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (-2.8973, 2.8973), 0.74),
)
FLANGE = 0.107  # link7 -> hand
HAND_YAW = -math.pi / 4
FINGER_OFFSET = 0.0584  # hand -> finger base
TCP_OFFSET = 0.105  # hand -> tool centre point (between the finger pads)
FINGER_MAX = 0.04  # per-finger opening (m)
ARM_KP = (2000.0, 2000.0, 2000.0, 2000.0, 1200.0, 1200.0, 1200.0)
ARM_DAMPING = (80.0, 80.0, 80.0, 80.0, 40.0, 40.0, 40.0)
ARM_COLOR = (0.95, 0.95, 0.95, 1.0)
JOINT_COLOR = (0.25, 0.25, 0.28, 1.0)

# Who acts in a scene: the Panda (the robot, with actions), or a floating two-finger hand
# (sva_jax.sim.hand: another embodiment's actionless video).
EMBODIMENTS = ("panda", "hand")

STATIC, FINGER, OBJECT, MOVING, SHELL = 1, 2, 4, 8, 16
CONAFFINITY = {STATIC: FINGER | OBJECT, FINGER: 0, OBJECT: STATIC | FINGER, MOVING: FINGER, SHELL: FINGER}


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Physics settings: 20 Hz control = ``substeps`` x ``timestep``."""

    timestep: float = 0.005
    substeps: int = 10
    iterations: int = 4
    ls_iterations: int = 8
    finger_friction: float = 1.5


@dataclasses.dataclass(frozen=True)
class EntityIndex:
    """Where an entity lives in the model."""

    name: str
    category: str
    is_object: bool
    body: int  # body id (object free body, or fixture base body)
    site: int  # site at the body origin
    qpos_adr: int = -1  # free joint (objects) or articulation joint (fixtures)
    dof_adr: int = -1
    handle_site: int = -1  # fixtures with a joint: grasp/push point on the moving part
    pivot_site: int = -1  # fixtures with a joint: the joint anchor on the static part
    moving_body: int = -1  # fixtures with a joint: the moving body (a drawer's In is tested in its frame)
    geoms: tuple[int, ...] = ()


@dataclasses.dataclass
class Scene:
    """A compiled scene: the MuJoCo model and the index tables the JAX code needs."""

    name: str
    mj_model: mujoco.MjModel
    physics: PhysicsConfig
    entities: dict[str, EntityIndex]
    arm_qpos_adr: np.ndarray  # (7,) Panda joints; (4,) the hand's x, y, z, yaw
    arm_dof_adr: np.ndarray  # (7,) Panda joints; (4,) the hand's x, y, z, yaw
    finger_qpos_adr: np.ndarray  # (2,)
    arm_actuators: np.ndarray  # (7,) Panda joints; (4,) the hand's x, y, z, yaw
    finger_actuators: np.ndarray  # (2,)
    ee_site: int
    hand_body: int
    camera_id: int
    home_qpos: np.ndarray  # (nq,) robot at home, objects at their region centres
    joint_low: np.ndarray  # (7,) Panda joints; (4,) the hand's x, y, z, yaw
    joint_high: np.ndarray  # (7,) Panda joints; (4,) the hand's x, y, z, yaw
    tasks: tuple[Task, ...]
    embodiment: str = "panda"  # who acts in the scene: one of EMBODIMENTS

    @property
    def object_names(self) -> list[str]:
        return [n for n, e in self.entities.items() if e.is_object]

    @property
    def fixture_names(self) -> list[str]:
        return [n for n, e in self.entities.items() if not e.is_object]


def _prism_vertices(r_bottom: float, r_top: float, half_height: float, sides: int) -> np.ndarray:
    ang = 2 * np.pi * np.arange(sides) / sides
    bottom = np.stack([r_bottom * np.cos(ang), r_bottom * np.sin(ang), np.full(sides, -half_height)], -1)
    top = np.stack([r_top * np.cos(ang), r_top * np.sin(ang), np.full(sides, half_height)], -1)
    return np.concatenate([bottom, top], 0)


def _add_part(spec: mujoco.MjSpec, body, part: categories.Part, name: str, group: int, friction: float):
    kwargs = dict(name=name, pos=list(part.pos), rgba=list(part.rgba), group=0)
    if part.kind == "box":
        g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(part.size), **kwargs)
    elif part.kind == "sphere":
        g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[part.size[0], 0, 0], **kwargs)
    elif part.kind == "capsule":
        g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[part.size[0], part.size[1], 0], **kwargs)
    elif part.kind == "ellipsoid":
        g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=list(part.size), **kwargs)
    elif part.kind == "prism":
        rb, rt, hh, sides = part.size
        mesh_name = f"prism_{rb:.4f}_{rt:.4f}_{hh:.4f}_{int(sides)}"
        if spec.mesh(mesh_name) is None:
            spec.add_mesh(name=mesh_name, uservert=_prism_vertices(rb, rt, hh, int(sides)).ravel().tolist())
        g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, **kwargs)
    else:
        raise ValueError(f"unknown part kind {part.kind!r} in geom {name!r}")
    g.friction = [friction, 0.005, 0.0001]
    if part.collide and group and not part.pairs_only:
        g.contype, g.conaffinity = group, CONAFFINITY[group]
    else:
        g.contype, g.conaffinity = 0, 0
    return g


def _pair_geoms(e: Entity) -> list[tuple[str, categories.Part]]:
    """(geom name, part) of what an entity offers to explicit contacts: its parts, and for a part
    of a fixture (a drawer) the parts of its moving body (what is put In a drawer lies on them)."""
    cat = categories.lookup(e.category)
    out = [(f"{e.name}_geom{i}", p) for i, p in enumerate(cat.parts)]
    if getattr(cat, "part", False) and cat.joint is not None:
        out += [(f"{e.name}_moving{i}", p) for i, p in enumerate(cat.joint.moving_parts)]
    return out


def _top_geoms(e: Entity) -> list[tuple[str, categories.Part]]:
    """(geom name, part) of a fixture's boxes whose top is the fixture's top (what stands on it rests on them)."""
    cat = categories.FIXTURES[e.category]
    return [(f"{e.name}_geom{i}", p) for i, p in enumerate(cat.parts)
            if p.kind == "box" and abs(p.pos[2] + p.size[2] - cat.top_height) < 1e-6]


def _pair_parts(spec: mujoco.MjSpec, a: Entity, b: Entity, done: set[tuple[str, str]], b_geoms=None) -> None:
    """Explicit contacts between every colliding part of ``a`` and of ``b`` (or ``b_geoms``), once per geom pair."""
    for g1, pa in _pair_geoms(a):
        for g2, pb in _pair_geoms(b) if b_geoms is None else b_geoms:
            if not (pa.collide and pb.collide) or (g1, g2) in done:
                continue
            done.add((g1, g2))
            spec.add_pair(geomname1=g1, geomname2=g2, condim=3, friction=[1.0, 1.0, 0.005, 0.0001, 0.0001])


def _add_goal_pairs(spec: mujoco.MjSpec, tasks: Sequence[Task]) -> None:
    """Explicit contacts between what an On / In goal places and where it goes, between
    objects that one task puts On / In the same target (they meet there), and between an object
    that starts on a fixture's top and that top."""
    done: set[tuple[str, str]] = set()
    shared: list[tuple[Entity, Entity]] = []
    for task in tasks:
        for atom in task.goal:
            if atom.predicate in ("On", "In"):
                _pair_parts(spec, task.entity(atom.args[0]), task.entity(atom.args[1]), done)
        for atoms in placements(task.goal).values():
            objs = [task.entity(a.args[0]) for a in atoms]
            shared += [tuple(sorted((a, b), key=lambda e: e.name)) for k, a in enumerate(objs) for b in objs[k + 1:]]
    for a, b in shared:  # after every goal pair: scenes without shared targets keep their pairs as they were
        _pair_parts(spec, a, b, done)
    for task in tasks:  # last, for the same reason
        for e in task.objects:
            if e.support is not None:
                f = task.entity(e.support)
                _pair_parts(spec, e, f, done, _top_geoms(f))


def _union_entities(scene_name: str, tasks: Sequence[Task]) -> list[Entity]:
    """The union of the scene's entities; a fixture must sit at the same place in every task."""
    union: dict[str, Entity] = {}
    for task in tasks:
        if task.scene != scene_name:
            raise TaskSpecError(task.name, "scene", f"is {task.scene!r}, expected {scene_name!r} for this scene")
        for e in task.entities:
            if e.name not in union:
                union[e.name] = e
                continue
            first = union[e.name]
            if first.category != e.category:
                raise TaskSpecError(task.name, e.name, f"category {e.category!r} differs from {first.category!r} in another task of the scene")
            if e.category in categories.FIXTURES and first.region != e.region:
                raise TaskSpecError(task.name, f"{e.name}.region", "fixtures must have the same region in every task of a scene")
    # Fixtures first: their bodies come first in the model, objects after.
    fixtures = [e for e in union.values() if e.category in categories.FIXTURES]
    objects = [e for e in union.values() if e.category in categories.OBJECTS]
    return fixtures + objects


def _build_arm(spec: mujoco.MjSpec) -> None:
    base = spec.worldbody.add_body(name="robot_base", pos=list(ROBOT_BASE))
    base.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.09, 0.05, 0], pos=[0, 0, 0.05],
                  rgba=list(JOINT_COLOR), contype=0, conaffinity=0)
    base.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0.05, 0, 0, 0.2], size=[0.06, 0, 0],
                  rgba=list(ARM_COLOR), contype=0, conaffinity=0)
    parent = base
    for i, (name, pos, quat, rng, mass) in enumerate(PANDA_LINKS):
        body = parent.add_body(name=name, pos=list(pos), quat=list(quat), gravcomp=1.0)
        body.explicitinertial = True
        body.mass, body.inertia, body.ipos = mass, [0.02, 0.02, 0.02], [0, 0, 0]
        body.add_joint(name=f"joint{i + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], range=list(rng),
                       limited=mujoco.mjtLimited.mjLIMITED_TRUE, armature=0.1, damping=1.0)
        # A capsule from this link's origin to the next link's origin: the visual skeleton.
        nxt = PANDA_LINKS[i + 1][1] if i + 1 < len(PANDA_LINKS) else (0.0, 0.0, FLANGE)
        radius = 0.06 if i < 4 else 0.05
        if np.linalg.norm(nxt) > 1e-6:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, *nxt], size=[radius, 0, 0],
                          rgba=list(ARM_COLOR), contype=0, conaffinity=0)
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius * 1.05, 0, 0], rgba=list(JOINT_COLOR),
                      contype=0, conaffinity=0)
        parent = body
    c, s = math.cos(HAND_YAW / 2), math.sin(HAND_YAW / 2)
    hand = parent.add_body(name="hand", pos=[0, 0, FLANGE], quat=[c, 0, 0, s], gravcomp=1.0)
    hand.explicitinertial = True
    hand.mass, hand.inertia = 0.73, [0.002, 0.002, 0.002]
    hand.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.095, 0.028], pos=[0, 0, 0.03],
                  rgba=list(ARM_COLOR), contype=0, conaffinity=0)
    hand.add_site(name="ee", pos=[0, 0, TCP_OFFSET], size=[0.005, 0, 0], rgba=[1, 0, 0, 0], group=4)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add_body(name=f"{side}_finger", pos=[0, 0, FINGER_OFFSET], gravcomp=1.0)
        finger.explicitinertial = True
        finger.mass, finger.inertia = 0.05, [1e-5, 1e-5, 1e-5]
        finger.add_joint(name=f"{side}_finger_joint", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0],
                         range=[0.0, FINGER_MAX], limited=mujoco.mjtLimited.mjLIMITED_TRUE, armature=0.05,
                         damping=2.0)
        g = finger.add_geom(name=f"{side}_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.011, 0.006, 0.024],
                            pos=[0, sign * 0.006, 0.046], rgba=list(JOINT_COLOR))
        g.contype, g.conaffinity = FINGER, CONAFFINITY[FINGER]
        g.friction = [1.5, 0.005, 0.0001]


def _add_arm_actuators(spec: mujoco.MjSpec) -> None:
    for i in range(7):
        act = spec.add_actuator(name=f"act_joint{i + 1}", target=f"joint{i + 1}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=ARM_KP[i], kv=ARM_DAMPING[i])
        act.ctrlrange = list(PANDA_LINKS[i][3])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE


def build_scene(tasks: Sequence[Task], physics: PhysicsConfig = PhysicsConfig(), image_size: tuple[int, int] = (128, 128),
                embodiment: str = "panda") -> Scene:
    """Compile the MuJoCo model shared by ``tasks`` (all of one scene), with the Panda or another
    embodiment of :data:`EMBODIMENTS` (``"hand"``: :mod:`sva_jax.sim.hand`)."""
    if not tasks:
        raise ValueError("build_scene needs at least one task")
    if embodiment not in EMBODIMENTS:
        raise ValueError(f"unknown embodiment {embodiment!r}; choose one of {EMBODIMENTS}")
    scene_name = tasks[0].scene
    entities = _union_entities(scene_name, tasks)

    spec = mujoco.MjSpec()
    spec.modelname = scene_name
    spec.compiler.degree = False  # joint ranges and angles below are radians
    spec.option.timestep = physics.timestep
    spec.option.iterations = physics.iterations
    spec.option.ls_iterations = physics.ls_iterations
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.global_.offwidth = max(640, image_size[1])
    spec.visual.global_.offheight = max(480, image_size[0])
    wb = spec.worldbody
    wb.add_light(name="sun", pos=[0.3, 0.5, 3.0], dir=[-0.1, -0.16, -1.0],
                 type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=True)
    # Floor (visual) and table: a visual slab plus an invisible collision plane at the top.
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], rgba=[0.45, 0.43, 0.4, 1],
                contype=0, conaffinity=0)
    wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[TABLE_HALF[0], TABLE_HALF[1], 0.025],
                pos=[0, 0, TABLE_Z - 0.025], rgba=[0.78, 0.7, 0.58, 1], contype=0, conaffinity=0)
    for lx in (-1, 1):
        for ly in (-1, 1):
            wb.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.025, (TABLE_Z - 0.05) / 2],
                        pos=[lx * (TABLE_HALF[0] - 0.05), ly * (TABLE_HALF[1] - 0.05), (TABLE_Z - 0.05) / 2],
                        rgba=[0.5, 0.42, 0.33, 1], contype=0, conaffinity=0)
    plane = wb.add_geom(name="table_collision", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1],
                        pos=[0, 0, TABLE_Z], rgba=[0, 0, 0, 0], group=3)
    plane.contype, plane.conaffinity = STATIC, CONAFFINITY[STATIC]
    wb.add_camera(name="agentview", pos=list(camera_lib.AGENTVIEW_POS), quat=list(camera_lib.AGENTVIEW_QUAT),
                  fovy=camera_lib.AGENTVIEW_FOVY)
    if embodiment == "panda":
        _build_arm(spec)
    else:
        from sva_jax.sim import hand as hand_lib  # it builds on this module's constants

        hand_lib.build(spec)

    park_slot = 0
    for e in entities:
        if e.category in categories.FIXTURES:
            cat = categories.FIXTURES[e.category]
            cx, cy = e.region.center
            yaw = 0.5 * (e.region.yaw[0] + e.region.yaw[1])
            px, py, pz = cat.part_pos  # a part of a fixture (a caddy's compartment) stands off its centre
            c, s = math.cos(yaw), math.sin(yaw)
            pos = [cx, cy, TABLE_Z] if cat.part_pos == (0.0, 0.0, 0.0) else [cx + c * px - s * py, cy + s * px + c * py, TABLE_Z + pz]
            body = wb.add_body(name=e.name, pos=pos, quat=[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
            if not (cat.part and cat.joint is not None):  # a drawer's site (where things are dropped in) moves with it
                body.add_site(name=f"{e.name}_site", size=[0.005, 0, 0], rgba=[0, 0, 0, 0], group=4)
            for k, part in enumerate(cat.parts):
                _add_part(spec, body, part, f"{e.name}_geom{k}", SHELL, 1.0)
            if cat.joint is not None:
                j = cat.joint
                o = np.array(j.body_pos)  # the moving body's origin; parts, handle and anchor are in the fixture frame
                local = lambda p: [float(v) for v in np.array(p) - o] if j.body_pos != (0.0, 0.0, 0.0) else list(p)
                moving = body.add_body(name=f"{e.name}_moving", pos=list(j.body_pos))
                moving.explicitinertial = True
                moving.mass, moving.inertia = 0.5, [0.002, 0.002, 0.002]
                jtype = mujoco.mjtJoint.mjJNT_SLIDE if j.kind == "slide" else mujoco.mjtJoint.mjJNT_HINGE
                moving.add_joint(name=f"{e.name}_joint", type=jtype, axis=list(j.axis), pos=local(j.pos),
                                 range=list(j.range), limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                                 damping=j.damping, armature=0.01)
                for k, part in enumerate(j.moving_parts):
                    _add_part(spec, moving, dataclasses.replace(part, pos=tuple(local(part.pos))),
                              f"{e.name}_moving{k}", MOVING, 1.0)
                moving.add_site(name=f"{e.name}_handle", pos=local(j.handle), size=[0.005, 0, 0], rgba=[0, 0, 0, 0], group=4)
                if cat.part:
                    moving.add_site(name=f"{e.name}_site", pos=list(cat.drop), size=[0.005, 0, 0], rgba=[0, 0, 0, 0], group=4)
                body.add_site(name=f"{e.name}_pivot", pos=list(j.pos), size=[0.005, 0, 0], rgba=[0, 0, 0, 0], group=4)
        else:
            cat = categories.OBJECTS[e.category]
            body = wb.add_body(name=e.name, pos=[PARK_X, 0.3 * park_slot, TABLE_Z + cat.base_offset])
            park_slot += 1
            body.add_freejoint(name=f"{e.name}_joint")
            body.add_site(name=f"{e.name}_site", size=[0.005, 0, 0], rgba=[0, 0, 0, 0], group=4)
            geoms = [_add_part(spec, body, part, f"{e.name}_geom{k}", OBJECT, cat.friction) for k, part in enumerate(cat.parts)]
            for g in geoms:  # the category's mass, split evenly over its parts
                g.mass = cat.mass / len(geoms)
            for k in categories.grasp_parts(cat) if cat.torsional_friction > 0.0 else ():
                geoms[k].condim, geoms[k].friction = 4, [cat.friction, cat.torsional_friction, 0.0001]

    _add_goal_pairs(spec, tasks)
    if embodiment == "panda":
        _add_arm_actuators(spec)
    for side in ("left", "right"):
        act = spec.add_actuator(name=f"act_{side}_finger", target=f"{side}_finger_joint", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=400.0, kv=20.0)
        act.ctrlrange = [0.0, FINGER_MAX]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-25.0, 25.0]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    mj_model = spec.compile()
    return _index(scene_name, mj_model, physics, entities, tuple(tasks), embodiment)


def _index(name, m: mujoco.MjModel, physics, entities: list[Entity], tasks, embodiment: str = "panda") -> Scene:
    def jid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)

    def sid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)

    def bid(n):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)

    table: dict[str, EntityIndex] = {}
    for e in entities:
        is_obj = e.category in categories.OBJECTS
        body = bid(e.name)
        geoms = tuple(int(g) for g in np.nonzero(m.geom_bodyid == body)[0])
        if is_obj:
            j = jid(f"{e.name}_joint")
            table[e.name] = EntityIndex(e.name, e.category, True, body, sid(f"{e.name}_site"),
                                        int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), geoms=geoms)
        else:
            cat = categories.FIXTURES[e.category]
            moving_geoms = ()
            kw = {}
            if cat.joint is not None:
                j = jid(f"{e.name}_joint")
                mb = bid(f"{e.name}_moving")
                moving_geoms = tuple(int(g) for g in np.nonzero(m.geom_bodyid == mb)[0])
                kw = dict(qpos_adr=int(m.jnt_qposadr[j]), dof_adr=int(m.jnt_dofadr[j]),
                          handle_site=sid(f"{e.name}_handle"), pivot_site=sid(f"{e.name}_pivot"), moving_body=mb)
            table[e.name] = EntityIndex(e.name, e.category, False, body, sid(f"{e.name}_site"),
                                        geoms=geoms + moving_geoms, **kw)
    if embodiment == "panda":
        joint_names, actuator_names = [f"joint{i + 1}" for i in range(7)], [f"act_joint{i + 1}" for i in range(7)]
    else:
        from sva_jax.sim import hand as hand_lib

        joint_names, actuator_names = list(hand_lib.JOINTS), list(hand_lib.ACTUATORS)
    arm_j = [jid(n) for n in joint_names]
    fin_j = [jid("left_finger_joint"), jid("right_finger_joint")]
    act = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
    scene = Scene(
        name=name, mj_model=m, physics=physics, entities=table,
        arm_qpos_adr=np.array([m.jnt_qposadr[j] for j in arm_j]),
        arm_dof_adr=np.array([m.jnt_dofadr[j] for j in arm_j]),
        finger_qpos_adr=np.array([m.jnt_qposadr[j] for j in fin_j]),
        arm_actuators=np.array([act(n) for n in actuator_names]),
        finger_actuators=np.array([act("act_left_finger"), act("act_right_finger")]),
        ee_site=sid("ee"), hand_body=bid("hand"),
        camera_id=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "agentview"),
        home_qpos=np.array(m.qpos0), joint_low=np.array([m.jnt_range[j][0] for j in arm_j]),
        joint_high=np.array([m.jnt_range[j][1] for j in arm_j]), tasks=tasks, embodiment=embodiment,
    )
    if embodiment == "panda":
        scene.home_qpos = _home_qpos(scene)
    else:  # the hand's mount is at HOME_EE: its Cartesian joints at zero are home
        scene.home_qpos[scene.finger_qpos_adr] = FINGER_MAX
    return scene


HOME_EE = np.array([-0.2, 0.0, TABLE_Z + 0.25])  # where the gripper waits, pointing down


def down_rotation(yaw: float = 0.0) -> np.ndarray:
    """The TCP frame pointing straight down (hand z = world -z), fingers closing along world y at yaw 0."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def _home_qpos(scene: Scene) -> np.ndarray:
    """Solve IK (damped least squares, MuJoCo C) for the gripper at HOME_EE pointing down."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    q = np.array(m.qpos0)
    q[scene.arm_qpos_adr] = [0.0, -0.3, 0.0, -2.4, 0.0, 2.1, math.pi / 4]
    q[scene.finger_qpos_adr] = FINGER_MAX
    target_r = down_rotation()
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(300):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        pos = d.site_xpos[scene.ee_site]
        rot = d.site_xmat[scene.ee_site].reshape(3, 3)
        err_r = _rotvec(target_r @ rot.T)
        err = np.concatenate([HOME_EE - pos, err_r])
        if np.linalg.norm(err) < 1e-6:
            break
        mujoco.mj_jacSite(m, d, jacp, jacr, scene.ee_site)
        jac = np.concatenate([jacp, jacr])[:, scene.arm_dof_adr]
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
        q[scene.arm_qpos_adr] = np.clip(q[scene.arm_qpos_adr] + dq, scene.joint_low, scene.joint_high)
    return q


def _rotvec(r: np.ndarray) -> np.ndarray:
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis * angle
