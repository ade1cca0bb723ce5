"""The experiment runner with stand-in training and evaluation: variants, shared runs, resume, tables, MCAP."""

import dataclasses
import json
import os

import pytest

from experiments import run as run_cli
from experiments.runner import UNSEEN_TASKS, ExperimentConfig, run
from sva_jax.data import hdf5
from sva_jax.logging import read_mcap
from sva_jax.suite import task_names
from sva_jax.train import checkpoint, programs

UNSEEN = UNSEEN_TASKS["tiny"]


class StandIns:
    """Records what the runner asks for; writes what real training / evaluation would leave behind."""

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
        successes = {"sva": 3, "uva": 1, "dp": 0, "dp_tr": 2}[cfg.model]
        n = len(ecfg.tasks) * 5 * ecfg.seeds
        out = os.path.join(ecfg.run_dir, "eval", "held_out")
        os.makedirs(out, exist_ok=True)
        doc = {"metrics": {
            "episodes": n, "trace_error": 4.0 + successes,
            "success": {"overall": {"rate": successes / n, "ci_low": 0.0, "ci_high": 0.5, "successes": successes}},
            "open_loop": {"action_mse": 0.1, "psnr_db": 20.0, "ssim": 0.5,
                          "fvd": {"metric": "FVD-VAE",
                                  "value": 1.5 if cfg.family.run_name(cfg) == "sva-channel" else 2.5}}},
            "timing": {"run_s": 1.0}}
        with open(os.path.join(out, "metrics.json"), "w") as f:
            json.dump(doc, f)


def _base_name(path):
    return os.path.basename(path).removesuffix("_demo.hdf5")


@pytest.fixture()
def cfg(tmp_path):
    return ExperimentConfig(preset="tiny", out=str(tmp_path / "exp"), progress=False)


def test_steerability_trains_every_baseline_without_unseen_actions(cfg):
    fake = StandIns()
    rows = run(cfg, run_cli.EXPERIMENTS["steerability"], fake.train, fake.eval)
    assert [c.model for c, _ in fake.trained] == ["sva", "uva", "dp", "dp_tr"]
    for c, files in fake.trained:
        assert set(c.data.actionless_tasks) == set(UNSEEN)
        assert not {_base_name(p) for p in files.robot} & set(UNSEEN)  # no model gets actions of unseen tasks
    assert all(tuple(e.tasks) == UNSEEN and e.traces == "held_out" for e in fake.evaluated)
    assert [r["variant"] for r in rows] == ["sva", "uva", "dp", "dp_tr"]
    assert rows[0]["successes"] == 3 and rows[2]["successes"] == 0 and rows[0]["episodes"] == len(UNSEEN) * 15

    root = os.path.join(cfg.out, "tiny-tiny")
    table = open(os.path.join(root, "steerability.md")).read()
    assert "| sva | 3/45 (7 %)" in table and "| dp_tr | 2/45" in table and "FVD-VAE" in table
    assert json.load(open(os.path.join(root, "steerability.json")))["rows"] == rows
    messages = [m for t, _, m in read_mcap(os.path.join(root, "steerability.mcap")) if t == "/experiment/steerability"]
    assert [m["variant"] for m in messages] == ["sva", "uva", "dp", "dp_tr"]

    again = StandIns()  # a rerun finds every run trained and evaluated
    assert run(cfg, run_cli.EXPERIMENTS["steerability"], again.train, again.eval) == rows
    assert again.trained == [] and again.evaluated == []


def test_experiments_share_identical_runs_and_change_only_their_factor(cfg):
    fake = StandIns()
    run(dataclasses.replace(cfg, variants=("sva",)), run_cli.EXPERIMENTS["steerability"], fake.train, fake.eval)
    fake.trained.clear()
    rows = run(cfg, run_cli.EXPERIMENTS["trace_encoding"], fake.train, fake.eval)
    # aligned_variable is the steerability SVA: reused, not retrained
    assert [(c.trace_mode, c.data.trace_span) for c, _ in fake.trained] == [("sequence", "variable"),
                                                                          ("channel", "fixed")]
    assert rows[0]["run"] == "sva-channel-variable-actionless" and rows[0]["fvd"] == 1.5 and rows[1]["fvd"] == 2.5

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
