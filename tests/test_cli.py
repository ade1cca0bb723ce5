"""The one way every command refuses its input: one ``error:`` line on stderr and an exit code."""

import pytest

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
    with pytest.raises(SystemExit) as exit_:
        run_cli.main(["--experiment", "nope"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and "nope" in err[0], err


@pytest.mark.parametrize("argv, names", [
    (["--suites", "nope"], "--suites: unknown suite 'nope'"),
    (["--states", "0"], "--states: must be >= 1"),
    (["--states", "two"], "--states"),
])
def test_expert_sweep_refuses_bad_flags_in_one_line(argv, names, capsys):
    from experiments import libero_expert

    with pytest.raises(SystemExit) as exit_:
        libero_expert.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and names in err[0], err


def test_expert_sweep_refuses_a_table_of_other_states(tmp_path, capsys):
    from experiments import libero_expert

    out = tmp_path / "sweep.json"
    out.write_text('{"states": 10, "seed": 0, "scenes": {}}')
    with pytest.raises(SystemExit) as exit_:
        libero_expert.main(["--suites", "tiny", "--states", "2", "--out", str(out)])
    assert exit_.value.code == 2
    assert capsys.readouterr().err == f"error: {out}: states: 10 there, --states 2 here\n"
    assert out.read_text() == '{"states": 10, "seed": 0, "scenes": {}}'  # nothing written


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
    with pytest.raises(SystemExit) as exit_:
        check_deps.main(["--pyproject", str(tmp_path / "pyproject.toml")])
    err = capsys.readouterr().err.splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and "project.dependencies: cannot be read" in err[0], err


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
