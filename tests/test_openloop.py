"""Open-loop metrics per window with bootstrap intervals, and the choice of held-out windows.

A stand-in policy (test_eval's) on two tasks' held-out demos written here
(no simulator): moving frames and random actions, so every window has its
own action MSE, PSNR and SSIM.
"""

import json
import os

import numpy as np
import pytest
from test_eval import _stand_in_bundle
from test_experiments import fake_results

from sva_jax import metrics as metrics_lib
from sva_jax.data import hdf5
from sva_jax.data.windows import ActionStats
from sva_jax.eval import openloop, outputs
from sva_jax.metrics import FVD_SURROGATE_NAME

STEPS = 24
DATA_HW = (32, 32)


def _write_demos(data_dir: str) -> list[str]:
    """Two tasks, demo_0 train and demo_1 valid each: frames that brighten and shift over time, random actions."""
    rng = np.random.default_rng(1)
    paths = []
    for k, task in enumerate(("task_a", "task_b")):
        eps = []
        for _ in range(2):
            base = rng.integers(0, 200, (*DATA_HW, 3))
            images = np.stack([np.roll(base, 2 * t, axis=1) + 2 * t for t in range(STEPS)]).clip(0, 255).astype(np.uint8)
            s = np.linspace(0, 1, STEPS)[:, None]
            ee_pixel = (np.array([4.0, 6.0]) + s * np.array([20.0, 18.0 - 4 * k])).astype(np.float32)
            eps.append(hdf5.DemoArrays(images=images, ee_pixel=ee_pixel,
                                       actions=rng.uniform(-1, 1, (STEPS, 7)).astype(np.float32)))
        path = os.path.join(data_dir, f"{task}_demo.hdf5")
        hdf5.write_episodes(path, eps, hdf5.DatasetAttrs(language=task.replace("_", " "), task_name=task),
                            masks={"train": [0], "valid": [1]})
        paths.append(path)
    return paths


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    root = tmp_path_factory.mktemp("openloop")
    paths = _write_demos(str(root))
    stats = ActionStats.from_datasets([hdf5.read_dataset(p) for p in paths])
    return paths, _stand_in_bundle(str(root), str(root), stats)


# ----------------------------------------------------------------------------- the bootstrap


def test_bootstrap_interval_contains_the_mean_narrows_and_is_seeded():
    rng = np.random.default_rng(0)
    few, many = rng.normal(1.0, 0.5, 20), rng.normal(1.0, 0.5, 2000)
    for x in (few, many):
        lo, hi = metrics_lib.bootstrap_ci(x)
        assert lo < x.mean() < hi
    width = lambda ci: ci[1] - ci[0]
    assert width(metrics_lib.bootstrap_ci(many)) < width(metrics_lib.bootstrap_ci(few)) / 5  # ~ 1/sqrt(n)
    assert metrics_lib.bootstrap_ci(few, seed=3) == metrics_lib.bootstrap_ci(few, seed=3)
    assert metrics_lib.bootstrap_ci(few, seed=3) != metrics_lib.bootstrap_ci(few, seed=4)
    # one window (or one left after dropping what carries nothing): no interval, not a zero-width one
    assert metrics_lib.bootstrap_ci([0.7]) is None
    assert metrics_lib.bootstrap_ci([0.7, float("nan"), None]) is None
    assert metrics_lib.bootstrap_ci([0.7, 5.0], weights=[3, 0]) is None
    assert metrics_lib.bootstrap_ci([0.7, 0.7, 0.7]) == pytest.approx((0.7, 0.7))  # equal values: zero width is the data's
    # weighted: the pooled mean of the resampled windows
    v, w = np.array([1.0, 2.0, 4.0, 8.0]), np.array([1, 1, 1, 5])
    assert metrics_lib.weighted_mean(v, w) == pytest.approx((1 + 2 + 4 + 40) / 8)
    lo, hi = metrics_lib.bootstrap_ci(v, w)
    assert lo < metrics_lib.weighted_mean(v, w) < hi and hi > metrics_lib.bootstrap_ci(v)[1]


def test_the_runner_uses_the_metrics_bootstrap():
    from experiments import runner

    assert runner.bootstrap_ci is metrics_lib.bootstrap_ci


def test_fvd_interval_resamples_pairs():
    rng = np.random.default_rng(0)
    real = rng.normal(size=(64, 4))
    assert metrics_lib.fvd_interval(real, real, resamples=50) == pytest.approx((0.0, 0.0), abs=1e-9)
    shifted = real + 2.0  # mean shift of 2 per dim: distance 16 on every resample, covariances equal
    assert metrics_lib.fvd_interval(real, shifted, resamples=50) == pytest.approx((16.0, 16.0), rel=1e-6)
    noisy = rng.normal(size=(64, 4)) + 1.0
    a = metrics_lib.fvd_interval(real, noisy, resamples=50, seed=1)
    assert a == metrics_lib.fvd_interval(real, noisy, resamples=50, seed=1) and a[0] < a[1]
    assert metrics_lib.fvd_interval(real[:1], noisy[:1]) is None
    # fewer clips than feature dimensions (I3D logits): the cross-Gram route gives the same distance
    a, b = rng.normal(size=(20, 48)), 1.3 * rng.normal(size=(30, 48)) + 0.2
    stats = metrics_lib.feature_statistics(a) + metrics_lib.feature_statistics(b)
    assert metrics_lib.frechet_distance(a, b) == pytest.approx(metrics_lib.frechet_distance_from_stats(*stats),
                                                               rel=1e-6)


# ----------------------------------------------------------------------------- per-window values


