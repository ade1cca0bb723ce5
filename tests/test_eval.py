"""The evaluation harness: expert through the loop, metrics, trace input and bad input, outputs of a run.

Two MJX replanning steps are compiled (expert and a stand-in PolicyBundle),
both at 32x32 with six worlds, so they share the env and its reset + render.
"""

import dataclasses
import json
import sys
import os
import time

import cv2
import imageio.v2 as imageio
import jax.numpy as jnp
import numpy as np
import pytest

from sva_jax import metrics as metrics_lib
from sva_jax.data import hdf5, traces
from sva_jax.data.windows import ActionStats, WindowSpec
from sva_jax.eval import EvalConfig, EvalInputError, Episode, cli, harness, sketch
from sva_jax.eval import episodes as episodes_lib
from sva_jax.eval import metrics as eval_metrics
from sva_jax.eval import policy as eval_policy
from sva_jax.logging import annotation_polylines, decode_compressed_image, read_mcap
from sva_jax.metrics import FVD_SURROGATE_NAME, wilson_interval
from sva_jax.sim import camera as camera_lib
from sva_jax.suite import get_suite
from sva_jax.train.bundle import PolicyBundle

HW = (32, 32)
TASKS = get_suite("tiny")
TASK_NAMES = [t.name for t in TASKS]


@pytest.fixture(scope="module")
def env():
    return harness.scene_env(tuple(TASKS), HW, True)


# ----------------------------------------------------------------------------- (1) expert through the harness


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("expert") / "human")
    cfg = EvalConfig(policy="expert", suite="tiny", traces="human", traces_per_task=1, image_size=HW[0], out=out,
                     progress=False)
    return cli.run(cfg)


@pytest.mark.slow
def test_expert_solves_every_tiny_task_through_the_harness(expert_run):
    results, out = expert_run
    assert sorted(e.task for e in results.episodes) == sorted(TASK_NAMES)  # one batch, every task
    m = results.metrics
    assert m["success"]["overall"]["successes"] == len(TASKS) and m["success"]["overall"]["trials"] == len(TASKS)
    for e in results.episodes:
        assert e.success, e.task
        assert e.steps < e.max_steps  # stopped at success, not at the step limit
        assert e.path.shape == (e.steps + 1, 2)  # start + one EE pixel per executed step, nothing after done
        assert results.frames[e.index].shape == (e.steps + 1, *HW, 3)
        assert np.isfinite(e.trace_error) and e.trace_error < 3.0  # the sketch follows the scene geometry
    assert os.path.isfile(os.path.join(out, "metrics.json"))


# ----------------------------------------------------------------------------- (2) metrics


def test_trace_error_is_zero_on_the_trace_and_large_for_half_a_path():
    trace = np.array([[2.0, 2.0], [20.0, 2.0], [20.0, 20.0]], np.float32)
    s = np.linspace(0, 1, 50)[:, None]
    dense = np.concatenate([trace[0] + s * (trace[1] - trace[0]), trace[1] + s * (trace[2] - trace[1])])
    half = dense[:50]  # stops at the corner: 18 of 36 px
    still = dense[:1]  # never moved
    err = eval_metrics.trace_errors([dense, half, still], [trace, trace, trace], num_resample=64)
    assert err["trace_error"][0] < 1e-3
    assert err["path_to_trace"][1] < 1e-3  # half a path never strays ...
    assert err["trace_to_path"][1] > 4.0  # ... but leaves half the trace uncovered
    assert err["trace_error"][1] > 2.0
    assert err["trace_error"][2] > err["trace_error"][1]


def test_eval_trace_errors_are_the_metrics_trace_function_per_episode():
    rng = np.random.default_rng(0)
    paths = [rng.uniform(0, 30, (n, 2)) for n in (1, 7)]  # padded into one batch: lengths and masks differ
    trace_list = [rng.uniform(0, 30, (n, 2)) for n in (5, 2)]
    got = eval_metrics.trace_errors(paths, trace_list, num_resample=16)
    for k, (p, t) in enumerate(zip(paths, trace_list)):
        want = metrics_lib.trace_errors(p, t, num_resample=16)
        for name in ("trace_error", "path_to_trace", "trace_to_path"):
            assert got[name][k] == pytest.approx(float(getattr(want, name)), rel=1e-5, abs=1e-5)


