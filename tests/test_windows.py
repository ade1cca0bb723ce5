"""Training windows, action normalization, the actionless guarantee, and the batched loader."""

import dataclasses
import json
import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sva_jax.data import hdf5, loader, windows

HW = (32, 32)


def _robot_file(path, count=4, length=40, seed=0, language="stack the blocks"):
    episodes = [hdf5.synthetic_episode(length + 3 * i, HW, seed=seed + i) for i in range(count)]
    hdf5.write_episodes(path, episodes, hdf5.DatasetAttrs(language, "robot_task"),
                        masks={"train": list(range(count - 1)), "valid": [count - 1]})
    return str(path), episodes


def _poisoned_actionless_file(path, length=30, with_actions=True):
    """An actionless file whose actions key, if anything read it, would fail or show up."""
    episodes = [hdf5.synthetic_episode(length, HW, seed=50 + i) for i in range(2)]
    for ep in episodes:
        ep.actions = None
    hdf5.write_episodes(path, episodes, hdf5.DatasetAttrs("watch the video", "video_task", actionless=True))
    if with_actions:
        with h5py.File(path, "a") as f:
            for name in ("demo_0", "demo_1"):
                f[f"data/{name}/actions"] = np.full((length, 5), 1e9)  # wrong shape and absurd values
    return str(path)


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    return _robot_file(tmp_path_factory.mktemp("robot") / "robot.hdf5")


def test_window_shapes_frames_and_action_padding(robot):
    path, episodes = robot
    spec = windows.WindowSpec()
    with hdf5.read_dataset(path) as ds:
        w = windows.cut_window(ds, "demo_0", 10, spec, rng=0)
        assert w.history.shape == (4, 32, 32, 3) and w.future.shape == (4, 32, 32, 3)
        assert w.history.dtype == np.uint8 and w.trace.shape == (32, 32, 3) and w.trace.dtype == np.uint8
        assert w.actions.shape == (16, 7) and w.actions.dtype == np.float32
        # red = frame index: history t-12 (clamped to 0), t-8, t-4, t; future t+4 .. t+16
        assert w.history[:, 5, 5, 0].tolist() == [0, 2, 6, 10] and w.history_mask.tolist() == [False, True, True, True]
        assert w.future[:, 5, 5, 0].tolist() == [14, 18, 22, 26] and w.future_mask.all()
        np.testing.assert_array_equal(w.actions, episodes[0].actions[10:26])  # raw without stats
        assert w.has_actions and w.action_mask.all() and w.language == "stack the blocks"

        end = windows.cut_window(ds, "demo_0", 35, spec, rng=0)  # T = 40: runs past the end
        assert end.future[:, 5, 5, 0].tolist() == [39, 39, 39, 39]
        assert end.future_mask.tolist() == [True, False, False, False]
        assert end.action_mask.tolist() == [True] * 5 + [False] * 11
        np.testing.assert_array_equal(end.actions[:5], episodes[0].actions[35:40])
        # past the end the last action repeats (the default) ...
        np.testing.assert_array_equal(end.actions[5:], np.repeat(episodes[0].actions[39:40], 11, axis=0))
        # ... or the robot holds still: no pose delta, the last gripper command
        last = episodes[0].actions[39]
        assert np.abs(last[:6]).max() > 0  # the synthetic demo ends mid-motion, as the expert's do
        hold = windows.cut_window(ds, "demo_0", 35, windows.WindowSpec(action_pad="hold"), rng=0)
        np.testing.assert_array_equal(hold.actions[:5], end.actions[:5])
        np.testing.assert_array_equal(hold.actions[5:, :6], 0.0)
        np.testing.assert_array_equal(hold.actions[5:, 6], last[6])
        assert hold.action_mask.tolist() == end.action_mask.tolist()
    with pytest.raises(ValueError, match="action_pad"):
        windows.WindowSpec(action_pad="zero")
    anchors = windows.anchors(40, windows.WindowSpec(pad_start=False, pad_end=False))
    assert anchors[0] == 12 and anchors[-1] == 40 - 1 - 16
    assert len(windows.anchors(40, spec)) == 40


def test_window_trace_spans_follow_the_mode(robot):
    path, _ = robot
    with hdf5.read_dataset(path) as ds:
        spans = [windows.cut_window(ds, "demo_1", 20, windows.WindowSpec(), rng=i).trace_span for i in range(30)]
        starts, ends = np.array(spans).T
        assert starts.min() >= 0 and starts.max() <= 8 and ends.min() >= 36 and ends.max() <= 42
        assert len(set(spans)) > 5
        fixed = windows.cut_window(ds, "demo_1", 20, windows.WindowSpec(trace_span="fixed"), rng=0)
        assert fixed.trace_span == (8, 36)
        assert fixed.trace[..., 0].max() == 255 and fixed.trace[..., 1:].max() == 0
        again = windows.cut_window(ds, "demo_1", 20, windows.WindowSpec(), rng=7)
        assert again.trace_span == windows.cut_window(ds, "demo_1", 20, windows.WindowSpec(), rng=7).trace_span
        resized = windows.cut_window(ds, "demo_1", 20, windows.WindowSpec(image_hw=(16, 16)), rng=0)
        assert resized.history.shape == (4, 16, 16, 3) and resized.trace.shape == (16, 16, 3)


