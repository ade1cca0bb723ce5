"""Trace the scripted expert through one LIBERO task's episodes, to see why the failing ones fail.

    python -m experiments.expert_trace --suite libero90 --task NAME [--states 10] [--worlds 3 7] [--engine mjx]

The initial states are those of ``experiments.libero_expert`` with the same ``--states`` (seed 0: the
keys are split over every task of the scene x states, task by task), on the same scene model (built
from every task of the scene). Per world it prints whether and when the goal held and, at the first
step of every phase and at the end: the phase, the TCP's and the goal objects' positions (relative
to the TCP), their tilt from upright, the finger openings, the arm joints nearest their limits and
which goal atoms hold. ``--engine c`` drives the same expert through MuJoCo C (``mujoco.mj_step``,
no MJX compile of the physics) for quick looks; MJX is what the sweep measures.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import numpy as np

from sva_jax import cli, runtime


@dataclasses.dataclass(frozen=True)
class TraceConfig:
    suite: str = "libero90"
    task: str = ""  # full task name
    states: int = 10  # as the sweep's --states (the keys depend on it)
    worlds: tuple[int, ...] = ()  # initial states to trace (all when empty)
    engine: Literal["mjx", "c"] = "mjx"  # MJX (what the sweep measures) or MuJoCo C
    every: int = 0  # > 0: also print every this many steps


def _scene_tasks(suite: str, name: str):
    from sva_jax.suite import get_suite, scenes

    tasks = get_suite(suite)
    for scene_tasks in scenes(tasks).values():
        for j, t in enumerate(scene_tasks):
            if t.name == name:
                return scene_tasks, j
    raise KeyError(f"{name!r} is not a task of {suite}")


def _task_keys(tasks, j: int, states: int):
    """The sweep's reset keys of task ``j`` of the scene (``experiments.libero_expert.initial_keys``)."""
    from experiments.libero_expert import initial_keys

    return initial_keys(len(tasks), states)[j * states:(j + 1) * states]


def _record(env, plan_state, data, atoms):
    """What one world's trace keeps of a step (jnp, under jit)."""
    import jax.numpy as jnp

    sc = env.scene
    names = [n for n in atoms if n in sc.entities]
    return dict(
        phase=plan_state.phase, tcp=data.site_xpos[env.arm.ee_site],
        obj=jnp.stack([data.xpos[sc.entities[n].body] for n in names]),
        up=jnp.stack([data.xmat[sc.entities[n].body].reshape(3, 3)[2, 2] for n in names]),
        fingers=data.qpos[env.arm.finger_qpos_adr], arm=data.qpos[env.arm.qpos_adr],
    )


def _mjx_traces(env, tasks, j, states, worlds):
    import jax

    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    keys = _task_keys(tasks, j, states)[np.array(worlds)]
    ids = [j] * len(worlds)
    tb, plans = env.task_batch(ids), expert_lib.plan_batch(env, ids)
    names = _goal_names(tasks[j])
    steps = tasks[j].max_steps

    def one(key, task, plan):
        state = env.reset(key, task)

        def body(carry, _):
            es, st = carry
            action, es2 = expert_lib.act(env, plan, es, st.data)
            st2 = env.step(st, action)
            rec = _record(env, es, st.data, names)
            rec.update(atoms=predicates.atom_values(task.goal, st.data))
            return (es2, st2), rec

        _, traj = jax.lax.scan(body, (expert_lib.init_state(), state), None, length=steps)
        return traj

    traj = jax.jit(jax.vmap(one))(keys, tb, plans)
    return [jax.tree.map(lambda x, w=w: np.asarray(x[w]), traj) for w in range(len(worlds))]


