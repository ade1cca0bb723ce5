"""README's GPU results table against the session JSONs it quotes (experiments/results/gpu_session_*.json)."""

import glob
import json
import os

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _held_out_rows():
    for path in sorted(glob.glob(os.path.join(REPO, "experiments", "results", "gpu_session_*.json"))):
        with open(path) as f:
            doc = json.load(f)
        for model, entry in doc["models"].items():
            s = entry.get("summary", {}).get("held_out")
            if s is not None:
                yield os.path.basename(path), model, s


def test_every_gpu_session_held_out_result_is_a_readme_row_with_its_numbers():
    """Each held-out evaluation of a committed GPU session appears as one row of README's table with the
    JSON's successes, interval, trace error and action MSE as README rounds them; a number retyped wrong, or
    a session committed without its row, fails."""
    with open(os.path.join(REPO, "README.md")) as f:
        rows = [line for line in f if line.startswith("| ")]
    found = list(_held_out_rows())
    assert len(found) >= 6  # the sessions of the table: SVA x 3, DP-Tr x 2, UVA, DP
    for name, model, s in found:
        n = s["episodes"]
        lo, hi = s["success_ci95"]
        parts = [f"{round(s['success'] * n)} / {n}", f"[{lo:.2f}, {hi:.2f}]", f"| {s['trace_error_px']:.2f} |",
                 f"{s['action_mse']:.4f}"]
        matches = [r for r in rows if all(p in r for p in parts)]
        assert len(matches) == 1, (name, model, parts, len(matches))