def test_action_stats_normalize_round_trip_and_json(robot, tmp_path):
    path, episodes = robot
    with hdf5.read_dataset(path) as ds:
        stats = windows.ActionStats.from_datasets([ds])
    train = np.concatenate([ep.actions for ep in episodes[:3]])  # mask/train = demos 0..2
    np.testing.assert_allclose(stats.minimum, train.min(0)) and np.testing.assert_allclose(stats.maximum, train.max(0))
    assert stats.count == len(train)
    normalized = stats.normalize(train)
    assert normalized.min() == pytest.approx(-1.0, abs=1e-6) and normalized.max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(stats.unnormalize(normalized), train, atol=1e-6)
    jitted = jax.jit(stats.normalize)(jnp.asarray(train))  # the same arithmetic on device
    np.testing.assert_allclose(np.asarray(jitted), normalized, atol=1e-6)

    flat = windows.ActionStats.compute([np.array([[0.0, 2.0], [1.0, 2.0]])])
    np.testing.assert_allclose(flat.normalize(np.array([[0.5, 2.0]])), [[0.0, 0.0]])
    np.testing.assert_allclose(flat.unnormalize(np.array([[0.0, 0.3]])), [[0.5, 2.0]])

    target = windows.stats_path(path)
    assert target.endswith("robot.action_stats.json")
    json_path = tmp_path / "stats.json"
    stats.save(json_path)
    loaded = windows.ActionStats.load(json_path)
    np.testing.assert_array_equal(loaded.minimum, stats.minimum)
    np.testing.assert_array_equal(loaded.maximum, stats.maximum)
    json_path.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="stats.json: format"):
        windows.ActionStats.load(json_path)


def test_no_actions_ever_come_from_an_actionless_split(robot, tmp_path, monkeypatch):
    robot_path, _ = robot
    poisoned = _poisoned_actionless_file(tmp_path / "video_poisoned.hdf5")
    absent = _poisoned_actionless_file(tmp_path / "video_absent.hdf5", with_actions=False)
    read_keys = []
    real_getitem = h5py.Group.__getitem__

    def spying_getitem(self, name):
        item = real_getitem(self, name)
        read_keys.append((self.file.filename, getattr(item, "name", str(name))))
        return item

    monkeypatch.setattr(h5py.Group, "__getitem__", spying_getitem)
    sources = [loader.Source(robot_path), loader.Source(poisoned, weight=60), loader.Source(absent, weight=60)]
    with loader.Loader(sources, batch_size=16, seed=3, prefetch=0) as it:
        batches = [next(it) for _ in range(4)]
    actions = np.concatenate([b["actions"] for b in batches])
    has = np.concatenate([b["has_actions"] for b in batches])
    mask = np.concatenate([b["action_mask"] for b in batches])
    source = np.concatenate([b["source_id"] for b in batches])
    assert (~has).sum() > 10 and has.sum() > 0
    assert np.all(actions[~has] == 0.0) and not mask[~has].any()
    np.testing.assert_array_equal(has, source == 0)
    assert np.abs(actions[has]).max() <= 1.0 + 1e-6 and np.abs(actions[has]).sum() > 0  # normalized robot actions
    touched = {key for file, key in read_keys if file in (poisoned, absent)}
    assert touched and not any(key.endswith("/actions") for key in touched)


def test_loader_batches_have_fixed_shapes_and_float_images(robot):
    path, _ = robot
    with loader.Loader([loader.Source(path)], batch_size=5, seed=0) as it:
        batch = next(it)
        assert it.languages == ("stack the blocks",)
    assert batch["history"].shape == (5, 4, 32, 32, 3) and batch["history"].dtype == np.float32
    assert batch["future"].shape == (5, 4, 32, 32, 3) and batch["trace"].shape == (5, 32, 32, 3)
    assert batch["history"].min() >= -1.0 and batch["history"].max() <= 1.0
    assert batch["trace"].min() == -1.0 and batch["trace"].max() == pytest.approx(1.0)
    assert batch["actions"].shape == (5, 16, 7) and batch["action_mask"].shape == (5, 16)
    assert batch["language_id"].dtype == np.int32 and batch["trace_span"].shape == (5, 2)
    with loader.Loader([loader.Source(path)], batch_size=5, seed=0, float_images=False) as it:
        raw = next(it)
    assert raw["history"].dtype == np.uint8
    np.testing.assert_allclose(loader.images_to_float(raw["history"]), batch["history"])
    with pytest.raises(ValueError, match="no episode long enough"):
        loader.Loader([loader.Source(path, split="valid")], spec=windows.WindowSpec(pad_end=False, chunk=90))


