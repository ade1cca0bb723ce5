"""Run folders and Orbax checkpoints.

Layout of a run folder::

    RUN/config.json                 the TrainConfig that made it (sva_jax.config.to_json)
    RUN/data.json                   absolute paths of its files, languages
    RUN/action_stats.json           action normalization (windows.ActionStats)
    RUN/train.mcap                  losses, throughput, sample images (one file per invocation: train-N.mcap)
    RUN/{stage}/checkpoints/{step}/ Orbax: state (params, optimizer, step), ema, extra (JSON)
    RUN/{stage}/done.json           written once the stage's last checkpoint is on disk (vae: the latent scale)
    RUN/finetune/policy.json        what loading the policy reads besides weights (sva_jax.train.policy)

``extra`` holds the loader state, the action statistics and the config, so a
checkpoint alone says how to continue it.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from sva_jax import config as config_lib
from sva_jax import io as atomic_io
from sva_jax.config import TrainConfig
from sva_jax.train import sharding

# Fields that may differ between a run and the invocation that resumes it.
RESUME_FREE_FIELDS = {"resume", "overwrite", "stage", "run_dir", "max_steps_per_invocation", "time_limit_s",
                      "log_every", "checkpoint_every", "sample_every", "keep_checkpoints", "warm_probe",
                      # how the loader works, not what it gives (its batches do not depend on them)
                      "data.num_workers", "data.prefetch", "data.worker_processes"}


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (exists, differs, or holds nothing to restore)."""


def write_json(path: str, obj: Any) -> None:
    """Write ``obj`` as JSON so that a reader never sees a half-written file (temp file + rename)."""
    atomic_io.write_json(path, obj, indent=2)


