"""The tabletop env as a ``brax.envs.base.Env``: state-vector observations and a shaped reward, for RL.

:class:`BraxTabletopEnv` wraps a :class:`~sva_jax.sim.env.TabletopEnv` for one
task or a mixture of tasks of its scene, so brax's training wrappers
(``brax.envs.wrappers.training.wrap``: vmap, episode limit, auto-reset) and
agents (``brax.training.agents.ppo``) drive it. Physics, success and the
observation pieces are the wrapped env's; this module only lays them out:

* ``pipeline_state``: the wrapped env's :class:`~sva_jax.sim.env.State`.
* ``obs`` (float32 vector): TCP position (3) and axis-angle orientation (3),
  finger openings (2), arm joint angles (7), every object's position and
  quaternion (7 each, parked objects included), the fixtures' articulation
  values, and a one-hot of the task among the scene's tasks.
* ``reward``: ``progress + reach_weight * reach``. ``progress`` is the
  fraction of the goal's atoms that hold (:func:`predicates.atom_values`; 1
  exactly when the goal holds, i.e. the wrapped env's sparse reward);
  ``reach = 1 - tanh(5 d)`` with ``d`` the distance from the TCP to the
  contact site of the first atom that does not hold yet (its object for
  On / In, its fixture's handle for Open / Close / TurnOn / TurnOff), and 1
  once the goal holds. ``reach_weight`` below 1 / (number of atoms) keeps
  completing an atom always worth more than the reach it gives up.
* ``done`` (float): the goal held, or the task's ``max_steps`` ran out; in
  the second case ``info["time_out"]`` is 1 (brax PPO's
  ``bootstrap_on_timeout``). A shorter ``episode_length`` of brax's
  EpisodeWrapper truncates first.
* ``metrics``: ``success`` (the goal holds), ``progress``, ``reach_distance``.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from sva_jax.sim import _mjx  # noqa: F401  (first: brax imports mujoco.mjx, whose Warp notice _mjx drops)
from brax.envs import base as brax_base

from sva_jax.sim import control as control_lib
from sva_jax.sim import predicates
from sva_jax.sim.env import TabletopEnv

Array = Any

REACH_SCALE = 5.0  # 1 / metres in reach = 1 - tanh(REACH_SCALE * d)


def contact_sites(env: TabletopEnv) -> np.ndarray:
    """(num_tasks, MAX_ATOMS) site the TCP goes to for each goal atom (-1 for padding rows)."""
    table = np.full((len(env.tasks), predicates.MAX_ATOMS), -1, np.int32)
    for i, task in enumerate(env.tasks):
        for k, atom in enumerate(task.goal):
            e = env.scene.entities[atom.args[0]]
            table[i, k] = e.site if e.is_object or e.handle_site < 0 else e.handle_site
    return table


class BraxTabletopEnv(brax_base.Env):
    """``reset(rng)`` draws a task of the mixture (uniformly, or with ``weights``) and an initial state."""

    def __init__(self, env: TabletopEnv, tasks: Sequence[str] | None = None, weights: Sequence[float] | None = None,
                 reach_weight: float = 0.2):
        names = tuple(tasks) if tasks else tuple(t.name for t in env.tasks)
        if weights is not None and (len(weights) != len(names) or min(weights) < 0 or sum(weights) <= 0):
            raise ValueError(f"weights: expected {len(names)} non-negative numbers with a positive sum, got {weights}")
        self.env = env
        self.task_names = names
        self.reach_weight = float(reach_weight)
        self._task_ids = [env.task_index(n) for n in names]
        self._tasks = jax.tree.map(np.asarray, env.task_batch(self._task_ids))
        self._logits = None if weights is None else np.log(np.asarray(weights, np.float32))
        self._sites = contact_sites(env)
        self._obs_size: int | None = None

    # ------------------------------------------------------------- brax API
    def reset(self, rng: Array) -> brax_base.State:
        k_task, k_init = jax.random.split(rng)
        if self._logits is None:
            i = jax.random.randint(k_task, (), 0, len(self._task_ids))
        else:
            i = jax.random.categorical(k_task, jnp.asarray(self._logits))
        task = jax.tree.map(lambda x: jnp.asarray(x)[i], self._tasks)
        inner = self.env.reset(k_init, task)
        reward, metrics = self.reward(inner)
        return brax_base.State(pipeline_state=inner, obs=self.observation(inner), reward=reward,
                               done=jnp.float32(0.0), metrics=metrics, info={"time_out": jnp.float32(0.0)})

    def step(self, state: brax_base.State, action: Array) -> brax_base.State:
        inner = self.env.step(state.pipeline_state, action)
        reward, metrics = self.reward(inner)
        time_out = inner.done & ~inner.success
        info = dict(state.info, time_out=time_out.astype(jnp.float32))
        return state.replace(pipeline_state=inner, obs=self.observation(inner), reward=reward,
                             done=inner.done.astype(jnp.float32), metrics=metrics, info=info)

    @property
    def observation_size(self) -> int:
        if self._obs_size is None:
            self._obs_size = int(jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1])
        return self._obs_size

    @property
    def action_size(self) -> int:
        return control_lib.ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    # ------------------------------------------------------------- pieces
    def observation(self, inner) -> Array:
        o, d = inner.obs, inner.data
        one_hot = jax.nn.one_hot(inner.task.task_id, len(self.env.tasks))
        parts = [o["ee_pos"], o["ee_ori"], o["gripper_states"], o["joint_states"],
                 self.env.object_poses(d).reshape(-1), self.env.fixture_joints(d), one_hot]
        return jnp.concatenate([jnp.asarray(p, jnp.float32).reshape(-1) for p in parts])

    def reward(self, inner) -> tuple[Array, dict]:
        """Reward and metrics of one world of the wrapped env (see the module docstring)."""
        goal = inner.task.goal
        holds = predicates.atom_values(goal, inner.data)
        real = goal.code > 0
        progress = jnp.sum(holds & real) / jnp.maximum(jnp.sum(real), 1)
        success = jnp.all(holds)
        first_open = jnp.argmin(holds)  # first atom that does not hold (0 when all do: masked below)
        site = jnp.asarray(self._sites)[inner.task.task_id, first_open]
        tcp = inner.obs["ee_pos"]
        dist = jnp.where(success, 0.0, jnp.linalg.norm(inner.data.site_xpos[jnp.maximum(site, 0)] - tcp))
        reach = 1.0 - jnp.tanh(REACH_SCALE * dist)
        reward = (progress + self.reach_weight * reach).astype(jnp.float32)
        metrics = {"success": success.astype(jnp.float32), "progress": progress.astype(jnp.float32),
                   "reach_distance": dist.astype(jnp.float32)}
        return reward, metrics