def test_loader_reads_only_the_frames_asked_for_and_the_step_converts_uint8(robot):
    path, _ = robot
    with loader.Loader([loader.Source(path)], batch_size=5, seed=0, float_images=False) as it:
        full = next(it)
    with loader.Loader([loader.Source(path)], batch_size=5, seed=0, float_images=False, frames_read=(2, 1)) as it:
        part = next(it)
    # The same windows (anchor, trace, actions); only the last 2 history and the first future frame.
    np.testing.assert_array_equal(part["history"], full["history"][:, -2:])
    np.testing.assert_array_equal(part["history_mask"], full["history_mask"][:, -2:])
    np.testing.assert_array_equal(part["future"], full["future"][:, :1])
    np.testing.assert_array_equal(part["future_mask"], full["future_mask"][:, :1])
    for key in ("trace", "actions", "action_mask", "t", "trace_span"):
        np.testing.assert_array_equal(part[key], full[key])
    with loader.Loader([loader.Source(path)], batch_size=5, seed=0, float_images=False, frames_read=(1, 0)) as it:
        assert next(it)["future"].shape == (5, 0, 32, 32, 3)
    with loader.Loader([loader.Source(path)], batch_size=5, seed=0, prefetch=0, frames_read=(0, 1)) as it:
        with pytest.raises(ValueError, match="frames_read=\\(0, 1\\)"):
            next(it)
    # The train step's conversion: every uint8 array as images_to_float, the rest untouched.
    floats = loader.batch_images_to_float(full)
    np.testing.assert_array_equal(floats["trace"], loader.images_to_float(full["trace"]))
    assert floats["history"].dtype == np.float32 and floats["actions"] is full["actions"]
    assert floats["has_actions"].dtype == bool


def _same(a, b):
    return all(np.array_equal(a[k], b[k]) for k in a)


def test_loader_is_deterministic_and_mixes_by_weight(robot, tmp_path):
    path, _ = robot
    other, _ = _robot_file(tmp_path / "other.hdf5", count=2, length=30, seed=20, language="open the drawer")
    sources = [loader.Source(path, weight=3.0), loader.Source(other, weight=1.0)]
    runs = []
    for workers, prefetch in ((1, 0), (2, 3)):
        with loader.Loader(sources, batch_size=6, seed=11, num_workers=workers, prefetch=prefetch) as it:
            runs.append([next(it) for _ in range(3)])
    assert all(_same(a, b) for a, b in zip(*runs))
    with loader.Loader(sources, batch_size=6, seed=12, prefetch=0) as it:
        assert not _same(next(it), runs[0][0])
        counts = np.bincount(it._epoch(0)[0], minlength=2)
        assert counts[0] == pytest.approx(3 * counts[1], abs=2)