def read_json(path: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise
    except (OSError, json.JSONDecodeError) as e:
        raise RunFolderError(f"{path}: cannot be read as JSON ({e})") from e


def load_config(run_dir: str) -> TrainConfig:
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise RunFolderError(f"{run_dir}: no config.json, so this is not a training run folder")
    data = read_json(path)
    if data.get("format") not in config_lib.CONFIG_FORMATS:
        raise RunFolderError(f"{path}: field 'format' is {data.get('format')!r}, expected {config_lib.CONFIG_FORMAT!r}")
    try:
        return config_lib.from_json(config_lib.upgrade(data["config"], data["format"]), source=path)
    except (KeyError, TypeError, ValueError) as e:
        raise RunFolderError(f"{path}: {e}") from e


def prepare_run_dir(cfg: TrainConfig) -> str:
    """Create, reuse (--resume, same config) or wipe (--overwrite) the run folder; refuse anything else.

    Every process decides from the folder as it found it; process 0 changes it only after all have
    looked, and every process returns once it is ready."""
    run_dir = cfg.resolved_run_dir()
    occupied = os.path.isdir(run_dir) and bool(os.listdir(run_dir))
    wipe = occupied and cfg.overwrite
    if occupied and not wipe and not cfg.resume:
        raise RunFolderError(
            f"{run_dir} already holds a run: pass --resume to continue it, --overwrite to start it over, "
            "or choose another --run-dir"
        )
    elif occupied and not wipe:
        saved = load_config(run_dir)
        same = config_lib.diff(config_lib.canonical(saved), config_lib.canonical(cfg))
        changed = [f for f in same if f not in RESUME_FREE_FIELDS and f.split(".")[0] not in RESUME_FREE_FIELDS]
        if changed:
            raise RunFolderError(
                f"{run_dir}/config.json was written by a different config (fields {', '.join(changed)}); "
                "resume with the same flags, use another --run-dir, or --overwrite"
            )
    elif not occupied and cfg.resume:
        raise RunFolderError(f"--resume: {run_dir} holds no run to resume")
    sharding.sync_hosts("run folder checked")
    if jax.process_index() == 0:
        if wipe:
            shutil.rmtree(run_dir)
        os.makedirs(run_dir, exist_ok=True)
        path = os.path.join(run_dir, "config.json")
        if not os.path.exists(path):
            write_json(path, {"format": config_lib.CONFIG_FORMAT, "config": config_lib.to_json(cfg)})
    sharding.sync_hosts("run folder ready")
    return run_dir


def latest_run_dir(root: str = "runs") -> str:
    """The most recently modified training run under ``root`` (a folder with config.json)."""
    candidates = [os.path.dirname(p) for p in glob.glob(os.path.join(root, "*", "config.json"))]
    if not candidates:
        raise FileNotFoundError(f"no training run under {os.path.abspath(root)!r}: train one first "
                                "(python -m sva_jax.train) or pass --run-dir")
    return max(candidates, key=lambda d: max(os.path.getmtime(p) for p in glob.glob(os.path.join(d, "**"),
                                                                                     recursive=True)))


def stage_done_path(run_dir: str, stage: str) -> str:
    return os.path.join(run_dir, stage, "done.json")


def stage_done(run_dir: str, stage: str) -> dict | None:
    path = stage_done_path(run_dir, stage)
    return read_json(path) if os.path.exists(path) else None


def mark_stage_done(run_dir: str, stage: str, info: dict) -> None:
    """Process 0 writes the stage's done.json; every process returns once it is there (the next stage reads it)."""
    if jax.process_index() == 0:
        write_json(stage_done_path(run_dir, stage), info)
    sharding.sync_hosts(f"stage {stage} done")


class StageCheckpoints:
    """Asynchronous Orbax checkpoints of one stage: items ``state``, ``ema`` and ``extra``."""

    def __init__(self, run_dir: str, stage: str, keep: int = 2):
        self.directory = os.path.abspath(os.path.join(run_dir, stage, "checkpoints"))
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=True, create=True)
        self.manager = ocp.CheckpointManager(self.directory, options=options,
                                             item_names=("state", "ema", "extra"))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: dict, extra: dict) -> None:
        core = {k: v for k, v in state.items() if k != "ema"}
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(core), ema=ocp.args.StandardSave(state["ema"]),
            extra=ocp.args.JsonSave(extra)))

    def restore(self, step: int, like: dict) -> tuple[dict, dict]:
        """Restore onto the shapes, dtypes and shardings of ``like`` (a state of the same structure)."""
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), like)
        core = {k: v for k, v in abstract.items() if k != "ema"}
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(core), ema=ocp.args.StandardRestore(abstract["ema"]),
            extra=ocp.args.JsonRestore()))
        return {**out["state"], "ema": out["ema"]}, out["extra"]

    def restore_ema(self, step: int | None = None) -> tuple[Any, dict, int]:
        """EMA parameters (host-default placement) and extra of ``step`` (default: latest)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise RunFolderError(f"{self.directory}: no checkpoint to restore")
        out = self.manager.restore(step, args=ocp.args.Composite(ema=ocp.args.StandardRestore(),
                                                                 extra=ocp.args.JsonRestore()))
        return out["ema"], out["extra"], step

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def vae_latent_scale(run_dir: str) -> float:
    """The latent scale the run's finished vae stage measured (its done.json)."""
    done = stage_done(run_dir, "vae")
    if done is None:
        raise RunFolderError(f"{run_dir}: no finished 'vae' stage (run --stage vae, or --stage all)")
    recorded = done if "latent_scale" in done else done.get("meta", {})  # runs trained before it moved up
    try:
        return float(recorded["latent_scale"])
    except (KeyError, TypeError, ValueError):
        raise RunFolderError(f"{stage_done_path(run_dir, 'vae')}: field 'latent_scale' is missing or not a number")


def final_ema(run_dir: str, stage: str) -> tuple[Any, dict, int]:
    """EMA parameters of a stage's last checkpoint (the one done.json names, else the latest)."""
    done = stage_done(run_dir, stage)
    ckpt = StageCheckpoints(run_dir, stage)
    try:
        return ckpt.restore_ema(None if done is None else int(done["step"]))
    finally:
        ckpt.close()


def as_numpy(tree: Any) -> Any:
    return jax.tree.map(np.asarray, tree)


__all__ = [
    "RunFolderError", "StageCheckpoints", "prepare_run_dir", "load_config", "latest_run_dir", "stage_done",
    "mark_stage_done", "final_ema", "vae_latent_scale",
]
