"""The evaluator executes exactly what the training data means.

A policy that replays a demo's own recorded actions through the evaluation
harness must reproduce the demo: same success step, same end-effector path,
and at every replanning step it must be shown the same history frames and
history mask as the training window cut from that demo at that step. Also:
``--traces train`` on the eval CLI path, argument errors of
``python -m sva_jax.data.generate``, and ``sva_jax.runtime``.

One tiny dataset (6 tasks x 3 demos, 16x16; the session's, tests/conftest.py) is generated once and one MJX
replanning step is compiled for the replay.
"""

import dataclasses
import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sva_jax import runtime
from sva_jax.data import hdf5, loader, windows
from sva_jax.eval import EvalConfig, cli, harness
from sva_jax.eval import episodes as episodes_lib
from sva_jax.eval.policy import EvalPolicy
from sva_jax.suite import get_suite

HW = (16, 16)
TASKS = get_suite("tiny")
MAX_STEPS = 120
EXECUTE = 4  # replan every 4 steps; with stride 2 the harness renders every gcd(4, 2) = 2 steps into a ring of 2
SPEC = windows.WindowSpec(history=2, future=2, stride=2, chunk=8, image_hw=HW, trace_span="fixed")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def data_dir(generated_tiny):
    cfg, report, _ = generated_tiny
    assert (cfg.image_size, cfg.image_size) == HW and cfg.max_steps == MAX_STEPS
    assert all(report["tasks"][t.name]["kept"] == cfg.demos for t in TASKS)
    return cfg.out


def _demo_record(data_dir, episode):
    file, name = episode.trace_id.split(":")
    with hdf5.read_dataset(os.path.join(data_dir, file)) as ds:
        d = ds.demos[name]
        return {"file": os.path.join(data_dir, file), "demo": name, "T": d.num_samples,
                "actions": np.asarray(d.actions, np.float32), "ee_pixel": np.asarray(d.ee_pixel, np.float32),
                "state0": np.asarray(d.states[0], np.float64)}


@pytest.fixture(scope="module")
def replay(data_dir):
    """Each task's first train demo replayed through harness.evaluate; the policy inputs of every replan."""
    eps = episodes_lib.held_out_episodes(data_dir, TASKS, HW, per_task=1, repeats=1, split="train")
    demos = [_demo_record(data_dir, e) for e in eps]
    length = math.ceil(MAX_STEPS / EXECUTE) * EXECUTE + SPEC.chunk  # every slice plan can ask for
    table = jnp.asarray(np.stack([np.concatenate([d["actions"], np.repeat(d["actions"][-1:], length - d["T"], 0)])
                                  for d in demos]))
    seen = {}

    def record(t, step, history, mask, trace):
        seen[int(t)] = {"step": np.asarray(step), "history": np.asarray(history), "mask": np.asarray(mask),
                        "trace": np.asarray(trace)}

    def plan(env, carry, obs, key):
        (r,) = carry
        t = r * EXECUTE
        chunk = jax.lax.dynamic_slice_in_dim(table, t, SPEC.chunk, axis=1)  # actions[t : t + chunk]
        jax.debug.callback(record, t, obs.state.step, obs.history, obs.history_mask, obs.trace)
        return (r + 1,), chunk

    policy = EvalPolicy(name="replay", window=SPEC, uses_trace=True,
                        embed_language=lambda langs: np.zeros((len(langs), 1), np.float32),
                        init=lambda env, task_ids: (jnp.int32(0),), plan=plan,
                        control=lambda env, carry, state, action: (carry, action))
    cfg = EvalConfig(suite="tiny", videos_per_task=0, max_steps=MAX_STEPS, execute_steps=EXECUTE, progress=False)
    results = harness.evaluate(policy, eps, cfg)
    jax.effects_barrier()
    return {"episodes": eps, "demos": demos, "results": results, "seen": seen}


def _windows_and_inputs(replay):
    """(t, world, window, eval inputs) for every replan step inside each demo."""
    out = []
    for t, inputs in sorted(replay["seen"].items()):
        for b, d in enumerate(replay["demos"]):
            if t < d["T"]:
                out.append((t, b, d, inputs))
    return out


