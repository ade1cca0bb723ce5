"""The scripted expert as a batched policy, and its closed-loop rollouts as single compiled calls.

The expert over a batch of worlds is :func:`expert_start` (its carry: the
worlds' plans and expert states) and :func:`expert_act` (one control step:
next carry and action from the batched env state). The rollouts below
(``lax.scan`` / ``while_loop`` over steps, used by data generation and the
benchmarks) and the evaluation harness's expert (``eval.policy.expert_policy``)
both run it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from sva_jax.sim import expert as expert_lib
from sva_jax.sim.render import Poses

Array = Any
ExpertCarry = tuple[expert_lib.Plan, expert_lib.ExpertState]  # batched over worlds


def expert_start(plans: expert_lib.Plan) -> ExpertCarry:
    """The expert's carry at the first step of worlds with these (stacked) plans."""
    n = plans.num_phases.shape[0]
    return plans, jax.vmap(lambda _: expert_lib.init_state())(jnp.arange(n))


def expert_act(env, carry: ExpertCarry, state) -> tuple[ExpertCarry, Array]:
    """One control step of the expert in every world: (next carry, actions (B, 7))."""
    plans, es = carry
    action, es = jax.vmap(lambda p, e, d: expert_lib.act(env, p, e, d))(plans, es, state.data)
    return (plans, es), action


def scan_expert(env, state, plans, num_steps: int, record: bool = True, after_success: int = 0):
    """Run the expert for ``num_steps`` control steps from a batched ``state``.

    Returns the final (state, expert state) and, with ``record``, the per-step
    trajectory: the observation the action was chosen from and the poses to
    render its frame from (``render.Poses``: images are rendered afterwards,
    by the env's frame renderer), the action, the reward and done flag after
    it, the flat simulator state before it, and ``active``: whether the world
    moved at that step.

    ``after_success``: a world whose episode ended in success keeps acting for
    that many more steps (the expert goes on with its plan, then holds still
    once the plan is done) before it freezes; a world that ran out of steps
    freezes at once. ``num_steps`` counts all steps, so it must leave room.
    """

    def body(loop, _):
        carry, st, extra = loop
        carry, action = expert_act(env, carry, st)
        on = st.done & st.success & (extra < after_success)  # acting past its success
        st2 = jax.vmap(env.step)(dataclasses.replace(st, done=st.done & ~on), action)
        out = None
        if record:
            out = dict(obs=st.obs, poses=Poses.from_data(st.data), actions=action, rewards=st2.reward, dones=st2.done,
                       states=jax.vmap(env.full_state)(st.data), active=~st.done | on)
        return (carry, st2, extra + on), out

    extra = jnp.zeros(state.done.shape, jnp.int32)
    ((_, es), final, _), traj = jax.lax.scan(body, (expert_start(plans), state, extra), None, length=num_steps)
    return final, es, traj


def run_expert_until_done(env, state, plans, max_steps: int):
    """Run the expert until every world is done (or ``max_steps``); no trajectory kept."""

    def cond(loop):
        i, _, st = loop
        return (i < max_steps) & ~jnp.all(st.done)

    def body(loop):
        i, carry, st = loop
        carry, action = expert_act(env, carry, st)
        return i + 1, carry, jax.vmap(env.step)(st, action)

    _, (_, es), final = jax.lax.while_loop(cond, body, (jnp.int32(0), expert_start(plans), state))
    return final, es
