"""The scene gallery on the tiny suite (one scene) at 16x16: one PNG per scene, the contact sheet, resuming."""

import cv2
import pytest
from conftest import exit_code

from experiments import scene_gallery
from sva_jax.suite import get_suite


def test_gallery_tiny(tmp_path, capsys):
    out = tmp_path / "gallery"
    argv = ["--suites", "tiny", "--image-size", "16", "--out", str(out)]
    scene_gallery.main(argv)
    png = cv2.imread(str(out / "TINY_KITCHEN.png"))
    assert png.shape == (16, 16, 3) and png.std() > 0  # not a blank frame
    sheet = (out / "README.md").read_text()
    assert "## TINY_KITCHEN" in sheet and "![TINY_KITCHEN](TINY_KITCHEN.png)" in sheet
    for task in get_suite("tiny"):
        assert f"- {task.language} (tiny: `{task.name}`)" in sheet
    capsys.readouterr()
    scene_gallery.main(argv)  # resumed: the existing PNG is kept, nothing is compiled
    assert "exists, kept" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--suites", "nope"], ["--image-size", "0"]])
def test_gallery_refuses(tmp_path, capsys, argv):
    assert exit_code(scene_gallery.main, argv + ["--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("error: ")