def test_wilson_intervals_and_summary():
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    assert wilson_interval(0, 6)[0] == 0.0 and 0.3 < wilson_interval(0, 6)[1] < 0.5
    assert wilson_interval(6, 6)[1] == 1.0
    mk = lambda task, ok, err: harness.EpisodeResult(0, task, "", 0, 0, ok, 10, 300, err, err, err,
                                                   np.zeros((2, 2)), np.zeros((2, 2)))
    eps = [mk("a", True, 1.0), mk("a", False, 3.0), mk("b", True, float("nan")), mk("b", True, 2.0)]
    m = eval_metrics.summarize(eps)
    assert m["per_task"]["a"]["success"]["successes"] == 1 and m["per_task"]["b"]["success"]["rate"] == 1.0
    assert m["success"]["overall"]["successes"] == 3 and m["success"]["overall"]["trials"] == 4
    assert m["success"]["mean_over_tasks"] == pytest.approx(0.75)
    assert m["per_task"]["b"]["trace_error"] == pytest.approx(2.0)  # NaN episodes do not poison the mean
    assert m["trace_error"] == pytest.approx(2.0)


def test_report_lists_where_the_failed_episodes_left_their_goal_joints():
    from sva_jax.eval import outputs

    mk = lambda task, ok, joints: harness.EpisodeResult(0, task, "", 0, 0, ok, 10, 300, 1.0, 1.0, 1.0,
                                                        np.zeros((2, 2)), np.zeros((2, 2)), joints)
    eps = [mk("turn_off", False, (0.4123,)), mk("turn_off", True, (0.1,)), mk("turn_off", False, (0.9,)),
           mk("bowl", False, ()), mk("drawer", True, (0.12,))]
    results = harness.EvalResults("dp", "tiny", (16, 16), 0.05, eps, {}, eval_metrics.summarize(eps),
                                  {"worlds": 5, "control_steps": 50, "run_s": 1.0, "compile_s": 0.5,
                                   "episodes_per_s": 5.0})
    lines = outputs._report_md(results, results.metrics, {"policy": "dp", "trace_set": "held_out"}, []).splitlines()
    listed = [x for x in lines if x.startswith("- turn_off:") or x.startswith("- bowl:") or x.startswith("- drawer:")]
    assert listed == ["- turn_off: 0.412, 0.900"]  # failed episodes with a joint goal only
    assert eps[0].to_json()["joint_values"] == [0.4123] and eps[3].to_json()["joint_values"] == []
    quiet = harness.EvalResults("dp", "tiny", (16, 16), 0.05, eps[1:2], {}, eval_metrics.summarize(eps[1:2]),
                                results.timing)
    assert "left the goal's joint" not in outputs._report_md(quiet, quiet.metrics, {"policy": "dp",
                                                                                   "trace_set": "x"}, [])


def test_history_layout_renders_only_steps_a_history_can_use():
    g, ring, positions, offsets = harness._history_layout(WindowSpec(history=4, stride=4, chunk=16), 8)
    assert (g, ring) == (4, 4) and positions.tolist() == [0, 1, 2, 3] and offsets.tolist() == [12, 8, 4, 0]
    g, ring, positions, offsets = harness._history_layout(WindowSpec(history=3, stride=4, chunk=16), 6)
    assert (g, ring) == (2, 5) and positions.tolist() == [0, 2, 4] and offsets.tolist() == [8, 4, 0]


# ----------------------------------------------------------------------------- (3) trace input and bad input


def test_trace_file_written_by_data_traces_loads_in_traces_option(tmp_path):
    path = str(tmp_path / "mine.json")
    drawn = np.array([[10.0, 100.0], [64.5, 60.0], [120.0, 20.0]])
    traces.save_points_json(path, drawn, (128, 128), task="turn_on_the_stove", seed=1)
    cfg = EvalConfig(policy="expert", suite="tiny", traces=path)
    (ep,) = cli.build_episodes(cfg, "tiny", HW, None)
    assert (ep.task, ep.seed, ep.init_state, ep.trace_id) == ("turn_on_the_stove", 1, None, "mine.json#0")
    np.testing.assert_allclose(ep.trace, camera_lib.rescale_pixels(drawn, (128, 128), HW), atol=1e-5)
    human = traces.read_trace_file(episodes_lib.human_traces_path("tiny"))
    traces.write_trace_file(path, human)
    eps = cli.build_episodes(dataclasses.replace(cfg, traces_per_task=1), "tiny", HW, None)
    assert sorted(e.task for e in eps) == sorted(TASK_NAMES)


