"""Atomic files and folders: written under a temporary name beside the destination, renamed onto it when complete.

A reader never sees a half-written file, and an interrupted write leaves the
destination as it was (absent, or the previous version). Temporary names start
with a dot and end in ``.tmp`` so they sort out of the way.

  * :class:`PendingFile`: the primitive, for writers that keep a file open for
    long (the MCAP logger): ``tmp`` to write, then ``commit()`` or ``discard()``.
  * :func:`atomic_file`: a context manager yielding the temporary path.
  * :func:`write_text`, :func:`write_bytes`, :func:`write_json`: the common cases.
  * :func:`atomic_dir`: the same for a whole folder (evaluation outputs).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from typing import Any, Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class PendingFile:
    """A temporary file beside ``path`` (created empty, with the permissions a new file would get).

    ``make_parents``: create the destination's folder first (otherwise it must exist).
    """

    def __init__(self, path: str | os.PathLike, make_parents: bool = False):
        self.path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(self.path))
        if make_parents:
            os.makedirs(folder, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(self.path) + ".", suffix=".tmp")
        os.close(fd)
        os.chmod(self.tmp, 0o666 & ~_umask())  # mkstemp's 0600 would survive the rename

    def commit(self) -> None:
        """Move the temporary file onto ``path`` (replacing it)."""
        os.replace(self.tmp, self.path)

    def discard(self) -> None:
        """Delete the temporary file if it is still there."""
        if os.path.exists(self.tmp):
            os.remove(self.tmp)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, make_parents: bool = False) -> Iterator[str]:
    """A temporary path beside ``path`` that replaces it only if the block finishes."""
    pending = PendingFile(path, make_parents)
    try:
        yield pending.tmp
        pending.commit()
    finally:
        pending.discard()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_file(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)


def write_json(path: str | os.PathLike, obj: Any, **dump_kwargs: Any) -> None:
    """``json.dump(obj, **dump_kwargs)`` into ``path``, atomically (nothing is written if encoding fails)."""
    write_text(path, json.dumps(obj, **dump_kwargs))


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[str]:
    """A temporary folder that becomes ``path`` only if the block finishes (an old ``path`` is replaced)."""
    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=parent)
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would survive the rename
    try:
        yield tmp
        old = None
        if os.path.exists(path):
            old = tempfile.mkdtemp(prefix="." + os.path.basename(path) + ".", suffix=".old", dir=parent)
            os.rmdir(old)
            os.rename(path, old)
        os.rename(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