def _cut(d, t):
    with hdf5.read_dataset(d["file"]) as ds:
        return windows.cut_window(ds, d["demo"], t, SPEC, 0)


def _equal_pixels(history_float, window_uint8):
    """(H*W*h',) bool: the eval frame pixel (back to uint8) equals the training window's."""
    back = np.rint((history_float + 1.0) * 127.5).astype(np.int32)
    return (np.abs(back - window_uint8.astype(np.int32)).max(-1) == 0).ravel()


# ----------------------------------------------------------------------------- (1) replay through the harness


@pytest.mark.slow
def test_replayed_demo_succeeds_at_its_own_length_along_its_recorded_path(replay):
    results = replay["results"]
    assert [r.trace_id for r in results.episodes] == [e.trace_id for e in replay["episodes"]]
    assert sorted({r.task for r in results.episodes}) == sorted(t.name for t in TASKS)
    for r, d in zip(results.episodes, replay["demos"]):
        assert r.success, r.trace_id
        assert r.steps == d["T"], (r.trace_id, r.steps, d["T"])  # success at the demo's last step, not before
        assert r.path.shape == (d["T"] + 1, 2)
        # path[k] = EE pixel after k steps = the demo's observation before action k.
        np.testing.assert_allclose(r.path[: d["T"]], d["ee_pixel"], atol=0.05, err_msg=r.trace_id)
        np.testing.assert_allclose(r.trace, d["ee_pixel"], atol=1e-6)  # same size: the trace is the whole track
        assert r.trace_error < 0.05, (r.trace_id, r.trace_error)
    assert results.metrics["success"]["overall"]["successes"] == len(results.episodes)
    # The goal's joint at the end (metrics.json per episode): past its threshold in each drawer / knob task,
    # none for the pick-and-place ones.
    joint = {r.task: r.joint_values for r in results.episodes}
    assert joint["put_the_black_bowl_on_the_plate"] == () and joint["put_the_cube_in_the_basket"] == ()
    (opened,), (closed,) = joint["open_the_drawer_of_the_cabinet"], joint["close_the_drawer_of_the_cabinet"]
    (on,), (off,) = joint["turn_on_the_stove"], joint["turn_off_the_stove"]
    assert opened >= 0.10 and closed <= 0.02 and on >= 0.6 and off <= 0.15, joint
    assert results.episodes[0].to_json()["joint_values"] == list(results.episodes[0].joint_values)


@pytest.mark.slow
def test_harness_replans_every_execute_steps_until_the_last_world_is_done(replay):
    longest = max(d["T"] for d in replay["demos"])
    replans = math.ceil(longest / EXECUTE)
    assert replay["results"].timing["replans"] == replans  # stops once every world is done, not at MAX_STEPS
    assert sorted(replay["seen"]) == [EXECUTE * r for r in range(replans)]
    for t, b, d, inputs in _windows_and_inputs(replay):
        assert int(inputs["step"][b]) == t  # the planner sees the state of step t (the chunk starts there)


# ----------------------------------------------------------------------------- (2) policy inputs = training windows


@pytest.mark.slow
def test_eval_history_and_mask_match_the_training_window_at_each_replan(replay):
    rows = _windows_and_inputs(replay)
    assert len(rows) > len(replay["demos"]) * 5
    assert any(not inputs["mask"][b].all() for t, b, d, inputs in rows)  # the pre-start padding is exercised
    equal = []
    for t, b, d, inputs in rows:
        w = _cut(d, t)
        h = inputs["history"][b]
        assert h.shape == (SPEC.history, *HW, 3) and h.min() >= -1.0 and h.max() <= 1.0
        np.testing.assert_array_equal(inputs["mask"][b], w.history_mask, err_msg=f"{d['demo']} t={t}")
        mean_abs = float(np.abs(h - loader.images_to_float(w.history)).mean())
        assert mean_abs < 0.01, (d["file"], t, mean_abs)
        eq = _equal_pixels(h, w.history)
        assert eq.mean() >= 0.98, (d["file"], t, eq.mean())  # physics replay may flip a pixel or two late on
        equal.append(eq)
    assert np.concatenate(equal).mean() >= 0.995


