"""The paper's claims against the runner's results: one verdict per claim, by a stated rule.

    python -m experiments.verdict runs/experiments/gpu-tiny   # holds steerability.json, actionless.json, trace_encoding.json

prints a markdown table (claim, the paper's number, ours with 95 %
intervals, verdict, machine). A claim compares two variants of one
experiment on one metric; :data:`RULE` says how the verdict follows.
A missing file, variant or metric makes the row "not measured".
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Literal, Mapping, Sequence

import tyro

from experiments.tables import OPEN_LOOP_INTERVALS, ResultsError, load_table
from sva_jax import cli

EXPERIMENT_NAMES = ("steerability", "actionless", "trace_encoding")

Status = Literal["reproduced", "not reproduced", "inconclusive", "not measured"]

RULE = (
    "Rule: each claim compares two variants on one metric and judges its direction, not its size. "
    "With a 95 % interval on both (Wilson for success rates, percentile bootstrap over episodes for trace errors "
    "and over held-out windows for open-loop action MSE and FVD): reproduced when the intervals do not overlap "
    "and ours is on the claimed side, not reproduced when they do not overlap and it is on the other side, "
    "inconclusive when they overlap. Where either has no interval (results written before the evaluator kept "
    "per-window values, or a single window) the sign of the difference decides and the verdict says "
    "\"point estimates\" (equal numbers: inconclusive). A missing result file, variant or metric: not measured."
)


@dataclasses.dataclass(frozen=True)
class Claim:
    key: str
    text: str
    paper: str  # the paper's number (or its figure, where the text gives none)
    experiment: str
    metric: str  # a row field of the experiment's table
    ours: str  # the variant the claim says is better
    other: str  # the variant it is compared with
    lower_is_better: bool
    trace_set: str | None = None  # a nested trace set of the row ("human"); None: the row's own


CLAIMS = (
    Claim("a", "SVA's open-loop action MSE is below DP-Tr's",
          "MSE \"reduced by 52%\" relative to DP-Tr (Sec. 4.2, Fig. 3)",
          "steerability", "action_mse", "sva", "dp_tr", lower_is_better=True),
    Claim("b1", "SVA's success on unseen tasks' traces is above DP-Tr's",
          "\"absolute improvement of 33%\" (Sec. 4.3, Fig. 5)",
          "steerability", "success", "sva", "dp_tr", lower_is_better=False),
    Claim("b2", "... and above UVA's", "above UVA (Fig. 5; no number in the text)",
          "steerability", "success", "sva", "uva", lower_is_better=False),
    Claim("b3", "... and above DP's", "above DP (Fig. 5; no number in the text)",
          "steerability", "success", "sva", "dp", lower_is_better=False),
    Claim("c1", "actionless video of the unseen tasks raises their success",
          "without it performance \"degrades ... by -21%\" (Sec. 4.4, Fig. 6)",
          "actionless", "success", "with_actionless", "robot_videos_only", lower_is_better=False),
    Claim("c2", "another embodiment's video (human hands) raises it further",
          "\"improves generalization by +3%\" (Sec. 4.4, Fig. 6)",
          "actionless", "success", "with_extra_video", "with_actionless", lower_is_better=False),
    Claim("d1", "channel concatenation (spatially aligned) beats sequence concatenation: lower FVD",
          "lower FVD (Sec. 4.5, Fig. 7; no number in the text)",
          "trace_encoding", "fvd", "aligned_variable", "sequence", lower_is_better=True),
    Claim("d2", "variable trace spans beat spans fixed to the prediction window: lower FVD",
          "lower FVD (Sec. 4.5, Fig. 7; no number in the text)",
          "trace_encoding", "fvd", "aligned_variable", "fixed_span", lower_is_better=True),
    Claim("e", "hand-drawn traces are followed: SVA's trace error is below DP-Tr's (--traces human)",
          "SVA follows them, DP-Tr deviates (Sec. 4.2, Fig. 4; qualitative)",
          "steerability", "trace_error_px", "sva", "dp_tr", lower_is_better=True, trace_set="human"),
)

_INTERVALS = {"success": "success_ci", "trace_error_px": "trace_error_ci", **OPEN_LOOP_INTERVALS}


@dataclasses.dataclass(frozen=True)
class Estimate:
    variant: str
    value: float
    interval: tuple[float, float] | None
    device: str | None
    counts: tuple[int, int] | None = None  # successes, episodes (success rates)
    metric_name: str | None = None  # e.g. the FVD's name (FVD-I3D or its VAE surrogate)


@dataclasses.dataclass(frozen=True)
class Verdict:
    claim: Claim
    status: Status
    reason: str
    ours: Estimate | None = None
    other: Estimate | None = None
    setting: str = ""  # preset and suite of the experiment's run


def estimate(doc: Mapping | None, claim: Claim, variant: str) -> Estimate | str:
    """The claim's metric for one variant of a loaded table, or why there is none."""
    if doc is None:
        return f"no {claim.experiment}.json"
    rows = [r for r in doc["rows"] if r["variant"] == variant]
    if not rows:
        return f"{variant} not run"
    r = rows[0]
    if "skipped" in r:
        return f"{variant} skipped ({r['skipped']})"
    src = r if claim.trace_set is None else r.get(claim.trace_set)
    if not isinstance(src, dict):
        return f"{variant} not evaluated on --traces {claim.trace_set}"
    if "skipped" in src:
        return f"{variant} --traces {claim.trace_set} skipped ({src['skipped']})"
    value = src.get(claim.metric)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        return f"{variant} has no {claim.metric}"
    ci = src.get(_INTERVALS.get(claim.metric, ""))
    counts = (src["successes"], src["episodes"]) if claim.metric == "success" else None
    return Estimate(variant, float(value), None if ci is None else (float(ci[0]), float(ci[1])), src.get("device"),
                    counts, r.get("fvd_metric") if claim.metric == "fvd" else None)


