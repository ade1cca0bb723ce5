"""Trace extraction, span sampling, rendering, hand-drawn input and validation."""

import json
import warnings

import cv2
import jax
import numpy as np
import pytest

from sva_jax.data import traces
from sva_jax.sim import camera as camera_lib


def _densify(points, step=0.1):
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def _curve_distance(a, b):
    """Symmetric mean distance in pixels between two polylines (NumPy: no per-shape compiles)."""
    da, db = _densify(np.asarray(a, float)), _densify(np.asarray(b, float))
    d = np.hypot(*(da[:, None] - db[None]).transpose(2, 0, 1))
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def _curve(n=120, size=64):
    s = np.linspace(0.0, 1.0, n)
    return np.stack([0.12 * size + 0.75 * size * s, 0.5 * size + 0.3 * size * np.sin(2.5 * s)], axis=1)


def test_extract_matches_camera_projection_and_marks_points_behind_camera():
    cam = camera_lib.agentview(64, 64)
    origin, rays = camera_lib.pixel_rays(cam)
    ee_pos = np.asarray(origin) + 1.0 * np.asarray(rays)[[10, 20, 30], [5, 40, 60]]
    pixels = traces.extract(cam, ee_pos)
    np.testing.assert_allclose(pixels, [[5, 10], [40, 20], [60, 30]], atol=1e-3)
    behind = traces.extract(cam, np.asarray(origin) - np.asarray(rays)[[10], [5]])
    assert np.isnan(behind).all()


@pytest.mark.parametrize("t", [0, 5, 12, 30, 59])
def test_variable_span_stays_in_the_papers_bounds(t):
    T, h_hist, h_fut, stride = 60, 4, 4, 4
    first = max(0, t - (h_hist - 1) * stride)
    last = min(T - 1, t + h_fut * stride)
    rng = traces.make_rng(123)
    spans = np.array([traces.sample_span(rng, t, T, h_hist, h_fut, stride) for _ in range(400)])
    starts, ends = spans[:, 0], spans[:, 1]
    assert starts.min() >= 0 and starts.max() <= first
    assert ends.min() >= last and ends.max() <= T - 1
    assert starts.min() == 0 and starts.max() == first  # both ends of U[0, t-h'+1] are reached
    assert ends.min() == last and ends.max() == T - 1
    assert np.all(ends > starts)


def test_fixed_span_is_exactly_the_window():
    assert traces.sample_span(None, 30, 60, 4, 4, 4, mode="fixed") == (18, 46)
    assert traces.sample_span(None, 2, 60, 4, 4, 4, mode="fixed") == (0, 18)  # clamped at the start
    assert traces.sample_span(None, 55, 60, 4, 4, 4, mode="fixed") == (43, 59)  # and at the end


def test_span_sampling_is_deterministic_given_a_seed_or_jax_key():
    a = [traces.sample_span(traces.make_rng(7), 30, 60) for _ in range(3)]
    assert len(set(a)) == 1
    key = jax.random.key(3)
    assert traces.sample_span(key, 30, 60) == traces.sample_span(key, 30, 60)
    assert traces.sample_span(jax.random.PRNGKey(3), 30, 60) == traces.sample_span(jax.random.PRNGKey(3), 30, 60)
    with pytest.raises(ValueError, match="unknown trace span"):
        traces.sample_span(0, 30, 60, mode="random")


def test_render_fades_red_from_one_to_half_and_nothing_else():
    img = traces.render(np.array([[6.0, 16.0], [57.0, 16.0]]), 32, 64, thickness=3)
    assert img.dtype == np.float32 and img.shape == (32, 64, 3)
    assert img[..., 1:].max() == 0.0
    assert img[16, 6, 0] == pytest.approx(1.0, abs=0.01)
    assert img[16, 57, 0] == pytest.approx(0.5, abs=0.01)
    assert img[16, 31, 0] == pytest.approx(0.75, abs=0.02)
    centre = img[16, 6:58, 0]
    assert np.all(np.diff(centre) <= 1e-6) and centre[0] - centre[-1] > 0.45
    assert img[2, :, 0].max() == 0.0  # black away from the line


