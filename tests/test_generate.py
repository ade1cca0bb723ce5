"""Expert demonstrations -> LIBERO-schema files, read back by the reader; data it did not write is kept."""

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import exit_code, truncated_dataset, write_manifest

from sva_jax import runtime
from sva_jax.data import generate, hdf5
from sva_jax.sim import camera as camera_lib
from sva_jax.suite import get_suite

TASKS = tuple(t.name for t in get_suite("tiny"))


@pytest.fixture(scope="module")
def generated(generated_tiny):
    """The session's tiny-suite generation (tests/conftest.py): 3 demos per task, the first task's file left
    truncated and marked as being written by an interrupted earlier run."""
    return generated_tiny


@pytest.mark.slow
def test_generated_files_follow_the_schema(generated):
    cfg, report, _ = generated
    assert report["demos"] == 3 * len(TASKS) and report["frames"] > 0
    assert generate.read_manifest(cfg.out) == {os.path.basename(generate.task_path(cfg.out, n)): "done" for n in TASKS}
    for name in TASKS:
        assert report["tasks"][name]["kept"] == 3
        path = generate.task_path(cfg.out, name)
        with hdf5.read_dataset(path, load_images=True) as ds:
            assert ds.info.task_name == name and ds.info.language
            assert ds.split("train") == ("demo_0", "demo_1") and ds.split("valid") == ("demo_2",)
            demo = ds.demos["demo_0"]
            T = demo.num_samples
            assert demo.actions.shape == (T, 7) and demo.images.shape == (T, cfg.image_size, cfg.image_size, 3)
            assert demo.images.dtype == np.uint8 and demo.images.std() > 3
            assert demo.dones[-1] == 1 and demo.rewards[-1] == 1.0 and demo.dones[:-1].sum() == 0
            # The stored EE pixel track is the camera projection of the stored EE positions.
            px, _ = camera_lib.project(ds.info.camera, demo.ee_pos)
            np.testing.assert_allclose(np.asarray(px), demo.ee_pixel, atol=1e-3)
            assert np.abs(demo.actions).max() <= 1.0 + 1e-6


@pytest.mark.slow
def test_rerun_skips_complete_files(generated):
    cfg, _, _ = generated
    mtimes = {n: os.path.getmtime(generate.task_path(cfg.out, n)) for n in TASKS}
    report = generate.generate(cfg)
    assert all(report["tasks"][n] == {"skipped": "complete file exists"} for n in TASKS)
    assert {n: os.path.getmtime(generate.task_path(cfg.out, n)) for n in TASKS} == mtimes


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="--valid"):
        generate.generate(generate.GenerateConfig(demos=2, valid=2, out=str(tmp_path)))
    with pytest.raises(ValueError, match="not in suite"):
        generate.generate(generate.GenerateConfig(demos=3, valid=1, out=str(tmp_path), tasks=("fly",)))


def test_unreadable_file_it_did_not_write_is_named_and_kept(tmp_path, capsys):
    out = str(tmp_path / "mine")
    os.makedirs(out)
    path = generate.task_path(out, TASKS[0])
    before = truncated_dataset(path)
    argv = ["--suite", "tiny", "--out", out, "--demos", "3", "--valid", "1", "--tasks", TASKS[0]]
    with pytest.raises(SystemExit) as exit_info:
        generate.main(argv)
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: ") and "not made by the generator" in lines[0]
    with open(path, "rb") as f:
        assert f.read() == before
    assert sorted(os.listdir(out)) == [os.path.basename(path)]  # nothing else written either


@pytest.mark.parametrize("entry, reason", [("done", "changed since"), (None, "does not list it")])
def test_unreadable_file_in_a_generated_folder_is_refused_unless_unfinished(tmp_path, entry, reason):
    out = str(tmp_path)
    path = generate.task_path(out, TASKS[0])
    truncated_dataset(path)
    write_manifest(out, {} if entry is None else {os.path.basename(path): entry})
    with pytest.raises(generate.DataFolderError, match=reason) as err:
        generate.pending(out, TASKS)
    assert str(err.value).startswith(f"{path}: ")
    write_manifest(out, {os.path.basename(path): "writing"})
    todo = generate.pending(out, TASKS)
    assert set(todo) == set(TASKS) and todo[TASKS[1]] is None and todo[TASKS[0]].startswith(f"{path}: ")


def test_unreadable_manifest_is_refused(tmp_path):
    with open(tmp_path / generate.MANIFEST, "w") as f:
        f.write("{not json")
    with pytest.raises(generate.DataFolderError, match=generate.MANIFEST):
        generate.pending(str(tmp_path), TASKS)