def test_trace_json_is_rescaled_and_validated(tmp_path):
    doc = {"image_size": [64, 64], "traces": [
        {"task": "turn_on_the_stove", "seed": 2, "points": [[0, 0], [31.5, 31.5], [63, 10]]},
        {"task": "put_the_cube_in_the_basket", "init_state": [0.0] * 5, "points": [[5, 5], [6, 40]]},
    ]}
    eps = episodes_lib.parse_trace_json(doc, TASKS, HW, "t.json")
    assert [e.task for e in eps] == ["turn_on_the_stove", "put_the_cube_in_the_basket"]
    assert eps[0].seed == 2 and eps[0].init_state is None and eps[1].init_state.shape == (5,)
    expect = np.asarray(camera_lib.rescale_pixels(np.array([[0, 0], [31.5, 31.5], [63, 10]], np.float32), (64, 64), HW))
    assert expect[0].tolist() == [-0.25, -0.25]  # inside the image, outside the pixel centres: clipped to them
    np.testing.assert_allclose(eps[0].trace, np.clip(expect, 0, HW[0] - 1), atol=1e-5)
    assert eps[0].trace[1].tolist() == [15.5, 15.5] and eps[0].image_hw == HW


def test_png_folder_gives_tasks_seeds_and_stroke_direction(tmp_path):
    for name, (a, b) in {"turn_on_the_stove.png": ((8, 8), (56, 40)),
                         "put_the_cube_in_the_basket_seed2.png": ((56, 56), (8, 20))}.items():
        img = np.zeros((64, 64, 3), np.uint8)
        cv2.line(img, a, b, (255, 255, 255), 3)
        cv2.imwrite(str(tmp_path / name), img)
    hint = lambda task, hw: np.array([60.0, 60.0])  # the gripper starts bottom right
    eps = episodes_lib.load_png_folder(str(tmp_path), TASKS, HW, start_hint_at=hint)
    by_task = {e.task: e for e in eps}
    assert by_task["put_the_cube_in_the_basket"].seed == 2 and by_task["turn_on_the_stove"].seed == 0
    cube = by_task["put_the_cube_in_the_basket"].trace  # drawn from (56, 56), the end nearer the hint
    assert np.hypot(*(cube[0] - np.array([27.75, 27.75]))) < 2.5 and np.hypot(*(cube[-1] - np.array([3.75, 9.75]))) < 2.5
    stove = by_task["turn_on_the_stove"].trace  # its end (56, 40) is nearer the hint: read from there
    assert np.hypot(*(stove[0] - np.array([27.75, 19.75]))) < 2.5


def test_init_state_restores_qpos_and_checks_its_length(env):
    m = env.mj_model
    qpos = np.asarray(env.initial_qpos(jnp.asarray([0, 3], jnp.uint32), env.task_arrays_list[1]), np.float64)
    flat = np.concatenate([qpos, np.full(m.nv, 9.0), np.full(m.nu, 7.0)])
    for given in (qpos, flat):
        ep = Episode(task=TASK_NAMES[1], trace=np.zeros((2, 2)), image_hw=HW, init_state=given)
        np.testing.assert_allclose(harness.initial_qpos(env, ep, 1), qpos, atol=1e-6)
    with pytest.raises(EvalInputError, match="init_state has 5 values"):
        harness.initial_qpos(env, Episode(task=TASK_NAMES[1], trace=np.zeros((2, 2)), image_hw=HW,
                                          init_state=np.zeros(5), trace_id="x.json#1"), 1)


def test_human_traces_are_valid_and_reproducible():
    path = episodes_lib.human_traces_path("tiny")
    assert sketch.check_human_traces(path, "tiny") == []
    with open(path) as f:
        shipped = json.load(f)
    fresh = sketch.sketch_traces("tiny")
    assert shipped == fresh.to_json()  # regenerating gives the shipped file, byte for byte
    with open(path) as f:
        assert f.read() == traces.format_trace_file(fresh)
    assert all(3 <= len(e["points"]) <= 8 for e in shipped["traces"])


