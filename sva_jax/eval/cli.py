"""``python -m sva_jax.eval``: resolve the policy and the traces, run the harness, write the outputs.

    python -m sva_jax.eval --traces held_out                     # latest run under runs/, 5 held-out traces x 3 seeds per task
    python -m sva_jax.eval --traces human --run-dir runs/RUN
    python -m sva_jax.eval --traces train                        # the training demos' own traces and initial states
    python -m sva_jax.eval --traces drawings/ --run-dir runs/RUN # TASK.png / TASK_seed<K>.png
    python -m sva_jax.eval --policy expert --suite tiny --traces human --out runs/expert_eval/human

``--traces held_out`` with a trained policy adds the open-loop metrics on
held-out windows (``--windows``, ``--window-traces``; per-window values in
``open_loop_windows.json`` beside metrics.json).

Input problems (unknown task, unreadable trace file, trace outside the
image, missing run folder or checkpoint) print one ``error:`` line naming
the file and field and exit with code 2 before anything is written.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from typing import Sequence

import jax
import numpy as np

from sva_jax import cli, runtime
from sva_jax.eval import episodes as episodes_lib
from sva_jax.eval import outputs
from sva_jax.eval.config import EvalConfig
from sva_jax.eval.episodes import EvalInputError
from sva_jax.eval.harness import EvalResults, evaluate, scene_env
from sva_jax.eval.policy import as_eval_policy, expert_policy
from sva_jax.sim import camera as camera_lib
from sva_jax.suite import get_suite, scenes
from sva_jax.train import checkpoint
from sva_jax.train import policy as policy_lib


def resolve_run_dir(cfg: EvalConfig) -> str:
    if cfg.run_dir is not None:
        if not os.path.isdir(cfg.run_dir):
            raise EvalInputError(f"{cfg.run_dir}: no such run folder (--run-dir)")
        return cfg.run_dir
    if not os.path.isdir(cfg.runs_root):
        raise EvalInputError(
            f"{cfg.runs_root}: no runs folder (--runs-root); train first (python -m sva_jax.train), "
            "pass --run-dir, or evaluate the expert with --policy expert --suite tiny"
        )
    try:
        return checkpoint.latest_run_dir(cfg.runs_root)
    except FileNotFoundError as err:
        raise EvalInputError(str(err)) from None


def load_policy(cfg: EvalConfig):
    """(EvalPolicy, run folder or None) for ``--policy``."""
    if cfg.policy == "expert":
        return expert_policy((cfg.image_size, cfg.image_size), cfg.execute_steps), None
    run_dir = resolve_run_dir(cfg)
    try:
        bundle = policy_lib.load_bundle(run_dir)
    except (EvalInputError, FileNotFoundError, ValueError, KeyError, OSError) as err:
        raise EvalInputError(f"{run_dir}: cannot load the trained policy ({err})") from None
    return as_eval_policy(bundle), run_dir


def _home_pixel_fn(suite_tasks, image_hw, shadows):
    """start_hint for PNG drawings: the gripper's pixel at the home pose, scaled to the drawing's size."""
    import mujoco

    by_name = {t.name: t for t in suite_tasks}
    groups = scenes(suite_tasks)

    def hint(task: str, drawing_hw):
        env = scene_env(tuple(groups[by_name[task].scene]), tuple(image_hw), shadows)
        d = mujoco.MjData(env.mj_model)
        d.qpos[:] = env.scene.home_qpos
        mujoco.mj_kinematics(env.mj_model, d)
        px, _ = camera_lib.project(env.camera_static(), np.asarray(d.site_xpos[env.scene.ee_site], np.float32))
        return np.asarray(camera_lib.rescale_pixels(px, tuple(image_hw), tuple(drawing_hw)))

    return hint


def build_episodes(cfg: EvalConfig, suite: str, image_hw: tuple[int, int], data_dir: str | None,
                   shadows: bool = True) -> list[episodes_lib.Episode]:
    """The episodes of ``--traces`` for the selected tasks, traces at the policy's ``image_hw``."""
    try:
        suite_tasks = get_suite(suite)
    except KeyError as err:
        raise EvalInputError(f"--suite: {err.args[0]}") from None
    tasks = episodes_lib.select_tasks(suite_tasks, cfg.tasks)
    names = {t.name for t in tasks}
    if cfg.traces in episodes_lib.DEMO_TRACE_SETS:
        if data_dir is None:
            raise EvalInputError(f"--traces {cfg.traces} needs the demos: pass --data-dir (the folder "
                                 "python -m sva_jax.data.generate wrote)")
        return episodes_lib.held_out_episodes(data_dir, tasks, image_hw, per_task=cfg.traces_per_task or 5,
                                              repeats=cfg.seeds, split=episodes_lib.DEMO_TRACE_SETS[cfg.traces])
    if cfg.traces == "human":
        eps = episodes_lib.load_trace_json(episodes_lib.human_traces_path(suite), suite_tasks, image_hw)
    elif os.path.isdir(cfg.traces):
        eps = episodes_lib.load_png_folder(cfg.traces, suite_tasks, image_hw,
                                           start_hint_at=_home_pixel_fn(suite_tasks, image_hw, shadows))
    elif cfg.traces.lower().endswith(".json") or os.path.isfile(cfg.traces):
        if not os.path.isfile(cfg.traces):
            raise EvalInputError(f"{cfg.traces}: no such trace file (--traces)")
        eps = episodes_lib.load_trace_json(cfg.traces, suite_tasks, image_hw)
    else:
        raise EvalInputError(f"--traces {cfg.traces!r}: not held_out, train, human, an existing .json file or a folder "
                             "of PNG drawings")
    eps = [e for e in eps if e.task in names]
    if not eps:
        raise EvalInputError(f"--traces {cfg.traces}: no traces for the selected tasks {sorted(names)}")
    return episodes_lib.limit_per_task(eps, cfg.traces_per_task)