def test_trainer_refuses_an_unreadable_file_before_making_its_run_folder(tmp_path, capsys):
    from sva_jax.train.__main__ import main as train_main

    data = tmp_path / "data"
    data.mkdir()
    path = generate.task_path(str(data), TASKS[0])
    before = truncated_dataset(path)
    run_dir = tmp_path / "run"
    assert exit_code(train_main, ["--preset", "tiny", "--data.data-dir", str(data), "--run-dir", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert f"error: {path}: " in err and "it is not overwritten" in err
    with open(path, "rb") as f:
        assert f.read() == before
    assert not run_dir.exists()


def test_trainer_refuses_demos_generated_with_another_after_success(tmp_path, capsys):
    from sva_jax import config as config_lib
    from sva_jax.train.__main__ import main as train_main

    data = tmp_path / "data"
    data.mkdir()
    for name in TASKS:  # the generator's files, demos cut at their success (after_success 0)
        hdf5.write_episodes(generate.task_path(str(data), name), [hdf5.synthetic_episode(12, (16, 16))],
                            hdf5.DatasetAttrs(name, name, env_metadata={"suite": "tiny", "after_success": 0}))
    run_dir = tmp_path / "run"
    argv = ["--preset", "tiny", "--data.data-dir", str(data), "--run-dir", str(run_dir)]
    assert exit_code(train_main, [*argv, "--data.after-success", "16"]) == 2
    err = capsys.readouterr().err
    assert f"error: {generate.task_path(str(data), TASKS[0])}: env_args after_success is 0, but --data.after-success is 16" in err
    assert not run_dir.exists()
    assert exit_code(train_main, [*argv, "--data.after-success", "-1"]) == 2
    assert "--data.after-success must be >= 0" in capsys.readouterr().err
    # Generated into its own default folder, beside the folder of demos cut at the success.
    d = config_lib.DataConfig(image_size=16, demos=3)
    assert d.resolved_dir() == "data/tiny-16px-3demos"
    assert dataclasses.replace(d, after_success=16).resolved_dir() == "data/tiny-16px-3demos-after16"


@pytest.mark.slow
def test_its_own_unfinished_file_is_generated_again_with_a_message(generated):
    cfg, report, err = generated
    path = generate.task_path(cfg.out, TASKS[0])
    assert f"{path}: unfinished output of an earlier generator run ({path}: not a readable HDF5 file" in err
    assert report["tasks"][TASKS[0]]["regenerated"].startswith(f"{path}: ")
    assert "regenerated" not in report["tasks"][TASKS[1]]  # it had no file
    assert generate.is_complete(path)


# ----------------------------------------------------------------------------- one render program for the session

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HW = (16, 16)


def test_generator_and_evaluator_render_through_one_frame_renderer():
    """Same scene, size and shadows: the generator's env and the evaluator's share one jitted render program."""
    from sva_jax.eval import harness
    from sva_jax.sim import render as render_lib
    from sva_jax.suite import scenes

    tasks = get_suite("tiny")
    cfg = generate.GenerateConfig(suite="tiny", image_size=HW[0])
    for scene_tasks in scenes(tasks).values():
        ours = generate.demo_env(scene_tasks, cfg).frame_renderer()
        theirs = harness.scene_env(tuple(scene_tasks), HW, True).frame_renderer()
        assert ours is theirs and ours.program is theirs.program
        assert isinstance(ours, render_lib.FrameRenderer) and ours.image_shape == (*HW, 3)
    other = harness.scene_env(tuple(tasks), HW, False).frame_renderer()  # no shadows: another program
    assert other is not ours


def test_render_device_cpu_reaches_the_frame_renderer_and_renders_the_same_frames(monkeypatch):
    """--render-device cpu (generator and evaluator) pins the frame program to the host CPU: on a CPU-only
    machine that is the default's one program; pinned (as on a GPU machine), the same frames; others refused."""
    from sva_jax.eval import harness
    from sva_jax.sim import render as render_lib
    from sva_jax.suite import scenes

    (scene_tasks,) = scenes(get_suite("tiny")).values()
    env = generate.demo_env(scene_tasks, generate.GenerateConfig(suite="tiny", image_size=HW[0], render_device="cpu"))
    assert env.config.render_device == "cpu"
    default = harness.scene_env(tuple(scene_tasks), HW, True).frame_renderer()
    assert env.frame_renderer() is harness.scene_env(tuple(scene_tasks), HW, True, "cpu").frame_renderer() is default
    assert default.devices is None

    ids = [i % len(scene_tasks) for i in range(3)]  # fewer worlds than a chunk: the padded path
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 3), env.task_batch(ids))
    poses = render_lib.Poses.from_data(state.data)
    monkeypatch.setattr(render_lib, "_platform", lambda device: "cpu" if device == "cpu" else None)
    pinned = render_lib.FrameRenderer(env.renderer, device="cpu")
    assert pinned.devices == tuple(jax.devices("cpu")) and pinned.chunk == render_lib.FRAME_CHUNK["cpu"]
    np.testing.assert_array_equal(pinned.render(poses), default.render(poses))
    monkeypatch.undo()
    with pytest.raises(ValueError, match="render device must be 'default' or 'cpu', got 'tpu'"):
        render_lib.FrameRenderer(env.renderer, device="tpu")


