"""Metrics: Wilson intervals, trace following, action MSE, PSNR/SSIM, Fréchet/FVD, I3D."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sva_jax.metrics import action, i3d, success, trace, video

# ----------------------------------------------------------------------------- success


@pytest.mark.parametrize(
    "k, n, low, high",
    [
        (0, 10, 0.0, 0.277533),
        (10, 10, 0.722467, 1.0),
        (5, 10, 0.236593, 0.763407),
        (1, 20, 0.008881, 0.236131),
        (45, 50, 0.786398, 0.956524),
    ],
)
def test_wilson_interval_known_values(k, n, low, high):
    lo, hi = success.wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-6)
    assert hi == pytest.approx(high, abs=1e-6)


def test_wilson_interval_matches_formula_and_edge_cases():
    z = 1.959963984540054
    k, n = 7, 23
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert success.wilson_interval(k, n) == pytest.approx((centre - half, centre + half), abs=1e-12)
    assert success.wilson_interval(0, 0) == (0.0, 1.0)
    lo99, hi99 = success.wilson_interval(5, 10, confidence=0.99)
    assert lo99 < 0.236593 and hi99 > 0.763407
    with pytest.raises(ValueError):
        success.wilson_interval(11, 10)


def test_success_report_per_task_and_overall():
    tasks = ["a"] * 10 + ["b"] * 10 + ["c"] * 5
    flags = [True] * 10 + [False] * 5 + [True] * 5 + [False] * 5
    report = success.success_report(tasks, flags)
    assert report.per_task["a"].rate == 1.0
    assert report.per_task["a"].ci_low == pytest.approx(0.722467, abs=1e-6)
    assert report.per_task["b"].rate == 0.5
    assert report.per_task["c"].successes == 0 and report.per_task["c"].ci_low == 0.0
    assert report.overall.successes == 15 and report.overall.trials == 25
    assert report.mean_over_tasks == pytest.approx((1.0 + 0.5 + 0.0) / 3)
    as_dict = report.to_dict()
    assert as_dict["overall"]["rate"] == pytest.approx(0.6)


# ------------------------------------------------------------------------------- trace


def _line(n, length=100.0):
    x = np.linspace(0.0, length, n)
    return np.stack([x, np.full_like(x, 50.0)], axis=-1)


def test_trace_error_perfect_half_noisy_and_symmetric():
    tr = _line(101)
    perfect = float(trace.trace_following_error(tr, tr))
    assert perfect == pytest.approx(0.0, abs=1e-5)
    # A differently sampled but geometrically identical path is still perfect (segment distances).
    assert float(trace.trace_following_error(_line(7), tr)) == pytest.approx(0.0, abs=1e-4)

    half = _line(51, 50.0)
    half_err = float(trace.trace_following_error(half, tr))
    # path->trace is 0; trace->path: points at x = 51..100 are 1..50 px away -> 1275/101.
    assert float(trace.directed_trace_error(half, tr)) == pytest.approx(0.0, abs=1e-5)
    assert float(trace.directed_trace_error(tr, half)) == pytest.approx(1275 / 101, rel=1e-4)
    assert half_err == pytest.approx(0.5 * 1275 / 101, rel=1e-4)

    rng = np.random.default_rng(0)
    noisy = tr + rng.normal(0.0, 1.0, tr.shape)
    noisy_err = float(trace.trace_following_error(noisy, tr))
    assert 0.0 < noisy_err < 1.5 < half_err

    other = _line(40) + np.array([3.0, 4.0])
    assert float(trace.trace_following_error(other, tr)) == pytest.approx(
        float(trace.trace_following_error(tr, other)), rel=1e-6
    )


def test_point_to_segment_distance_not_vertex():
    polyline = np.array([[0.0, 0.0], [10.0, 0.0]])
    d = trace.point_to_polyline_distances(np.array([[5.0, 3.0], [-4.0, 3.0], [13.0, -4.0]]), polyline)
    np.testing.assert_allclose(np.asarray(d), [3.0, 5.0, 5.0], atol=1e-5)
    single = trace.point_to_polyline_distances(
        np.array([[3.0, 4.0]]), np.array([[0.0, 0.0], [99.0, 99.0]]), np.array([True, False])
    )
    np.testing.assert_allclose(np.asarray(single), [5.0], atol=1e-5)


def test_batched_trace_error_with_padding_matches_unpadded():
    rng = np.random.default_rng(1)
    tr = _line(30)
    paths = [tr[:12] + rng.normal(0, 0.5, (12, 2)), tr + rng.normal(0, 0.5, tr.shape), tr[::3]]
    n_max = max(len(p) for p in paths)
    padded = np.full((3, n_max, 2), 1e4)  # garbage in padding must not matter
    mask = np.zeros((3, n_max), bool)
    for i, p in enumerate(paths):
        padded[i, : len(p)] = p
        mask[i, : len(p)] = True
    traces = np.broadcast_to(tr, (3,) + tr.shape)
    got = np.asarray(trace.batched_trace_following_error(padded, traces, mask, np.ones((3, 30), bool)))
    want = [float(trace.trace_following_error(p, tr)) for p in paths]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    one_way = np.asarray(trace.batched_directed_trace_error(padded, traces, mask, np.ones((3, 30), bool)))
    np.testing.assert_allclose(one_way, [float(trace.directed_trace_error(p, tr)) for p in paths], rtol=1e-5)
    empty = trace.directed_trace_error(padded[0], tr, np.zeros(n_max, bool))
    assert np.isnan(float(empty))


def test_resampling_removes_dwell_weighting():
    tr = _line(11)
    # Robot dwells 200 steps 5 px off the trace at one spot, then moves along it.
    dwell = np.concatenate([np.tile([[0.0, 55.0]], (200, 1)), tr], axis=0)
    raw = float(trace.trace_following_error(dwell, tr))
    resampled = float(trace.trace_following_error(dwell, tr, num_resample=64))
    assert resampled < raw
    pts, m = trace.resample_polyline(tr, None, 5)
    np.testing.assert_allclose(np.asarray(pts)[:, 0], [0, 25, 50, 75, 100], atol=1e-4)
    assert bool(np.all(np.asarray(m)))


def test_resampling_places_query_points_but_measures_to_the_original_corners():
    corner = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s = np.linspace(0.0, 1.0, 41)[:, None]
    along = np.concatenate([corner[0] + s * (corner[1] - corner[0]), corner[1] + s * (corner[2] - corner[1])])
    # 4 points by arc length miss the corner; a polyline through them would cut it by ~2.4 px.
    e = trace.trace_errors(along, corner, num_resample=4)
    assert float(e.trace_error) == pytest.approx(0.0, abs=1e-5)
    assert float(e.trace_error) == pytest.approx(0.5 * (float(e.path_to_trace) + float(e.trace_to_path)))
    assert float(trace.trace_following_error(along, corner, num_resample=4)) == float(e.trace_error)


# ------------------------------------------------------------------------------ action


def test_action_mse_masked_per_dim():
    pred = np.zeros((2, 4, 3), np.float32)
    target = np.zeros((2, 4, 3), np.float32)
    target[..., 0] = 1.0
    target[..., 2] = 2.0
    target[1, 3] = 100.0  # padded step: must be ignored
    mask = np.ones((2, 4), bool)
    mask[1, 3] = False
    out = action.action_mse(pred, target, mask)
    np.testing.assert_allclose(np.asarray(out["mse_per_dim"]), [1.0, 0.0, 4.0], atol=1e-6)
    assert float(out["mse"]) == pytest.approx(5.0 / 3.0)
    assert int(out["num_steps"]) == 7
    unmasked = action.action_mse(pred, target)
    assert float(unmasked["mse"]) > 100
    scaled = action.action_mse(pred, target, mask, normalize=lambda a: a * 0.5)
    assert float(scaled["mse"]) == pytest.approx(5.0 / 12.0)
    jitted = jax.jit(action.action_mse)(pred, target, mask)
    assert float(jitted["mse"]) == pytest.approx(5.0 / 3.0)


# ------------------------------------------------------------------------------- video


def test_psnr_identical_capped_and_known_value():
    x = np.random.default_rng(0).random((3, 16, 16, 3)).astype(np.float32)
    assert float(video.psnr(x, x)) == video.PSNR_CAP_DB
    assert math.isinf(float(video.psnr(x, x, cap_db=None)))
    zeros = np.zeros((2, 8, 8, 3), np.float32)
    assert float(video.psnr(zeros, zeros + 0.1)) == pytest.approx(20.0, abs=1e-4)
    a = np.zeros((1, 8, 8, 3), np.uint8)
    assert float(video.psnr(a, a + 255)) == pytest.approx(0.0, abs=1e-5)
    # uint8 is scaled to [0, 1]: same value as the float computation.
    b = (x * 255).astype(np.uint8)
    assert float(video.psnr(b, 255 - b)) == pytest.approx(
        float(video.psnr(b / 255.0, (255 - b) / 255.0)), abs=1e-3
    )


def test_ssim_identical_constant_and_ordering():
    rng = np.random.default_rng(0)
    x = rng.random((2, 3, 24, 24, 3)).astype(np.float32)
    assert float(video.ssim(x, x)) == pytest.approx(1.0, abs=1e-5)
    assert video.ssim_per_frame(x, x).shape == (2, 3)
    # Constant frames: variances vanish, SSIM = (2ab + C1) / (a^2 + b^2 + C1).
    a, b = 0.2, 0.6
    c1 = 0.01**2
    got = float(video.ssim(np.full((1, 16, 16, 1), a), np.full((1, 16, 16, 1), b)))
    assert got == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), abs=5e-4)  # float32 E[x^2]-mu^2
    slight = np.clip(x + rng.normal(0, 0.02, x.shape), 0, 1)
    heavy = np.clip(x + rng.normal(0, 0.3, x.shape), 0, 1)
    assert 1.0 > float(video.ssim(x, slight)) > float(video.ssim(x, heavy))


def test_frechet_distance_closed_form():
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    d1, d2 = np.array([1.0, 4.0, 9.0]), np.array([4.0, 1.0, 1.0])
    want = np.sum((mu1 - mu2) ** 2) + np.sum((np.sqrt(d1) - np.sqrt(d2)) ** 2)
    got = video.frechet_distance_from_stats(mu1, np.diag(d1), mu2, np.diag(d2))
    assert got == pytest.approx(want, rel=1e-10)
    # A common rotation keeps the distance (covariances commute after rotation).
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    rotated = video.frechet_distance_from_stats(q @ mu1, q @ np.diag(d1) @ q.T, q @ mu2, q @ np.diag(d2) @ q.T)
    assert rotated == pytest.approx(want, rel=1e-9)
    # Non-commuting 2x2 case against the 1-D-reduced closed form: S1 = I, so tr sqrt(S2) = sum sqrt(eig S2).
    s2 = np.array([[2.0, 0.7], [0.7, 1.0]])
    want2 = 2.0 + np.trace(s2) - 2.0 * np.sum(np.sqrt(np.linalg.eigvalsh(s2)))
    assert video.frechet_distance_from_stats(np.zeros(2), np.eye(2), np.zeros(2), s2) == pytest.approx(want2)
    # From samples: converges to the closed form.
    rng = np.random.default_rng(1)
    fa = rng.normal(mu1, np.sqrt(d1), size=(20000, 3))
    fb = rng.normal(mu2, np.sqrt(d2), size=(20000, 3))
    assert video.frechet_distance(fa, fb) == pytest.approx(want, rel=0.03)
    assert video.frechet_distance(fa, fa) == pytest.approx(0.0, abs=1e-8)


def test_fvd_surrogate_named_and_i3d_requires_weights():
    rng = np.random.default_rng(0)
    real = rng.random((12, 4, 8, 8, 3)).astype(np.float32)
    fake = np.clip(real + 0.3, 0, 1)

    def frozen_features(v):  # stands in for frozen-VAE features: per-frame channel means
        return np.asarray(v).mean(axis=(2, 3)).reshape(len(v), -1)

    res = video.fvd_surrogate(real, fake, frozen_features, batch_size=5)
    assert res["metric"] == "FVD-VAE (surrogate, not comparable to published FVD)"
    assert res["num_real"] == 12 and res["feature_dim"] == 12 and res["value"] > 0
    same = video.fvd(real, real, extractor="surrogate", feature_fn=frozen_features)
    assert same["value"] == pytest.approx(0.0, abs=1e-8)
    with pytest.raises(ValueError, match="I3D weights"):
        video.fvd(real, fake)


# --------------------------------------------------------------------------------- I3D

# Independent spec of piergiaj/pytorch-i3d InceptionI3d: (in_channels, b0, b1a, b1b, b2a, b2b, b3b).
PIERGIAJ_MIXED = [
    ("Mixed_3b", 192, 64, 96, 128, 16, 32, 32),
    ("Mixed_3c", 256, 128, 128, 192, 32, 96, 64),
    ("Mixed_4b", 480, 192, 96, 208, 16, 48, 64),
    ("Mixed_4c", 512, 160, 112, 224, 24, 64, 64),
    ("Mixed_4d", 512, 128, 128, 256, 24, 64, 64),
    ("Mixed_4e", 512, 112, 144, 288, 32, 64, 64),
    ("Mixed_4f", 528, 256, 160, 320, 32, 128, 128),
    ("Mixed_5b", 832, 256, 160, 320, 32, 128, 128),
    ("Mixed_5c", 832, 384, 192, 384, 48, 128, 128),
]


def _synthetic_piergiaj_state_dict(rng, num_classes=400):
    sd = {}

    def unit(name, cin, cout, k):
        sd[f"{name}.conv3d.weight"] = rng.standard_normal((cout, cin, k, k, k)).astype(np.float32)
        sd[f"{name}.bn.weight"] = rng.random(cout).astype(np.float32) + 0.5
        sd[f"{name}.bn.bias"] = rng.standard_normal(cout).astype(np.float32)
        sd[f"{name}.bn.running_mean"] = rng.standard_normal(cout).astype(np.float32)
        sd[f"{name}.bn.running_var"] = rng.random(cout).astype(np.float32) + 0.5
        sd[f"{name}.bn.num_batches_tracked"] = np.array(7, dtype=np.int64)

    unit("Conv3d_1a_7x7", 3, 64, 7)
    unit("Conv3d_2b_1x1", 64, 64, 1)
    unit("Conv3d_2c_3x3", 64, 192, 3)
    for name, cin, c0, c1a, c1b, c2a, c2b, c3b in PIERGIAJ_MIXED:
        unit(f"{name}.b0", cin, c0, 1)
        unit(f"{name}.b1a", cin, c1a, 1)
        unit(f"{name}.b1b", c1a, c1b, 3)
        unit(f"{name}.b2a", cin, c2a, 1)
        unit(f"{name}.b2b", c2a, c2b, 3)
        unit(f"{name}.b3b", cin, c3b, 1)
    sd["logits.conv3d.weight"] = rng.standard_normal((num_classes, 1024, 1, 1, 1)).astype(np.float32)
    sd["logits.conv3d.bias"] = rng.standard_normal(num_classes).astype(np.float32)
    return sd


def _check_mapping(variables, sd):
    shapes = i3d.i3d_variable_shapes(400)
    flat_want = jax.tree_util.tree_flatten_with_path(shapes)[0]
    flat_got = {tuple(str(p.key) for p in kp): v for kp, v in jax.tree_util.tree_flatten_with_path(variables)[0]}
    assert len(flat_got) == len(flat_want)
    for kp, leaf in flat_want:
        path = tuple(str(p.key) for p in kp)
        assert path in flat_got, path
        assert flat_got[path].shape == leaf.shape, path
    n_torch = sum(1 for k in sd if not k.endswith("num_batches_tracked"))
    assert n_torch == len(flat_want)
    p, bs = variables["params"], variables["batch_stats"]
    w = sd["Conv3d_1a_7x7.conv3d.weight"]
    np.testing.assert_array_equal(np.asarray(p["Conv3d_1a_7x7"]["conv3d"]["kernel"]), w.transpose(2, 3, 4, 1, 0))
    assert float(p["Conv3d_1a_7x7"]["conv3d"]["kernel"][1, 2, 3, 0, 5]) == w[5, 0, 1, 2, 3]
    np.testing.assert_array_equal(np.asarray(p["Mixed_4e"]["b2b"]["bn"]["scale"]), sd["Mixed_4e.b2b.bn.weight"])
    np.testing.assert_array_equal(np.asarray(p["Mixed_4e"]["b2b"]["bn"]["bias"]), sd["Mixed_4e.b2b.bn.bias"])
    np.testing.assert_array_equal(
        np.asarray(bs["Mixed_5c"]["b3b"]["bn"]["mean"]), sd["Mixed_5c.b3b.bn.running_mean"]
    )
    np.testing.assert_array_equal(np.asarray(bs["Mixed_3b"]["b0"]["bn"]["var"]), sd["Mixed_3b.b0.bn.running_var"])
    np.testing.assert_array_equal(np.asarray(p["logits"]["conv3d"]["bias"]), sd["logits.conv3d.bias"])
    # Semantics of the transposition: flax conv at the centre of a 3x3x3 input equals
    # sum over (i,t,h,w) of torch_weight[o,i,t,h,w] * x[t,h,w,i] (PyTorch cross-correlation).
    kernel = p["Conv3d_2c_3x3"]["conv3d"]["kernel"]
    x = np.random.default_rng(3).standard_normal((1, 3, 3, 3, 64)).astype(np.float32)
    conv = jax.lax.conv_general_dilated(
        jnp.asarray(x), kernel, (1, 1, 1), "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC")
    )
    want = np.einsum("oithw,thwi->o", sd["Conv3d_2c_3x3.conv3d.weight"], x[0])
    np.testing.assert_allclose(np.asarray(conv[0, 1, 1, 1]), want, rtol=1e-4, atol=1e-3)


def test_i3d_loader_maps_piergiaj_npz(tmp_path):
    sd = _synthetic_piergiaj_state_dict(np.random.default_rng(0))
    path = tmp_path / "rgb_imagenet.npz"
    np.savez(path, **{"module." + k if k.startswith("Mixed_5c") else k: v for k, v in sd.items()})
    variables = i3d.load_i3d_params(path)
    _check_mapping(variables, sd)
    # Flax-layout npz round trip.
    flax_path = tmp_path / "i3d_flax.npz"
    i3d.save_i3d_params_npz(variables, flax_path)
    again = i3d.load_i3d_params(flax_path)
    for a, b in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A missing weight is reported by name.
    broken = dict(sd)
    del broken["Mixed_4c.b1b.conv3d.weight"]
    with pytest.raises(ValueError, match="Mixed_4c.b1b.conv3d.weight"):
        i3d.torch_state_dict_to_variables(broken)


def test_i3d_loader_pt(tmp_path):
    try:
        import torch
    except ImportError:
        with pytest.raises(ImportError, match="convert_i3d_torch_to_npz"):
            i3d.load_i3d_params(tmp_path / "rgb_imagenet.pt")
        pytest.skip("torch is not installed (optional): .pt loading checked only for its error message")
    sd = _synthetic_piergiaj_state_dict(np.random.default_rng(0))
    pt = tmp_path / "rgb_imagenet.pt"
    torch.save({k: torch.from_numpy(np.asarray(v)) for k, v in sd.items()}, pt)
    _check_mapping(i3d.load_i3d_params(pt), sd)
    i3d.convert_i3d_torch_to_npz(pt, tmp_path / "converted.npz")
    _check_mapping(i3d.load_i3d_params(tmp_path / "converted.npz"), sd)


def test_i3d_forward_shapes_and_protocol_helpers():
    variables = i3d.init_i3d_variables(seed=0)
    clips = np.random.default_rng(0).integers(0, 256, (3, 4, 48, 48, 3), dtype=np.uint8)
    repeated = np.asarray(i3d.repeat_frames(clips, 4))
    assert repeated.shape == (3, 16, 48, 48, 3)
    np.testing.assert_array_equal(repeated[:, 0:4], np.repeat(clips[:, :1], 4, axis=1))
    np.testing.assert_array_equal(repeated[:, 12:16], np.repeat(clips[:, 3:4], 4, axis=1))
    pre = i3d.preprocess_for_i3d(clips[:1], resolution=64)
    assert pre.shape == (1, 4, 64, 64, 3) and float(pre.min()) >= -1.0 and float(pre.max()) <= 1.0
    features = i3d.make_i3d_feature_fn(variables, batch_size=2, resolution=64, frame_repeat=2)
    out = features(clips)  # 3 clips in batches of 2 (last one padded), 8 frames of 64x64
    assert out.shape == (3, 400) and np.all(np.isfinite(out))