def _c_traces(env, tasks, j, states, worlds):
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from sva_jax.sim import control as control_lib
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import predicates

    keys = _task_keys(tasks, j, states)
    task = env.task_arrays_list[j]
    plan = jax.tree.map(jnp.asarray, expert_lib.make_plan(env.scene, tasks[j]))
    names = _goal_names(tasks[j])
    m = env.mj_model

    @jax.jit
    def policy(es, data):
        action, es2 = expert_lib.act(env, plan, es, data)
        rec = _record(env, es, data, names)
        rec.update(atoms=predicates.atom_values(task.goal, data))
        return control_lib.action_to_ctrl(env.arm, env.config.control, data, action), es2, rec

    out = []
    for w in worlds:
        st = env.reset(keys[w], task)
        d = env_lib.mj_data_from(env, st.data)
        d.ctrl[:] = np.asarray(st.data.ctrl)
        es, recs = expert_lib.init_state(), []
        for _ in range(tasks[j].max_steps):
            ctrl, es, rec = policy(es, mjx.put_data(m, d))
            recs.append(jax.tree.map(np.asarray, rec))
            if recs[-1]["atoms"].all():  # the goal holds: the episode ends, as in the env
                break
            d.ctrl[:] = np.asarray(ctrl)
            for _ in range(env.config.physics.substeps):
                mujoco.mj_step(m, d)
        out.append({k: np.stack([r[k] for r in recs]) for k in recs[0]})
    return out


def _goal_names(task) -> list[str]:
    """The entities the goal names, in order (fixtures' parts are looked up in the scene later)."""
    out: list[str] = []
    for a in task.goal:
        for n in a.args:
            if n not in out:
                out.append(n)
    return out


def _line(env, tr, k, names) -> str:
    lo, hi = env.arm.low, env.arm.high
    q = tr["arm"][k]
    margin = np.minimum(q - lo, hi - q)
    near = np.argsort(margin)[:2]
    joints = " ".join(f"j{i + 1}:{margin[i]:+.2f}" for i in near)
    tcp = tr["tcp"][k]
    objs = " ".join(f"{n[:14]}=({', '.join(f'{v:+.3f}' for v in tr['obj'][k][i] - tcp)}) up={tr['up'][k][i]:.3f}"
                    for i, n in enumerate(names))
    f = tr["fingers"][k]
    return (f"  t={k:3d} ph={int(tr['phase'][k]):2d} tcp=({tcp[0]:+.3f}, {tcp[1]:+.3f}, {tcp[2]:.3f}) "
            f"fingers=({f[0]:.3f}, {f[1]:.3f}) {objs} [obj-tcp] margins {joints} atoms={tr['atoms'][k].astype(int)}")


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(TraceConfig, argv, prog="python -m experiments.expert_trace")
    bad = [w for w in cfg.worlds if not 0 <= w < cfg.states]
    if bad:
        cli.fail(f"--worlds: {bad} not among the --states {cfg.states} initial states (0 to {cfg.states - 1})")
    runtime.configure()
    from sva_jax.sim import env as env_lib

    with cli.exits_on(KeyError, prefix="--task: "):
        tasks, j = _scene_tasks(cfg.suite, cfg.task)
    worlds = list(cfg.worlds) or list(range(cfg.states))
    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(render=False))
    traces = (_mjx_traces if cfg.engine == "mjx" else _c_traces)(env, tasks, j, cfg.states, worlds)
    names = [n for n in _goal_names(tasks[j]) if n in env.scene.entities]
    for w, tr in zip(worlds, traces):
        ok = np.nonzero(tr["atoms"].all(axis=-1))[0]
        goal = " ".join(f"{a.predicate}({' '.join(a.args)})" for a in tasks[j].goal)
        print(f"world {w}: {'success at step ' + str(ok[0]) if len(ok) else 'FAIL'} (goal {goal})")
        phase = tr["phase"]
        marks = [0] + [k for k in range(1, len(phase)) if phase[k] != phase[k - 1]]
        if cfg.every:
            marks = sorted(set(marks) | set(range(0, len(phase), cfg.every)))
        for k in marks + [len(phase) - 1]:
            print(_line(env, tr, k, names))


if __name__ == "__main__":
    main()
