"""Scripted-expert success on the libero10 / libero90 suites (MJX, no rendering).

    python -m experiments.libero_expert [--states 2] [--scenes KITCHEN_SCENE1 ...] [--tasks NAME ...] [--out F.json]

One batch per scene: every task of the scene (or those of ``--tasks``, full task names)
x ``--states`` initial states (seed 0). With ``--out`` every scene's results are added to that JSON file as
it finishes, and a rerun skips the scenes the file already holds (for the same ``--states``).
On a CPU the package sets XLA's CPU flag itself (``sva_jax.runtime``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

from sva_jax import cli, io, runtime


@dataclasses.dataclass(frozen=True)
class ExpertSweepConfig:
    suites: tuple[str, ...] = ("libero10", "libero90")  # sva_jax.suite names
    states: int = 2  # initial states per task (seed 0)
    scenes: tuple[str, ...] = ()  # only these scenes (all when empty)
    tasks: tuple[str, ...] = ()  # only these tasks, full names (all when empty); reruns them even if --out holds them
    out: str | None = None  # JSON file the results are added to, scene by scene


def initial_keys(num_tasks: int, states: int, seed: int = 0):
    """The reset keys of a scene's batch, task by task (``states`` per task): task j's are [j * states:(j + 1) * states]."""
    import jax

    return jax.random.split(jax.random.PRNGKey(seed), num_tasks * states)


def run_scene(tasks, states: int, seed: int = 0):
    import jax
    import numpy as np

    from sva_jax.sim import env as env_lib
    from sva_jax.sim import expert as expert_lib
    from sva_jax.sim import rollout

    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(render=False))
    ids = [i for i in range(len(tasks)) for _ in range(states)]
    tb, plans = env.task_batch(ids), expert_lib.plan_batch(env, ids)
    keys = initial_keys(len(tasks), states, seed)
    limit = max(t.max_steps for t in tasks)

    @jax.jit
    def run(keys, tb, plans):
        return rollout.run_expert_until_done(env, jax.vmap(env.reset)(keys, tb), plans, max_steps=limit)

    final, _ = run(keys, tb, plans)
    ok, steps = np.asarray(final.success), np.asarray(final.step)
    return {t.name: (int(ok[[k for k, i in enumerate(ids) if i == j]].sum()), states,
                     int(steps[[k for k, i in enumerate(ids) if i == j]].max()))
            for j, t in enumerate(tasks)}


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(ExpertSweepConfig, argv, prog="python -m experiments.libero_expert")
    if cfg.states < 1:
        cli.fail(f"--states: must be >= 1, got {cfg.states}")
    runtime.configure()
    import jax

    from sva_jax.suite import get_suite, scenes

    with cli.exits_on(KeyError, prefix="--suites: "):
        suites = {suite: get_suite(suite) for suite in cfg.suites}
    doc = cli.resume_json(cfg.out, {"states": cfg.states}, "a sweep's JSON file") or {
        "states": cfg.states, "seed": 0, "device": jax.devices()[0].device_kind, "scenes": {}}
    for suite, suite_tasks in suites.items():
        chosen = [t for t in suite_tasks if not cfg.tasks or t.name in cfg.tasks]
        for scene, tasks in scenes(chosen).items():
            key = f"{suite}/{scene}"
            if (cfg.scenes and scene not in cfg.scenes) or (cfg.out and key in doc["scenes"] and not cfg.tasks):
                continue
            t0 = time.time()
            res = run_scene(tasks, cfg.states)
            for name, (ok, n, steps) in res.items():
                print(f"{suite}\t{name}\t{ok}/{n}\tmax_steps_used={steps}", flush=True)
            print(f"# {suite} {scene}: {time.time() - t0:.0f} s", flush=True)
            doc["scenes"][key] = {"seconds": round(time.time() - t0, 1), "tasks": {
                name: {"successes": ok, "episodes": n, "max_steps_used": steps} for name, (ok, n, steps) in res.items()}}
            if cfg.out:
                io.write_json(cfg.out, doc, indent=1)


if __name__ == "__main__":
    main()