def _bad_json(tmp_path, doc):
    p = tmp_path / "traces.json"
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return str(p)


BAD_INPUTS = {
    "unknown task": (lambda t: ["--traces", _bad_json(t, {"image_size": [128, 128], "traces": [
        {"task": "fly_to_the_moon", "seed": 0, "points": [[1, 1], [5, 5]]}]})], "traces[0].task"),
    "not json": (lambda t: ["--traces", _bad_json(t, '{"image_size": [128, 128], "traces": [')], "not valid JSON"),
    "out of image": (lambda t: ["--traces", _bad_json(t, {"image_size": [128, 128], "traces": [
        {"task": "turn_on_the_stove", "seed": 0, "points": [[1, 1], [140, 5]]}]})], "traces[0].points[1]"),
    "bad seed": (lambda t: ["--traces", _bad_json(t, {"image_size": [128, 128], "traces": [
        {"task": "turn_on_the_stove", "seed": -1, "points": [[1, 1], [5, 5]]}]})], "traces[0].seed"),
    "no image_size": (lambda t: ["--traces", _bad_json(t, {"traces": []})], "image_size"),
    "missing file": (lambda t: ["--traces", str(t / "nope.json")], "nope.json"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_trace_input_exits_2_and_writes_nothing(case, tmp_path, capsys):
    make_args, expected = BAD_INPUTS[case]
    out = tmp_path / "out" / "eval"
    with pytest.raises(SystemExit) as exc:
        cli.main(["--policy", "expert", "--suite", "tiny", "--out", str(out), *make_args(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and expected in err
    assert not (tmp_path / "out").exists()


def test_missing_run_folder_or_checkpoint_exits_2(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    for args, expected in ((["--run-dir", str(tmp_path / "no_run")], "no_run: no such run folder"),
                           (["--runs-root", str(tmp_path / "no_runs")], "no runs folder"),
                           (["--runs-root", str(empty)], "no training run under"),  # latest_run_dir finds none
                           (["--run-dir", str(empty)], f"{empty}: cannot load the trained policy")):
        with pytest.raises(SystemExit) as exc:
            cli.main(["--traces", "human", *args])
        assert exc.value.code == 2
        assert expected in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["empty"] and os.listdir(empty) == []


def test_expert_held_out_needs_a_data_folder(tmp_path):
    with pytest.raises(EvalInputError, match="--data-dir"):
        cli.run(EvalConfig(policy="expert", suite="tiny", traces="held_out", out=str(tmp_path / "o")))
    with pytest.raises(EvalInputError, match="no such data folder"):
        cli.run(EvalConfig(policy="expert", suite="tiny", traces="held_out", data_dir=str(tmp_path / "d"),
                           out=str(tmp_path / "o")))
    assert os.listdir(tmp_path) == []


def test_missing_video_writer_fails_before_any_rollout(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import now raises ImportError
    cfg = EvalConfig(policy="expert", suite="tiny", traces="human", out=str(tmp_path / "o"), progress=False)
    with pytest.raises(RuntimeError, match="--videos-per-task 0"):
        cli.run(cfg)
    assert os.listdir(tmp_path) == []
    with pytest.raises(ValueError, match="videos_per_task"):
        EvalConfig(videos_per_task=-1)


# ----------------------------------------------------------------------------- (4) a run with a stand-in bundle

DATA_HW = (64, 64)
STEPS = 20
LIMIT = 16
UP = 0.3  # the stand-in's upward action once its history is all real frames


def _write_held_out(env, data_dir):
    """Two demos per task (train, valid): constant frames, a straight EE track, random actions, real start states."""
    rng = np.random.default_rng(0)
    m = env.mj_model
    actions_by_task = {}
    for k, task in enumerate(TASKS):
        eps = []
        for d in range(2):
            qpos = np.asarray(env.initial_qpos(jnp.asarray([k, d], jnp.uint32), env.task_arrays_list[k]), np.float64)
            states = np.tile(np.concatenate([qpos, np.zeros(m.nv), np.zeros(m.nu)]), (STEPS, 1))
            s = np.linspace(0, 1, STEPS)[:, None]
            ee_pixel = (np.array([10.0, 12.0]) + s * np.array([40.0, 30.0 - 4 * k])).astype(np.float32)
            images = np.full((STEPS, *DATA_HW, 3), 40 * k + 20 * d, np.uint8)
            actions = rng.uniform(-1, 1, (STEPS, 7)).astype(np.float32)
            eps.append(hdf5.DemoArrays(images=images, ee_pixel=ee_pixel, actions=actions, states=states))
        actions_by_task[task.name] = [e.actions for e in eps]
        hdf5.write_episodes(os.path.join(data_dir, f"{task.name}_demo.hdf5"), eps,
                            hdf5.DatasetAttrs(language=task.language, task_name=task.name),
                            masks={"train": [0], "valid": [1]})
    return actions_by_task


def _stand_in_bundle(run_dir, data_dir, stats):
    """Hold still until the whole history is real, then move up; future = the current frame; latents = 8x8 pooling.

    The history_mask dependence makes the mask wiring observable: closed loop
    the arm rests for the first plan (its first frame is a repeat) and rises
    after, open loop the predicted actions differ by anchor.
    """
    window = WindowSpec(history=2, future=2, stride=4, chunk=8, image_hw=HW)

    def act(history, mask, trace, lang, key):
        up = UP * jnp.all(mask, axis=1).astype(jnp.float32)
        return jnp.zeros((history.shape[0], window.chunk, 7), jnp.float32).at[:, :, 2].set(up[:, None])

    def predict_video(history, mask, trace, lang, key):
        future = jnp.repeat(history[:, -1:], window.future, axis=1)
        return future, act(history, mask, trace, lang, key)

    def encode_frames(x):
        return x.reshape(x.shape[0], 4, 8, 4, 8, 3).mean(axis=(2, 4))

    return PolicyBundle(
        name="stand-in", model="sva", run_dir=run_dir, step=0, suite="tiny", data_dir=data_dir, window=window,
        uses_trace=True, action_stats=stats, act=act,
        embed_language=lambda langs: np.zeros((len(langs), 4), np.float32),
        predict_video=predict_video, encode_frames=encode_frames,
    )


@pytest.fixture(scope="module")
def bundle_run(tmp_path_factory, env):
    root = tmp_path_factory.mktemp("run")
    run_dir, data_dir = str(root / "run"), str(root / "data")
    os.makedirs(run_dir)
    os.makedirs(data_dir)
    actions = _write_held_out(env, data_dir)
    stats = ActionStats.compute(a[0] for a in actions.values())
    bundle = _stand_in_bundle(run_dir, data_dir, stats)
    cfg = EvalConfig(traces="held_out", traces_per_task=1, seeds=1, max_steps=LIMIT, windows=1000, window_batch=32,
                     progress=False)
    results, out = cli.run(cfg, policy=bundle)
    return results, out, actions, stats, run_dir


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:os.fork")  # imageio reads the mp4 through an ffmpeg subprocess
def test_held_out_run_writes_every_output(bundle_run):
    results, out, _, _, run_dir = bundle_run
    assert out == os.path.join(run_dir, "eval", "held_out")
    assert sorted(os.listdir(os.path.join(run_dir, "eval"))) == ["held_out"]  # no temporary folder left
    for e in results.episodes:  # resting then rising never succeeds: every world stops at the step limit
        assert not e.success and e.steps == LIMIT and e.path.shape == (LIMIT + 1, 2)
        assert e.trace_error > 1.0
        # First plan at t=0: history = [repeat of frame 0 (mask False), frame 0] -> rest for 8 steps;
        # second plan at t=8: [frame 4, frame 8], all real -> rise.
        assert np.abs(e.path[:9] - e.path[0]).max() < 0.05
        assert np.linalg.norm(e.path[-1] - e.path[8]) > 0.3
    with open(os.path.join(out, "metrics.json")) as f:
        doc = json.load(f)
    assert doc["metrics"]["episodes"] == len(TASKS) and doc["metrics"]["success"]["overall"]["successes"] == 0
    assert len(doc["episodes"]) == len(TASKS) and doc["header"]["trace_set"] == "held_out"
    report = open(os.path.join(out, "report.md")).read()
    assert "**overall**" in report and FVD_SURROGATE_NAME in report
    timing = doc["timing"]  # compile timed apart from the rollouts; every executed step counted
    assert timing["compile_s"] > 0 and timing["run_s"] > 0 and timing["worlds"] == len(TASKS)
    programs = timing["compile_programs_s"]  # each program's compile apart, side by side: the total is their wall
    assert set(programs) == {"render", "start", "plan", "execute"} and min(programs.values()) >= 0
    assert max(programs.values()) <= timing["compile_s"] <= sum(programs.values()) + 1.0
    assert timing["compile_max_program_s"] == pytest.approx(max(programs.values()))  # one scene here
    assert timing["control_steps"] == len(TASKS) * LIMIT
    assert timing["episodes_per_s"] == pytest.approx(len(TASKS) / timing["run_s"])
    assert 0 <= timing["open_loop_waited_s"] <= timing["open_loop_s"]  # the open loop ran beside the rollouts
    assert "after" in report and "episodes/s" in report
    assert len(doc["videos"]) == len(TASKS)
    frames = imageio.mimread(os.path.join(out, "videos", doc["videos"][0]))
    assert len(frames) == LIMIT + 1 and frames[0].shape[0] >= 256

    messages = list(read_mcap(os.path.join(out, "eval.mcap")))
    topics = {t for t, _, _ in messages}
    assert {"/episode_000/camera", "/episode_000/trace", "/episode_000/path", "/eval/episodes"} <= topics
    image = next(m for t, _, m in messages if t == "/episode_000/camera")
    assert decode_compressed_image(image).shape == (*HW, 3)
    trace_msg = next(m for t, _, m in messages if t == "/episode_000/trace")
    np.testing.assert_allclose(annotation_polylines(trace_msg)[0][0], results.episodes[0].trace, atol=1e-4)
    per_episode = [m for t, _, m in messages if t == "/eval/episodes"]
    assert len(per_episode) == len(TASKS) and not any(m["success"] for m in per_episode)


@pytest.mark.slow
def test_learned_policies_share_one_execute_program(bundle_run, env):
    """The env's control steps are one compiled program for every bundle (the chunk passed through); each
    policy plans with its own, and the expert, which overrides every action, executes with its own."""
    _, _, _, stats, run_dir = bundle_run
    first, second = (eval_policy.from_bundle(_stand_in_bundle(run_dir, "unused", stats)) for _ in range(2))
    videos = np.array([0, 2])
    plan_a, execute_a, ring_a = harness._make_replan(env, first, 8, videos)
    plan_b, execute_b, ring_b = harness._make_replan(env, second, 8, videos)
    assert execute_a is execute_b and plan_a is not plan_b and ring_a.length == ring_b.length
    assert harness._make_replan(env, first, 8, videos)[0] is plan_a  # the same policy again: its plan reused
    assert harness._make_replan(env, first, 8, np.array([1]))[1] is not execute_a  # other video worlds
    assert harness._make_replan(env, eval_policy.expert_policy(HW, 8), 8, videos)[1] is not execute_a


@pytest.mark.slow
def test_reported_trace_error_is_the_metrics_trace_function(bundle_run):
    results, out, _, _, _ = bundle_run
    with open(os.path.join(out, "metrics.json")) as f:
        reported = json.load(f)["episodes"]
    assert len(reported) == len(results.episodes)
    for e, doc in zip(results.episodes, reported):
        want = metrics_lib.trace_errors(e.path, e.trace, num_resample=EvalConfig().trace_resample)
        for name in ("trace_error", "path_to_trace", "trace_to_path"):
            assert doc[name] == pytest.approx(float(getattr(want, name)), rel=1e-5), name


@pytest.mark.slow
def test_held_out_episodes_use_the_demo_state_and_track(bundle_run, env):
    results, _, _, _, _ = bundle_run
    for e in results.episodes:
        k = TASK_NAMES.index(e.task)
        assert e.trace_id == f"{e.task}_demo.hdf5:demo_1"
        track = (np.array([10.0, 12.0]) + np.linspace(0, 1, STEPS)[:, None] * np.array([40.0, 30.0 - 4 * k]))
        np.testing.assert_allclose(e.trace, np.asarray(camera_lib.rescale_pixels(track, DATA_HW, HW)), atol=1e-4)


@pytest.mark.slow
def test_open_loop_metrics_use_normalized_actions_and_true_futures(bundle_run):
    results, out, actions, stats, _ = bundle_run
    ol = results.metrics["open_loop"]
    lo, hi = np.asarray(stats.minimum), np.asarray(stats.maximum)
    norm = lambda a: 2.0 * (a - lo) / (hi - lo) - 1.0
    sq = []
    for task_actions in actions.values():
        valid = task_actions[1]
        for t in range(STEPS):  # every anchor of the valid demo, chunk steps that exist
            pred = np.zeros(7)
            pred[2] = UP if t >= 4 else 0.0  # history frame t-4 exists from t = 4 on
            sq.append((norm(pred) - norm(valid[t : t + 8])) ** 2)
    expected = np.concatenate(sq).mean()
    assert ol["windows"] == len(TASKS) * STEPS
    assert ol["action_mse"] == pytest.approx(expected, rel=1e-4)
    assert ol["psnr_db"] == pytest.approx(100.0)  # static scenes: the current frame is the future
    assert ol["ssim"] == pytest.approx(1.0, abs=1e-4)
    assert ol["fvd"]["metric"] == FVD_SURROGATE_NAME and abs(ol["fvd"]["value"]) < 1e-6
    with open(os.path.join(out, "open_loop_windows.json")) as f:  # the windows beside metrics.json
        per_window = json.load(f)
    assert per_window["digest"] == ol["window_selection"]["digest"] and len(per_window["windows"]) == ol["windows"]
    lo, hi = ol["action_mse_ci"]
    assert lo < ol["action_mse"] < hi


def test_a_held_out_trace_ends_at_the_demos_first_success(tmp_path):
    from sva_jax.data import generate

    task = TASKS[0]
    demos = [hdf5.synthetic_episode(20, HW, seed=s) for s in range(2)]
    dones = np.zeros(20, np.uint8)
    dones[13:] = 1  # succeeded after step 13, then went on (generate --after-success 6)
    demos[1] = dataclasses.replace(demos[1], dones=dones, rewards=dones.astype(np.float32))
    path = generate.task_path(str(tmp_path), task.name)
    hdf5.write_episodes(path, demos, hdf5.DatasetAttrs(task.language, task.name), {"train": [0], "valid": [1]})
    with hdf5.read_dataset(path) as ds:
        assert ds.demos["demo_1"].until_done() == 14 and ds.demos["demo_0"].until_done() == 20
        track = {n: ds.demos[n].ee_pixel for n in ("demo_0", "demo_1")}
    for split, name, length in (("valid", "demo_1", 14), ("train", "demo_0", 20)):
        (ep,) = episodes_lib.held_out_episodes(str(tmp_path), [task], HW, per_task=1, repeats=1, split=split)
        assert ep.trace_id.endswith(name) and len(ep.trace) == length
        np.testing.assert_allclose(ep.trace, track[name][:length], atol=1e-5)


def test_compile_jobs_run_side_by_side():
    """A scene's programs compile at once: the wall time is about the longest job's, not the sum."""
    from sva_jax.eval.harness import _compile_side_by_side

    def job(value):
        return lambda: (time.sleep(0.4), value)[1]

    results, seconds, wall = _compile_side_by_side({"a": job(1), "b": job(2), "c": job(3)})
    assert results == {"a": 1, "b": 2, "c": 3} and min(seconds.values()) >= 0.4
    assert wall < 1.0 < sum(seconds.values())


def test_work_beside_returns_its_result_or_raises_its_error():
    """cli._beside: the open-loop metrics run in a thread beside the rollouts; their result, or their error
    where they fail, arrives where they are collected."""
    from sva_jax.eval.cli import _beside

    join = _beside(lambda a, b: (time.sleep(0.2), a + b)[1], 2, 3)
    assert join()[0] == 5 and join()[1] >= 0.2

    def fails():
        raise ValueError("bad window")

    with pytest.raises(ValueError, match="bad window"):
        _beside(fails)()