@pytest.mark.slow
def test_history_comparison_would_catch_a_one_step_offset(replay):
    """Guard on the test above: at 16 px, frames one control step apart already differ beyond its tolerance."""
    for shift in (-1, 1):
        equal = []
        for t, b, d, inputs in _windows_and_inputs(replay):
            w = _cut(d, min(max(t + shift, 0), d["T"] - 1))
            equal.append(_equal_pixels(inputs["history"][b], w.history))
        assert np.concatenate(equal).mean() < 0.99, shift


@pytest.mark.slow
def test_eval_trace_is_the_whole_demo_track_rendered_as_training_renders_it(replay):
    """The eval trace = the training trace image of a window whose span is the whole episode."""
    images = []
    for d in replay["demos"]:
        # fixed span at t=0 with one history frame and T future frames 1 step apart = steps [0, T-1]
        whole = dataclasses.replace(SPEC, history=1, future=d["T"], stride=1)
        with hdf5.read_dataset(d["file"]) as ds:
            w = windows.cut_window(ds, d["demo"], 0, whole, 0)
        assert w.trace_span == (0, d["T"] - 1)
        images.append(loader.images_to_float(w.trace))
    assert len({img.tobytes() for img in images}) == len(images)  # every world has its own trace
    for t, inputs in replay["seen"].items():
        for b, expect in enumerate(images):
            np.testing.assert_allclose(inputs["trace"][b], expect, atol=1e-5, err_msg=f"world {b} t={t}")


# ----------------------------------------------------------------------------- (3) --traces train


@pytest.mark.slow
def test_traces_train_uses_the_training_demos_and_held_out_the_valid_ones(data_dir):
    assert episodes_lib.trace_set_name("train") == "train"
    assert episodes_lib.trace_set_name("held_out") == "held_out"
    assert episodes_lib.trace_set_name("some/dir/mine.json") == "mine"
    got = {}
    for traces_arg, split in (("train", "train"), ("held_out", "valid")):
        eps = cli.build_episodes(EvalConfig(traces=traces_arg, seeds=2, traces_per_task=1), "tiny", HW, data_dir)
        assert len(eps) == len(TASKS) * 2  # one demo per task from each split, two seeds each
        assert [e.repeat for e in eps] == [0, 1] * len(TASKS)
        for e in eps:
            file, name = e.trace_id.split(":")
            with hdf5.read_dataset(os.path.join(data_dir, file)) as ds:
                assert name in ds.split(split) and ds.info.task_name == e.task
                demo = ds.demos[name]
                np.testing.assert_array_equal(e.init_state, np.asarray(demo.states[0], np.float64))
                np.testing.assert_allclose(e.trace, demo.ee_pixel, atol=1e-6)
        got[traces_arg] = eps
    assert not {e.trace_id for e in got["train"]} & {e.trace_id for e in got["held_out"]}
    for a, b in zip(got["train"], got["held_out"]):
        assert a.task == b.task and not np.array_equal(a.init_state, b.init_state)


# ----------------------------------------------------------------------------- (4) generate CLI argument errors


def _quiet_env():
    env = dict(os.environ, JAX_PLATFORMS="cpu", SVA_JAX_CACHE="0")
    env["XLA_FLAGS"] = runtime.cpu_xla_flags(env.get("XLA_FLAGS", ""))
    return env


@pytest.mark.parametrize("args, names", [
    (["--demos", "3"], ["--valid", "--demos"]),  # default --valid 5 is not < 3
    (["--tasks", "no_such_task"], ["--tasks", "no_such_task"]),
])
def test_generate_cli_refuses_bad_arguments_with_one_error_line(tmp_path, args, names):
    out = tmp_path / "never"
    proc = subprocess.run([sys.executable, "-m", "sva_jax.data.generate", *args, "--out", str(out)],
                          capture_output=True, text=True, env=_quiet_env(), cwd=REPO, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "Failed to import" not in ln]
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert all(n in lines[0] for n in names), lines[0]
    assert "Traceback" not in proc.stderr
    assert not [ln for ln in proc.stdout.splitlines() if ln.strip() and "Failed to import" not in ln], proc.stdout
    assert not out.exists()


