"""Atomic files and folders: nothing appears under the real name until the write is complete."""

import json
import os
import stat

import numpy as np
import pytest

from sva_jax import io


def test_write_json_replaces_only_when_complete(tmp_path):
    path = tmp_path / "a.json"
    io.write_json(path, {"x": 1}, indent=1)
    assert json.loads(path.read_text()) == {"x": 1}
    with pytest.raises(TypeError):
        io.write_json(path, {"x": np.zeros(2)})  # not JSON-serializable: the old file stays
    assert json.loads(path.read_text()) == {"x": 1} and os.listdir(tmp_path) == ["a.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600
    with pytest.raises(FileNotFoundError):
        io.write_text(tmp_path / "missing" / "b.txt", "x")  # parents are made only when asked


def test_pending_file_and_atomic_dir(tmp_path):
    pending = io.PendingFile(tmp_path / "sub" / "log.bin", make_parents=True)
    with open(pending.tmp, "wb") as f:
        f.write(b"abc")
    assert not (tmp_path / "sub" / "log.bin").exists()
    pending.commit()
    assert (tmp_path / "sub" / "log.bin").read_bytes() == b"abc"

    out = tmp_path / "out"
    with io.atomic_dir(out) as tmp:
        open(os.path.join(tmp, "old.txt"), "w").close()
    with pytest.raises(RuntimeError):
        with io.atomic_dir(out) as tmp:
            open(os.path.join(tmp, "new.txt"), "w").close()
            raise RuntimeError("interrupted")
    assert os.listdir(out) == ["old.txt"]  # the failed write left the earlier result
    with io.atomic_dir(out) as tmp:
        open(os.path.join(tmp, "new.txt"), "w").close()
    assert os.listdir(out) == ["new.txt"] and sorted(os.listdir(tmp_path)) == ["out", "sub"]