def test_render_fade_is_monotonic_along_a_curved_path():
    points = _curve(200, 128)
    img = traces.render(points, 128, 128)
    on_path = np.round(points).astype(int)
    red = img[on_path[:, 1], on_path[:, 0], 0]
    assert red[0] == pytest.approx(1.0, abs=0.02) and red[-1] == pytest.approx(0.5, abs=0.02)
    assert np.all(np.diff(red) <= 0.01)  # pixel rounding allows a hair of jitter
    assert np.corrcoef(np.arange(len(red)), red)[0, 1] < -0.99


def test_a_trace_that_stays_put_renders_as_a_full_intensity_dot():
    img = traces.render([[5.0, 5.0], [5.0, 5.0], [5.01, 5.0]], 16, 16, thickness=3)
    assert img[5, 5, 0] == pytest.approx(1.0) and 4 <= (img[..., 0] > 0.5).sum() <= 16


def test_render_uint8_and_thickness_scale_with_resolution():
    pts = np.array([[4.0, 4.0], [20.0, 20.0]])
    u8 = traces.render_uint8(pts, 32, 32)
    assert u8.dtype == np.uint8 and u8[4, 4, 0] == 255
    assert traces.default_thickness(32, 32) == 2
    assert traces.default_thickness(128, 128) == 3
    assert traces.default_thickness(256, 256) == 5
    thin = (traces.render(pts, 32, 32, thickness=1)[..., 0] > 0).sum()
    thick = (traces.render(pts, 32, 32, thickness=4)[..., 0] > 0).sum()
    assert thick > thin


def test_hand_drawn_points_are_rescaled_like_the_camera_and_render_the_same(tmp_path):
    drawn = _curve(50, 256)
    points = traces.from_points(drawn, (256, 256), (64, 64), source="my_drawing")
    expected = np.asarray(camera_lib.rescale_pixels(drawn, (256, 256), (64, 64)))
    np.testing.assert_allclose(points, expected, atol=1e-5)
    np.testing.assert_array_equal(traces.render(points, 64, 64), traces.render(expected, 64, 64))
    path = tmp_path / "drawing.json"
    traces.save_points_json(path, drawn, (256, 256), task="open_the_drawer")
    np.testing.assert_allclose(traces.load(path, (64, 64)), points, atol=1e-5)


def test_trace_file_round_trips_and_names_the_bad_field(tmp_path):
    records = (traces.TraceRecord(task="a", points=np.array([[1.0, 2.0], [3.5, 4.0]]), seed=3),
               traces.TraceRecord(task="b", points=np.array([[0.0, 0.0], [9.0, 9.0]]), init_state=np.arange(4.0)))
    path = tmp_path / "t.json"
    traces.write_trace_file(path, traces.TraceFile(image_hw=(16, 32), traces=records))
    assert path.read_text().splitlines()[2] == '  {"task": "a", "seed": 3, "points": [[1, 2], [3.5, 4]]},'
    back = traces.read_trace_file(path)
    assert back.image_hw == (16, 32) and [r.task for r in back.traces] == ["a", "b"]
    assert back.traces[0].seed == 3 and back.traces[0].init_state is None
    np.testing.assert_array_equal(back.traces[1].init_state, np.arange(4.0))
    np.testing.assert_array_equal(back.traces[0].points, records[0].points)
    with pytest.raises(traces.TraceFileError, match="traces holds 2 traces"):
        traces.load(path, (16, 32))
    bad = {"image_size": [16, 16], "traces": [{"task": "a", "seed": 1, "init_state": [0.0], "points": [[1, 1], [2, 2]]}]}
    with pytest.raises(traces.TraceFileError, match=r"src: traces\[0\]: give either seed or init_state"):
        traces.parse_trace_file(bad, "src")
    with pytest.raises(traces.TraceFileError, match=r"src: traces\[0\].points: a trace needs at least 2 points"):
        traces.parse_trace_file({"image_size": [16, 16], "traces": [{"task": "a", "points": [[1, 1]]}]}, "src")


