"""The one way every command refuses its input: one ``error:`` line on stderr and an exit code."""

import numpy as np
import pytest

from conftest import refused_in_one_line
from experiments import run as run_cli
from sva_jax import cli


def test_exits_on_turns_the_named_errors_into_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        with cli.exits_on(KeyError, prefix="runs/x: "):
            raise KeyError("unknown suite 'nope'")
    assert exit_.value.code == 2
    assert capsys.readouterr().err == "error: runs/x: unknown suite 'nope'\n"  # a KeyError's text, not its repr
    with pytest.raises(SystemExit) as exit_:
        with cli.exits_on(RuntimeError, code=3):
            raise RuntimeError("loss is nan")
    assert exit_.value.code == 3 and capsys.readouterr().err == "error: loss is nan\n"


def test_exits_on_lets_other_errors_through():
    with pytest.raises(ZeroDivisionError):
        with cli.exits_on(ValueError):
            1 / 0


def test_experiment_runner_refuses_a_bad_flag_in_one_line(capsys):
    assert "nope" in refused_in_one_line(run_cli.main, ["--experiment", "nope"], capsys)


@pytest.mark.parametrize("argv, names", [
    (["--suites", "nope"], "--suites: unknown suite 'nope'"),
    (["--states", "0"], "--states: must be >= 1"),
    (["--states", "two"], "--states"),
])
def test_expert_sweep_refuses_bad_flags_in_one_line(argv, names, capsys):
    from experiments import libero_expert

    assert names in refused_in_one_line(libero_expert.main, argv, capsys)


@pytest.mark.parametrize("module, argv, text", [
    ("libero_expert", ["--suites", "tiny", "--states", "2"], '{"states": 10, "seed": 0, "scenes": {}}'),
    ("action_noise", ["--states", "2"], '{"suite": "tiny", "states": 10, "seed": 0, "pose_only": false, "rows": {}}'),
])
def test_experiment_refuses_a_table_of_another_setup(module, argv, text, tmp_path, capsys):
    """cli.resume_json: a results file written for other --states is refused by name, and nothing is written."""
    import importlib

    out = tmp_path / "table.json"
    out.write_text(text)
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(f"experiments.{module}").main([*argv, "--out", str(out)])
    assert exit_.value.code == 2
    assert capsys.readouterr().err == f"error: {out}: states: 10 there, --states 2 here\n"
    assert out.read_text() == text  # nothing written


@pytest.mark.parametrize("argv, names", [
    (["--suite", "nope"], "--suite: unknown suite 'nope'"),
    (["--states", "0"], "--states: must be >= 1"),
    (["--sigmas", "0", "-0.1"], "--sigmas: must be >= 0"),
    (["--holds", "0"], "--holds: must be >= 1"),
])
def test_action_noise_refuses_bad_flags_in_one_line(argv, names, capsys):
    from experiments import action_noise

    assert names in refused_in_one_line(action_noise.main, argv, capsys)


def test_action_noise_rerun_with_every_row_done_runs_nothing(tmp_path, capsys):
    from experiments import action_noise

    out = tmp_path / "noise.json"
    text = ('{"suite": "tiny", "states": 1, "seed": 0, "pose_only": false, "rows": '
            '{"sigma=0,hold=8": {}, "sigma=0.1,hold=8": {}}}')
    out.write_text(text)
    action_noise.main(["--states", "1", "--sigmas", "0", "0.1", "--holds", "8", "--out", str(out)])
    assert "every row is in" in capsys.readouterr().out and out.read_text() == text


