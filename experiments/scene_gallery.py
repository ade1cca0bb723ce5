"""One agentview frame per scene of the LIBERO suites, from our renderer, next to each task's language.

    python -m experiments.scene_gallery [--suites libero10 libero90] [--image-size 128] [--out docs/libero_scenes]

Writes ``{out}/{SCENE}.png`` (the initial state of the scene's first task, reset with ``--seed``, the
default Panda) and one contact sheet ``{out}/README.md``: every scene with its image and the language of
every supported task of it (``task.language``, from the BDDL file). A scene that appears in several suites
is rendered once. Resumable: a PNG that already exists is kept; the sheet is rewritten after every scene.
Each scene builds and compiles its own model (minutes on a CPU).
"""

from __future__ import annotations

import dataclasses
import os
import re
import time
from collections.abc import Sequence

from sva_jax import cli


@dataclasses.dataclass(frozen=True)
class GalleryConfig:
    suites: tuple[str, ...] = ("libero10", "libero90")  # sva_jax.suite names
    image_size: int = 128  # frames are image_size x image_size
    out: str = "docs/libero_scenes"  # folder for the PNGs and README.md
    seed: int = 0  # the reset's PRNG seed (object placements in their regions)


def scene_tasks(suites: Sequence[str]) -> dict[str, list[tuple[str, object]]]:
    """Scene -> [(suite, task)] over ``suites`` in order, the scenes sorted by name (KITCHEN_SCENE2 before 10)."""
    from sva_jax.suite import get_suite, scenes

    out: dict[str, list[tuple[str, object]]] = {}
    for suite in suites:
        for scene, tasks in scenes(get_suite(suite)).items():
            out.setdefault(scene, []).extend((suite, t) for t in tasks)
    return dict(sorted(out.items(), key=lambda kv: re.sub(r"\d+", lambda m: m.group().zfill(4), kv[0])))


def render_scene(tasks, image_size: int, seed: int):
    """The agentview frame (S, S, 3) uint8 of the first task's initial state."""
    import jax
    import numpy as np

    from sva_jax.sim import env as env_lib

    env = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(image_size=(image_size, image_size)))

    @jax.jit
    def frame(keys, task_batch):
        return jax.vmap(env.render)(jax.vmap(env.reset)(keys, task_batch).data)[0]

    return np.asarray(frame(jax.random.split(jax.random.PRNGKey(seed), 1), env.task_batch([0])))


def contact_sheet(cfg: GalleryConfig, listing: dict[str, list[tuple[str, object]]]) -> str:
    command = f"python -m experiments.scene_gallery --suites {' '.join(cfg.suites)} --image-size {cfg.image_size}"
    lines = [f"# LIBERO scenes ({', '.join(cfg.suites)})", "",
             (f"The initial state of the first task listed under each scene, {cfg.image_size}x{cfg.image_size} "
              f"agentview from `sva_jax.sim.render` (seed {cfg.seed}), and the language of every supported task "
              f"of the scene. Written by `{command} --out {cfg.out}`."), ""]
    for scene, entries in listing.items():
        lines += [f"## {scene}", ""]
        if os.path.isfile(os.path.join(cfg.out, f"{scene}.png")):
            lines += [f"![{scene}]({scene}.png)", ""]
        else:
            lines += ["(not rendered yet: rerun the command above)", ""]
        lines += [f"- {task.language} ({suite}: `{task.name}`)" for suite, task in entries] + [""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(GalleryConfig, argv, prog="python -m experiments.scene_gallery")
    if cfg.image_size < 1:
        cli.fail(f"--image-size: must be >= 1, got {cfg.image_size}")
    from sva_jax import io, runtime
    from sva_jax.data.traces import save_png

    runtime.configure()
    with cli.exits_on(KeyError):  # an unknown suite
        listing = scene_tasks(cfg.suites)
    os.makedirs(cfg.out, exist_ok=True)
    for i, (scene, entries) in enumerate(listing.items(), 1):
        path = os.path.join(cfg.out, f"{scene}.png")
        if os.path.isfile(path):
            print(f"[{i}/{len(listing)}] {scene}: {path} exists, kept", flush=True)
            continue
        start = time.perf_counter()
        first = entries[0][1].name
        tasks = [t for suite, t in entries if suite == entries[0][0]]  # the first suite's tasks of the scene
        save_png(path, render_scene(tasks, cfg.image_size, cfg.seed))
        io.write_text(os.path.join(cfg.out, "README.md"), contact_sheet(cfg, listing))
        print(f"[{i}/{len(listing)}] {scene}: {path} ({first}, {time.perf_counter() - start:.0f} s)", flush=True)
    io.write_text(os.path.join(cfg.out, "README.md"), contact_sheet(cfg, listing))
    print(f"wrote {os.path.join(cfg.out, 'README.md')} ({len(listing)} scenes)")


if __name__ == "__main__":
    main()
