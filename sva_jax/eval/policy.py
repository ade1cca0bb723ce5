"""The harness's one policy interface, with adapters for a trained PolicyBundle and the scripted expert.

A learned policy plans an action chunk once per replanning step from images;
the expert decides every control step from the simulator state. Both fit one
loop when a policy has two pure functions:

  ``plan(env, carry, obs, key) -> (carry, chunk (B, C, 7))``   once per replan
  ``control(env, carry, state, action (B, 7)) -> (carry, action (B, 7))``   every control step

``control`` gets the chunk's action for that step and the batched env state.
The bundle adapter plans with ``bundle.act`` and passes the chunk through;
the expert adapter plans nothing and overrides every action with
``sim.rollout.expert_act`` on the state (the one expert policy, which data
generation runs too), so it goes through exactly the same rendering, stopping
and metrics as a trained model (upper bound and harness check).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sva_jax.data.windows import WindowSpec
from sva_jax.sim import expert as expert_lib
from sva_jax.sim import rollout

Array = Any


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlanInput:
    """What a policy sees at a replanning step (B worlds)."""

    state: Any  # batched env.State (only state-based policies such as the expert may read it)
    history: Array  # (B, h', H, W, 3) float32 in [-1, 1], oldest first, last = current frame
    history_mask: Array  # (B, h') bool, False where the first frame was repeated before the start
    trace: Array  # (B, H, W, 3) float32 in [-1, 1]
    lang: Array  # (B, D) float32


def observed_proprio(obs: dict, keys: Sequence[str]) -> Array:
    """(B, D): ``keys`` of a batch of the env's observations side by side (``window.proprio``'s order), in
    environment units; the files hold the same values under the same names (``sim.env.observe``)."""
    return jnp.concatenate([jnp.reshape(obs[k], (jnp.shape(obs[k])[0], -1)) for k in keys], axis=-1)


@dataclasses.dataclass(frozen=True)
class EvalPolicy:
    """A policy as the harness runs it; build with :func:`from_bundle` or :func:`expert_policy`."""

    name: str
    window: WindowSpec  # history frames, frame stride, chunk and image_hw the policy consumes
    uses_trace: bool
    embed_language: Callable[[Sequence[str]], np.ndarray]  # host: instructions -> (B, D)
    init: Callable[[Any, np.ndarray], Any]  # host: (env, task ids (B,)) -> carry pytree
    plan: Callable[[Any, Any, PlanInput, Array], tuple[Any, Array]]
    control: Callable[[Any, Any, Any, Array], tuple[Any, Array]]
    bundle: Any = None  # the PolicyBundle behind it, if any (open-loop metrics need it)

    @property
    def image_hw(self) -> tuple[int, int]:
        return tuple(self.window.image_hw)


def from_bundle(bundle) -> EvalPolicy:
    """A trained policy (``sva_jax.train.bundle.PolicyBundle``): plan = ``bundle.act``, execute the chunk."""
    if bundle.window.image_hw is None:
        raise ValueError(f"bundle {bundle.name!r}: window.image_hw is not set; a trained bundle must fix it")

    keys = bundle.window.proprio

    def plan(env, carry, obs: PlanInput, key):
        extra = {"proprio": observed_proprio(obs.state.obs, keys)} if keys else {}  # only a policy trained with it
        return carry, bundle.act(obs.history, obs.history_mask, obs.trace, obs.lang, key, **extra)

    return EvalPolicy(
        name=bundle.name, window=bundle.window, uses_trace=bundle.uses_trace,
        embed_language=bundle.embed_language, init=lambda env, task_ids: (), plan=plan, control=execute_chunk,
        bundle=bundle,
    )


def execute_chunk(env, carry, state, action):
    """A learned policy's ``control``: the chunk's action as planned. One function for every bundle, so the
    harness compiles one execute program per scene batch for all of them."""
    return carry, action


def expert_control(env, carry, state, action):
    """The expert's ``control``: ``sim.rollout.expert_act`` on the state, whatever was planned."""
    return rollout.expert_act(env, carry, state)


def expert_policy(image_hw: tuple[int, int] = (128, 128), execute_steps: int = 8) -> EvalPolicy:
    """The scripted expert (sim/expert.py) through the harness; it ignores images, trace and language.

    Its window asks for one history frame per replanning step, so the harness
    renders each world once per replan, as little as any policy.
    """

    def init(env, task_ids):
        return rollout.expert_start(expert_lib.plan_batch(env, list(np.asarray(task_ids).tolist())))

    def plan(env, carry, obs: PlanInput, key):
        b = obs.history.shape[0]
        return carry, jnp.zeros((b, execute_steps, 7), jnp.float32)

    return EvalPolicy(
        name="expert", window=WindowSpec(history=1, future=1, stride=execute_steps, chunk=execute_steps,
                                         image_hw=tuple(image_hw)),
        uses_trace=False, embed_language=lambda langs: np.zeros((len(langs), 1), np.float32),
        init=init, plan=plan, control=expert_control,
    )


def as_eval_policy(policy_or_bundle, image_hw: tuple[int, int] = (128, 128), execute_steps: int = 8) -> EvalPolicy:
    """Accept an EvalPolicy, a PolicyBundle, or the string "expert"."""
    if isinstance(policy_or_bundle, EvalPolicy):
        return policy_or_bundle
    if isinstance(policy_or_bundle, str):
        if policy_or_bundle != "expert":
            raise ValueError(f"unknown policy {policy_or_bundle!r}; pass a PolicyBundle, an EvalPolicy or 'expert'")
        return expert_policy(image_hw, execute_steps)
    return from_bundle(policy_or_bundle)