def judge(ours: Estimate, other: Estimate, lower_is_better: bool) -> tuple[Status, str]:
    """The verdict of :data:`RULE` on two estimates."""
    if ours.interval is not None and other.interval is not None:
        (lo_a, hi_a), (lo_b, hi_b) = ours.interval, other.interval
        if lo_b <= hi_a and lo_a <= hi_b:
            return "inconclusive", "95 % intervals overlap"
        ours_lower, reason = hi_a < lo_b, "95 % intervals disjoint"
    elif ours.value == other.value:
        return "inconclusive", "point estimates equal"
    else:
        ours_lower, reason = ours.value < other.value, "point estimates, no interval"
    return ("reproduced" if ours_lower == lower_is_better else "not reproduced"), reason


def _setting(doc: Mapping | None) -> str:
    header = (doc or {}).get("header") or {}
    return f"preset {header.get('preset', '?')}, suite {header.get('suite', '?')}" if doc else ""


def verdicts(results: Mapping[str, Mapping | None]) -> tuple[Verdict, ...]:
    """One verdict per claim of :data:`CLAIMS`, from loaded tables by experiment name (None: not run)."""
    out = []
    for claim in CLAIMS:
        doc = results.get(claim.experiment)
        ours, other = estimate(doc, claim, claim.ours), estimate(doc, claim, claim.other)
        missing = [e for e in (ours, other) if isinstance(e, str)]
        if missing:
            out.append(Verdict(claim, "not measured", "; ".join(dict.fromkeys(missing)), setting=_setting(doc)))
            continue
        status, reason = judge(ours, other, claim.lower_is_better)
        out.append(Verdict(claim, status, reason, ours, other, _setting(doc)))
    return tuple(out)


def _value(e: Estimate, metric: str) -> str:
    if metric == "success":
        k, n = e.counts
        text = f"{k}/{n} ({e.value * 100:.0f} %)"
    elif metric == "trace_error_px":
        text = f"{e.value:.2f} px"
    else:
        text = f"{e.value:.4g}"
    if e.interval is not None:
        text += f" [{e.interval[0]:.2f}, {e.interval[1]:.2f}]"
    return f"{e.variant} {text}"


def _difference(ours: Estimate, other: Estimate, metric: str) -> str:
    if metric == "success":
        return f"{(ours.value - other.value) * 100:+.0f} points"
    if metric == "trace_error_px":
        return f"{ours.value - other.value:+.2f} px"
    if other.value == 0:
        return f"{ours.value - other.value:+.4g}"
    return f"{(ours.value - other.value) / abs(other.value) * 100:+.0f} %"


def _machine(v: Verdict) -> str:
    if v.ours is None:
        return ""
    devices = ", ".join(dict.fromkeys(d for d in (v.ours.device, v.other.device) if d)) or "device not recorded"
    return f"{devices} ({v.setting})"


def format_verdicts(vs: Sequence[Verdict]) -> str:
    """The verdict table (markdown) and the rule it follows."""
    lines = ["| claim | paper | ours (95 % intervals) | verdict | machine |", "| --- | --- | --- | --- | --- |"]
    for v in vs:
        c = v.claim
        if v.ours is None:
            ours = f"not measured: {v.reason}"
            verdict = "not measured"
        else:
            name = f" ({v.ours.metric_name})" if v.ours.metric_name else ""
            ours = (f"{_value(v.ours, c.metric)} vs {_value(v.other, c.metric)}{name}: "
                    f"{_difference(v.ours, v.other, c.metric)}")
            verdict = f"**{v.status}** ({v.reason})"
        lines.append(f"| ({c.key}) {c.text} | {c.paper} | {ours} | {verdict} | {_machine(v)} |")
    return "\n".join(lines + ["", RULE, ""])


def load_results(results_dir: str) -> dict[str, dict | None]:
    """The tables of :data:`EXPERIMENT_NAMES` in a folder (None where a file is absent; ResultsError if bad)."""
    if not os.path.isdir(results_dir):
        raise ResultsError(f"{results_dir}: no such folder")
    out: dict[str, dict | None] = {}
    for name in EXPERIMENT_NAMES:
        path = os.path.join(results_dir, f"{name}.json")
        if not os.path.exists(path):
            out[name] = None
            continue
        doc = load_table(path)
        if doc["experiment"] != name:
            raise ResultsError(f"{path}: experiment: {doc['experiment']!r}, expected {name!r}")
        out[name] = doc
    return out


@dataclasses.dataclass(frozen=True)
class VerdictConfig:
    """``python -m experiments.verdict RESULTS_DIR``."""

    results_dir: tyro.conf.Positional[str]  # the runner's folder (steerability.json, actionless.json, ...)


def main(argv: Sequence[str] | None = None) -> None:
    cfg = cli.parse(VerdictConfig, argv, prog="python -m experiments.verdict")
    with cli.exits_on(ResultsError):
        results = load_results(cfg.results_dir)
    print(format_verdicts(verdicts(results)), end="")


if __name__ == "__main__":
    main()
