"""The steering page: request validation, one expert rollout through the real server, the page in headless Chromium.

One server (scripted expert, tiny suite, 32x32) is shared by the module;
every error case is refused before any simulation, the API rollout (capped at
one replanning step) compiles the scene once, and the browser test reuses
those programs for a whole episode (the step cap is data, not a new program).
"""

import base64
import http.client
import json
import os
import shutil
import subprocess
import tempfile
import time

import cv2
import numpy as np
import pytest
from conftest import refused_in_one_line

from sva_jax.eval.episodes import parse_trace_json
from sva_jax.steer import SteerConfig, SteerService
from sva_jax.steer import __main__ as steer_main
from sva_jax.steer import server as server_lib
from sva_jax.suite import get_suite

HW = (32, 32)
MAX_STEPS = 8  # one replanning step of the expert
TASK = get_suite("tiny")[0].name
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS_SCREENSHOT = os.path.join(REPO, "docs", "steer.png")  # refreshed only with SVA_JAX_UPDATE_DOCS=1


@pytest.fixture(scope="module")
def served():
    cfg = SteerConfig(port=0, image_size=HW[0], max_body_bytes=4096)
    service = SteerService(cfg)
    server, thread = server_lib.serve_in_thread(service)
    yield service, server.server_address[1]
    server.shutdown()
    server.server_close()
    service.close()


def request(port, method, path, body=None, headers=None, timeout=30):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    data = body if isinstance(body, (bytes, type(None))) else json.dumps(body).encode()
    hdrs = {"Content-Type": "application/json"} if data is not None else {}
    hdrs.update(headers or {})
    conn.request(method, path, body=data, headers=hdrs)
    res = conn.getresponse()
    raw = res.read()
    conn.close()
    ctype = res.getheader("Content-Type", "")
    return res.status, (json.loads(raw) if ctype.startswith("application/json") else raw)


def doc(points, task=TASK, seed=0, size=HW):
    return {"image_size": list(size), "traces": [{"task": task, "seed": seed, "points": points}]}


GOOD = [[16.0, 5.0], [14.0, 11.0], [14.0, 14.0], [19.0, 9.0]]


def test_info_and_page_are_served(served):
    _, port = served
    status, info = request(port, "GET", "/api/info")
    assert status == 200 and info["policy"] == "expert" and not info["uses_trace"] and not info["has_video"]
    assert info["image_size"] == list(HW) and TASK in [t["name"] for t in info["tasks"]]
    status, page = request(port, "GET", "/")
    assert status == 200 and b"steer.js" in page
    for name in ("steer.js", "steer.css"):
        assert request(port, "GET", f"/static/{name}")[0] == 200
    html = page.decode() + "".join(request(port, "GET", f"/static/{n}")[1].decode() for n in ("steer.js", "steer.css"))
    assert "http://" not in html and "https://" not in html  # nothing from the network
    assert request(port, "GET", "/static/../server.py")[0] == 404


def test_first_frame(served):
    _, port = served
    status, frame = request(port, "GET", f"/api/frame?task={TASK}&seed=1", timeout=900)  # compiles reset + render
    assert status == 200 and frame["image"].startswith("data:image/png;base64,")
    assert len(frame["ee"]) == 2 and all(-0.5 <= v <= HW[0] - 0.5 for v in frame["ee"])
    status, err = request(port, "GET", "/api/frame?task=nope")
    assert status == 400 and "unknown task 'nope'" in err["error"]
    assert request(port, "GET", f"/api/frame?task={TASK}&seed=-1")[0] == 400


BAD_REQUESTS = {
    "unknown task": (doc(GOOD, task="fly_to_the_moon"), {}, 400, "traces[0].task: unknown task 'fly_to_the_moon'"),
    "empty trace": (doc([]), {}, 400, "traces[0].points"),
    "NaN point": (json.dumps(doc([[1.0, 2.0], [float("nan"), 3.0]])).encode(), {}, 400, "NaN"),
    "out-of-image point": (doc([[1.0, 2.0], [40.0, 3.0]]), {}, 400, "traces[0].points[1] = [40.0, 3.0] lies outside"),
    "oversized body": (b"{" + b" " * 5000 + b"}", {}, 413, "at most 4096"),
    "wrong content type": (json.dumps(doc(GOOD)).encode(), {"Content-Type": "text/plain"}, 415, "application/json"),
    "bad JSON": (b'{"image_size": [32, 32], "traces": [', {}, 400, "not valid JSON"),
    "not an object": ([1, 2], {}, 400, "JSON object"),
    "two traces": ({"image_size": [32, 32], "traces": [doc(GOOD)["traces"][0]] * 2}, {}, 400, "exactly one"),
    "bad max_steps": (dict(doc(GOOD), max_steps=0), {}, 400, "max_steps"),
}


