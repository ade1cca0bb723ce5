"""LIBERO-style 7-D actions -> actuator targets, in JAX.

An action is (dx, dy, dz, drx, dry, drz, gripper) in [-1, 1]: a delta of the
tool-centre-point position (``pos_scale`` metres at |a| = 1, like LIBERO's
OSC output_max of 5 cm) and a world-frame axis-angle rotation delta
(``rot_scale`` radians at |a| = 1), plus a gripper command (-1 open, +1 close,
LIBERO's convention). The pose delta becomes joint position targets with one
damped-least-squares IK step on the arm's geometric Jacobian (built from MJX's
joint axes and anchors) plus a null-space pull towards the home posture.
The arm is gravity-compensated, so position servos track those targets.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

from sva_jax.sim import scene as scene_lib

Array = Any

ACTION_SIZE = 7  # (dx, dy, dz, drx, dry, drz, gripper)
GRIPPER = 6  # the gripper command's index; the six before it are the pose delta


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    pos_scale: float = 0.05  # metres of TCP motion per control step at |a| = 1
    rot_scale: float = 0.5  # radians of rotation per control step at |a| = 1
    ik_damping: float = 0.05  # DLS damping (lambda), keeps steps finite near singularities
    nullspace_gain: float = 0.2  # fraction of the posture error corrected per step in the null space


@dataclasses.dataclass(frozen=True)
class ArmIndex:
    """The static indices control needs, as plain numpy (closed over by jitted code)."""

    qpos_adr: np.ndarray
    joint_ids: np.ndarray
    finger_qpos_adr: np.ndarray
    arm_actuators: np.ndarray
    finger_actuators: np.ndarray
    ee_site: int
    home: np.ndarray  # (7,) home joint angles
    low: np.ndarray
    high: np.ndarray
    nu: int

    @classmethod
    def from_scene(cls, scene: scene_lib.Scene) -> "ArmIndex":
        m = scene.mj_model
        joint_ids = np.array([int(np.nonzero(m.jnt_qposadr == a)[0][0]) for a in scene.arm_qpos_adr])
        return cls(
            qpos_adr=scene.arm_qpos_adr, joint_ids=joint_ids, finger_qpos_adr=scene.finger_qpos_adr,
            arm_actuators=scene.arm_actuators, finger_actuators=scene.finger_actuators, ee_site=scene.ee_site,
            home=scene.home_qpos[scene.arm_qpos_adr], low=scene.joint_low, high=scene.joint_high, nu=m.nu,
        )


def ee_pose(arm: ArmIndex, data) -> tuple[Array, Array]:
    """Tool-centre-point position (3,) and rotation (3, 3) in world coordinates."""
    return data.site_xpos[arm.ee_site], data.site_xmat[arm.ee_site].reshape(3, 3)


def arm_jacobian(arm: ArmIndex, data) -> Array:
    """(6, 7) geometric Jacobian of the TCP: hinge axis x lever arm, and the axis."""
    axes = data.xaxis[arm.joint_ids]  # (7, 3)
    anchors = data.xanchor[arm.joint_ids]
    p = data.site_xpos[arm.ee_site]
    jacp = jnp.cross(axes, p[None, :] - anchors)
    return jnp.concatenate([jacp.T, axes.T], axis=0)


def joint_targets(arm: ArmIndex, cfg: ControlConfig, data, action: Array) -> Array:
    """Arm joint position targets (7,) realizing the pose delta of ``action``."""
    action = jnp.clip(action, -1.0, 1.0)
    twist = jnp.concatenate([action[:3] * cfg.pos_scale, action[3:6] * cfg.rot_scale])
    jac = arm_jacobian(arm, data)
    q = data.qpos[arm.qpos_adr]
    jjt = jac @ jac.T + (cfg.ik_damping**2) * jnp.eye(6)
    dq = jac.T @ jnp.linalg.solve(jjt, twist)
    # Null-space posture term: project the pull to home onto the Jacobian's null space.
    j_pinv = jac.T @ jnp.linalg.solve(jjt, jnp.eye(6))
    null = jnp.eye(7) - j_pinv @ jac
    dq = dq + null @ (cfg.nullspace_gain * (arm.home - q))
    return jnp.clip(q + dq, arm.low, arm.high)


def gripper_target(action: Array) -> Array:
    """Per-finger opening target: -1 -> fully open, +1 -> closed, linear in between."""
    g = jnp.clip(action[GRIPPER], -1.0, 1.0)
    return 0.5 * (1.0 - g) * scene_lib.FINGER_MAX


def hold_action(action: Any) -> np.ndarray:
    """The action (..., 7) that holds still: no pose delta, ``action``'s gripper command kept."""
    action = np.asarray(action)
    held = np.zeros_like(action)
    held[..., GRIPPER] = action[..., GRIPPER]
    return held


def action_to_ctrl(arm: ArmIndex, cfg: ControlConfig, data, action: Array) -> Array:
    """The full actuator control vector (nu,) for one control step."""
    ctrl = jnp.zeros(arm.nu, dtype=data.qpos.dtype)
    ctrl = ctrl.at[arm.arm_actuators].set(joint_targets(arm, cfg, data, action))
    return ctrl.at[arm.finger_actuators].set(gripper_target(action))
