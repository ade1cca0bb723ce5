"""The experiment runner with stand-in training and evaluation: variants, shared runs, resume, tables, plots, MCAP."""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from experiments import plots
from experiments import run as run_cli
from experiments.runner import UNSEEN_TASKS, ExperimentConfig, run
from sva_jax.data import hdf5
from sva_jax.eval import episodes as episodes_lib
from sva_jax.eval import outputs
from sva_jax.eval.harness import EpisodeResult, EvalResults
from sva_jax.eval.metrics import summarize
from sva_jax.logging import read_mcap
from sva_jax.suite import task_names
from sva_jax.train import checkpoint, programs

UNSEEN = UNSEEN_TASKS["tiny"]
HELD_OUT_SUCCESSES = {"sva": 3, "uva": 1, "dp": 0, "dp_tr": 2}  # of 5 traces x seeds per unseen task
HUMAN_SUCCESSES = {"sva": 6, "uva": 2, "dp": 1, "dp_tr": 1}  # of the 3 built-in sketches per unseen task


def fake_results(model: str, tasks, per_task: int, successes: int, trace_error: float, open_loop=None,
                 hw=(16, 16)) -> EvalResults:
    """What the evaluator returns for ``per_task`` episodes of each task: the first ``successes`` succeed,
    trace errors spread around ``trace_error``; one rollout's frames (a path moving along a V trace)."""
    trace = np.array([[2.0, 2.0], [8.0, 12.0], [14.0, 4.0]], np.float32)
    path = np.linspace([2.0, 2.0], [8.0, 11.0], 8).astype(np.float32)
    eps = []
    for i in range(len(tasks) * per_task):
        err = trace_error * (1.0 + 0.1 * (i % 3 - 1))
        eps.append(EpisodeResult(i, tasks[i // per_task], f"t{i}", 0, 0, i < successes, 7, 120, err, err, err,
                                 path, trace))
    metrics = summarize(eps)
    if open_loop is not None:
        metrics["open_loop"] = open_loop
    frames = {0: np.full((8, *hw, 3), 90, np.uint8)}
    timing = {"worlds": len(eps), "control_steps": 7, "run_s": 1.0, "compile_s": 0.5, "episodes_per_s": 1.0}
    return EvalResults(model, "tiny", hw, 0.1, eps, frames, metrics, timing)


class StandIns:
    """Records what the runner asks for; writes what real training / evaluation would leave behind
    (evaluation: ``sva_jax.eval.outputs.write_outputs`` of stand-in results)."""

    def __init__(self):
        self.trained, self.evaluated = [], []

    def train(self, cfg):
        cfg.check()
        files = programs.data_files(cfg)  # the real trainer's view of the variant's data
        self.trained.append((cfg, files))
        run_dir = checkpoint.prepare_run_dir(cfg)
        for stage in cfg.stages:
            os.makedirs(os.path.join(run_dir, stage))  # where the stage's checkpoints would be
            checkpoint.mark_stage_done(run_dir, stage, {"step": 1})
        return {}

    def eval(self, ecfg):
        self.evaluated.append(ecfg)
        cfg = checkpoint.load_config(ecfg.run_dir)
        name = episodes_lib.trace_set_name(ecfg.traces)
        if ecfg.traces == "human":
            results = fake_results(cfg.model, ecfg.tasks, 3, HUMAN_SUCCESSES[cfg.model],
                                   1.0 if cfg.model == "sva" else 5.0)
        else:
            fvd = 1.5 if cfg.family.run_name(cfg) == "sva-channel" else 2.5
            open_loop = {"windows": 8, "action_mse": 0.1, "action_mse_ci": [0.08, 0.12], "psnr_db": 20.0,
                         "psnr_db_ci": [19.0, 21.0], "ssim": 0.5, "ssim_ci": [0.45, 0.55],
                         "fvd": {"metric": "FVD-VAE", "value": fvd, "num_real": 8, "num_generated": 8,
                                 "ci": [fvd - 0.2, fvd + 0.3], "resamples": 200},
                         "window_selection": {"traces": ecfg.window_traces, "candidates": 8,
                                              "digest": f"{ecfg.window_traces}-{ecfg.windows}-{ecfg.seed}"}}
            results = fake_results(cfg.model, ecfg.tasks, 5 * ecfg.seeds, HELD_OUT_SUCCESSES[cfg.model],
                                   4.0 + HELD_OUT_SUCCESSES[cfg.model], open_loop)
        header = {"policy": cfg.model, "trace_set": name, "device": "cpu"}
        outputs.write_outputs(results, ecfg.out or os.path.join(ecfg.run_dir, "eval", name), header, {},
                              video_size=32)


def _base_name(path):
    return os.path.basename(path).removesuffix("_demo.hdf5")


class PlotCalls(list):
    draw_at_end = False  # draw the final call (chart and rollout grid) for real


@pytest.fixture()
def plot_calls(monkeypatch):
    """Records what the runner asks experiments.plots to draw (experiment, rows, with the rollout grid?);
    draws nothing but, with ``draw_at_end``, the final chart and grid (charts cost a second each on 2 cores)."""
    calls = PlotCalls()
    draw = plots.write_plots

    def record(doc, root, out=None, rollouts=True):
        calls.append((doc["experiment"], [r["variant"] for r in doc["rows"]], rollouts))
        return draw(doc, root, out, rollouts) if calls.draw_at_end and rollouts else {}

    monkeypatch.setattr(plots, "write_plots", record)
    return calls


@pytest.fixture()
def cfg(tmp_path):
    return ExperimentConfig(preset="tiny", out=str(tmp_path / "exp"), progress=False)


def test_steerability_trains_every_baseline_without_unseen_actions(cfg, plot_calls):
    fake = StandIns()
    plot_calls.draw_at_end = True
    rows = run(cfg, run_cli.EXPERIMENTS["steerability"], fake.train, fake.eval)
    variants = ["sva", "uva", "dp", "dp_tr"]  # the chart with every table, the rollout grid at the end
    expected_plots = [("steerability", variants[:i], False) for i in range(1, 5)] + [("steerability", variants, True)]
    assert plot_calls == expected_plots
    assert [c.model for c, _ in fake.trained] == ["sva", "uva", "dp", "dp_tr"]
    for c, files in fake.trained:
        assert set(c.data.actionless_tasks) == set(UNSEEN)
        assert not {_base_name(p) for p in files.robot} & set(UNSEEN)  # no model gets actions of unseen tasks
    assert all(tuple(e.tasks) == UNSEEN for e in fake.evaluated)
    assert [e.traces for e in fake.evaluated] == ["held_out", "human"] * 4  # held-out demos and hand-drawn sketches
    assert [r["variant"] for r in rows] == ["sva", "uva", "dp", "dp_tr"]
    assert rows[0]["successes"] == 3 and rows[2]["successes"] == 0 and rows[0]["episodes"] == len(UNSEEN) * 15
    human = rows[0]["human"]
    assert (human["successes"], human["episodes"]) == (6, 9) and human["device"] == "cpu"
    lo, hi = human["trace_error_ci"]  # bootstrap over the episodes' trace errors (0.9, 1.0, 1.1 px)
    assert 0.9 <= lo < human["trace_error_px"] < hi <= 1.1
    assert rows[0]["video"] == os.path.join(rows[0]["run"], "eval", "held_out", "videos",
                                            "000_put_the_cube_in_the_basket_success.mp4")

    root = os.path.join(cfg.out, "tiny-tiny")
    table = open(os.path.join(root, "steerability.md")).read()
    assert "| sva | 3/45 (7 %)" in table and "| dp_tr | 2/45" in table and "FVD-VAE" in table
    assert "## --traces human" in table and "| sva | 6/9 (67 %)" in table
    doc = json.load(open(os.path.join(root, "steerability.json")))
    assert doc["rows"] == rows and doc["experiment"] == "steerability" and doc["trace_sets"] == ["held_out", "human"]
    messages = [m for t, _, m in read_mcap(os.path.join(root, "steerability.mcap")) if t == "/experiment/steerability"]
    assert [m["variant"] for m in messages] == ["sva", "uva", "dp", "dp_tr"]
    for png in ("steerability.png", "steerability_rollouts.png"):
        assert os.path.getsize(os.path.join(root, png)) > 10_000
    entries = plots.rollout_entries(doc, root)  # one rollout per variant and trace set
    assert [label.split("\n")[0] for label, _ in entries] == [f"{v}, {t} traces" for v in ("sva", "uva", "dp", "dp_tr")
                                                               for t in ("held_out", "human")]

    plot_calls.clear()
    plot_calls.draw_at_end = False
    again = StandIns()  # a rerun finds every run trained and evaluated
    assert run(cfg, run_cli.EXPERIMENTS["steerability"], again.train, again.eval) == rows
    assert again.trained == [] and again.evaluated == [] and plot_calls == expected_plots


def test_human_traces_are_skipped_where_the_suite_has_none(cfg, monkeypatch, plot_calls):
    """A suite without built-in sketches: the held-out evaluation runs, the human row says why it is empty."""
    def no_sketches(suite):
        raise episodes_lib.EvalInputError(f"--traces human: no built-in human traces for suite {suite!r}")

    monkeypatch.setattr(episodes_lib, "human_traces_path", no_sketches)
    fake = StandIns()
    rows = run(dataclasses.replace(cfg, variants=("sva",)), run_cli.EXPERIMENTS["steerability"], fake.train, fake.eval)
    assert [e.traces for e in fake.evaluated] == ["held_out"]
    assert "no built-in human traces" in rows[0]["human"]["skipped"]
    table = open(os.path.join(cfg.out, "tiny-tiny", "steerability.md")).read()
    assert "| sva | skipped: --traces human: no built-in human traces" in table


def test_experiments_share_identical_runs_and_change_only_their_factor(cfg, plot_calls):
    fake = StandIns()
    run(dataclasses.replace(cfg, variants=("sva",)), run_cli.EXPERIMENTS["steerability"], fake.train, fake.eval)
    fake.trained.clear()
    rows = run(cfg, run_cli.EXPERIMENTS["trace_encoding"], fake.train, fake.eval)
    # aligned_variable is the steerability SVA: reused, not retrained
    assert [(c.trace_mode, c.data.trace_span) for c, _ in fake.trained] == [("sequence", "variable"),
                                                                          ("channel", "fixed")]
    assert rows[0]["run"] == "sva-channel-variable-actionless" and rows[0]["fvd"] == 1.5 and rows[1]["fvd"] == 2.5
    # scored on windows whose traces extend beyond the prediction window, kept apart from steerability's
    held_out = [e for e in fake.evaluated if e.traces == "held_out"]
    assert [(e.window_traces, e.windows, os.path.basename(e.out)) for e in held_out[-3:]] == [
        ("beyond", 256, "held_out_beyond")] * 3
    assert held_out[0].window_traces == "policy" and os.path.basename(held_out[0].out) == "held_out"
    assert {r["windows_digest"] for r in rows} == {"beyond-256-0"} and rows[0]["fvd_ci"] == [1.3, 1.8]
    table = open(os.path.join(cfg.out, "tiny-tiny", "trace_encoding.md")).read()
    assert "| 1.500 [1.300, 1.800] (FVD-VAE) |" in table and "0.1000 [0.0800, 0.1200]" in table
    assert "after the last predicted frame: the same windows for every variant (digest beyond-256-0)" in table

    fake.trained.clear()
    rows = run(cfg, run_cli.EXPERIMENTS["actionless"], fake.train, fake.eval)
    (robot_only, files), (other, other_files) = fake.trained  # with_actionless is the same SVA again
    assert set(robot_only.data.exclude_tasks) == set(UNSEEN) and robot_only.data.actionless_tasks == ()
    assert not {_base_name(p) for p in files.all} & set(UNSEEN)  # nothing of the unseen tasks at all
    # The third row: by default the simulated hand's video of every task, as video only, on top of with_actionless.
    assert other.data.embodiment_video == ("hand",) and set(other.data.actionless_tasks) == set(UNSEEN)
    hand = {_base_name(p) for p in other_files.video if p.endswith("_hand_demo.hdf5")}
    assert hand == {f"{t}_hand" for t in task_names("tiny", ("tiny",))}
    assert not {_base_name(p) for p in other_files.robot} & (hand | set(UNSEEN))
    assert [r["variant"] for r in rows] == ["robot_videos_only", "with_actionless", "with_extra_video"]
    assert rows[2]["run"] == "sva-channel-variable-actionless-handvideo"
    assert plot_calls[-1] == ("actionless", ["robot_videos_only", "with_actionless", "with_extra_video"], True)


def test_actionless_third_row_takes_extra_video_files_instead(cfg, tmp_path):
    video = tmp_path / "hands.hdf5"
    hdf5.write_episodes(video, [hdf5.synthetic_episode(12, (16, 16))], hdf5.DatasetAttrs("a task", "a_task", actionless=True))
    fake = StandIns()
    cfg = dataclasses.replace(cfg, variants=("with_extra_video",), extra_video=(str(video),))
    rows = run(cfg, run_cli.EXPERIMENTS["actionless"], fake.train, fake.eval)
    (other, files), = fake.trained
    assert other.data.embodiment_video == () and files.video[-1] == str(video)
    assert rows[0]["run"] == "sva-channel-variable-actionless-video1"


def test_bad_requests_exit_2_before_any_work(cfg, tmp_path, capsys):
    for argv, field in ((["--variants", "bogus"], "--variants"), (["--extra-video", str(tmp_path / "no.hdf5")], "--extra-video"),
                        (["--unseen-tasks", "not_a_task"], "--unseen-tasks"), (["--suite", "nope"], "--suite")):
        with pytest.raises(SystemExit) as exit_info:
            run_cli.main(["--preset", "tiny", "--out", cfg.out, *argv])
        assert exit_info.value.code == 2 and field in capsys.readouterr().err
    assert not os.path.exists(cfg.out)


def test_variants_run_in_separate_sessions_end_in_one_table(cfg, plot_calls):
    """Session 1 runs sva, session 2 (a fresh machine: no run folder, the table copied back) runs dp_tr: the
    table holds both, sva's row as session 1 measured it; a table of another setup is refused."""
    steer = run_cli.EXPERIMENTS["steerability"]
    first = run(dataclasses.replace(cfg, variants=("sva",)), steer, StandIns().train, StandIns().eval)
    root = os.path.join(cfg.out, "tiny-tiny")
    for name in os.listdir(root):  # only the table travels between sessions
        if os.path.isdir(os.path.join(root, name)):
            shutil.rmtree(os.path.join(root, name))
    second = StandIns()
    rows = run(dataclasses.replace(cfg, variants=("dp_tr",)), steer, second.train, second.eval)
    assert [c.model for c, _ in second.trained] == ["dp_tr"]  # sva is not trained again
    assert [r["variant"] for r in rows] == ["sva", "dp_tr"] and rows[0] == first[0]
    with open(os.path.join(root, "steerability.json")) as f:
        assert [r["variant"] for r in json.load(f)["rows"]] == ["sva", "dp_tr"]
    again = StandIns()  # every variant selected: sva has no run folder here, so its stored row stands
    assert [r["variant"] for r in run(cfg, steer, again.train, again.eval)] == ["sva", "uva", "dp", "dp_tr"]
    assert [c.model for c, _ in again.trained] == ["uva", "dp"]
    with pytest.raises(ValueError, match=r"steerability.json: header.seeds per trace: 3 there, 1 here"):
        run(dataclasses.replace(cfg, eval_seeds=1), steer, StandIns().train, StandIns().eval)


def test_session_report_pairs_models_scored_on_the_same_windows():
    """Two models of one session on the same open-loop windows get their MSE difference with a paired
    interval; a model scored on other windows (another digest) is not paired with them."""
    from experiments import session_report

    rng = np.random.default_rng(0)

    def windows(mse, digest):
        return {"digest": digest, "windows": [{"file": "f.hdf5", "demo": f"demo_{i}", "t": i, "trace_span": [0, 9],
                                               "action_mse": float(m), "action_steps": 16} for i, m in enumerate(mse)]}

    a = rng.uniform(0.01, 0.05, 40)
    noise = rng.normal(0, 0.002, 40)
    doc = {"models": {"dp_tr": {"open_loop_windows": {"held_out": windows(a, "d1")}},
                      "sva": {"open_loop_windows": {"held_out": windows(a - 0.01 + noise, "d1")}},
                      "uva": {"open_loop_windows": {"held_out": windows(a - 0.02, "d2")}}}}
    pairs = session_report.paired(doc)
    assert set(pairs) == {"held_out"} and set(pairs["held_out"]) == {"sva-dp_tr"}
    d = pairs["held_out"]["sva-dp_tr"]
    assert d["windows"] == 40 and d["digest"] == "d1"
    assert d["ci"][0] < d["mean"] < d["ci"][1] < 0  # B below A, the interval excluding 0
    assert abs(d["mean"] - (-0.01 + noise.mean())) < 1e-9


def test_session_report_leaves_out_a_model_folder_the_session_did_not_train(tmp_path):
    """Another session's run in the same folder (an archive unpacked over an earlier one) is not reported as
    this session's: only the start line's MODELS are, the other folder is listed under left_out."""
    from experiments import session_report

    (tmp_path / "results").mkdir()
    for model in ("sva", "uva"):
        (tmp_path / model / "finetune").mkdir(parents=True)
        (tmp_path / model / "config.json").write_text("{}")
        (tmp_path / model / "finetune" / "done.json").write_text(json.dumps({"step": 5000}))
    (tmp_path / "gpu_session.log").write_text('01:46:32 start: PRESET=gpu MODELS="sva" RENDER_DEVICE=auto\n'
                                              "02:07:25 done (status 0)\n")
    doc = session_report.report(str(tmp_path))
    assert list(doc["models"]) == ["sva"] and doc["models"]["sva"]["stages"]["finetune"]["step"] == 5000
    assert list(doc["left_out"]) == ["uva"] and "MODELS (sva)" in doc["left_out"]["uva"]
    (tmp_path / "gpu_session.log").unlink()  # no session log: every folder is reported, as before
    assert list(session_report.report(str(tmp_path))["models"]) == ["sva", "uva"]
