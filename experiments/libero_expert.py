"""Scripted-expert success on the libero10 / libero90 suites (MJX on CPU, no rendering).

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false JAX_PLATFORMS=cpu \
        python experiments/libero_expert.py [--states 2] [--scenes KITCHEN_SCENE1 ...] [--tasks NAME ...] [--out F.json]

One batch per scene: every task of the scene (or those of ``--tasks``, full task names)
x ``--states`` initial states (seed 0). With ``--out`` every scene's results are added to that JSON file as
it finishes, and a rerun skips the scenes the file already holds (for the same ``--states``).
"""

import argparse
import json
import os
import time

from sva_jax import cli, io, runtime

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
    ap.add_argument("--out", default=None, help="JSON file the results are added to, scene by scene")
    args = ap.parse_args()
    doc = {"states": args.states, "seed": 0, "device": jax.devices()[0].device_kind, "scenes": {}}
    if args.out and os.path.exists(args.out):
        with open(args.out) as f:
            doc = json.load(f)
        if doc.get("states") != args.states:
            cli.fail(f"{args.out}: states: {doc.get('states')} there, --states {args.states} here")
    for suite in args.suites:
        chosen = [t for t in get_suite(suite) if not args.tasks or t.name in args.tasks]
        for scene, tasks in scenes(chosen).items():
            key = f"{suite}/{scene}"
            if (args.scenes and scene not in args.scenes) or (args.out and key in doc["scenes"] and not args.tasks):
                continue
            t0 = time.time()
            res = run_scene(tasks, args.states)
            for name, (ok, n, steps) in res.items():
                print(f"{suite}\t{name}\t{ok}/{n}\tmax_steps_used={steps}", flush=True)
            print(f"# {suite} {scene}: {time.time() - t0:.0f} s", flush=True)
            doc["scenes"][key] = {"seconds": round(time.time() - t0, 1), "tasks": {
                name: {"successes": ok, "episodes": n, "max_steps_used": steps} for name, (ok, n, steps) in res.items()}}
            if args.out:
                io.write_json(args.out, doc, indent=1)


if __name__ == "__main__":
    main()