def test_per_window_values_pool_to_the_reported_means(held_out, tmp_path):
    paths, bundle = held_out
    result = openloop.open_loop_metrics(bundle, paths, num_windows=256, batch_size=16, seed=0, fvd_resamples=50)
    ol, per = result.summary, result.per_window
    assert ol["windows"] == len(per) == 2 * STEPS  # every anchor of the two valid demos (fewer than 256)
    for name, weight in (("action_mse", "action_steps"), ("psnr_db", "future_frames"), ("ssim", "future_frames")):
        values = np.array([w[name] for w in per])
        weights = np.array([w[weight] for w in per])
        assert np.std(values[weights > 0]) > 0, name  # windows differ
        pooled = np.nansum(values * weights) / weights[np.isfinite(values)].sum()
        assert ol[name] == pytest.approx(pooled, rel=1e-5), name
        lo, hi = ol[f"{name}_ci"]
        assert lo < ol[name] < hi, name
        assert (lo, hi) == pytest.approx(metrics_lib.bootstrap_ci(values, weights, seed=0)), name
    assert sum(w["action_steps"] for w in per) == ol["action_steps"]
    late = [w["future_frames"] for w in per if w["t"] >= STEPS - 8]  # future frames t+4, t+8 past the end: not counted
    assert late == [1, 1, 1, 1, 0, 0, 0, 0] * 2
    fvd = ol["fvd"]
    assert fvd["metric"] == FVD_SURROGATE_NAME and fvd["resamples"] == 50 and fvd["ci"][0] < fvd["ci"][1]
    assert ol["window_selection"] == {"traces": "policy", "candidates": 2 * STEPS,
                                      "digest": result.windows_doc()["digest"], "file": openloop.WINDOWS_FILE}

    out = outputs.write_outputs(fake_results("sva", ["task_a"], 1, 0, 1.0, ol), str(tmp_path / "eval"),
                                {"policy": "sva", "trace_set": "held_out"}, {}, video_size=32,
                                extra_files={openloop.WINDOWS_FILE: result.windows_doc()})
    lo, hi = ol["action_mse_ci"]
    with open(os.path.join(out, "report.md")) as f:
        assert f"{ol['action_mse']:.4f} [{lo:.4f}, {hi:.4f}]" in f.read()
    with open(os.path.join(out, openloop.WINDOWS_FILE)) as f:
        text = f.read()
    assert len(text.splitlines()) == len(per) + 2  # one window a line
    doc = json.loads(text)
    assert doc["digest"] == ol["window_selection"]["digest"] and len(doc["windows"]) == len(per)
    assert doc["windows"][0] == json.loads(json.dumps(outputs._jsonable(per[0])))


# ----------------------------------------------------------------------------- the choice of windows


def test_beyond_windows_extend_past_the_prediction_and_are_shared_by_variants(held_out):
    paths, bundle = held_out
    spec, stats = bundle.window, bundle.action_stats
    fixed = type(spec)(**{**spec.__dict__, "trace_span": "fixed"})
    last = lambda w: min(STEPS - 1, w.t + spec.future * spec.stride)

    chosen = openloop.sample_windows(paths, spec, 256, 0, stats, window_traces="beyond")
    room = STEPS - 1 - spec.future * spec.stride  # anchors t < room leave steps after the last predicted frame
    assert chosen.candidates == len(chosen.windows) == 2 * room  # fewer than 256 exist: all of them
    assert all(w.trace_span[1] > last(w) for w in chosen.windows)
    assert all(openloop.extends_beyond(w.trace_span, w.t, STEPS, spec) for w in chosen.windows)

    other = openloop.sample_windows(paths, fixed, 256, 0, stats, window_traces="beyond")  # the fixed-span variant
    assert other.records() == chosen.records() and other.digest == chosen.digest
    assert all(np.array_equal(a.trace, b.trace) for a, b in zip(chosen.windows, other.windows))
    own = openloop.sample_windows(paths, fixed, 256, 0, stats)  # its own (fixed) spans end at the last frame
    assert not any(w.trace_span[1] > last(w) for w in own.windows) and own.digest != chosen.digest

    some = openloop.sample_windows(paths, spec, 5, 0, stats, window_traces="beyond")
    assert len(some.windows) == 5 and len({(f, w.t) for f, w in zip(some.files, some.windows)}) == 5
    assert all(w.trace_span[1] > last(w) for w in some.windows)
    assert openloop.sample_windows(paths, spec, 5, 0, stats, window_traces="beyond").digest == some.digest
    assert openloop.sample_windows(paths, spec, 5, 1, stats, window_traces="beyond").digest != some.digest


def test_paired_open_loop_difference_matches_windows_and_weights():
    from experiments.open_loop import paired_difference

    def w(t, mse, steps=8, demo="demo_0"):
        return {"file": "f.hdf5", "demo": demo, "t": t, "trace_span": [0, 4], "action_mse": mse, "action_steps": steps}

    a = [w(0, 0.5), w(4, 0.3, steps=4), w(8, 0.2), w(0, 0.9, demo="demo_1")]
    b = [w(0, 0.4), w(4, 0.1, steps=4), w(8, 0.1)]  # demo_1's window was not scored for B
    d = paired_difference(a, b)
    assert d["windows"] == 3
    np.testing.assert_allclose(d["mean"], (8 * -0.1 + 4 * -0.2 + 8 * -0.1) / 20)
    assert d["ci"][0] <= d["mean"] <= d["ci"][1] < 0  # B is lower on every shared window
    assert paired_difference(a[:1], b) is None  # one shared window: no interval