def test_action_noise_row_scores_the_injected_error_in_normalized_units_and_the_failed_joints():
    """summarize: the MSE is over the steps the worlds acted, in ActionStats units (a dimension's half-range
    is 1); success per task; a joint goal's failed worlds report where the joint ended."""
    from types import SimpleNamespace

    from experiments import action_noise
    from sva_jax.data.windows import ActionStats
    from sva_jax.sim import predicates

    tasks = [SimpleNamespace(name="put"), SimpleNamespace(name="turn_off")]
    ids = [0, 0, 1, 1]
    clean = np.zeros((4, 3, 7), np.float32)
    noisy = clean.copy()
    noisy[:, :, 0] = 0.5  # raw 0.5 on a dimension whose half-range is 0.5: 1.0 normalized
    noisy[:, 2, 0] = 9.0  # the third step is after every world was done: not counted
    acted = np.array([[True, True, False]] * 4)
    stats = ActionStats(minimum=np.full(7, -0.5), maximum=np.full(7, 0.5))
    off = predicates.CODES["TurnOff"]
    goal = SimpleNamespace(code=np.array([[1, 0], [1, 0], [off, 0], [off, 0]]),
                           qpos_adr=np.array([[0, 0], [0, 0], [2, 0], [2, 0]]),
                           params=np.array([[[0.0] * 4] * 2] * 2 + [[[0.15, 0, 0, 0]] * 2] * 2))
    final = SimpleNamespace(success=np.array([True, False, True, False]), step=np.array([10, 300, 30, 300]),
                            data=SimpleNamespace(qpos=np.array([[0, 0, 0.1], [0, 0, 0.2], [0, 0, 0.1], [0, 0, 0.4]])),
                            task=SimpleNamespace(goal=goal))
    row = action_noise.summarize(tasks, ids, final, clean, noisy, acted, stats)
    assert row["action_mse"] == pytest.approx(1.0 / 7)
    assert row["action_mse_per_dim"][0] == pytest.approx(1.0) and row["action_mse_per_dim"][1] == 0.0
    assert row["success"]["successes"] == 2 and row["success"]["trials"] == 4
    assert row["tasks"]["put"]["success"]["successes"] == 1 and row["tasks"]["put"]["mean_steps"] == 155.0
    assert "failed_final_joint" not in row["tasks"]["put"]
    assert row["tasks"]["turn_off"]["joint_threshold"] == pytest.approx(0.15)
    assert row["tasks"]["turn_off"]["failed_final_joint"] == [0.4]  # the failed world only


def test_check_deps_names_each_missing_dependency_and_fails_only_on_required_ones(tmp_path, capsys):
    from experiments import check_deps

    pyproject = tmp_path / "pyproject.toml"
    pyproject.write_text('[project]\nname = "x"\ndependencies = ["numpy>=2.0", "no-such-dist-a==1.0", '
                         '"no_such_dist_b>=2 ; python_version >= \'3.11\'"]\n')
    assert check_deps.main(["--pyproject", str(pyproject)]) == 1
    assert capsys.readouterr().out.splitlines() == [
        "missing: no-such-dist-a (no-such-dist-a==1.0)",
        "missing: no_such_dist_b (no_such_dist_b>=2 ; python_version >= '3.11')"]
    assert check_deps.main(["--pyproject", str(pyproject), "--optional", "no-such-dist-a", "no-such-dist-b"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "missing: no-such-dist-a (no-such-dist-a==1.0) optional"
    assert check_deps.main([]) == 0 and capsys.readouterr().out == ""  # this project's own environment


def test_check_deps_refuses_an_unreadable_pyproject_in_one_line(tmp_path, capsys):
    from experiments import check_deps

    (tmp_path / "pyproject.toml").write_text("[project\n")
    line = refused_in_one_line(check_deps.main, ["--pyproject", str(tmp_path / "pyproject.toml")], capsys)
    assert "project.dependencies: cannot be read" in line, line


def test_a_refused_command_prints_only_its_error_line():
    """mujoco-mjx's notice about its absent Warp backend ("Failed to import warp") does not reach the user:
    a bad flag in a fresh process gives one error line on stderr and nothing on stdout, exit 2."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-m", "sva_jax.data.generate", "--demos", "3", "--out", "unused"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 2
    assert done.stdout == "", done.stdout
    assert done.stderr.strip().splitlines() == ["error: --valid (5) must be at least 1 and smaller than --demos (3)"]


@pytest.mark.parametrize("text, names", [("{not json", "not a JSON list of step-compile rows"),
                                         ('{"rows": []}', "not a JSON list of step-compile rows (a dict)")])
def test_step_compile_refuses_a_results_file_it_cannot_append_to(text, names, tmp_path, capsys):
    from experiments import step_compile

    out = tmp_path / "step_compile.json"
    out.write_text(text)
    assert names in refused_in_one_line(step_compile.main, ["--preset", "tiny", "--out", str(out)], capsys)
    assert out.read_text() == text  # refused before anything is compiled or written


def test_step_compile_refuses_an_option_set_that_is_not_key_value(tmp_path, capsys):
    from experiments import step_compile

    out = tmp_path / "step_compile.json"
    line = refused_in_one_line(step_compile.main, ["--preset", "tiny", "--option-sets", "xla_a=1,xla_b",
                                                   "--out", str(out)], capsys)
    assert "--option-sets: 'xla_b' is not key=value" in line
    assert not out.exists()  # refused before anything is compiled or written