# ----------------------------------------------------------------------------- (5) runtime


def test_cpu_xla_flags_adds_the_fusion_flag_unless_set_either_way():
    assert runtime.cpu_xla_flags("") == "--xla_cpu_use_fusion_emitters=false"
    assert runtime.cpu_xla_flags("--xla_dump_to=/tmp/d") == "--xla_dump_to=/tmp/d --xla_cpu_use_fusion_emitters=false"
    assert runtime.cpu_xla_flags("--xla_cpu_use_fusion_emitters=true") == "--xla_cpu_use_fusion_emitters=true"
    assert runtime.cpu_xla_flags("--xla_cpu_use_fusion_emitters=false") == "--xla_cpu_use_fusion_emitters=false"


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    for var in ("JAX_COMPILATION_CACHE_DIR", "XDG_CACHE_HOME", "SVA_JAX_CACHE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setattr(runtime, "_accelerator_plugin", lambda: False)
    assert runtime.cache_dir() is None  # CPU-only install: off unless a folder is given
    monkeypatch.setattr(runtime, "_accelerator_plugin", lambda: True)
    assert runtime.cache_dir() == os.path.join(str(tmp_path / "home"), ".cache", "sva_jax", "jax")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert runtime.cache_dir() == os.path.join(str(tmp_path / "xdg"), "sva_jax", "jax")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "explicit"))
    assert runtime.cache_dir() == str(tmp_path / "explicit")  # wins over XDG_CACHE_HOME
    monkeypatch.setenv("SVA_JAX_CACHE", "1")
    assert runtime.cache_dir() == str(tmp_path / "explicit")
    monkeypatch.setenv("SVA_JAX_CACHE", "0")
    assert runtime.cache_dir() is None  # off, even with an explicit folder


def test_configure_sets_the_flag_and_the_cache_folder_before_jax_starts(tmp_path):
    code = ("import os, jax; from sva_jax import runtime; runtime.configure(); runtime.configure(); "
            "print(os.environ['XLA_FLAGS']); print(jax.config.jax_compilation_cache_dir)")
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_dump_to=/nonexistent",
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("SVA_JAX_CACHE", None)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    flags, folder = proc.stdout.splitlines()[-2:]
    assert flags == "--xla_dump_to=/nonexistent --xla_cpu_use_fusion_emitters=false"  # added once, idempotent
    assert folder == str(tmp_path / "cache")


