"""Test setup: CPU backend, the XLA flag that makes MJX fast on CPU, headless GL."""

import os

from sva_jax import runtime  # imports no JAX

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["XLA_FLAGS"] = runtime.cpu_xla_flags(os.environ.get("XLA_FLAGS", ""))
os.environ.setdefault("MUJOCO_GL", "egl")
# One persistent compilation cache for the session: tests that build the same programs again (a resumed
# training run, a second evaluation) load them instead of compiling. A fresh folder, so nothing carries over.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    _cache = tempfile.mkdtemp(prefix="sva_jax_test_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)


import pytest

# The suite runs in two pytest-xdist workers (pyproject.toml: -n 2 --dist loadgroup). A file's tests stay in one
# worker, so its module fixtures (a trained run, a compiled env) are built once; files that share a session
# fixture are one group.
SHARED_FIXTURE_GROUPS = {"test_generate": "generated_tiny", "test_execution": "generated_tiny"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.path.stem
        item.add_marker(pytest.mark.xdist_group(SHARED_FIXTURE_GROUPS.get(module, module)))


GENERATED_HW = (16, 16)
GENERATED_MAX_STEPS = 120


@pytest.fixture(scope="session")
def tiny_physics_env():
    """The tiny suite's scene without a renderer (state observations only), shared by the tests that step it."""
    from sva_jax.sim import env as env_lib
    from sva_jax.suite import get_suite

    return env_lib.TabletopEnv(get_suite("tiny"), env_lib.EnvConfig(render=False))


def exit_code(main, argv) -> int:
    """A command's exit status: what ``main(argv)`` returns, or the code of the SystemExit it raises."""
    try:
        return main(argv) or 0
    except SystemExit as exit_:
        return exit_.code


def refused_in_one_line(main, argv, capsys) -> str:
    """``main(argv)`` exits 2 (returned or raised) with one ``error:`` line on stderr; that line."""
    capsys.readouterr()
    code = exit_code(main, argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: "), (code, err)
    return err[0]


def truncated_dataset(path: str) -> bytes:
    """A LIBERO-schema file cut to half its length (as a crash or a failed copy leaves it); returns its bytes."""
    from sva_jax.data import hdf5

    hdf5.write_episodes(path, [hdf5.synthetic_episode(12, (8, 8))], hdf5.DatasetAttrs("a task", "a_task"))
    with open(path, "rb") as f:
        data = f.read()[: os.path.getsize(path) // 2]
    with open(path, "wb") as f:
        f.write(data)
    return data


def write_manifest(folder: str, files: dict) -> None:
    """The generator's manifest in ``folder`` saying ``files`` ({name: "writing" | "done"})."""
    from sva_jax.data import generate

    generate._write_manifest(folder, files)


@pytest.fixture(scope="session")
def generated_tiny(tmp_path_factory):
    """The tiny suite generated once (3 demos per task: 2 train, 1 valid; 16x16; 120 steps), shared by the
    generator's tests and the execution tests. The folder is one an interrupted earlier run left: its manifest
    marks the first task's file as being written, and that file is truncated (the generator must redo it).

    Returns ``(cfg, report, stderr)``. batch=3: the expert fails one bowl demo, and the replacement round
    (3 worlds) reuses the compiled 3-world rollout instead of compiling a second shape.
    """
    import contextlib
    import io

    from sva_jax.data import generate
    from sva_jax.suite import get_suite

    out = str(tmp_path_factory.mktemp("generated_tiny"))
    first = generate.task_path(out, get_suite("tiny")[0].name)
    truncated_dataset(first)
    write_manifest(out, {os.path.basename(first): "writing"})
    cfg = generate.GenerateConfig(suite="tiny", demos=3, valid=1, out=out, image_size=GENERATED_HW[0], batch=3,
                                  max_steps=GENERATED_MAX_STEPS)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        report = generate.generate(cfg)
    return cfg, report, err.getvalue()
