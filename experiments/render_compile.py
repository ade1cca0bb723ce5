"""Compile time of the renderer's program (``sim.render.FrameRenderer``'s chunk) from an empty cache,
with and without shadows, and the frames/s it renders a batch of worlds at.

    python -m experiments.render_compile --variant shadows --out experiments/results/render_compile.json
    python -m experiments.render_compile --variant no_shadows --out ...

One variant per process (JAX's persistent cache is turned off here), so every compile starts cold.
Appends {variant, device, devices, batch, chunk, image_size, compile_s, frames_per_s, checksum, xla_flags} to the JSON
list at --out (``experiments/render_compile_flags.sh`` runs it under several XLA flags at once).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from typing import Literal

from sva_jax import cli, io


@dataclasses.dataclass(frozen=True)
class Args:
    variant: Literal["shadows", "no_shadows"] = "shadows"  # with or without the shadow rays
    batch: int = 90  # worlds rendered (the held-out evaluation's 6 tasks x 5 traces x 3 seeds)
    chunk: int | None = None  # frames per call of the compiled program (default: render.frame_chunk(), what ships)
    image_size: int = 128
    render_device: Literal["default", "cpu"] = "default"  # cpu: the host's CPU even on a GPU machine
    out: str | None = None


def main(argv: Sequence[str] | None = None) -> dict:
    a = cli.parse(Args, argv, prog="python -m experiments.render_compile")
    os.environ["SVA_JAX_CACHE"] = "0"
    xla_flags = os.environ.get("XLA_FLAGS", "")  # as given (runtime.configure may add the CPU default)
    from sva_jax import runtime

    runtime.configure(host_render=a.render_device == "cpu")
    import jax
    import numpy as np

    from sva_jax.sim import env as env_lib
    from sva_jax.sim import render as render_lib
    from sva_jax.suite import get_suite

    tasks = get_suite("tiny")
    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(image_size=(a.image_size,) * 2, render=False))
    rcfg = render_lib.RenderConfig(height=a.image_size, width=a.image_size, shadows=a.variant == "shadows")
    renderer = render_lib.Renderer(env.mj_model, rcfg)
    poses = host_poses(env, a.batch)
    frames = render_lib.FrameRenderer(renderer, a.chunk, a.render_device)  # what every session renders through
    compile_s = frames.compile()
    frames.render(poses)
    t = time.perf_counter()
    for _ in range(5):
        img = frames.render(poses)
    fps = 5 * a.batch / (time.perf_counter() - t)
    devices = frames.devices or jax.devices()[:1]
    row = {"variant": a.variant, "device": str(devices[0].device_kind), "devices": len(devices),
           "host_cores": os.cpu_count(), "jax": jax.__version__,
           "batch": a.batch, "chunk": frames.chunk, "image_size": a.image_size, "compile_s": compile_s,
           "frames_per_s": fps, "checksum": int(img.astype(np.int64).sum()), "xla_flags": xla_flags}
    print(json.dumps(row), flush=True)
    if a.out:
        rows = []
        if os.path.exists(a.out):
            with open(a.out) as f:
                rows = json.load(f)
        io.write_json(a.out, rows + [row], indent=1)
    return row


def host_poses(env, batch: int, seed: int = 0):
    """The renderer's input for ``batch`` worlds (task i % tasks, initial states sampled from ``seed``), posed
    by MuJoCo's C kinematics on the host: no MJX program is compiled, on any device, for a frame rate that
    does not depend on where the poses came from, and the same frames (checksum) as MJX's reset gives. The
    2-core CPU's probe (``--render-device cpu --batch 64``) took 17.9 and 20.0 s this way against 25.5 and
    23.9 s with MJX's reset compiled, which a GPU session's render-device probe compiled on the GPU
    (experiments/results/render_probe_poses_cpu2.json)."""
    import jax
    import mujoco
    import numpy as np

    from sva_jax.sim import render as render_lib

    ids = [i % len(env.tasks) for i in range(batch)]
    with jax.default_device(jax.devices("cpu")[0]):  # the sampling of the objects' places: a small program
        qpos = np.asarray(jax.jit(jax.vmap(env.initial_qpos))(jax.random.split(jax.random.PRNGKey(seed), batch),
                                                              env.task_batch(ids)))
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    rows = []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        rows.append((d.geom_xpos.copy(), d.geom_xmat.reshape(-1, 3, 3).copy(), d.cam_xpos.copy(),
                     d.cam_xmat.reshape(-1, 3, 3).copy()))
    return render_lib.Poses(*(np.stack(x).astype(np.float32) for x in zip(*rows)))


if __name__ == "__main__":
    main()