def test_configure_leaves_xla_flags_alone_with_a_gpu_plugin(monkeypatch):
    """XLA builds shipped with GPU plugins may abort on the CPU option (jaxlib 0.11: 'Unknown flag in XLA_FLAGS')."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/nonexistent")
    monkeypatch.setenv("SVA_JAX_CACHE", "0")
    monkeypatch.setattr(runtime, "_accelerator_plugin", lambda: True)
    runtime.configure()
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/nonexistent"
    monkeypatch.setattr(runtime, "_accelerator_plugin", lambda: False)
    runtime.configure()
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/nonexistent --xla_cpu_use_fusion_emitters=false"


def test_configure_host_render_leaves_the_cpu_device_count_alone_where_it_must(monkeypatch):
    """Only where an accelerator plugin is installed and the user has not set the count: on a CPU-only install
    the CPU is the default backend (the trainer's mesh would see every device). Too late (JAX's backends are
    up, as in this process) it leaves the count alone rather than fail: the host renders on one device."""
    jax.devices()
    count = jax.config.jax_num_cpu_devices
    monkeypatch.setenv("SVA_JAX_CACHE", "0")
    attempts = []
    monkeypatch.setattr(runtime, "_host_devices", attempts.append)
    monkeypatch.setattr(runtime, "_accelerator_plugin", lambda: False)
    runtime.configure(host_render=True)
    monkeypatch.setattr(runtime, "_accelerator_plugin", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    runtime.configure(host_render=True)
    runtime.configure(host_render=False)
    assert attempts == []
    monkeypatch.setenv("XLA_FLAGS", "")
    runtime.configure(host_render=True)  # the one case it acts on
    assert attempts == [runtime.host_device_count()]
    monkeypatch.undo()
    runtime._host_devices(3)  # backends up: no error, nothing changed
    assert jax.config.jax_num_cpu_devices == count


def test_on_host_runs_fresh_computations_on_the_cpu_device_whatever_the_default():
    """runtime.on_host (the trainer's fresh parameters): inside it, jitted and eager computations land on the
    host's CPU device even where the process's default device is another one (a GPU on a GPU host; here a
    second CPU device stands in for it)."""
    code = ("import jax, jax.numpy as jnp\n"
            "from sva_jax import runtime\n"
            "d = jax.devices()\n"
            "jax.config.update('jax_default_device', d[1])\n"
            "a = jnp.zeros(3)\n"
            "with runtime.on_host():\n"
            "    k = jax.device_put(jax.random.PRNGKey(0), runtime.host_device())\n"
            "    b = jax.jit(lambda k: jax.random.normal(k, (3,)))(k)\n"
            "    c = jnp.ones(2) + 1\n"
            "print(a.devices() == {d[1]}, b.devices() == {d[0]}, c.devices() == {d[0]}, runtime.host_device() == d[0])\n")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", SVA_JAX_CACHE="0", PYTHONPATH=REPO)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["True"] * 4, out.stdout


def _session(env, *args, script="gpu_session.sh"):
    return subprocess.run(["bash", os.path.join(REPO, "experiments", script), *args], capture_output=True,
                          text=True, env=env, cwd=REPO, timeout=1500)


def test_gpu_session_script_trains_evaluates_and_resumes_on_the_tiny_preset(data_dir, tmp_path):
    """The one-GPU recipe's script end to end on CPU (tiny preset, the session's generated data): SVA's three
    stages, the held-out evaluation with a video per task, a rerun that redoes nothing, and the archive
    poll_session.sh brings back."""
    import shutil
    import tarfile

    root, out, data = tmp_path / "session", tmp_path / "out", str(tmp_path / "data")
    out.mkdir()
    shutil.copytree(data_dir, data)  # the generator finds every file complete and only writes its report
    env = dict(os.environ, PRESET="tiny", ROOT=str(root), DATA=data, DEMOS="3", VALID="1", IMAGE_SIZE="16",
               RENDER_DEVICE="auto", CPU_RENDER_FPS="1",  # the host's render rate measured, the CPU chosen
               MAX_EPISODE_STEPS=str(MAX_STEPS), MODELS="sva", EVAL_SETS="held_out", VIDEOS="1",
               TRAIN_FLAGS="--vae-stage.steps 2 --pretrain.steps 2 --finetune.steps 2",
               EVAL_FLAGS="--seeds 1 --max-steps 16 --windows 8", PYTHONPATH=REPO,
               PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    first = _session(env)
    assert first.returncode == 0, first.stdout + first.stderr[-3000:]
    assert "data: done" in first.stdout and "train sva: done" in first.stdout and "eval sva --traces held_out: done" in first.stdout
    assert "render device: cpu (the host CPU renders" in first.stdout, first.stdout
    assert "models: sva (concurrently; memory: sva 0.90)" in first.stdout  # one model: the whole 0.9 share
    metrics = json.load(open(root / "results" / "sva-held_out.json"))
    assert metrics["metrics"]["episodes"] == len(TASKS)  # one valid demo per task x --seeds 1 (EVAL_FLAGS)
    videos = sorted(os.listdir(root / "sva" / "eval" / "held_out" / "videos"))
    assert len(videos) == len(TASKS), videos  # VIDEOS=1: the first episode of each task
    logs = {p.name: p.read_text() for p in (root / "logs").iterdir()}
    again = _session(env)  # every step's output exists: nothing runs again
    assert again.returncode == 0 and "data:" not in again.stdout, again.stdout
    assert {p.name: p.read_text() for p in (root / "logs").iterdir()} == logs
    log = tmp_path / "gpu_session.log"  # where a device launch sends the session's lines (experiments/README.md)
    log.write_text(first.stdout)
    polled = _session(dict(env, OUT=str(out), LOG=str(log)), "1", script="poll_session.sh")
    assert polled.returncode == 0, polled.stderr
    names = tarfile.open(out / "session.tgz").getnames()
    assert "results/sva-held_out.json" in names and any(n.endswith(".mp4") for n in names), names
    assert not any("checkpoints" in n for n in names)
    fresh = _session(dict(env, OUT=str(tmp_path / "out2"), LOG=str(tmp_path / "absent.log")), "30",
                     script="poll_session.sh")  # a machine that never ran the session: refused at once, not polled
    assert fresh.returncode == 3 and fresh.stderr.startswith("error: ") and "absent.log" in fresh.stderr, fresh
    # The archive, unpacked, is what experiments.session_report turns into the committed JSON.
    unpacked = tmp_path / "unpacked"
    tarfile.open(out / "session.tgz").extractall(unpacked, filter="data")
    from experiments import session_report

    session_report.main([str(unpacked), "--machine", "cpu", "--command", "test", "--out", str(tmp_path / "r.json")])
    doc = json.load(open(tmp_path / "r.json"))
    assert set(doc["models"]["sva"]["stages"]) == {"vae", "pretrain", "finetune"}
    assert doc["session_elapsed"]["from"].startswith("start: PRESET=tiny")
    seconds = doc["session_elapsed"]["seconds"]
    assert list(seconds.values()) == sorted(seconds.values()) and "train sva: done" in seconds
    assert session_report.elapsed(["23:59:58 a", "00:00:03 b"])["seconds"] == {"a": 0, "b": 5}
    assert doc["models"]["sva"]["summary"]["held_out"]["episodes"] == len(TASKS)
    kept = doc["models"]["sva"]["open_loop_windows"]["held_out"]  # each window's own values, for pairing later
    assert len(kept["windows"]) == 8 and kept["digest"] == metrics["metrics"]["open_loop"]["window_selection"]["digest"]
    assert doc["models"]["sva"]["eval"]["held_out"]["config"]["render_device"] == "cpu"
    assert set(doc["generate"]["tasks"]) == {t.name for t in TASKS}  # the data's report came back with the results
    assert doc["render_check"][0]["device"] == "cpu" and doc["render_check"][0]["frames_per_s"] > 0  # and the render check


def test_vae_traces_session_script_scores_three_vae_stages_and_resumes(data_dir, tmp_path):
    """experiments/vae_traces_session.sh on CPU (tiny preset): the frames-only and the two trace-fraction vae
    stages side by side, scored by experiments.vae_traces; a rerun trains and scores nothing again."""
    import shutil

    root, data = tmp_path / "session", str(tmp_path / "data")
    shutil.copytree(data_dir, data)
    env = dict(os.environ, PRESET="tiny", ROOT=str(root), DATA=data, DEMOS="3", VALID="1", IMAGE_SIZE="16",
               MAX_EPISODE_STEPS=str(MAX_STEPS), STEPS="2", WINDOWS="4", PYTHONPATH=REPO,
               PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    first = _session(env, script="vae_traces_session.sh")
    assert first.returncode == 0 and "done (status 0)" in first.stdout, first.stdout + first.stderr[-3000:]
    rows = json.load(open(root / "results" / "vae_traces.json"))
    assert [(os.path.basename(r["run"]), r["trace_fraction"], r["vae_steps"]) for r in rows] == [
        ("frames800", 0.0, 2), ("trace800", 0.25, 2), ("trace1600", 0.25, 4)]
    assert all(r["valid_traces"] == 4 and 0.0 <= r["line_iou"] <= 1.0 for r in rows)
    assert sorted(p.name for p in (root / "results").glob("*.png")) == [
        f"{n}_vae_traces.png" for n in ("frames800", "trace1600", "trace800")]
    logs = {p.name: p.read_text() for p in (root / "logs").iterdir()}
    again = _session(env, script="vae_traces_session.sh")
    assert again.returncode == 0 and "data: done" not in again.stdout, again.stdout
    assert {p.name: p.read_text() for p in (root / "logs").iterdir()} == logs
