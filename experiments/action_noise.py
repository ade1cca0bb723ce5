"""How much action error each task tolerates: the scripted expert, closed loop, with noise on its actions.

    python -m experiments.action_noise [--suite tiny] [--states 10] [--sigmas 0 0.1 0.2 0.3] [--holds 1 8] [--out F.json]

Every learned policy here imitates the scripted expert, and every one of them misses some tasks more than
others. This asks how much of that is the task: the expert runs closed loop (it sees the state every step,
as a policy sees a frame every replan) from ``--states`` random initial states per task, and each action it
sends is perturbed by Gaussian noise of ``sigma`` in the evaluator's normalized action units (each dimension's
half-range over the expert's own noise-free actions, ``data.windows.ActionStats``). ``--holds``: how many
control steps one draw of the noise lasts; 1 is a fresh error every step, 8 one error held over the 8 actions
a policy executes between its replans (a chunk off by a constant, which a diffusion policy's chunk mostly is).
``--pose-only`` leaves the gripper command exact.

Each row reports the action MSE the noise amounted to on the steps the worlds acted (after clipping to the
action box, in the same normalized units as the evaluator's open-loop action MSE), per task success with its
Wilson interval, the mean steps, and for the tasks whose goal is a joint (drawers, knobs) the joint's final
value in the failed worlds beside its threshold. With ``--out`` each row is added to the JSON file as it
finishes and a rerun skips the rows the file holds. On a CPU the package sets XLA's CPU flag itself.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

from sva_jax import cli, io, runtime


@dataclasses.dataclass(frozen=True)
class ActionNoiseConfig:
    suite: str = "tiny"  # sva_jax.suite name; one scene's tasks (the first scene of the suite)
    states: int = 10  # random initial states per task
    sigmas: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3)  # noise std, normalized action units
    holds: tuple[int, ...] = (1, 8)  # control steps one noise draw lasts
    pose_only: bool = False  # no noise on the gripper command
    seed: int = 0  # initial states and noise
    out: str | None = None  # JSON file the rows are added to


def _row_key(sigma: float, hold: int) -> str:
    return f"sigma={sigma:g},hold={hold}"


def build(tasks, states: int, seed: int, pose_only: bool):
    """(task index of each world, a compiled ``run(sigma, hold, half_range) -> (final state, clean actions
    (B, T, 7), noisy, acted (B, T))``)."""
    import jax
    import jax.numpy as jnp

    from experiments.libero_expert import initial_keys
    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import rollout
    from sva_jax.sim.control import GRIPPER

    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(render=False))
    ids = [i for i in range(len(tasks)) for _ in range(states)]
    tb, plans = env.task_batch(ids), expert_lib.plan_batch(env, ids)
    keys = initial_keys(len(tasks), states, seed)
    noise_keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 1), len(ids))
    limit = max(t.max_steps for t in tasks)
    mask = jnp.ones(7).at[GRIPPER].set(0.0 if pose_only else 1.0)

    @jax.jit
    def run(sigma, hold, half_range):
        def body(loop, i):
            carry, st = loop
            carry, clean = rollout.expert_act(env, carry, st)
            eps = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, i // hold), (7,)))(noise_keys)
            noisy = jnp.clip(clean + sigma * half_range * mask * eps, -1.0, 1.0)
            return (carry, jax.vmap(env.step)(st, noisy)), (clean, noisy, ~st.done)

        start = jax.vmap(env.reset)(keys, tb)
        (_, final), (clean, noisy, acted) = jax.lax.scan(body, (rollout.expert_start(plans), start),
                                                         jnp.arange(limit))
        return final, jnp.swapaxes(clean, 0, 1), jnp.swapaxes(noisy, 0, 1), jnp.swapaxes(acted, 0, 1)

    return ids, run


def summarize(tasks, ids, final, clean, noisy, acted, stats) -> dict:
    """One row: the injected action MSE and per task success, steps and (joint goals) final joint values."""
    import numpy as np

    from sva_jax.metrics.success import SuccessRate
    from sva_jax.sim import predicates

    acted = np.asarray(acted, bool)
    err = (stats.normalize(np.asarray(noisy)) - stats.normalize(np.asarray(clean)))[acted]
    ok, steps = np.asarray(final.success, bool), np.asarray(final.step)
    joints = predicates.joint_values(final.task.goal, final.data.qpos)  # the tiny suite's goals: one atom each
    threshold = np.asarray(final.task.goal.params)[:, 0, 0]
    ids = np.asarray(ids)
    per_task = {}
    for j, t in enumerate(tasks):
        w = ids == j
        rate = SuccessRate.from_counts(int(ok[w].sum()), int(w.sum()))
        entry = {"success": dataclasses.asdict(rate), "mean_steps": float(steps[w].mean())}
        if joints[np.flatnonzero(w)[0]]:
            entry["joint_threshold"] = float(threshold[w][0])
            entry["failed_final_joint"] = [round(joints[b][0], 3) for b in np.flatnonzero(w & ~ok)]
        per_task[t.name] = entry
    overall = SuccessRate.from_counts(int(ok.sum()), len(ok))
    return {"action_mse": float(np.mean(err**2)), "action_mse_per_dim": np.mean(err**2, 0).round(5).tolist(),
            "success": dataclasses.asdict(overall), "tasks": per_task}


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(ActionNoiseConfig, argv, prog="python -m experiments.action_noise")
    if cfg.states < 1:
        cli.fail(f"--states: must be >= 1, got {cfg.states}")
    if any(s < 0 for s in cfg.sigmas):
        cli.fail(f"--sigmas: must be >= 0, got {list(cfg.sigmas)}")
    if any(h < 1 for h in cfg.holds):
        cli.fail(f"--holds: must be >= 1, got {list(cfg.holds)}")
    runtime.configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sva_jax.data.windows import ActionStats
    from sva_jax.suite import get_suite, scenes

    with cli.exits_on(KeyError, prefix="--suite: "):
        tasks = next(iter(scenes(get_suite(cfg.suite)).values()))
    setup = {"suite": cfg.suite, "states": cfg.states, "seed": cfg.seed, "pose_only": cfg.pose_only}
    doc = cli.resume_json(cfg.out, setup, "an action-noise JSON file") or {
        **setup, "device": jax.devices()[0].device_kind, "rows": {}}
    if all(_row_key(sigma, hold) in doc["rows"] for hold in cfg.holds for sigma in cfg.sigmas):
        print(f"# every row is in {cfg.out} already", flush=True)
        return
    ids, run = build(tasks, cfg.states, cfg.seed, cfg.pose_only)
    t0 = time.time()
    final, clean, noisy, acted = run(jnp.float32(0.0), jnp.int32(1), jnp.ones(7, jnp.float32))
    acted_np = np.asarray(acted, bool)
    stats = ActionStats.compute([np.asarray(clean)[acted_np]])  # the expert's own noise-free actions
    doc["half_range"] = stats.half_range.round(5).tolist()
    print(f"# compiled and ran the noise-free batch ({len(ids)} worlds) in {time.time() - t0:.0f} s", flush=True)
    half = jnp.asarray(stats.half_range, jnp.float32)
    for hold in cfg.holds:
        for sigma in cfg.sigmas:
            key = _row_key(sigma, hold)
            if key in doc["rows"]:
                continue
            t1 = time.time()
            out = (final, clean, noisy, acted) if sigma == 0 else run(jnp.float32(sigma), jnp.int32(hold), half)
            row = {"sigma": sigma, "hold": hold, **summarize(tasks, ids, *out, stats),
                   "seconds": round(time.time() - t1, 1)}
            doc["rows"][key] = row
            per = "  ".join(f"{n[:14]} {r['success']['successes']}/{r['success']['trials']}" for n, r in row["tasks"].items())
            print(f"{key}\tmse {row['action_mse']:.4f}\t{row['success']['successes']}/{row['success']['trials']}\t{per}",
                  flush=True)
            if cfg.out:
                io.write_json(cfg.out, doc, indent=1)


if __name__ == "__main__":
    main()
