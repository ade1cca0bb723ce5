"""Open-loop metrics of several trained runs on the same held-out windows, with 95 % intervals.

    python -m experiments.open_loop RUN_A RUN_B [--tasks T ...] [--windows 256] [--out compare.json]

Each run's policy is scored by ``sva_jax.eval.openloop.open_loop_metrics`` (what ``python -m sva_jax.eval
--traces held_out`` reports as ``open_loop``) with one seed, so runs of one window geometry see the same
windows (the output says whether their window digests agree). Where two runs are given, the difference of
their action MSE gets a paired bootstrap interval over the shared windows. No closed-loop rollouts: a
minute or two per run on a CPU instead of the evaluation's ten.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Sequence

import numpy as np
import tyro

from sva_jax import cli, runtime
from sva_jax import io as atomic_io


@dataclasses.dataclass(frozen=True)
class OpenLoopConfig:
    runs: tyro.conf.Positional[tuple[str, ...]]  # training run folders (with a finetune checkpoint)
    tasks: tuple[str, ...] = ()  # only these tasks' held-out demos (default: the run's suite)
    windows: int = 256  # held-out windows (all when fewer exist)
    window_batch: int = 32
    seed: int = 0
    fvd_resamples: int = 0  # bootstrap replicates of FVD (0: none; the action MSE interval is always there)
    out: str | None = None  # JSON of every run's open-loop summary (and the paired difference)


def paired_difference(a: list[dict], b: list[dict], seed: int = 0) -> dict | None:
    """Action MSE of B minus A over the windows both scored (matched by file, demo, step and trace span),
    weighted by valid action steps as the pooled MSE is, with a 95 % bootstrap interval over those windows."""
    from sva_jax import metrics as metrics_lib

    def key(w):
        return w["file"], w["demo"], w["t"], tuple(w["trace_span"])

    bw = {key(w): w for w in b}
    pairs = [(w, bw[key(w)]) for w in a if key(w) in bw]
    if len(pairs) < 2:
        return None
    diff = np.asarray([wb["action_mse"] - wa["action_mse"] for wa, wb in pairs], np.float64)
    steps = np.asarray([wa["action_steps"] for wa, _ in pairs], np.float64)
    ci = metrics_lib.bootstrap_ci(diff, steps, seed=seed)
    return {"windows": len(pairs), "mean": metrics_lib.weighted_mean(diff, steps),
            "ci": None if ci is None else list(ci)}


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(OpenLoopConfig, argv, prog="python -m experiments.open_loop")
    runtime.configure()
    from sva_jax.eval import episodes as episodes_lib
    from sva_jax.eval.openloop import open_loop_metrics
    from sva_jax.suite import get_suite
    from sva_jax.train import checkpoint as ckpt_lib
    from sva_jax.train import policy as policy_lib

    results = []
    for run in cfg.runs:
        with cli.exits_on(ckpt_lib.RunFolderError, ValueError, KeyError, prefix=f"{run}: "):
            bundle = policy_lib.load_bundle(run)
            tasks = episodes_lib.select_tasks(get_suite(bundle.suite), cfg.tasks)
        r = open_loop_metrics(bundle, episodes_lib.held_out_datasets(bundle.data_dir, tasks), cfg.windows,
                              cfg.window_batch, cfg.seed, fvd_resamples=cfg.fvd_resamples)
        s = r.summary
        print(f"{run}: action MSE {s['action_mse']:.4f} {s.get('action_mse_ci')} on {s['windows']} windows "
              f"(digest {s['window_selection']['digest'][:12]})", flush=True)
        results.append({"run": run, "open_loop": s, "per_window": r.per_window})
    doc = {"runs": [{"run": r["run"], "open_loop": r["open_loop"]} for r in results],
           "same_windows": len({r["open_loop"]["window_selection"]["digest"] for r in results}) == 1}
    if len(results) == 2:
        doc["action_mse_b_minus_a"] = paired_difference(results[0]["per_window"], results[1]["per_window"],
                                                        cfg.seed)
        print(f"action MSE {cfg.runs[1]} - {cfg.runs[0]}: {doc['action_mse_b_minus_a']}")
    if cfg.out:
        atomic_io.write_text(cfg.out, json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