def test_loader_resumes_exactly_from_its_state(robot):
    path, _ = robot
    with loader.Loader([loader.Source(path)], batch_size=7, seed=5, prefetch=2) as it:
        epoch_size = it.epoch_size  # 3 train demos: 40 + 43 + 46 anchors
        for _ in range(20):  # 140 windows: past the first epoch boundary
            next(it)
        state = json.loads(json.dumps(it.get_state()))
        expected = [next(it) for _ in range(2)]
    assert state == {"seed": 5, "epoch": 140 // epoch_size, "position": 140 % epoch_size, "epoch_size": epoch_size}
    with loader.Loader([loader.Source(path)], batch_size=7, seed=0, prefetch=2, num_workers=2) as resumed:
        next(resumed)  # a restored loader may have run ahead; set_state rewinds it
        resumed.set_state(state)
        assert all(_same(next(resumed), e) for e in expected)
        with pytest.raises(ValueError, match="data or window spec changed"):
            resumed.set_state({**state, "epoch_size": epoch_size + 1})


def test_worker_processes_give_the_threads_batches_and_resume_alike(robot, tmp_path):
    path, _ = robot
    other, _ = _robot_file(tmp_path / "other.hdf5", count=2, length=30, seed=21, language="open the drawer")
    sources = [loader.Source(path), loader.Source(other, weight=1.0)]
    rng = np.random.default_rng(0)
    with loader.Loader(sources, prefetch=0) as probe:  # a latent table per source: (T, 2, 2, 4) per demo
        tables = [{name: rng.normal(size=(d.demos[name].num_samples, 2, 2, 4)).astype(np.float32)
                   for name in d.demos} for d in probe._datasets]
    kwargs = dict(batch_size=6, seed=4, frame_latents=tables, float_images=False)
    with loader.Loader(sources, num_workers=2, prefetch=3, **kwargs) as threads, \
            loader.Loader(sources, num_workers=2, prefetch=3, processes=True, **kwargs) as procs:
        files = [h[0] for h in procs._shared.handles]
        assert len(files) == 2 and all(os.path.exists(f) for f in files)
        assert all(_same(next(threads), next(procs)) for _ in range(4))
        state = threads.get_state()
        assert procs.get_state() == state
        expected = [next(threads) for _ in range(2)]
        procs.set_state({**state, "seed": 9})  # another seed: the workers follow it
        with loader.Loader(sources, prefetch=0, **{**kwargs, "seed": 9}) as fresh:
            fresh.set_state({**state, "seed": 9})
            assert _same(next(procs), next(fresh))
        procs.set_state(state)
        assert all(_same(next(procs), e) for e in expected)
    assert not any(os.path.exists(f) for f in files)  # close deleted the shared tables
    with pytest.raises(ValueError, match="differ in dtype or frame shape"):
        loader.SharedTables([{"a": np.zeros((3, 2)), "b": np.zeros((3, 4))}])


def test_throughput_measurement(robot):
    path, _ = robot
    with loader.Loader([loader.Source(path)], batch_size=4, seed=0) as it:
        result = loader.measure_throughput(it, num_batches=3, warmup=1)
    assert result["windows"] == 12 and result["windows_per_s"] > 0


def test_proprio_is_the_current_steps_state_normalized_over_the_train_split(robot, tmp_path):
    path, episodes = robot
    spec = windows.WindowSpec(history=2, future=2, stride=2, chunk=8, proprio=("gripper_states", "ee_pos"))
    assert spec.proprio_dim == 5 and windows.WindowSpec().proprio_dim == 0
    with hdf5.read_dataset(path) as ds:
        raw = windows.cut_window(ds, "demo_1", 7, spec, rng=[0])
        # the keys in the spec's order, at the anchor step (the current frame), in the file's units
        np.testing.assert_allclose(raw.proprio, np.concatenate([episodes[1].gripper_states[7], episodes[1].ee_pos[7]]),
                                   rtol=1e-6)
        stats = windows.proprio_stats([ds], spec.proprio, split="train")
        train = np.concatenate([np.concatenate([e.gripper_states, e.ee_pos], 1) for e in episodes[:-1]])
        np.testing.assert_allclose(stats.minimum, train.min(0), rtol=1e-6)
        np.testing.assert_allclose(stats.maximum, train.max(0), rtol=1e-6)
        normed = windows.cut_window(ds, "demo_1", 7, spec, rng=[0], proprio_stats=stats)
        np.testing.assert_allclose(stats.unnormalize(normed.proprio), raw.proprio, rtol=1e-5, atol=1e-6)
        assert np.abs(normed.proprio).max() <= 1.0 + 1e-6  # a train demo's state lies inside the train range
    with loader.Loader([loader.Source(path)], spec, batch_size=3, prefetch=0) as ld:  # stats from the train split
        batch = ld.batch_at({"epoch": 0, "position": 0})
        np.testing.assert_allclose(ld.proprio_stats.maximum, stats.maximum)
    assert batch["proprio"].shape == (3, 5) and batch["proprio"].dtype == np.float32
    with loader.Loader([loader.Source(path)], dataclasses.replace(spec, proprio=()), batch_size=3, prefetch=0) as ld:
        assert "proprio" not in ld.batch_at({"epoch": 0, "position": 0}) and ld.proprio_stats is None
    with pytest.raises(ValueError, match="proprio must be distinct keys of"):
        windows.WindowSpec(proprio=("ee_pos", "qvel"))


def test_proprio_of_a_file_without_the_key_is_refused_by_name_and_video_gets_zeros(tmp_path):
    ep = hdf5.synthetic_episode(20, HW)
    ep.gripper_states = None
    path = str(tmp_path / "no_gripper.hdf5")
    hdf5.write_episodes(path, [ep], hdf5.DatasetAttrs("a task", "a_task"))
    spec = windows.WindowSpec(history=2, future=2, stride=2, chunk=8, proprio=("ee_pos", "gripper_states"))
    with hdf5.read_dataset(path) as ds:
        with pytest.raises(ValueError, match=r"no_gripper.hdf5: data/demo_0/obs/gripper_states: missing"):
            windows.cut_window(ds, "demo_0", 4, spec, rng=[0])
    video = _poisoned_actionless_file(tmp_path / "video.hdf5")
    with hdf5.read_dataset(video) as ds:  # another embodiment's video has no robot state: the middle of the range
        np.testing.assert_array_equal(windows.cut_window(ds, "demo_0", 4, spec, rng=[0]).proprio, np.zeros(5))
