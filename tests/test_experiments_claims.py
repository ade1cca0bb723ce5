"""The verdict table of the paper's claims and the bar charts, on tables built by the runner's own row code."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import refused_in_one_line
from matplotlib.container import BarContainer, ErrorbarContainer
from test_experiments import fake_results

from experiments import actionless, plots, steerability, trace_encoding, verdict
from experiments.runner import closed_loop, row, table_doc
from sva_jax import metrics as metrics_lib
from sva_jax.metrics import wilson_interval

HEADER = {"preset": "demo", "suite": "tiny"}
TASKS = ("put_the_cube_in_the_basket", "close_the_drawer_of_the_cabinet", "turn_off_the_stove")


def metrics_doc(successes: int, per_task: int = 15, trace_error: float = 4.0, action_mse=None, fvd=None,
                device: str = "cpu") -> dict:
    """An evaluation's metrics.json as ``sva_jax.eval.outputs`` writes it (no videos)."""
    open_loop = None
    if action_mse is not None:
        open_loop = {"windows": 256, "action_mse": action_mse, "psnr_db": 20.0, "ssim": 0.5,
                     "fvd": None if fvd is None else {"metric": "FVD-VAE", "value": fvd}}
    results = fake_results("policy", TASKS, per_task, successes, trace_error, open_loop)
    return {"header": {"device": device}, "metrics": results.metrics,
            "episodes": [e.to_json() for e in results.episodes], "videos": []}


def table(experiment, docs: dict, human: dict | None = None) -> dict:
    """The runner's {experiment}.json for these evaluations (a str: the variant was skipped for that reason)."""
    rows = []
    for v in experiment.variants:
        if v.name not in docs:
            continue
        if isinstance(docs[v.name], str):
            rows.append({"variant": v.name, "skipped": docs[v.name]})
            continue
        r = row(v, f"run-{v.name}", docs[v.name])
        if human is not None:
            r["human"] = closed_loop(human[v.name], f"run-{v.name}/eval/human")
        rows.append(r)
    return json.loads(json.dumps(table_doc(experiment, HEADER, rows)))  # as the file holds it


@pytest.fixture()
def results():
    steer = table(steerability.EXPERIMENT, {
        "sva": metrics_doc(20, action_mse=0.05, fvd=1.0),  # 20/45
        "uva": metrics_doc(16, action_mse=0.07, fvd=1.2),  # 16/45: intervals overlap SVA's
        "dp": metrics_doc(40, action_mse=0.09),  # 40/45: clearly above SVA; no video, no FVD
        "dp_tr": metrics_doc(2, action_mse=0.10),  # 2/45: clearly below SVA
    }, human={"sva": metrics_doc(6, 3, trace_error=1.0), "uva": metrics_doc(2, 3),
              "dp": metrics_doc(1, 3), "dp_tr": metrics_doc(1, 3, trace_error=5.0)})
    encoding = table(trace_encoding.EXPERIMENT, {  # fixed_span not run (--variants)
        "aligned_variable": metrics_doc(20, action_mse=0.05, fvd=1.0),
        "sequence": metrics_doc(18, action_mse=0.06, fvd=1.6)})
    return {"steerability": steer, "trace_encoding": encoding, "actionless": None}


def test_verdict_rules(results):
    by_key = {v.claim.key: v for v in verdict.verdicts(results)}
    assert list(by_key) == [c.key for c in verdict.CLAIMS]
    assert {k: v.status for k, v in by_key.items()} == {
        "a": "reproduced", "b1": "reproduced", "b2": "inconclusive", "b3": "not reproduced",
        "c1": "not measured", "c2": "not measured", "d1": "reproduced", "d2": "not measured", "e": "reproduced"}
    # the test's premises, through the project's Wilson interval
    sva, uva, dp, dp_tr = (wilson_interval(k, 45) for k in (20, 16, 40, 2))
    assert uva[1] > sva[0] and dp[0] > sva[1] and dp_tr[1] < sva[0]
    assert by_key["b1"].ours.interval == pytest.approx(sva) and by_key["b1"].ours.counts == (20, 45)
    assert by_key["b2"].reason == "95 % intervals overlap" and by_key["b3"].reason == "95 % intervals disjoint"
    assert by_key["a"].reason == "point estimates, no interval" and by_key["a"].ours.interval is None
    e = by_key["e"]  # hand-drawn traces: bootstrap intervals of the trace error over episodes
    assert e.ours.value == pytest.approx(1.0) and e.ours.interval[1] < e.other.interval[0]
    assert e.reason == "95 % intervals disjoint"
    assert by_key["c1"].reason == "no actionless.json" and by_key["d2"].reason == "fixed_span not run"


