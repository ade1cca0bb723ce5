"""One GPU session's numbers in one JSON, from what ``experiments/poll_session.sh`` brought back.

    python -m experiments.session_report SESSION_DIR --machine "NVIDIA H100 80GB HBM3, JAX 0.11.2" \
        --command "DEMOS=30 bash experiments/gpu_session.sh" --out experiments/results/NAME.json

SESSION_DIR is the unpacked ``session.tgz``: ``results/`` (every evaluation's metrics.json as
``MODEL-TRACES.json``, the data's ``generate_report.json`` and the render check's ``render_host_cpu.json``), ``MODEL/STAGE/done.json`` (each stage's
final metrics, compile time and throughput), ``MODEL/config.json`` and ``gpu_session.log`` (the session's
timestamped lines). Nothing is computed here that the tools did not measure: the document copies their
numbers and adds a per-model summary of the headline ones (success with its interval, trace error, action
MSE) so that README rows can be checked against it.

Each evaluation's open-loop windows (``MODEL/eval/TRACES/open_loop_windows.json``: where each window is and
its own action MSE, PSNR, SSIM) are kept too, so models scored on the same windows can be compared window
by window later; where two models of the session were (equal window digests), ``paired_open_loop`` has the
difference of their action MSE with a paired bootstrap interval (``experiments.open_loop``'s), which is
tighter than the two models' own intervals side by side.

A model folder the session's start line does not name in ``MODELS`` (another session's run, unpacked into the
same folder or left under the same ROOT) is left out, and listed under ``left_out``.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
from collections.abc import Sequence

import tyro

from sva_jax import cli
from sva_jax import io as atomic_io

SESSION_LOG = "gpu_session.log"


class SessionError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """``python -m experiments.session_report SESSION_DIR --machine M --command C --out FILE``."""

    session: tyro.conf.Positional[str]  # the unpacked session.tgz
    machine: str  # the accelerator and JAX version it ran on, as the reader should see them
    command: str  # the session's command line
    out: str  # the JSON to write
    what: str = "the gpu recipe on the tiny suite, one GPU session"
    note: str = ""  # what the tools' files do not say (a session cut short, and where)


def _load(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise SessionError(f"{path}: {e}") from None


def summary(metrics: dict) -> dict:
    """The headline numbers of one evaluation's metrics.json."""
    m = metrics["metrics"]
    overall = m["success"]["overall"]
    ol = m.get("open_loop") or {}
    return {"episodes": m["episodes"], "success": overall["rate"],
            "success_ci95": [overall["ci_low"], overall["ci_high"]], "trace_error_px": m.get("trace_error"),
            "per_task_success": {t: v["success"]["rate"] for t, v in m.get("per_task", {}).items()},
            **{k: ol[k] for k in ("action_mse", "psnr_db", "ssim") if k in ol}}


def elapsed(lines: Sequence[str]) -> dict:
    """Seconds from the session log's first timestamped line to each later one (``HH:MM:SS text``; a
    session that passes midnight counts on), the end-to-end time being the last line's."""
    out, first, day, last = {}, None, 0, None
    for line in lines:
        h, m, sec = (int(v) for v in line[:8].split(":"))
        t = h * 3600 + m * 60 + sec
        if last is not None and t < last:
            day += 86400
        last, t = t, t + day
        first = t if first is None else first
        out[line[9:]] = t - first
    return {"from": lines[0][9:], "seconds": out} if lines else {}


def paired(doc: dict) -> dict:
    """``{"TRACES": {"B-A": difference}}`` for each pair of the session's models scored on the same windows."""
    from experiments.open_loop import paired_difference

    out: dict = {}
    models = sorted(doc["models"])
    for i, a in enumerate(models):
        for b in models[i + 1:]:
            for traces, wa in doc["models"][a].get("open_loop_windows", {}).items():
                wb = doc["models"][b].get("open_loop_windows", {}).get(traces)
                if wb is None or wa["digest"] != wb["digest"]:
                    continue
                diff = paired_difference(wa["windows"], wb["windows"])
                if diff is not None:
                    out.setdefault(traces, {})[f"{b}-{a}"] = {"digest": wa["digest"], **diff}
    return out


def session_models(lines: Sequence[str]) -> tuple[str, ...] | None:
    """The models the session's start line names (``MODELS="sva dp_tr"``), or None without that line."""
    for line in lines:
        match = re.search(r' start: .*\bMODELS="([^"]*)"', line)
        if match:
            return tuple(match.group(1).split())
    return None


def report(session: str) -> dict:
    """Everything under ``session`` the report holds (see the module docstring)."""
    if not os.path.isdir(os.path.join(session, "results")):
        raise SessionError(f"{session}: no results/ folder (is it an unpacked session.tgz?)")
    doc: dict = {"models": {}}
    # the data's report, and the host render check that chose where frames are rendered (devices, frames/s)
    for key, name in (("generate", "generate_report.json"), ("render_check", "render_host_cpu.json")):
        path = os.path.join(session, "results", name)
        if os.path.isfile(path):
            doc[key] = _load(path)
    log = os.path.join(session, SESSION_LOG)
    if os.path.isfile(log):
        with open(log) as f:
            doc["session_log"] = [line.rstrip("\n") for line in f if line[:2].isdigit() and line[2:3] == ":"]
        doc["session_elapsed"] = elapsed(doc["session_log"])
    trained = session_models(doc.get("session_log", []))
    for config in sorted(glob.glob(os.path.join(session, "*", "config.json"))):
        model_dir = os.path.dirname(config)
        model = os.path.basename(model_dir)
        if trained is not None and model not in trained:  # another session's run in the same folder
            doc.setdefault("left_out", {})[model] = f"not one of this session's MODELS ({' '.join(trained)})"
            continue
        entry: dict = {"stages": {}, "eval": {}, "summary": {}}
        for done in sorted(glob.glob(os.path.join(model_dir, "*", "done.json"))):
            entry["stages"][os.path.basename(os.path.dirname(done))] = _load(done)
        for path in sorted(glob.glob(os.path.join(session, "results", f"{model}-*.json"))):
            traces = os.path.basename(path)[len(model) + 1 : -len(".json")]
            metrics = _load(path)
            entry["eval"][traces] = metrics
            entry["summary"][traces] = summary(metrics)
            windows = os.path.join(model_dir, "eval", traces, "open_loop_windows.json")
            if os.path.isfile(windows):
                entry.setdefault("open_loop_windows", {})[traces] = _load(windows)
        doc["models"][model] = entry
    if not doc["models"]:
        raise SessionError(f"{session}: no MODEL/config.json (no model trained in this session)")
    pairs = paired(doc)
    if pairs:
        doc["paired_open_loop"] = pairs
    return doc


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(ReportConfig, argv, prog="python -m experiments.session_report")
    with cli.exits_on(SessionError):
        doc = {"what": cfg.what, "machine": cfg.machine, "command": cfg.command,
               **({"note": cfg.note} if cfg.note else {}), **report(cfg.session)}
    atomic_io.write_json(cfg.out, doc)
    for model, entry in doc["models"].items():
        for traces, s in entry["summary"].items():
            print(f"{model} --traces {traces}: success {s['success']} {s['success_ci95']}, "
                  f"trace error {s['trace_error_px']}, action mse {s.get('action_mse')}")
    for traces, diffs in doc.get("paired_open_loop", {}).items():
        for name, d in diffs.items():
            print(f"--traces {traces}: action mse {name} {d['mean']:+.4f} {d['ci']} over {d['windows']} windows")
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