@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_bad_run_requests_get_a_4xx_json_error_and_the_server_keeps_serving(served, case):
    _, port = served
    body, headers, want_status, want_text = BAD_REQUESTS[case]
    status, err = request(port, "POST", "/api/run", body, headers)
    assert status == want_status, err
    assert want_text in err["error"], err["error"]
    assert request(port, "GET", "/api/info")[0] == 200


def test_unknown_job_and_routes(served):
    _, port = served
    assert request(port, "GET", "/api/job/abc123")[0] == 404
    assert request(port, "GET", "/api/nothing")[0] == 404
    assert request(port, "GET", "/api/run")[0] == 405


def wait_job(port, job_id, timeout=900):
    t0 = time.time()
    while time.time() - t0 < timeout:
        status, job = request(port, "GET", f"/api/job/{job_id}")
        assert status == 200
        if job["state"] in ("done", "error"):
            return job
        time.sleep(0.5)
    raise AssertionError(f"job {job_id} did not finish in {timeout} s")


@pytest.mark.slow
def test_expert_rollout_through_the_server(served):
    _, port = served
    status, job = request(port, "POST", "/api/run", dict(doc(GOOD), max_steps=MAX_STEPS))
    assert status == 202 and job["state"] == "queued" and job["position"] == 0, job
    job = wait_job(port, job["job"])
    assert job["state"] == "done", job.get("error")
    r = job["result"]
    assert r["policy"] == "expert" and not r["uses_trace"] and r["predicted"] is None
    assert 1 <= r["steps"] <= MAX_STEPS == r["max_steps"]
    assert len(r["frames"]) == r["steps"] + 1 and r["frames"][0].startswith("data:image/jpeg;base64,")
    assert len(r["path"]) == r["steps"] + 1 and np.isfinite(r["trace_error"])
    assert r["trace"][0] == pytest.approx(GOOD[0], abs=1e-3)
    # Compiled once: the next rollouts of the scene reuse the programs; a second job waits its turn.
    first = request(port, "POST", "/api/run", dict(doc(GOOD, seed=1), max_steps=MAX_STEPS))[1]
    second = request(port, "POST", "/api/run", dict(doc(GOOD, seed=2), max_steps=MAX_STEPS))[1]
    assert second["position"] == 1, second
    for j in (first, second):
        done = wait_job(port, j["job"], timeout=120)
        assert done["state"] == "done" and done["result"]["timing"]["compile_s"] < 1.0, done.get("error")


def test_predicted_frames_of_a_video_policy(served):
    """predicted_frames feeds predict_video the first frame as the harness's first replanning step sees it."""
    import dataclasses

    from sva_jax.data.windows import WindowSpec

    seen = {}

    def fake_predict(history, mask, trace, lang, key):
        seen.update(history=history.shape, mask=(mask.shape, mask.dtype), trace=trace.shape, lang=lang.shape)
        return history[:, -1:].repeat(3, axis=1), None  # "predicts" the current frame

    class FakeBundle:  # only what the service reads of a PolicyBundle
        name, model, suite, run_dir, step, uses_trace = "fake", "sva", "tiny", None, 0, True
        window = WindowSpec(history=2, future=3, stride=4, chunk=8, image_hw=HW)
        embed_language = staticmethod(lambda langs: np.zeros((len(langs), 4), np.float32))
        predict_video = staticmethod(fake_predict)

    shared, _ = served  # its env, reset and render are compiled already
    service = SteerService(shared.cfg, policy=dataclasses.replace(shared.policy, bundle=FakeBundle,
                                                                   window=FakeBundle.window))
    assert service.has_video and service.info()["has_video"]
    (ep,) = parse_trace_json(doc(GOOD), service.tasks, HW, "test")
    frames = service.predicted_frames(ep)
    assert len(frames) == 3 and frames[0].startswith("data:image/png;base64,")
    assert seen["history"] == (1, 2, *HW, 3) and seen["mask"] == ((1, 2), np.dtype(bool))
    assert seen["trace"] == (1, *HW, 3) and seen["lang"] == (1, 4)
    decode = lambda url: cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    first = decode(service.first_frame(TASK, 0)["image"])
    predicted = decode(frames[0])
    assert predicted.shape[0] == shared.cfg.video_size and np.abs(predicted[::8, ::8].astype(int) - first).max() <= 1