def test_missing_inputs_are_not_measured(results):
    results["actionless"] = table(actionless.EXPERIMENT, {
        "robot_videos_only": metrics_doc(5), "with_actionless": metrics_doc(30),
        "with_extra_video": "needs --extra-video FILE.hdf5"})
    del results["steerability"]["rows"][0]["human"]  # a table from before the human evaluation
    results["steerability"]["rows"][3]["action_mse"] = None  # open loop not run
    by_key = {v.claim.key: v for v in verdict.verdicts(results)}
    assert by_key["c1"].status == "reproduced"
    assert (by_key["c2"].status, by_key["c2"].reason) == (
        "not measured", "with_extra_video skipped (needs --extra-video FILE.hdf5)")
    assert (by_key["e"].status, by_key["e"].reason) == ("not measured", "sva not evaluated on --traces human")
    assert (by_key["a"].status, by_key["a"].reason) == ("not measured", "dp_tr has no action_mse")
    nothing = verdict.verdicts({})
    assert {v.status for v in nothing} == {"not measured"}


def test_judge_without_intervals_and_lower_is_better():
    ours, other = verdict.Estimate("sva", 0.2, None, "cpu"), verdict.Estimate("dp_tr", 0.1, None, "cpu")
    assert verdict.judge(ours, other, lower_is_better=True) == ("not reproduced", "point estimates, no interval")
    assert verdict.judge(ours, ours, lower_is_better=True) == ("inconclusive", "point estimates equal")
    with_ci = verdict.Estimate("sva", 2.0, (1.5, 2.5), "cpu")
    assert verdict.judge(with_ci, verdict.Estimate("dp", 5.0, (4.0, 6.0), "cpu"), True)[0] == "reproduced"
    assert verdict.judge(with_ci, verdict.Estimate("dp", 5.0, None, "cpu"), True)[1] == "point estimates, no interval"


def _with_window_mse(doc: dict, per_window: np.ndarray) -> dict:
    """metrics_doc's open loop from per-window action MSEs, pooled and bootstrapped as the evaluator does."""
    doc["metrics"]["open_loop"].update(action_mse=metrics_lib.weighted_mean(per_window),
                                       action_mse_ci=list(metrics_lib.bootstrap_ci(per_window)))
    return doc


def test_open_loop_intervals_turn_point_estimates_into_interval_verdicts(tmp_path):
    spread = np.random.default_rng(0).normal(0.0, 0.05, 64)
    narrow = np.random.default_rng(1).normal(0.0, 0.002, 256)
    point = {"sva": metrics_doc(20, action_mse=0.09), "dp_tr": metrics_doc(2, action_mse=0.10)}
    close = {"sva": _with_window_mse(metrics_doc(20, action_mse=0.0), spread + 0.09),
             "dp_tr": _with_window_mse(metrics_doc(2, action_mse=0.0), spread + 0.10)}
    apart = {"sva": _with_window_mse(metrics_doc(20, action_mse=0.0), narrow + 0.05),
             "dp_tr": _with_window_mse(metrics_doc(2, action_mse=0.0), narrow + 0.10)}
    claim_a = {}
    for name, docs in (("point", point), ("close", close), ("apart", apart)):
        (a,) = [v for v in verdict.verdicts({"steerability": table(steerability.EXPERIMENT, docs)})
                if v.claim.key == "a"]
        claim_a[name] = (a.status, a.reason)
    assert claim_a == {"point": ("reproduced", "point estimates, no interval"),
                       "close": ("inconclusive", "95 % intervals overlap"),  # same 0.01 gap as "point"
                       "apart": ("reproduced", "95 % intervals disjoint")}
    doc = table(steerability.EXPERIMENT, close)
    assert doc["rows"][0]["action_mse"] == pytest.approx(0.09 + spread.mean())
    lo, hi = doc["rows"][0]["action_mse_ci"]
    assert lo < doc["rows"][0]["action_mse"] < hi
    text = verdict.format_verdicts(verdict.verdicts({"steerability": doc}))
    assert f"sva {doc['rows'][0]['action_mse']:.4g} [{lo:.2f}, {hi:.2f}]" in text
    _, panels = plots.bar_figure(doc)
    (mse,) = [p for p in panels if p.title.startswith("action MSE")]
    assert mse.title == "action MSE, open loop" and mse.bars[0].interval == pytest.approx((lo, hi))

    bad = json.loads(json.dumps(doc))
    bad["rows"][0]["fvd_ci"] = [1.0]
    (tmp_path / "steerability.json").write_text(json.dumps(bad))
    with pytest.raises(verdict.ResultsError, match=r"rows\[0\]\.fvd_ci: expected \[low, high\]"):
        verdict.load_table(str(tmp_path / "steerability.json"))


