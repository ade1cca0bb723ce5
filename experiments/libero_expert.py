"""Scripted-expert success on the libero10 / libero90 suites (MJX on CPU, no rendering).

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false JAX_PLATFORMS=cpu \
        python experiments/libero_expert.py [--states 2] [--scenes KITCHEN_SCENE1 ...] [--tasks NAME ...]

One batch per scene: every task of the scene (or those of ``--tasks``, full task names)
x ``--states`` initial states (seed 0).
"""

import argparse
import os
import time

from sva_jax import runtime

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["XLA_FLAGS"] = runtime.cpu_xla_flags(os.environ.get("XLA_FLAGS", ""))

import jax
import numpy as np

from sva_jax.sim import env as env_lib
from sva_jax.sim import expert as expert_lib
from sva_jax.sim import rollout
from sva_jax.suite import get_suite, scenes


def run_scene(tasks, states: int, seed: int = 0):
    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(render=False))
    ids = [i for i in range(len(tasks)) for _ in range(states)]
    tb, plans = env.task_batch(ids), expert_lib.plan_batch(env, ids)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(ids))
    limit = max(t.max_steps for t in tasks)

    @jax.jit
    def run(keys, tb, plans):
        return rollout.run_expert_until_done(env, jax.vmap(env.reset)(keys, tb), plans, max_steps=limit)

    final, _ = run(keys, tb, plans)
    ok, steps = np.asarray(final.success), np.asarray(final.step)
    return {t.name: (int(ok[[k for k, i in enumerate(ids) if i == j]].sum()), states,
                     int(steps[[k for k, i in enumerate(ids) if i == j]].max()))
            for j, t in enumerate(tasks)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--suites", nargs="+", default=["libero10", "libero90"])
    ap.add_argument("--states", type=int, default=2)
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--tasks", nargs="*", default=None)
    args = ap.parse_args()
    for suite in args.suites:
        chosen = [t for t in get_suite(suite) if not args.tasks or t.name in args.tasks]
        for scene, tasks in scenes(chosen).items():
            if args.scenes and scene not in args.scenes:
                continue
            t0 = time.time()
            res = run_scene(tasks, args.states)
            for name, (ok, n, steps) in res.items():
                print(f"{suite}\t{name}\t{ok}/{n}\tmax_steps_used={steps}", flush=True)
            print(f"# {suite} {scene}: {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
