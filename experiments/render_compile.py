"""Compile time of the renderer's batched program from an empty cache, per RenderConfig variant.

    python -m experiments.render_compile --variant shadows --out experiments/results/render_compile.json
    python -m experiments.render_compile --variant no_shadows --out ...

One variant per process (JAX's persistent cache is turned off here), so every compile starts cold.
Appends {variant, device, batch, image_size, compile_s, frames_per_s} to the JSON list at --out.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Literal

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    variant: Literal["shadows", "no_shadows"] = "shadows"  # with or without the shadow rays
    batch: int = 90  # the held-out evaluation's batch (6 tasks x 5 traces x 3 seeds)
    image_size: int = 128
    out: str | None = None


def main(a: Args) -> dict:
    os.environ["SVA_JAX_CACHE"] = "0"
    from sva_jax import runtime

    runtime.configure()
    import jax
    import jax.numpy as jnp

    from sva_jax.sim import env as env_lib
    from sva_jax.sim import render as render_lib
    from sva_jax.suite import get_suite

    tasks = get_suite("tiny")
    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(image_size=(a.image_size,) * 2, render=False))
    rcfg = render_lib.RenderConfig(height=a.image_size, width=a.image_size, shadows=a.variant == "shadows")
    renderer = render_lib.Renderer(env.mj_model, rcfg)
    ids = [i % len(tasks) for i in range(a.batch)]
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), a.batch), env.task_batch(ids))
    fn = jax.jit(jax.vmap(lambda d: renderer.render(d)["rgb"]))
    t = time.perf_counter()
    compiled = fn.lower(state.data).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(state.data))
    t = time.perf_counter()
    for _ in range(5):
        img = compiled(state.data)
    jax.block_until_ready(img)
    fps = 5 * a.batch / (time.perf_counter() - t)
    row = {"variant": a.variant, "device": str(jax.devices()[0].device_kind), "jax": jax.__version__,
           "batch": a.batch, "image_size": a.image_size, "compile_s": compile_s, "frames_per_s": fps,
           "checksum": int(jnp.sum(img.astype(jnp.int32)))}
    print(json.dumps(row), flush=True)
    if a.out:
        rows = json.load(open(a.out)) if os.path.exists(a.out) else []
        with open(a.out, "w") as f:
            json.dump(rows + [row], f, indent=1)
    return row


if __name__ == "__main__":
    main(tyro.cli(Args))
