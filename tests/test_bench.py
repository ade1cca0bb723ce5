"""``python -m sva_jax.bench sim``: one entry per scene of the suite, written as it goes; bad flags refused."""

import json

import pytest

from conftest import exit_code
from sva_jax import bench


def test_sim_bench_measures_each_chosen_scene_into_the_json(tmp_path):
    out = tmp_path / "sim.json"
    code = exit_code(bench.main, ["sim", "--suite", "tiny", "--scenes", "TINY_KITCHEN", "--batch-sizes", "2",
                                  "--steps", "2", "--render-batch", "2", "--image-size", "16",
                                  "--render-repeats", "1", "--expert-episodes", "0", "--out", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["suite"] == "tiny" and list(doc["scenes"]) == ["TINY_KITCHEN"]
    row = doc["scenes"]["TINY_KITCHEN"]
    assert row["tasks"] == 6 and row["physics"]["2"]["steps_per_s"] > 0
    assert row["render"]["frames_per_s"] > 0 and row["render"]["image_size"] == 16
    assert row["expert"] == {}  # --expert-episodes 0: no expert run


@pytest.mark.parametrize("argv, names", [
    (["sim", "--suite", "libero90", "--scenes", "NOPE"], "--scenes: ['NOPE'] not in suite 'libero90'"),
    (["sim", "--suite", "nope"], "--suite: unknown suite 'nope'"),
    (["nope"], "usage: python -m sva_jax.bench"),
])
def test_bench_refuses_bad_flags_in_one_line_before_compiling(argv, names, tmp_path, capsys):
    assert exit_code(bench.main, argv + ["--out", str(tmp_path / "x.json")] if argv[0] == "sim" else argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {names}"), err
    assert not (tmp_path / "x.json").exists()
