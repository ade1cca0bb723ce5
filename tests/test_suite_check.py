"""``python -m sva_jax.suite check FILE ...``: one exact line per file, exit 0 / 2, never a traceback."""

import os
import subprocess
import sys


from sva_jax.suite import __main__ as suite_main
from sva_jax.suite import libero

STOVE_MOKA = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl"
OK_LINE = ("OK KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it: 2 objects, 1 fixture, "
           "goal (TurnOn flat_stove_1) (On moka_pot_1 flat_stove_1)")


def _bundled(name: str = STOVE_MOKA) -> str:
    return os.path.join(libero.BDDL_DIR, "libero_10", name)


def _variant(tmp_path, text: str, name: str = STOVE_MOKA) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _replaced(tmp_path, old: str, new: str) -> str:
    text = open(_bundled()).read()
    assert old in text
    return _variant(tmp_path, text.replace(old, new))


def _check(capsys, *paths) -> tuple[int, list[str], list[str]]:
    rc = suite_main.main(["check", *paths])
    out, err = capsys.readouterr()
    return rc, out.splitlines(), err.splitlines()


def test_check_ok_bundled_file(capsys):
    assert _check(capsys, _bundled()) == (0, [OK_LINE], [])


def test_check_ok_table_region_goal(capsys):
    path = os.path.join(libero.BDDL_DIR, "libero_90", "LIVING_ROOM_SCENE6_put_the_chocolate_pudding_to_the_right_of_the_plate.bddl")
    assert _check(capsys, path) == (0, [
        "OK LIVING_ROOM_SCENE6_put_the_chocolate_pudding_to_the_right_of_the_plate: 4 objects, 0 fixtures, "
        "goal (On chocolate_pudding_1 living_room_table_plate_right_region)"], [])


def test_check_unknown_category_named_as_written(tmp_path, capsys):
    path = _replaced(tmp_path, "moka_pot_1 - moka_pot", "moka_pot_1 - Foo_Bar")
    assert _check(capsys, path) == (2, [], [f"error: {path}: (:objects) moka_pot_1: unknown object category 'Foo_Bar'"])


def test_check_unsupported_predicate(tmp_path, capsys):
    path = _replaced(tmp_path, "(Turnon flat_stove_1)", "(Up moka_pot_1)")
    assert _check(capsys, path) == (2, [], [f"error: {path}: (:goal) (Up moka_pot_1): predicate Up is not modelled"])


def test_check_truncated_file(tmp_path, capsys):
    text = open(_bundled()).read()
    path = _variant(tmp_path, text[: text.index("(:goal")])  # the (define ... never closed
    assert _check(capsys, path) == (2, [], [f"error: {path}: (syntax) 1 unclosed '('"])
    path = _variant(tmp_path, "")
    assert _check(capsys, path) == (2, [], [f"error: {path}: (syntax) expected one (define (problem ...) ...) expression"])


def test_check_missing_file_and_order_of_lines(tmp_path, capsys):
    missing = str(tmp_path / "KITCHEN_SCENE1_nothing.bddl")
    rc, out, err = _check(capsys, _bundled(), missing, str(tmp_path))
    assert rc == 2 and out == [OK_LINE]
    assert err == [f"error: {missing}: (file) no such file", f"error: {tmp_path}: (file) is a directory, not a .bddl file"]


def test_check_usage_errors(capsys):
    assert suite_main.main([]) == 2
    assert capsys.readouterr().err.startswith("error: usage: python -m sva_jax.suite check FILE.bddl")
    assert suite_main.main(["chek", "x.bddl"]) == 2
    assert capsys.readouterr().err.startswith("error: unknown command 'chek'; usage:")
    assert suite_main.main(["check"]) == 2
    assert capsys.readouterr().err.startswith("error: usage:")


def test_check_module_entry_point(tmp_path):
    """The command itself, in a fresh process: exit 2, no traceback."""
    missing = str(tmp_path / "x.bddl")
    p = subprocess.run([sys.executable, "-m", "sva_jax.suite", "check", _bundled(), missing],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stdout.splitlines() == [OK_LINE]
    assert p.stderr.splitlines()[-1] == f"error: {missing}: (file) no such file"
    assert "Traceback" not in p.stderr
