"""The brax adapter: brax's training wrappers drive it, and a few PPO iterations run on a tiny task."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo

from sva_jax.sim import brax_env
from sva_jax.sim import env as env_lib
from sva_jax.suite import categories, get_suite

MIX = ("open_the_drawer_of_the_cabinet", "turn_on_the_stove")


@pytest.fixture(scope="module")
def benv(tiny_physics_env):
    return brax_env.BraxTabletopEnv(tiny_physics_env, MIX)


def test_wrapped_reset_draws_the_mixture_and_lays_out_the_state(benv, tiny_physics_env):
    env = tiny_physics_env
    wrapped = training.wrap(benv, episode_length=3)
    s = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 16))
    assert benv.action_size == 7 and benv.backend == "mjx"
    assert s.obs.shape == (16, benv.observation_size) and s.obs.dtype == jnp.float32
    assert np.isfinite(np.asarray(s.obs)).all()
    ids = np.asarray(s.pipeline_state.task.task_id)
    assert set(ids.tolist()) == {env.task_index(n) for n in MIX}  # both tasks of the mixture are drawn
    one_hot = np.asarray(s.obs[:, -len(env.tasks):])
    np.testing.assert_array_equal(one_hot.argmax(-1), ids)
    np.testing.assert_allclose(np.asarray(s.obs[:, :3]), np.asarray(s.pipeline_state.obs["ee_pos"]), atol=1e-6)
    # Object poses follow the arm's 15 entries: each object's position is its body's world position.
    poses = np.asarray(s.obs[:, 15:15 + 7 * len(env.object_names)]).reshape(16, -1, 7)
    bodies = [env.scene.entities[n].body for n in env.object_names]
    np.testing.assert_allclose(poses[..., :3], np.asarray(s.pipeline_state.data.xpos)[:, bodies], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(poses[..., 3:], axis=-1), 1.0, atol=1e-5)
    # Nothing holds at the start: the reward is the reach term alone.
    d = np.asarray(s.metrics["reach_distance"])
    assert (d > 0.05).all() and (np.asarray(s.metrics["success"]) == 0).all()
    np.testing.assert_allclose(np.asarray(s.reward), benv.reach_weight * (1 - np.tanh(brax_env.REACH_SCALE * d)),
                               rtol=1e-5)
    assert {"steps", "truncation", "first_obs", "first_pipeline_state", "time_out"} <= set(s.info)
    assert np.asarray(s.done).dtype == np.float32


def test_reward_follows_the_goal_predicates(benv, tiny_physics_env):
    env = tiny_physics_env
    cabinet = env.scene.entities["wooden_cabinet_1"]
    opened = categories.FIXTURES[cabinet.category].joint.on_threshold + 0.02

    @jax.jit
    @jax.vmap
    def reward_with_open_drawer(key, task):
        qpos = env.initial_qpos(key, task).at[cabinet.qpos_adr].set(opened)
        inner = env.reset_to(qpos, task)
        return benv.reward(inner), inner.obs["ee_pos"], inner.data.site_xpos

    tasks = env.task_batch([env.task_index(n) for n in MIX])
    (r, m), tcp, sites = jax.device_get(reward_with_open_drawer(jax.random.split(jax.random.PRNGKey(1), 2), tasks))
    assert m["success"][0] == 1.0 and m["progress"][0] == 1.0 and m["reach_distance"][0] == 0.0
    np.testing.assert_allclose(r[0], 1.0 + benv.reach_weight, rtol=1e-6)
    # The stove task does not hold with the drawer open: the TCP is pulled to the knob's lever.
    lever = env.scene.entities["flat_stove_1"].handle_site
    assert m["success"][1] == 0.0 and m["progress"][1] == 0.0
    np.testing.assert_allclose(m["reach_distance"][1], np.linalg.norm(sites[1, lever] - tcp[1]), rtol=1e-5)
    r = r[1]
    assert 0.0 < float(r) < benv.reach_weight


@pytest.fixture(scope="module")
def drawer_benv():
    """The tiny suite's open-drawer task reduced to its cabinet: the same physics, half the compile time."""
    task = next(t for t in get_suite("tiny") if t.name == MIX[0])
    task = dataclasses.replace(task, objects=(), fixtures=tuple(f for f in task.fixtures if f.name == "wooden_cabinet_1"))
    return brax_env.BraxTabletopEnv(env_lib.TabletopEnv([task], env_lib.EnvConfig(render=False)))


@pytest.mark.slow
def test_brax_ppo_runs_a_few_iterations(drawer_benv):
    benv = drawer_benv
    logged = []
    episode_length = 4
    make_policy, params, _ = ppo.train(
        benv, num_timesteps=16, episode_length=episode_length, num_envs=4, batch_size=4, num_minibatches=1,
        unroll_length=4, num_updates_per_batch=1, num_evals=2, run_evals=False, log_training_metrics=True,
        training_metrics_steps=16, use_pmap_on_reset=False, normalize_observations=True, seed=0,
        network_factory=functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16, 16),
                                          value_hidden_layer_sizes=(16, 16)),
        progress_fn=lambda step, metrics: logged.append((step, dict(metrics))))
    episodes = [m for _, m in logged if "episode/sum_reward" in m]
    assert episodes, f"no finished episode was logged: {logged}"
    for m in episodes:
        assert m["episode/length"] == episode_length  # brax's EpisodeWrapper cut the episodes
        assert np.isfinite(m["episode/sum_reward"]) and 0.0 <= m["episode/sum_reward"] <= episode_length * (
            1 + benv.reach_weight)
        assert np.isfinite(m["episode/total_loss"])
    assert logged[-1][0] >= 16
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))
    policy = make_policy(params, deterministic=True)
    obs = jnp.zeros((1, benv.observation_size))
    action, _ = policy(obs, jax.random.PRNGKey(0))
    assert action.shape == (1, 7) and np.all(np.abs(np.asarray(action)) <= 1.0)
