"""Goal predicates in JAX: On / In / Open / Close / TurnOn / TurnOff (On a table area too).

A task's goal is compiled on the host into fixed-size :class:`GoalArrays`
(one row per atom, padded to ``MAX_ATOMS``) so that worlds with different
tasks are one batch: every atom type is evaluated and the row's type code
selects the result. This module is the only definition of when a goal holds.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sva_jax.suite import categories
from sva_jax.suite.task import Task

Array = Any

MAX_ATOMS = 4
CODES = {"On": 1, "In": 2, "Open": 3, "Close": 4, "TurnOn": 5, "TurnOff": 6}
ON_AREA = 7  # On a goal area (categories.TABLE_AREA): inside its box, resting on the table
JOINT_CODES = (CODES["Open"], CODES["Close"], CODES["TurnOn"], CODES["TurnOff"])  # atoms on a fixture's joint

ON_Z_TOLERANCE = (-0.015, 0.02)  # bottom of the object vs top of the support (m)
SETTLED_SPEED = 0.15  # m/s: a placed object must be at rest, not falling through


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GoalArrays:
    code: Array  # (G,) int32, 0 = padding
    a_body: Array  # (G,) body of the first argument
    a_dof: Array  # (G,) first free-joint dof of an object argument (for its speed)
    b_body: Array  # (G,) body of the second argument (On / In)
    qpos_adr: Array  # (G,) articulation joint (Open / Close / TurnOn / TurnOff)
    params: Array  # (G, 4) float: see goal_arrays


def goal_arrays(scene, task: Task) -> GoalArrays:
    """Compile ``task.goal`` against the scene's index tables."""
    rows = []
    for atom in task.goal:
        a = scene.entities[atom.args[0]]
        code = CODES[atom.predicate]
        a_dof, b_body, qadr, params = -1, 0, 0, [0.0, 0.0, 0.0, 0.0]
        if atom.predicate in ("On", "In"):
            b = scene.entities[atom.args[1]]
            a_cat, b_cat = categories.lookup(a.category), categories.lookup(b.category)
            a_dof, b_body = a.dof_adr, b.body
            if atom.predicate == "On" and categories.is_area(b.category):
                r = task.entity(atom.args[1]).region
                code = ON_AREA
                params = [0.5 * (r.x[1] - r.x[0]), 0.5 * (r.y[1] - r.y[0]), a_cat.base_offset, 0.0]
            elif atom.predicate == "On":
                params = [b_cat.support_radius, b_cat.top_height, a_cat.base_offset, 0.0]
            else:
                params = [b_cat.inner_half[0], b_cat.inner_half[1], b_cat.rim_height + b_cat.rim_slack, 0.0]
                if categories.is_part(b.category) and b.moving_body >= 0:  # a drawer: In its moving box
                    b_body = b.moving_body
        else:
            joint = categories.FIXTURES[a.category].joint
            qadr = a.qpos_adr
            on = atom.predicate in ("Open", "TurnOn")
            params = [joint.on_threshold if on else joint.off_threshold, 0.0, 0.0, 0.0]
        rows.append((code, a.body, a_dof, b_body, qadr, params))
    if len(rows) > MAX_ATOMS:
        raise ValueError(f"task {task.name!r}: goal has {len(rows)} atoms, at most {MAX_ATOMS} supported")
    while len(rows) < MAX_ATOMS:
        rows.append((0, 0, -1, 0, 0, [0.0] * 4))
    col = lambda i, dt: np.array([r[i] for r in rows], dtype=dt)
    return GoalArrays(
        code=col(0, np.int32), a_body=col(1, np.int32), a_dof=col(2, np.int32), b_body=col(3, np.int32),
        qpos_adr=col(4, np.int32), params=np.array([r[5] for r in rows], np.float32),
    )


def atom_values(goal: GoalArrays, data) -> Array:
    """(G,) bool: whether each atom holds (padding rows hold trivially)."""

    def one(code, a_body, a_dof, b_body, qpos_adr, p):
        pa = data.xpos[a_body]
        pb = data.xpos[b_body]
        rb = data.xmat[b_body].reshape(3, 3)
        speed = jnp.linalg.norm(jax.lax.dynamic_slice(data.qvel, (jnp.maximum(a_dof, 0),), (3,)))
        settled = (a_dof < 0) | (speed < SETTLED_SPEED)
        # On: centre within the support radius, bottom resting on the support's top.
        horiz = jnp.linalg.norm(pa[:2] - pb[:2])
        gap = (pa[2] - p[2]) - (pb[2] + p[1])
        on = (horiz <= p[0]) & (gap >= ON_Z_TOLERANCE[0]) & (gap <= ON_Z_TOLERANCE[1]) & settled
        # In: inside the container's inner box, expressed in the container's frame (a drawer's: its moving body),
        # the centre at most the category's rim_slack above its rim (p[2]).
        local = rb.T @ (pa - pb)
        inside = (jnp.abs(local[0]) <= p[0]) & (jnp.abs(local[1]) <= p[1]) & (local[2] > 0.0) & (local[2] <= p[2])
        # On an area: inside its box (its frame), bottom resting on the table top (the area's origin).
        area_gap = local[2] - p[2]
        on_area = ((jnp.abs(local[0]) <= p[0]) & (jnp.abs(local[1]) <= p[1]) & (area_gap >= ON_Z_TOLERANCE[0])
                   & (area_gap <= ON_Z_TOLERANCE[1]) & settled)
        q = data.qpos[qpos_adr]
        values = jnp.stack([jnp.array(True), on, inside & settled, q >= p[0], q <= p[0], q >= p[0], q <= p[0], on_area])
        return values[code]

    return jax.vmap(one)(goal.code, goal.a_body, goal.a_dof, goal.b_body, goal.qpos_adr, goal.params)


def joint_values(goal: GoalArrays, qpos: np.ndarray) -> list[tuple[float, ...]]:
    """Host side, for a batch: each world's final values of its goal's joint atoms, in goal order (a
    drawer's opening in m, a knob's angle in rad; compare with ``goal.params[..., 0]``, the threshold);
    () for a goal without one. ``goal`` batched (B, G), ``qpos`` (B, nq)."""
    code, adr, qpos = np.asarray(goal.code), np.asarray(goal.qpos_adr), np.asarray(qpos)
    return [tuple(float(qpos[b, adr[b, g]]) for g in range(code.shape[1]) if code[b, g] in JOINT_CODES)
            for b in range(code.shape[0])]


def goal_satisfied(goal: GoalArrays, data) -> Array:
    """() bool: the conjunction of the goal's atoms."""
    return jnp.all(atom_values(goal, data))
