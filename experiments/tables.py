"""The runner's table files (``{experiment}.json``, written by :func:`experiments.runner.run`): read and checked.

Kept apart from the runner so that plotting and judging a table imports no
simulator or model code.
"""

from __future__ import annotations

import json
import os
from typing import Any


class ResultsError(ValueError):
    """A results file that is missing or not in the runner's format; the message is ``FILE: FIELD: problem``."""


_NUMBER = (int, float)
_CLOSED_LOOP_FIELDS = {"episodes": int, "successes": int, "success": _NUMBER, "trace_error_px": _NUMBER}
_OPTIONAL_FIELDS = {"action_mse": _NUMBER, "psnr_db": _NUMBER, "ssim": _NUMBER, "fvd": _NUMBER}
# open-loop intervals: [low, high] from the evaluator's bootstrap over windows; absent or None in tables
# written before metrics.json held them (or where the metric itself is missing)
OPEN_LOOP_INTERVALS = {"action_mse": "action_mse_ci", "psnr_db": "psnr_db_ci", "ssim": "ssim_ci", "fvd": "fvd_ci"}


def _check_interval(value: Any, where: str) -> None:
    ok = (isinstance(value, list) and len(value) == 2
          and all(isinstance(v, _NUMBER) and not isinstance(v, bool) for v in value))
    if not ok:
        raise ResultsError(f"{where}: expected [low, high], got {value!r}")


def _check_closed_loop(r: dict, where: str, optional: dict) -> None:
    for name, kind in {**_CLOSED_LOOP_FIELDS, **optional}.items():
        if name not in r:
            if name in optional:
                continue
            raise ResultsError(f"{where}.{name}: missing")
        value = r[name]
        if value is None and (name in optional or name == "trace_error_px"):  # not measured / not finite
            continue
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ResultsError(f"{where}.{name}: not a number: {value!r}")
    _check_interval(r.get("success_ci"), f"{where}.success_ci")
    for name in ("trace_error_ci", *(OPEN_LOOP_INTERVALS[m] for m in optional if m in OPEN_LOOP_INTERVALS)):
        if r.get(name) is not None:
            _check_interval(r[name], f"{where}.{name}")


def load_table(path: str) -> dict:
    """Read and check an ``{experiment}.json`` that the runner wrote (ResultsError names the file and field).

    Files written before the document named its experiment take it from the file name.
    """
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise ResultsError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ResultsError(f"{path}: not a JSON file ({err})") from None
    if not isinstance(doc, dict):
        raise ResultsError(f"{path}: expected an object with 'rows', got {type(doc).__name__}")
    doc = {"experiment": os.path.splitext(os.path.basename(path))[0], "trace_sets": ["held_out"], **doc}
    if not isinstance(doc["experiment"], str):
        raise ResultsError(f"{path}: experiment: not a name: {doc['experiment']!r}")
    if not isinstance(doc.get("rows"), list):
        raise ResultsError(f"{path}: rows: " + ("missing" if "rows" not in doc else "not a list"))
    if not isinstance(doc.get("header", {}), dict):
        raise ResultsError(f"{path}: header: not an object")
    nested = doc["trace_sets"][1:] if isinstance(doc["trace_sets"], list) else None
    if nested is None or not all(isinstance(t, str) for t in nested):
        raise ResultsError(f"{path}: trace_sets: not a list of names: {doc['trace_sets']!r}")
    for i, r in enumerate(doc["rows"]):
        where = f"{path}: rows[{i}]"
        if not isinstance(r, dict) or not isinstance(r.get("variant"), str):
            raise ResultsError(f"{where}.variant: missing")
        if "skipped" in r:
            continue
        _check_closed_loop(r, where, _OPTIONAL_FIELDS)
        for name in nested:
            sub = r.get(name)
            if not isinstance(sub, dict):
                raise ResultsError(f"{where}.{name}: missing")
            if "skipped" not in sub:
                _check_closed_loop(sub, f"{where}.{name}", {})
    return doc