_HOST_RENDER = """
import numpy as np
from sva_jax import runtime
runtime._accelerator_plugin = lambda: True  # as on a GPU machine: configure gives the CPU one device per core
cores = runtime.host_device_count
runtime.host_device_count = lambda: max(2, cores())  # two at least, whatever the test machine has
runtime.configure(host_render=True)
import jax
from sva_jax.data import generate
from sva_jax.sim import render as render_lib
from sva_jax.suite import get_suite, scenes
assert len(jax.local_devices(backend="cpu")) == runtime.host_device_count(), jax.local_devices(backend="cpu")
(tasks,) = scenes(get_suite("tiny")).values()
env = generate.demo_env(tasks, generate.GenerateConfig(suite="tiny", image_size=16))
ids = [i % len(tasks) for i in range(11)]
state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 11), env.task_batch(ids))
poses = render_lib.Poses.from_data(state.data)
default = render_lib.FrameRenderer(env.renderer)  # the default backend's first device alone
render_lib._platform = lambda device: "cpu" if device == "cpu" else None  # pinned, as on a GPU machine
spread = render_lib.FrameRenderer(env.renderer, device="cpu")
n = len(spread.devices)
assert spread.chunk % n == 0 and spread.chunk >= render_lib.FRAME_CHUNK["cpu"], (spread.chunk, n)
a, b = spread.render(poses), default.render(poses)
(arg,), _ = spread._executable.input_shardings  # each device gets its share of the chunk's frames
for sh, spec in zip(jax.tree.leaves(arg), jax.tree.leaves(spread._spec)):
    assert len(sh.device_set) == n and sh.shard_shape(spec.shape)[0] == spread.chunk // n, (sh, spec.shape)
assert a.shape == (11, 16, 16, 3) and a.any()
np.testing.assert_array_equal(a, b)
print("devices", n, "chunk", spread.chunk)
"""


def test_host_render_spreads_frames_over_one_cpu_device_per_core_with_the_same_frames():
    """--render-device cpu on a GPU machine: runtime.configure(host_render=True) gives JAX's CPU one device per
    core and the frame program splits each chunk over all of them (11 frames: a padded chunk), frame for frame
    what one device renders."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", SVA_JAX_CACHE="0", PYTHONPATH=REPO)
    env["XLA_FLAGS"] = runtime.cpu_xla_flags(env.get("XLA_FLAGS", ""))  # configure skips it "on a GPU machine"
    proc = subprocess.run([sys.executable, "-c", _HOST_RENDER], capture_output=True, text=True, env=env, cwd=REPO,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert int(proc.stdout.split()[-3]) >= 2


_COMPILE_RENDER = """
import sys
from sva_jax import runtime
runtime.configure()
import jax
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # at 16 px the CPU may compile it in < 1 s
from sva_jax.data import generate
from sva_jax.eval import harness
from sva_jax.suite import get_suite, scenes
(tasks,) = scenes(get_suite("tiny")).values()
if sys.argv[1] == "generator":
    env = generate.demo_env(tasks, generate.GenerateConfig(suite="tiny", image_size=16))
else:
    env = harness.scene_env(tuple(tasks), (16, 16), True)
env.frame_renderer().compile()
"""


def test_evaluator_loads_the_generators_render_program_from_the_persistent_cache(tmp_path):
    """Across processes (a session's data generation, then its evaluation) the render program is one cache entry."""
    cache = tmp_path / "cache"

    def compile_in_a_new_process(who):
        env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache),
                   JAX_LOG_COMPILES="1", PYTHONPATH=REPO)
        env.pop("SVA_JAX_CACHE", None)
        proc = subprocess.run([sys.executable, "-c", _COMPILE_RENDER, who], capture_output=True, text=True, env=env,
                              cwd=REPO, timeout=600)
        assert proc.returncode == 0, proc.stderr
        return proc.stderr

    renders = lambda: sorted(p.name for p in cache.iterdir() if p.name.startswith("jit_render_frames-"))
    compile_in_a_new_process("generator")
    assert len(renders()) == 1
    log = compile_in_a_new_process("evaluator")
    assert "Persistent compilation cache hit for 'jit_render_frames'" in log
    assert len(renders()) == 1  # loaded, not compiled into a second entry


def test_replacement_rounds_keep_the_first_rounds_rollout_shape():
    # The recipe's case: 300 worlds in calls of 256, then 3 replacements run padded to 256, not as a 3-world
    # rollout (a second compile).
    shape, first = generate.world_chunks(list(range(300)), 256, None)
    assert shape == 256 and [len(p) for _, p in first] == [256, 256] and [len(i) for i, _ in first] == [256, 44]
    assert first[1][1][44:] == [299] * 212  # padding repeats the last world; its episodes are never kept
    shape, retry = generate.world_chunks([7, 8, 9], 256, shape)
    assert shape == 256 and len(retry) == 1 and retry[0][0] == [7, 8, 9] and len(retry[0][1]) == 256
    # A first round smaller than the batch sets the shape; a larger replacement round is cut to it.
    shape, small = generate.world_chunks(list(range(12)), 256, None)
    assert shape == 12 and [len(p) for _, p in small] == [12]
    _, more = generate.world_chunks(list(range(18)), 256, shape)
    assert [len(i) for i, _ in more] == [12, 6] and all(len(p) == 12 for _, p in more)