def test_verdict_table_and_cli(results, tmp_path, capsys):
    text = verdict.format_verdicts(verdict.verdicts(results))
    b1 = next(line for line in text.splitlines() if line.startswith("| (b1)"))
    assert '"absolute improvement of 33%"' in b1 and "+40 points" in b1
    assert "sva 20/45 (44 %) [0.31, 0.59] vs dp_tr 2/45 (4 %)" in b1
    assert "**reproduced** (95 % intervals disjoint)" in b1 and b1.endswith("| cpu (preset demo, suite tiny) |")
    a = next(line for line in text.splitlines() if line.startswith("| (a)"))
    assert '"reduced by 52%"' in a and "sva 0.05 vs dp_tr 0.1: -50 %" in a
    assert "| not measured: no actionless.json | not measured |" in text and verdict.RULE in text

    for name in ("steerability", "trace_encoding"):
        (tmp_path / f"{name}.json").write_text(json.dumps(results[name]))
    verdict.main([str(tmp_path)])
    assert capsys.readouterr().out == text

    bad = json.loads(json.dumps(results["steerability"]))
    bad["rows"][1]["success_ci"] = [0.1]
    (tmp_path / "steerability.json").write_text(json.dumps(bad))
    bad_field = f"error: {tmp_path / 'steerability.json'}: rows[1].success_ci: expected [low, high], got [0.1]"
    for argv, message in (([str(tmp_path / "nope")], f"error: {tmp_path / 'nope'}: no such folder"),
                          ([str(tmp_path)], bad_field)):
        with pytest.raises(SystemExit) as exit_info:
            verdict.main(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.splitlines() == [message]


def test_plotting_and_judging_import_no_simulator():
    """Their stdout is the product (a markdown table): nothing the simulator prints at import may reach it."""
    code = "import sys, experiments.plots, experiments.verdict; print(sorted({'mujoco', 'jax'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.stdout == "[]\n"


def test_bar_chart_has_a_bar_per_measured_variant(results, tmp_path, capsys):
    fig, panels = plots.bar_figure(results["steerability"])
    titles = [p.title for p in panels]
    assert titles == ["success rate, held_out traces", "trace error (px), held_out traces",
                      "success rate, human traces", "trace error (px), human traces",
                      "action MSE, open loop (no interval)", "FVD-VAE (no interval)",
                      "PSNR (dB), open loop (no interval)", "SSIM, open loop (no interval)"]
    fvd = panels[titles.index("FVD-VAE (no interval)")]
    assert [b.variant for b in fvd.bars] == ["sva", "uva"]  # the diffusion policies predict no video
    assert len(fig.axes) == len(panels)
    for ax, panel in zip(fig.axes, panels):
        (bars,) = [c for c in ax.containers if isinstance(c, BarContainer)]
        assert len(bars) == len(panel.bars)  # one rectangle per variant
        assert [t.get_text() for t in ax.get_xticklabels()] == [b.variant for b in panel.bars]
        assert [rect.get_height() for rect in bars] == pytest.approx([b.value for b in panel.bars])
        errorbars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
        assert len(errorbars) == (panel.bars[0].interval is not None)  # intervals drawn where there are some
    assert panels[0].bars[0].interval == pytest.approx(wilson_interval(20, 45))

    skipped = table(actionless.EXPERIMENT, {"robot_videos_only": metrics_doc(5), "with_actionless": metrics_doc(30),
                                            "with_extra_video": "needs --extra-video FILE.hdf5"})
    fig, panels = plots.bar_figure(skipped)
    assert [b.variant for b in panels[0].bars] == ["robot_videos_only", "with_actionless"]
    assert any(t.get_text() == "skipped: with_extra_video" for t in fig.texts)

    path = tmp_path / "steerability.json"
    path.write_text(json.dumps(results["steerability"]))
    plots.main([str(path)])
    assert capsys.readouterr().out.splitlines() == [f"bars: {tmp_path / 'steerability.png'}"]  # no videos: no grid
    assert os.path.getsize(tmp_path / "steerability.png") > 10_000
    (tmp_path / "broken.json").write_text("{not json")
    for name, message in (("missing.json", "no such file"), ("broken.json", "not a JSON file")):
        line = refused_in_one_line(plots.main, [str(tmp_path / name)], capsys)
        assert line.startswith(f"error: {tmp_path / name}: {message}"), line


def test_rollouts_cli_lays_out_evaluator_videos(tmp_path, capsys):
    import imageio.v2 as imageio

    from experiments import rollouts

    videos = []
    for i, outcome in enumerate(("success", "fail")):
        path = str(tmp_path / f"00{i}_open_the_drawer_{outcome}.mp4")
        frames = [np.full((32, 32, 3), 20 * t, np.uint8) for t in range(10)]
        imageio.mimwrite(path, frames, format="FFMPEG", fps=10, macro_block_size=1)
        videos.append(path)
    assert plots.video_label(videos[1]) == "open the drawer\nfail"
    frames, idx = plots.video_frames(videos[0], 4)
    assert list(idx) == [0, 3, 6, 9] and frames.shape[0] == 4
    assert frames[-1].mean() > frames[0].mean() + 100  # the last frame is the last one written, not the first
    out = str(tmp_path / "grid.png")
    rollouts.main([*videos, "--out", out, "--frames", "4"])
    assert os.path.getsize(out) > 1000
    with pytest.raises(SystemExit) as exit_info:
        rollouts.main([str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "never.png")])
    assert exit_info.value.code == 2 and not os.path.exists(tmp_path / "never.png")
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"error: {tmp_path / 'missing.mp4'}: no such video file (videos)"