def run(cfg: EvalConfig, policy=None) -> tuple[EvalResults, str]:
    """The whole evaluation: policy (given, or from ``cfg``), episodes, rollouts, open-loop metrics, outputs.

    ``policy``: a PolicyBundle or EvalPolicy to evaluate instead of loading
    ``cfg.run_dir`` (tests, notebooks). Returns the results and the output folder.
    """
    if policy is None:
        eval_policy, run_dir = load_policy(cfg)
    else:
        eval_policy = as_eval_policy(policy, (cfg.image_size, cfg.image_size), cfg.execute_steps)
        run_dir = eval_policy.bundle.run_dir if eval_policy.bundle is not None else None
    bundle = eval_policy.bundle
    suite = cfg.suite or (bundle.suite if bundle is not None else None)
    if suite is None:
        raise EvalInputError("--policy expert needs --suite (e.g. --suite tiny)")
    data_dir = cfg.data_dir or (bundle.data_dir if bundle is not None else None)
    if cfg.videos_per_task > 0:
        outputs.require_video_writer()
    if cfg.i3d_weights is not None and not os.path.isfile(cfg.i3d_weights):
        raise EvalInputError(f"{cfg.i3d_weights}: no such I3D weights file (--i3d-weights)")
    name = episodes_lib.trace_set_name(cfg.traces)
    if cfg.out is not None:
        out_dir = cfg.out
    elif run_dir is not None:
        out_dir = os.path.join(run_dir, "eval", name)
    else:
        out_dir = os.path.join(cfg.runs_root, "expert_eval", name)
    episodes = build_episodes(cfg, suite, eval_policy.image_hw, data_dir, cfg.shadows)
    cfg = dataclasses.replace(cfg, suite=suite)

    pending_open_loop = None
    if cfg.open_loop and cfg.traces == "held_out" and bundle is not None:
        from sva_jax.eval.openloop import open_loop_metrics

        tasks = episodes_lib.select_tasks(get_suite(suite), cfg.tasks)
        # Beside the rollouts: its own programs and data (held-out windows), none of theirs.
        pending_open_loop = _beside(
            open_loop_metrics, bundle, episodes_lib.held_out_datasets(data_dir, tasks), cfg.windows,
            cfg.window_batch, cfg.seed, cfg.i3d_weights, cfg.window_traces, cfg.fvd_resamples)
    results = evaluate(eval_policy, episodes, cfg)
    extra_files = {}
    if pending_open_loop is not None:
        from sva_jax.eval.openloop import WINDOWS_FILE

        t = time.perf_counter()
        open_loop, seconds = pending_open_loop()
        results.timing.update(open_loop_s=seconds, open_loop_waited_s=time.perf_counter() - t)
        results.metrics["open_loop"] = open_loop.summary
        extra_files[WINDOWS_FILE] = open_loop.windows_doc()
    header = {
        "policy": eval_policy.name,
        "model": getattr(bundle, "model", "expert"),
        "run_dir": run_dir,
        "checkpoint_step": getattr(bundle, "step", None),
        "suite": suite,
        "trace_set": name,
        "traces": cfg.traces,
        "episodes": len(episodes),
        "image_size": list(eval_policy.image_hw),
        "execute_steps": cfg.execute_steps,
        "device": str(jax.devices()[0].device_kind),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    config = dataclasses.asdict(cfg)
    out = outputs.write_outputs(results, out_dir, header, config, cfg.mcap_every, cfg.video_size, extra_files)
    return results, out


def _beside(fn, *args):
    """Start ``fn(*args)`` in a background thread (a daemon: an error of the main thread's ends the process
    without waiting for it); the returned function waits for it and gives its result and the seconds it ran,
    or raises its error."""
    out: dict = {}

    def work():
        t = time.perf_counter()
        try:
            out["value"] = fn(*args)
        except BaseException as err:  # noqa: BLE001 - raised again where the result is collected
            out["error"] = err
        out["seconds"] = time.perf_counter() - t

    thread = threading.Thread(target=work, name=getattr(fn, "__name__", "beside"), daemon=True)
    thread.start()

    def join():
        thread.join()
        if "error" in out:
            raise out["error"]
        return out["value"], out["seconds"]

    return join


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(EvalConfig, argv, prog="python -m sva_jax.eval")
    runtime.configure(host_render=cfg.render_device == "cpu")
    with cli.exits_on(EvalInputError):
        results, out = run(cfg)
    print(outputs.format_table(results.metrics))
    print(outputs.format_timing(results.timing))
    print(f"\noutputs: {out}")
