"""Demonstrations from the scripted expert, written as one LIBERO-schema HDF5 file per task.

    python -m sva_jax.data.generate --suite tiny --demos 50 --out data/tiny
    python -m sva_jax.data.generate --suite tiny --demos 50 --out data/tiny --embodiment hand

Every task of a scene runs in one vectorized MJX batch (worlds = tasks x
demos, in chunks of ``--batch`` worlds); an episode is cut at the step where
its goal first holds, or ``--after-success N`` steps later (the expert goes
on with its plan, e.g. lets go and backs away, then holds still; ``dones``
marks every step from the success on), and failed episodes are dropped and
counted, never written. The rollout records poses, not images: the kept
episodes' frames are rendered afterwards by the env's frame renderer
(``sim.render.FrameRenderer``), the one compiled render program the evaluator
uses too. Files are written atomically; rerunning skips tasks whose file is
complete, so an interrupted run resumes where it stopped.

Data the generator did not write is never replaced. A folder the generator
creates (absent or empty when it starts) gets a manifest, ``sva_generate.json``,
that marks each task file ``writing`` before it is written and ``done`` after.
An existing task file that cannot be read is generated again only if that
manifest says it is the generator's own unfinished output; any other
unreadable file raises :class:`DataFolderError` naming it (exit 2 in the CLIs).

``--embodiment hand`` has the floating two-finger hand of :mod:`sva_jax.sim.hand`
do the same tasks with the same expert: its files (``{task}_hand_demo.hdf5``,
so they can share a folder with the robot's) are actionless video, holding
frames, the end-effector track (``obs/ee_pos``, ``obs/ee_pixel``,
``obs/ee_ori``), rewards, dones and simulator states, but no actions and no
robot joint or gripper states: what another embodiment's video gives.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import zlib
from typing import Literal, Sequence

import jax
import numpy as np
from tqdm import tqdm

from sva_jax import cli, io, runtime
from sva_jax.data import hdf5
from sva_jax.sim import env as env_lib
from sva_jax.sim import expert as expert_lib
from sva_jax.sim import rollout
from sva_jax.sim import scene as scene_lib
from sva_jax.sim.render import FrameRenderer, Poses, RenderDevice
from sva_jax.suite import get_suite, scenes
from sva_jax.suite.task import Task


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    suite: str = "tiny"
    demos: int = 50  # successful demonstrations kept per task
    valid: int = 5  # of which the last ones form mask/valid (held out)
    out: str = "data/tiny"
    image_size: int = 128
    batch: int = 256  # worlds per compiled rollout call
    max_attempts: int = 3  # extra rounds of rollouts to replace failed episodes
    seed: int = 0
    actionless: bool = False  # mark the suite's files actionless (actions kept for held-out eval only)
    image_compression: str | None = "lzf"
    tasks: tuple[str, ...] = ()  # only these tasks of the suite (default: all)
    max_steps: int | None = None  # cap on episode length (default: each task's own limit)
    # control steps the expert keeps acting after its first success, recorded in the demo: it goes on with its
    # plan (lets go, backs away) and holds still once the plan is done, so a chunk that starts near the success
    # has the expert's real next actions (a demo cut at the success ends mid-motion and its last chunks are
    # padded). --max-steps does not count them; dones marks them (rewards: where the goal still holds).
    after_success: int = 0
    # who demonstrates: the Panda (actions kept), or the floating hand (video and EE track only, no actions)
    embodiment: Literal["panda", "hand"] = "panda"
    # where the frames are rendered (sim/render.py, RenderDevice): the default backend, or the host CPU,
    # which skips the renderer's minutes-long GPU compile and is faster overall for a few thousand frames
    render_device: RenderDevice = "default"

    def check(self) -> None:
        """Flag combinations that cannot work (``generate`` calls it; the CLI turns it into exit 2)."""
        if self.demos < 2:
            raise ValueError(f"--demos must be >= 2 (train and valid demos per task), got {self.demos}")
        if not 0 < self.valid < self.demos:
            raise ValueError(f"--valid ({self.valid}) must be at least 1 and smaller than --demos ({self.demos})")
        if self.image_size < 8:
            raise ValueError(f"--image-size must be >= 8, got {self.image_size}")
        if self.batch < 1 or self.max_attempts < 0:
            raise ValueError(f"--batch must be >= 1 and --max-attempts >= 0, got {self.batch} and {self.max_attempts}")
        if self.max_steps is not None and self.max_steps < 2:
            raise ValueError(f"--max-steps must be >= 2 (a trace needs two steps), got {self.max_steps}")
        if self.after_success < 0:
            raise ValueError(f"--after-success must be >= 0, got {self.after_success}")
        if self.embodiment not in scene_lib.EMBODIMENTS:
            raise ValueError(f"--embodiment must be one of {scene_lib.EMBODIMENTS}, got {self.embodiment!r}")


def task_path(out: str, task_name: str, embodiment: str = "panda") -> str:
    """A task's file: ``{task}_demo.hdf5`` (LIBERO's name) for the robot, ``{task}_{embodiment}_demo.hdf5`` else."""
    suffix = "" if embodiment == "panda" else f"_{embodiment}"
    return os.path.join(out, f"{task_name}{suffix}_demo.hdf5")


MANIFEST = "sva_generate.json"
MANIFEST_FORMAT = "sva_jax.generate/1"


class DataFolderError(ValueError):
    """A file in a data folder that cannot be read and must not be replaced; the message names it."""


def _unreadable(path: str) -> str | None:
    """Why the reader refuses ``path`` (None: a complete dataset)."""
    try:
        with hdf5.read_dataset(path) as ds:
            return None if ds.demos else f"{path}: no demos"
    except (hdf5.DatasetError, OSError) as err:
        return str(err) if str(err).startswith(path) else f"{path}: {err}"


def is_complete(path: str) -> bool:
    """A file the reader accepts (written to the end): skip it on rerun."""
    return os.path.exists(path) and _unreadable(path) is None


def read_manifest(out: str) -> dict | None:
    """The generator's record of its own files in ``out`` ({file name: "writing" | "done"}), None without one."""
    path = os.path.join(out, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as err:
        raise DataFolderError(f"{path}: cannot be read as the generator's manifest ({err}); "
                              "restore or delete it") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise DataFolderError(f"{path}: field 'format' is not {MANIFEST_FORMAT!r}; restore or delete it")
    files = data.get("files")
    if not isinstance(files, dict) or not all(v in ("writing", "done") for v in files.values()):
        raise DataFolderError(f"{path}: field 'files' must map file names to \"writing\" or \"done\"")
    return files


def _write_manifest(out: str, files: dict) -> None:
    io.write_json(os.path.join(out, MANIFEST), {"format": MANIFEST_FORMAT, "files": files}, indent=2)


def pending(out: str, names: Sequence[str], embodiment: str = "panda") -> dict[str, str | None]:
    """Tasks of ``names`` whose file in ``out`` must be (re)generated: {name: None (no file) or why the
    existing file is the generator's own unfinished output}. Raises :class:`DataFolderError` for a file
    that cannot be read and is not (the manifest ``sva_generate.json`` in ``out`` says) such output."""
    return _pending(out, names, read_manifest(out) if os.path.isdir(out) else None, embodiment)


def _pending(out: str, names: Sequence[str], files: dict | None,
             embodiment: str = "panda") -> dict[str, str | None]:
    """:func:`pending` with the folder's manifest already read (``files``: None without one)."""
    todo: dict[str, str | None] = {}
    for name in names:
        path = task_path(out, name, embodiment)
        if not os.path.exists(path):
            todo[name] = None
            continue
        problem = _unreadable(path)
        if problem is None:
            continue
        entry = None if files is None else files.get(os.path.basename(path))
        if entry == "writing":
            todo[name] = problem
            continue
        whose = (f"{out} was not made by the generator (no {MANIFEST})" if files is None else
                 f"{MANIFEST} does not list it as the generator's output" if entry is None else
                 f"the generator finished it ({MANIFEST}), so it changed since")
        raise DataFolderError(f"{problem}; {whose}: it is not overwritten. Repair, move or delete it, "
                              "or generate into another folder")
    return todo


def _episode_length(traj: dict, k: int) -> int:
    """Steps world ``k`` of a recorded batch took before it froze (it freezes once done)."""
    return int(np.asarray(traj["active"][:, k]).sum())


def _render_episodes(frames: FrameRenderer, traj: dict, worlds: Sequence[int]) -> list[np.ndarray]:
    """The agentview frames (T, H, W, 3) of these worlds' episodes, rendered from their recorded poses in one
    call of the env's frame renderer (the program the evaluator renders with too)."""
    if not worlds:
        return []
    lengths = [_episode_length(traj, k) for k in worlds]
    poses = Poses(*(np.concatenate([x[:n, k] for n, k in zip(lengths, worlds)]) for x in traj["poses"]))
    images = frames.render(poses)
    return np.split(images, np.cumsum(lengths)[:-1])


def _episode_from(traj: dict, k: int, images: np.ndarray, robot: bool = True) -> hdf5.DemoArrays:
    """World ``k`` of a recorded batch up to where it froze (its first success, and ``after_success`` steps
    more), with its rendered ``images``. Without
    ``robot`` (another embodiment's video) the actions and the joint and gripper states are left out."""
    length = len(images)
    obs = {key: np.asarray(v[:length, k]) for key, v in traj["obs"].items()}
    only_robot = lambda x: x if robot else None
    return hdf5.DemoArrays(
        images=images, ee_pos=obs["ee_pos"], actions=only_robot(np.asarray(traj["actions"][:length, k])),
        ee_ori=obs["ee_ori"], gripper_states=only_robot(obs["gripper_states"]),
        joint_states=only_robot(obs["joint_states"]), states=np.asarray(traj["states"][:length, k], np.float64),
        rewards=np.asarray(traj["rewards"][:length, k]), dones=np.asarray(traj["dones"][:length, k]),
        ee_pixel=obs["ee_pixel"],
    )


def demo_env(scene_tasks: Sequence[Task], cfg: GenerateConfig) -> env_lib.TabletopEnv:
    """The env a scene's demos are generated in (its frame renderer is the evaluator's, for the robot)."""
    return env_lib.TabletopEnv(scene_tasks, env_lib.EnvConfig(image_size=(cfg.image_size,) * 2,
                                                              embodiment=cfg.embodiment, render_device=cfg.render_device))


def world_chunks(worlds: list[int], batch: int, shape: int | None) -> tuple[int, list[tuple[list[int], list[int]]]]:
    """A round's worlds as rollout calls ``(ids, ids padded)`` of one shape: ``shape`` worlds, or for the
    first round (``shape`` None) ``batch``, or all its worlds if fewer. The last call is padded with copies
    of its last world (whose episodes are not kept). A replacement round of a few worlds then runs the
    compiled rollout, padded, instead of compiling a rollout of its own shape."""
    size = shape or min(batch, len(worlds))
    chunks = [worlds[lo : lo + size] for lo in range(0, len(worlds), size)]
    return size, [(ids, ids + [ids[-1]] * (size - len(ids))) for ids in chunks]


def generate(cfg: GenerateConfig, todo: dict[str, str | None] | None = None) -> dict:
    """Write the suite's datasets; returns counts (kept / failed per task) and throughput.

    ``todo``: :func:`pending` of the selected tasks when the caller has just computed it (the trainer), so the
    folder's files are opened once; else it is computed here."""
    cfg.check()
    tasks = get_suite(cfg.suite)
    if cfg.tasks:
        unknown = sorted(set(cfg.tasks) - {t.name for t in tasks})
        if unknown:
            raise ValueError(f"--tasks: {unknown} not in suite {cfg.suite!r}; known: {[t.name for t in tasks]}")
        tasks = tuple(t for t in tasks if t.name in cfg.tasks)
    robot = cfg.embodiment == "panda"
    files = read_manifest(cfg.out) if os.path.isdir(cfg.out) else None
    # Refuses foreign unreadable files before writing anything.
    redo = _pending(cfg.out, [t.name for t in tasks], files, cfg.embodiment) if todo is None else todo
    ours = not os.path.isdir(cfg.out) or not os.listdir(cfg.out)
    os.makedirs(cfg.out, exist_ok=True)
    manifest = {} if ours else files
    if ours:
        _write_manifest(cfg.out, manifest)
    for name, problem in redo.items():
        if problem is not None:
            print(f"{task_path(cfg.out, name, cfg.embodiment)}: unfinished output of an earlier generator run ({problem}); "
                  "generating it again", file=sys.stderr)
    report: dict = {"suite": cfg.suite, "embodiment": cfg.embodiment, "tasks": {}, "frames": 0, "demos": 0, "seconds": 0.0}
    t_start = time.perf_counter()
    for scene_name, scene_tasks in scenes(tasks).items():
        todo = [t for t in scene_tasks if t.name in redo]
        for t in scene_tasks:
            if t not in todo:
                report["tasks"][t.name] = {"skipped": "complete file exists"}
        if not todo:
            continue
        env = demo_env(scene_tasks, cfg)
        frames = env.frame_renderer()
        max_steps = cfg.max_steps or max(t.max_steps for t in todo)

        @jax.jit
        def run(keys, tb, plans):
            state = jax.vmap(env.reset)(keys, tb)
            final, _, traj = rollout.scan_expert(env, state, plans, max_steps + cfg.after_success, record=True,
                                                 after_success=cfg.after_success)
            return final, traj

        kept: dict[str, list[hdf5.DemoArrays]] = {t.name: [] for t in todo}
        failed = {t.name: 0 for t in todo}
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), zlib.crc32(scene_name.encode()) % (2**31))
        if not robot:  # other initial states than the robot's demos of the same seed
            key = jax.random.fold_in(key, zlib.crc32(cfg.embodiment.encode()) % (2**31))
        bar = tqdm(total=cfg.demos * len(todo), desc=f"{scene_name} demos", unit="demo", file=sys.stderr)
        shape = None  # worlds per rollout call: the first round's, kept by the replacement rounds
        for attempt in range(1 + cfg.max_attempts):
            need = [(t.name, cfg.demos - len(kept[t.name])) for t in todo if len(kept[t.name]) < cfg.demos]
            if not need:
                break
            # Ask for a few extra episodes after a round with failures.
            worlds = [env.task_index(n) for n, c in need for _ in range(c if attempt == 0 else c + 2)]
            shape, chunks = world_chunks(worlds, cfg.batch, shape)
            for ids, ids_p in chunks:
                key, sub = jax.random.split(key)
                final, traj = run(jax.random.split(sub, len(ids_p)), env.task_batch(ids_p), expert_lib.plan_batch(env, ids_p))
                final, traj = jax.device_get((final, traj))
                keep = []  # worlds of this batch whose episode is kept: only their frames are rendered
                wanted = {n: cfg.demos - len(kept[n]) for n in kept}
                for k, tid in enumerate(ids):
                    name = env.tasks[tid].name
                    if wanted[name] <= 0:
                        continue
                    if bool(final.success[k]):
                        keep.append(k)
                        wanted[name] -= 1
                    else:
                        failed[name] += 1
                for k, images in zip(keep, _render_episodes(frames, traj, keep)):
                    kept[env.tasks[ids[k]].name].append(_episode_from(traj, k, images, robot))
                    bar.update(1)
        bar.close()
        for t in todo:
            eps = kept[t.name]
            if len(eps) <= cfg.valid:
                raise RuntimeError(f"task {t.name!r}: only {len(eps)} successful expert episodes "
                                   f"({failed[t.name]} failed); cannot form train and valid splits")
            n = len(eps)
            attrs = hdf5.DatasetAttrs(
                language=t.language, task_name=t.name, camera=env.camera_static(),
                actionless=cfg.actionless or not robot,
                env_metadata={"suite": cfg.suite, "scene": scene_name, "embodiment": cfg.embodiment,
                              "image_size": cfg.image_size, "control_hz": 20, "substeps": env.config.physics.substeps,
                              "timestep": env.config.physics.timestep, "max_steps": t.max_steps,
                              "after_success": cfg.after_success},
            )
            masks = {"train": list(range(n - cfg.valid)), "valid": list(range(n - cfg.valid, n))}
            path = task_path(cfg.out, t.name, cfg.embodiment)
            if manifest is not None:
                manifest[os.path.basename(path)] = "writing"
                _write_manifest(cfg.out, manifest)
            hdf5.write_episodes(path, eps, attrs, masks, image_compression=cfg.image_compression)
            if manifest is not None:
                manifest[os.path.basename(path)] = "done"
                _write_manifest(cfg.out, manifest)
            frames = int(sum(len(e.images) for e in eps))
            report["tasks"][t.name] = {"kept": n, "failed": failed[t.name], "frames": frames}
            if redo[t.name] is not None:
                report["tasks"][t.name]["regenerated"] = redo[t.name]
            report["frames"] += frames
            report["demos"] += n
    report["seconds"] = time.perf_counter() - t_start
    if report["seconds"] > 0:
        report["demos_per_s"] = report["demos"] / report["seconds"]
        report["frames_per_s"] = report["frames"] / report["seconds"]
    return report


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(GenerateConfig, argv, prog="python -m sva_jax.data.generate")  # a bad flag: one error line, exit 2
    runtime.configure(host_render=cfg.render_device == "cpu")
    with cli.exits_on(ValueError, KeyError):  # GenerateConfig.check, unknown suite
        cfg.check()
        tasks = get_suite(cfg.suite)
    unknown = sorted(set(cfg.tasks) - {t.name for t in tasks})
    if unknown:
        cli.fail(f"--tasks: {unknown} not in suite {cfg.suite!r}; known: {[t.name for t in tasks]}")
    with cli.exits_on(DataFolderError):
        report = generate(cfg)
    for name, r in report["tasks"].items():
        print(f"{name:45s} {json.dumps(r)}")
    print(f"{report['demos']} demos, {report['frames']} frames in {report['seconds']:.1f} s")
    io.write_json(os.path.join(cfg.out, "generate_report.json"), report, indent=2)


if __name__ == "__main__":
    main()
