"""A second embodiment: a floating two-finger hand (no arm), for actionless video of another body.

The paper pretrains on human-hand videos; this is their simulated stand-in in
our own scenes. The hand is a skin-coloured palm with a thumb and an index
finger and a short sleeved wrist, driven by Cartesian joints instead of an
arm:

  world
  └─ hand_mount   at :data:`scene.HOME_EE`, world-aligned; joints hand_x, hand_y,
     │            hand_z (slides) and hand_yaw (hinge about world z), position servos
     └─ hand      the palm frame, z pointing down (as the Panda's hand at rest)
        ├─ ee site (the tool-centre point, on the mount's origin: yaw turns about it)
        └─ left_finger / right_finger   slides along the palm's +-y, as the Panda's

Everything the scripted expert and the environment rely on is the Panda's:
the TCP frame (``scene.down_rotation(yaw)`` when the hand points down), the
finger joints, actuators and opening range, and the collision pads (same
boxes at the same place relative to the TCP, hidden in geom group 3 under
rounded fingertips). So the expert's plans (:mod:`sva_jax.sim.expert`) drive
the hand unchanged; only :func:`action_to_ctrl` differs: a LIBERO-style 7-D
action moves the Cartesian joints directly (position delta, and the world-z
part of the rotation delta: the hand has no roll or pitch joint, it always
points down as the expert keeps it). Every visible part of the hand is
visual only (no contacts), as the Panda's links are.

    python -m sva_jax.sim.hand --out docs/hand_embodiment.png

renders one agentview frame of the hand part-way through a task (:func:`snapshot`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sva_jax.sim import control as control_lib
from sva_jax.sim import scene as scene_lib

Array = Any

JOINTS = ("hand_x", "hand_y", "hand_z", "hand_yaw")  # the "arm" joints of this embodiment, in ctrl order
ACTUATORS = tuple(f"act_{j}" for j in JOINTS)
# Joint travel from the mount (HOME_EE): x, y, z in metres, yaw in radians.
RANGES = ((-0.45, 0.75), (-0.65, 0.65), (-0.32, 0.45), (-math.pi, math.pi))
KP = (2000.0, 2000.0, 2000.0, 30.0)
KV = (90.0, 90.0, 90.0, 1.0)
ARMATURE = (0.1, 0.1, 0.1, 0.01)

SKIN = (0.87, 0.66, 0.53, 1.0)
SKIN_DARK = (0.74, 0.52, 0.41, 1.0)  # knuckles and fingertips
NAIL = (0.96, 0.84, 0.80, 1.0)
SLEEVE = (0.16, 0.36, 0.62, 1.0)


def _visual(body, **kw):
    g = body.add_geom(**kw)
    g.contype, g.conaffinity = 0, 0
    return g


def build(spec: mujoco.MjSpec) -> None:
    """Add the hand's bodies, joints and its four Cartesian actuators to ``spec`` (fingers' actuators are the
    scene's, shared with the Panda)."""
    mount = spec.worldbody.add_body(name="hand_mount", pos=list(scene_lib.HOME_EE), gravcomp=1.0)
    mount.explicitinertial = True
    mount.mass, mount.inertia = 0.6, [0.002, 0.002, 0.002]
    for name, rng, arm in zip(JOINTS, RANGES, ARMATURE):
        kind = mujoco.mjtJoint.mjJNT_HINGE if name == "hand_yaw" else mujoco.mjtJoint.mjJNT_SLIDE
        axis = {"hand_x": [1, 0, 0], "hand_y": [0, 1, 0]}.get(name, [0, 0, 1])
        mount.add_joint(name=name, type=kind, axis=axis, range=list(rng), limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                        armature=arm, damping=1.0)
    # The palm frame: rotated half a turn about x (z down), its origin TCP_OFFSET above the TCP.
    hand = mount.add_body(name="hand", pos=[0, 0, scene_lib.TCP_OFFSET], quat=[0, 1, 0, 0], gravcomp=1.0)
    hand.explicitinertial = True
    hand.mass, hand.inertia = 0.3, [0.001, 0.001, 0.001]
    hand.add_site(name="ee", pos=[0, 0, scene_lib.TCP_OFFSET], size=[0.005, 0, 0], rgba=[1, 0, 0, 0], group=4)
    ell, cap, sph = mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE
    # Palm: wide along the fingers' spread (y), thin front to back (x).
    _visual(hand, name="hand_palm", type=ell, size=[0.03, 0.05, 0.034], pos=[0, 0, 0.03], rgba=list(SKIN))
    _visual(hand, name="hand_knuckles", type=cap, fromto=[0.012, -0.03, 0.055, 0.012, 0.03, 0.055],
            size=[0.014, 0, 0], rgba=list(SKIN_DARK))
    # Wrist and a short sleeve, up and back towards where a person would stand (-x).
    _visual(hand, name="hand_wrist", type=cap, fromto=[0, 0, 0.0, -0.05, 0, -0.07], size=[0.024, 0, 0],
            rgba=list(SKIN))
    _visual(hand, name="hand_sleeve", type=cap, fromto=[-0.06, 0, -0.085, -0.13, 0, -0.18], size=[0.034, 0, 0],
            rgba=list(SLEEVE))
    for side, sign in (("left", 1.0), ("right", -1.0)):  # left = index finger, right = thumb
        finger = hand.add_body(name=f"{side}_finger", pos=[0, 0, scene_lib.FINGER_OFFSET], gravcomp=1.0)
        finger.explicitinertial = True
        finger.mass, finger.inertia = 0.05, [1e-5, 1e-5, 1e-5]
        finger.add_joint(name=f"{side}_finger_joint", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0],
                         range=[0.0, scene_lib.FINGER_MAX], limited=mujoco.mjtLimited.mjLIMITED_TRUE, armature=0.05,
                         damping=2.0)
        radius = 0.0095 if side == "left" else 0.011
        _visual(finger, name=f"{side}_phalanx", type=cap, fromto=[0, sign * 0.012, -0.03, 0, sign * 0.007, 0.02],
                size=[radius, 0, 0], rgba=list(SKIN))
        _visual(finger, name=f"{side}_joint_knuckle", type=sph, size=[radius * 1.05, 0, 0],
                pos=[0, sign * 0.008, 0.02], rgba=list(SKIN_DARK))
        _visual(finger, name=f"{side}_tip", type=cap, fromto=[0, sign * 0.007, 0.02, 0, sign * 0.006, 0.062],
                size=[radius * 0.9, 0, 0], rgba=list(SKIN))
        _visual(finger, name=f"{side}_nail", type=ell, size=[0.006, 0.002, 0.009],
                pos=[0, sign * (0.006 + radius * 0.85), 0.058], rgba=list(NAIL))
        # The Panda's collision pad, at the same place; hidden (group 3) under the fingertip.
        pad = finger.add_geom(name=f"{side}_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.011, 0.006, 0.024],
                              pos=[0, sign * 0.006, 0.046], rgba=list(SKIN), group=3)
        pad.contype, pad.conaffinity = scene_lib.FINGER, scene_lib.CONAFFINITY[scene_lib.FINGER]
        pad.friction = [1.5, 0.005, 0.0001]
    for name, act_name, rng, kp, kv in zip(JOINTS, ACTUATORS, RANGES, KP, KV):
        act = spec.add_actuator(name=act_name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        act.ctrlrange = list(rng)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE


def joint_targets(arm: control_lib.ArmIndex, cfg: control_lib.ControlConfig, data, action: Array) -> Array:
    """The Cartesian joints' targets (4,): TCP position + the action's delta, yaw + its world-z rotation delta."""
    action = jnp.clip(action, -1.0, 1.0)
    delta = jnp.concatenate([action[:3] * cfg.pos_scale, action[5:6] * cfg.rot_scale])
    return jnp.clip(data.qpos[arm.qpos_adr] + delta, arm.low, arm.high)


def action_to_ctrl(arm: control_lib.ArmIndex, cfg: control_lib.ControlConfig, data, action: Array) -> Array:
    """The full actuator control vector (nu,) for one control step (the Panda's is control.action_to_ctrl)."""
    ctrl = jnp.zeros(arm.nu, dtype=data.qpos.dtype)
    ctrl = ctrl.at[arm.arm_actuators].set(joint_targets(arm, cfg, data, action))
    return ctrl.at[arm.finger_actuators].set(control_lib.gripper_target(action))


@dataclasses.dataclass(frozen=True)
class SnapshotConfig:
    """One agentview frame of the hand carrying out a task with the scripted expert."""

    out: str = "docs/hand_embodiment.png"
    suite: str = "tiny"
    task: str = "put_the_black_bowl_on_the_plate"
    steps: int = 18  # expert control steps before the frame (18: the bowl just lifted)
    image_size: int = 128
    seed: int = 0


def snapshot(cfg: SnapshotConfig) -> np.ndarray:
    """The frame (H, W, 3) uint8 after ``cfg.steps`` expert steps of ``cfg.task`` from a reset with ``cfg.seed``."""
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import rollout
    from sva_jax.suite import get_suite, scenes

    tasks = get_suite(cfg.suite)
    task = next((t for t in tasks if t.name == cfg.task), None)
    if task is None:
        raise ValueError(f"--task: {cfg.task!r} not in suite {cfg.suite!r}; known: {[t.name for t in tasks]}")
    env = env_lib.TabletopEnv(scenes(tasks)[task.scene],
                              env_lib.EnvConfig(image_size=(cfg.image_size,) * 2, embodiment="hand"))
    ids = [env.task_index(task.name)]

    @jax.jit
    def run(keys, tb, plans):
        final, _, _ = rollout.scan_expert(env, jax.vmap(env.reset)(keys, tb), plans, cfg.steps, record=False)
        return jax.vmap(env.render)(final.data)[0]

    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), 1)
    return np.asarray(run(keys, env.task_batch(ids), expert_lib.plan_batch(env, ids)))


def main(argv: Sequence[str] | None = None) -> None:
    from sva_jax import cli, runtime
    from sva_jax.data.traces import save_png

    runtime.configure()
    cfg = cli.parse(SnapshotConfig, argv, prog="python -m sva_jax.sim.hand")
    with cli.exits_on(ValueError, KeyError):  # unknown task, unknown suite
        rgb = snapshot(cfg)
    save_png(cfg.out, rgb)
    print(f"wrote {cfg.out} ({rgb.shape[1]}x{rgb.shape[0]}, {cfg.task}, step {cfg.steps})")


if __name__ == "__main__":
    main()