def test_cli_bad_flags_print_one_error_line(capsys):
    for argv in (["--bogus", "3"], ["--port", "abc"], ["--port", "-5"]):
        refused_in_one_line(steer_main.parse_args, argv, capsys)


# ----------------------------------------------------------------------------- the page in headless Chromium


def _chromium():
    """(chromium, chromedriver) paths, installing Debian's packages if possible; else pytest.skip."""
    pytest.importorskip("selenium", reason="selenium is not installed (pip install selenium)")
    names = ("chromium", "chromedriver")
    if not all(shutil.which(n) for n in names) and shutil.which("apt-get") and os.geteuid() == 0:
        # A fresh machine's package lists are empty: update them first.
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update"], capture_output=True, timeout=600, env=env)
        subprocess.run(["apt-get", "install", "-y", "chromium", "chromium-driver"], capture_output=True, timeout=900,
                       env=env)
    found = [shutil.which(n) for n in names]
    if not all(found):
        pytest.skip("Debian's chromium and chromium-driver are not installed and cannot be installed here")
    return found


@pytest.mark.slow
def test_page_draw_run_and_screenshot(served, tmp_path):
    chromium, chromedriver = _chromium()
    shot = DOCS_SCREENSHOT if os.environ.get("SVA_JAX_UPDATE_DOCS") == "1" else str(tmp_path / "steer.png")
    from selenium import webdriver
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    service, port = served
    profile = tempfile.mkdtemp(prefix="steer-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-sync", f"--user-data-dir={profile}",
                 "--window-size=1280,800", "--hide-scrollbars"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=webdriver.ChromeService(executable_path=chromedriver), options=opts)
    try:
        driver.set_window_size(1280, 800)
        driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                               {"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": False})
        driver.get(f"http://127.0.0.1:{port}/")
        wait = WebDriverWait(driver, 120)
        wait.until(lambda d: d.execute_script("return document.getElementById('status').textContent")
                   .startswith("Draw a trace"))
        canvas = driver.find_element(By.ID, "draw")
        w = canvas.size["width"]
        scale = w / HW[1]
        ee = driver.execute_script("return state.ee")
        pts = [ee] + [[x, y] for x, y in GOOD[1:]]
        offsets = [((x + 0.5) * scale - w / 2, (y + 0.5) * scale - w / 2) for x, y in pts]
        chain = ActionChains(driver).move_to_element_with_offset(canvas, *map(int, offsets[0])).click_and_hold()
        for (x0, y0), (x1, y1) in zip(offsets, offsets[1:]):
            chain = chain.move_by_offset(int(round(x1 - x0)), int(round(y1 - y0)))
        chain.release().perform()
        n = driver.execute_script("return tracePoints().length")
        assert n >= 4, n
        run = driver.find_element(By.ID, "run")
        assert run.is_enabled()
        run.click()
        WebDriverWait(driver, 900).until(
            lambda d: d.execute_script("return !document.getElementById('metrics').hidden")
            or "failed" in d.find_element(By.ID, "status").text)
        assert not driver.find_element(By.ID, "metrics").get_attribute("hidden"), driver.find_element(By.ID, "status").text
        assert driver.execute_script("return state.video.length") >= 2
        assert "success" in driver.find_element(By.ID, "m-success").text  # the expert solves every tiny task
        # Hold on the last frame, so the screenshot shows the whole path drawn over the video.
        driver.execute_script("play(false); seek(state.video.length - 1);")
        time.sleep(0.5)  # the progress bar's transition
        os.makedirs(os.path.dirname(shot), exist_ok=True)
        driver.save_screenshot(shot)
        assert os.path.getsize(shot) > 10_000

        # The downloadable trace is an evaluator --traces file; a saved one loads back (rescaled to the image).
        drawn = driver.execute_script("return traceDocument()")
        (ep,) = parse_trace_json(drawn, service.tasks, HW, "page")
        assert ep.task == TASK and ep.seed == 0 and len(ep.trace) >= 2
        saved = os.path.join(profile, "saved.json")
        with open(saved, "w") as f:
            json.dump(doc([[0.5, 1.5], [15.5, 7.5]], task=get_suite("tiny")[1].name, seed=3, size=(16, 16)), f)
        driver.find_element(By.ID, "load").send_keys(saved)
        wait.until(lambda d: d.find_element(By.ID, "status").text.startswith("Loaded saved.json"))
        loaded = driver.execute_script("return traceDocument()")
        assert loaded["traces"][0]["task"] == get_suite("tiny")[1].name and loaded["traces"][0]["seed"] == 3
        assert np.allclose(loaded["traces"][0]["points"], [[1.5, 3.5], [31.5, 15.5]])
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