def test_png_of_a_trace_image_round_trips_with_its_direction(tmp_path):
    original = _curve(150, 128)
    image = traces.render(original, 128, 128)
    for name, pts in (("forward.png", original), ("reverse.png", original[::-1])):
        img = traces.render(pts, 128, 128)
        traces.save_png(tmp_path / name, img)
        back = traces.load(tmp_path / name, (128, 128))
        assert _curve_distance(back, pts) < 0.6
        assert np.hypot(*(back[0] - pts[0])) < 1.5 and np.hypot(*(back[-1] - pts[-1])) < 1.5
        rerendered = traces.render(back, 128, 128)
        assert np.abs(rerendered - img).mean() < 0.005
    # at half resolution the points land where the camera's rescaling puts them
    small = traces.from_png(tmp_path / "forward.png", (64, 64))
    expected = np.asarray(camera_lib.rescale_pixels(original, (128, 128), (64, 64)))
    assert _curve_distance(small, expected) < 0.5
    assert image.max() == pytest.approx(1.0, abs=0.01)


def test_png_drawing_without_fade_uses_the_start_hint(tmp_path):
    canvas = np.full((64, 64, 3), 255, np.uint8)
    stroke = np.array([[50, 10], [30, 30], [12, 50]], np.int32)
    cv2.polylines(canvas, [stroke.reshape(-1, 1, 2)], False, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.imwrite(str(tmp_path / "pen.png"), canvas)
    hinted = traces.from_png(tmp_path / "pen.png", start_hint=(12, 50))
    assert np.hypot(*(hinted[0] - [12, 50])) < 2.0 and np.hypot(*(hinted[-1] - [50, 10])) < 2.0
    default = traces.from_png(tmp_path / "pen.png")  # no fade, no hint: the top end first
    assert default[0, 1] < default[-1, 1]


def test_bad_traces_raise_with_the_source_named():
    with pytest.raises(ValueError, match=r"task_7: trace has NaN"):
        traces.validate([[1.0, 2.0], [np.nan, 3.0], [4.0, 4.0]], 32, 32, source="task_7")
    with pytest.raises(ValueError, match=r"drawing.png: trace has 1 point"):
        traces.validate([[1.0, 2.0]], 32, 32, source="drawing.png")
    with pytest.raises(ValueError, match=r"trace: all 2 trace points lie outside the 32x32 image"):
        traces.validate([[-10.0, 2.0], [40.0, 50.0]], 32, 32)
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        traces.validate(np.zeros((4, 3)), 32, 32)


def test_partly_outside_trace_is_clipped_with_a_warning():
    pts = [[5.0, 5.0], [40.0, 5.0], [10.0, -3.0], [20.0, 20.0]]
    with pytest.warns(UserWarning, match=r"hand: 2 of 4 trace points lie outside the 32x32 image"):
        out = traces.validate(pts, 32, 32, source="hand")
    np.testing.assert_allclose(out, [[5, 5], [31, 5], [10, 0], [20, 20]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        traces.validate(pts, 32, 32, warn=False)


def test_unusable_trace_files_raise(tmp_path):
    cv2.imwrite(str(tmp_path / "blank.png"), np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(ValueError, match="blank.png: no stroke found"):
        traces.from_png(tmp_path / "blank.png")
    (tmp_path / "bad.json").write_text(json.dumps({"image_size": [32, 32], "points": [[1, 2], [3, 4]]}))
    with pytest.raises(ValueError, match="bad.json: traces is missing"):
        traces.load(tmp_path / "bad.json", (32, 32))
    with pytest.raises(ValueError, match="no such trace file"):
        traces.load(tmp_path / "missing.png", (32, 32))
