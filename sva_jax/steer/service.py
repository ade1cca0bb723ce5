"""The rollout service behind the steering page: first frames, a one-at-a-time job queue, encoded results.

Everything simulated goes through the evaluator's own code: the episode comes
from :func:`sva_jax.eval.episodes.parse_trace_json` (done by the server), the
rollout from :func:`sva_jax.eval.harness.evaluate` with one episode, the
overlay from :func:`sva_jax.eval.outputs.overlay_frames`. The scene env and its
reset + render are cached by the harness; the jitted replanning step, which
``evaluate`` builds afresh per call, is kept by :func:`reuse_replan_programs`,
so each scene compiles once and later requests reuse its programs.

Jobs run in one background thread, first come first served; a job reports its
place in the queue while it waits, then its phase and elapsed time (the
harness exposes no per-step callback, so the page shows time, with the last
run's duration of that scene as the estimate).
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import threading
import time
import traceback
import uuid
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sva_jax import runtime
from sva_jax.data import loader, traces
from sva_jax.eval import harness, outputs
from sva_jax.eval.config import EvalConfig
from sva_jax.eval.episodes import Episode, EvalInputError
from sva_jax.eval.policy import EvalPolicy, as_eval_policy, expert_policy, observed_proprio
from sva_jax.suite import get_suite, scenes


@dataclasses.dataclass(frozen=True)
class SteerConfig:
    """``python -m sva_jax.steer [--run-dir RUN] [--port 8765] [--host 127.0.0.1] [--suite tiny]``."""

    run_dir: str | None = None  # trained run to steer (sva_jax.train.policy.load_bundle); default: the scripted expert
    port: int = 8765  # 0: any free port
    host: str = "127.0.0.1"  # only this machine; pass 0.0.0.0 to serve the network
    suite: str | None = None  # default: the run's suite, or tiny for the expert
    image_size: int = 128  # expert only: render size (a trained policy fixes its own)
    max_steps: int | None = None  # cap on every rollout's step limit (default: the task's own)
    execute_steps: int = 8  # actions of each predicted chunk executed before replanning
    seed: int = 0  # policy sampling key
    video_size: int = 256  # rollout frames are upscaled (nearest) to at least this many pixels
    jpeg_quality: int = 90
    max_body_bytes: int = 65536  # larger request bodies are refused (413)
    max_queue: int = 8  # waiting rollouts at most; more are refused (503)
    keep_jobs: int = 16  # finished jobs kept for polling
    shadows: bool = True

    def __post_init__(self):
        for name in ("image_size", "execute_steps", "video_size", "max_body_bytes", "max_queue", "keep_jobs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")


def encode_image(rgb: np.ndarray, fmt: str = ".png", quality: int = 90) -> str:
    """An RGB uint8 image as a ``data:`` URL (PNG or JPEG through cv2.imencode)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == ".jpg" else []
    ok, buf = cv2.imencode(fmt, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise RuntimeError(f"cv2.imencode({fmt}) failed")
    mime = "image/jpeg" if fmt == ".jpg" else "image/png"
    return f"data:{mime};base64,{base64.b64encode(buf.tobytes()).decode('ascii')}"


def upscale(rgb: np.ndarray, min_size: int) -> np.ndarray:
    """Nearest-neighbour upscale by an integer factor so the short side reaches ``min_size``."""
    h, w = rgb.shape[:2]
    s = max(1, -(-min_size // min(h, w)))
    return cv2.resize(rgb, (w * s, h * s), interpolation=cv2.INTER_NEAREST)


def load_policy(cfg: SteerConfig) -> EvalPolicy:
    """The scripted expert, or the trained policy of ``cfg.run_dir``."""
    if cfg.run_dir is None:
        return expert_policy((cfg.image_size, cfg.image_size), cfg.execute_steps)
    from sva_jax.train import policy as policy_lib

    try:
        bundle = policy_lib.load_bundle(cfg.run_dir)
    except (FileNotFoundError, ValueError, KeyError, OSError) as err:
        raise EvalInputError(f"{cfg.run_dir}: cannot load the trained policy ({err}) (--run-dir)") from None
    return as_eval_policy(bundle)


@dataclasses.dataclass
class Job:
    """One requested rollout; mutated only by the service under its lock."""

    id: str
    episode: Episode
    max_steps: int | None
    state: str = "queued"  # queued | running | done | error
    phase: str = "waiting"
    submitted: float = dataclasses.field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    result: dict | None = None
    error: str | None = None


class SteerService:
    """Policy + suite + a FIFO of rollout jobs run by one worker thread (``start`` / ``close``)."""

    def __init__(self, cfg: SteerConfig = SteerConfig(), policy: Any = None):
        self.cfg = cfg
        self.policy = load_policy(cfg) if policy is None else as_eval_policy(
            policy, (cfg.image_size, cfg.image_size), cfg.execute_steps)
        bundle = self.policy.bundle
        self.suite = cfg.suite or (bundle.suite if bundle is not None else "tiny")
        try:
            self.tasks = tuple(get_suite(self.suite))
        except KeyError as err:
            raise EvalInputError(f"--suite: {err.args[0]}") from None
        self.by_name = {t.name: t for t in self.tasks}
        self.scene_groups = scenes(self.tasks)
        self.image_hw = self.policy.image_hw
        self._lock = threading.Condition()
        self._render_lock = threading.Lock()
        self._pending: collections.deque[Job] = collections.deque()
        self._jobs: collections.OrderedDict[str, Job] = collections.OrderedDict()
        self._frames: dict[tuple[str, int], dict] = {}
        self._last_run_s: dict[str, float] = {}  # scene -> seconds of its last rollout (progress estimate)
        self._predict = None
        self._thread: threading.Thread | None = None
        self._closed = False

    # ------------------------------------------------------------------ description
    @property
    def has_video(self) -> bool:
        return self.policy.bundle is not None and self.policy.bundle.predict_video is not None

    def info(self) -> dict:
        bundle = self.policy.bundle
        model = getattr(bundle, "model", "expert")
        steered = bool(self.policy.uses_trace) and model != "uva"  # UVA is conditioned on language only
        if bundle is None:
            note = "Scripted expert: it follows its own plan and ignores the drawn trace (no predicted frames)."
        elif not steered:
            note = f"{self.policy.name} ignores the drawn trace (it is conditioned on language only)."
        else:
            note = f"{self.policy.name} is steered by the drawn trace."
        return {
            "policy": self.policy.name, "model": model, "uses_trace": steered,
            "has_video": self.has_video, "note": note, "suite": self.suite, "image_size": list(self.image_hw),
            "max_steps": self.cfg.max_steps, "run_dir": getattr(bundle, "run_dir", None),
            "checkpoint_step": getattr(bundle, "step", None),
            "tasks": [{"name": t.name, "language": t.language, "max_steps": int(t.max_steps)} for t in self.tasks],
        }

    def _env(self, task: str):
        scene_tasks = self.scene_groups[self.by_name[task].scene]
        return harness.scene_env(tuple(scene_tasks), self.image_hw, self.cfg.shadows)

    def _start(self, episode: Episode) -> tuple[np.ndarray, dict]:
        """(first frame (H, W, 3) uint8, the env's observation (a batch of one)) of the episode's initial state,
        as the harness starts it."""
        env = self._env(episode.task)
        task_id = env.task_index(episode.task)
        qpos = harness.initial_qpos(env, episode, task_id)
        state, frames = harness.start_worlds(env, jnp.asarray(qpos[None]), env.task_batch([task_id]))
        return frames[0], state.obs

    def first_frame(self, task: str, seed: int) -> dict:
        """The agentview image a trace is drawn on (PNG data URL) and the gripper's pixel in it."""
        if task not in self.by_name:
            raise EvalInputError(f"task: unknown task {task!r}; suite {self.suite!r} has {sorted(self.by_name)}")
        with self._render_lock:
            if (task, seed) not in self._frames:
                frame, obs = self._start(Episode(task=task, trace=np.zeros((0, 2), np.float32),
                                                 image_hw=self.image_hw, seed=seed))
                ee = np.asarray(obs["ee_pixel"][0], np.float32)
                self._frames[(task, seed)] = {"task": task, "seed": seed, "image_size": list(self.image_hw),
                                              "image": encode_image(frame), "ee": ee.tolist()}
                while len(self._frames) > 256:
                    self._frames.pop(next(iter(self._frames)))
            return self._frames[(task, seed)]

    # ------------------------------------------------------------------ jobs
    def start(self) -> "SteerService":
        if self._thread is None:
            self._thread = threading.Thread(target=self._worker, name="steer-rollouts", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def submit(self, episode: Episode, max_steps: int | None = None) -> dict:
        """Queue a rollout of ``episode``; raises :class:`QueueFull` when ``max_queue`` wait already."""
        cap = [v for v in (max_steps, self.cfg.max_steps) if v is not None]
        job = Job(id=uuid.uuid4().hex[:12], episode=episode, max_steps=min(cap) if cap else None)
        with self._lock:
            if len(self._pending) >= self.cfg.max_queue:
                raise QueueFull(f"{len(self._pending)} rollouts are waiting (max_queue {self.cfg.max_queue}); "
                                "try again when one has finished")
            self._pending.append(job)
            self._jobs[job.id] = job
            self._forget_old()
            self._lock.notify_all()
            return self._describe(job)

    def job(self, job_id: str) -> dict | None:
        with self._lock:
            job = self._jobs.get(job_id)
            return None if job is None else self._describe(job)

    def _forget_old(self) -> None:
        finished = [j.id for j in self._jobs.values() if j.state in ("done", "error")]
        for jid in finished[: max(0, len(finished) - self.cfg.keep_jobs)]:
            del self._jobs[jid]

    def _describe(self, job: Job) -> dict:
        out = {"job": job.id, "state": job.state, "phase": job.phase, "task": job.episode.task,
               "seed": job.episode.seed}
        if job.state == "queued":
            out["position"] = list(self._pending).index(job) + (1 if self._running() else 0)
        if job.started is not None:
            out["elapsed_s"] = round((job.finished or time.time()) - job.started, 2)
            estimate = self._last_run_s.get(self.by_name[job.episode.task].scene)
            out["estimate_s"] = None if estimate is None else round(estimate, 1)
        if job.error is not None:
            out["error"] = job.error
        if job.result is not None:
            out["result"] = job.result
        return out

    def _running(self) -> bool:
        return any(j.state == "running" for j in self._jobs.values())

    def _worker(self) -> None:
        while True:
            with self._lock:
                while not self._pending and not self._closed:
                    self._lock.wait()
                if self._closed:
                    return
                job = self._pending.popleft()
                job.state, job.phase, job.started = "running", "rollout", time.time()
            try:
                result = self._rollout(job)
                with self._lock:
                    job.state, job.phase, job.result = "done", "done", result
            except Exception as err:  # a failed rollout fails its job, never the server
                traceback.print_exc()
                with self._lock:
                    job.state, job.phase = "error", "error"
                    job.error = str(err) if isinstance(err, EvalInputError) else f"{type(err).__name__}: {err}"
            finally:
                with self._lock:
                    job.finished = time.time()
                    self._forget_old()

    def _set_phase(self, job: Job, phase: str) -> None:
        with self._lock:
            job.phase = phase

    def _rollout(self, job: Job) -> dict:
        """Run the job's episode through the harness and encode the overlaid video + metrics."""
        ep = job.episode
        cfg = EvalConfig(suite=self.suite, image_size=self.image_hw[0], execute_steps=self.cfg.execute_steps,
                         max_steps=job.max_steps, seed=self.cfg.seed, videos_per_task=1, progress=False,
                         shadows=self.cfg.shadows)
        t0 = time.time()
        res = harness.evaluate(self.policy, [ep], cfg)  # the harness reuses its jitted step per policy
        self._last_run_s[self.by_name[ep.task].scene] = time.time() - t0
        r = res.episodes[0]
        predicted = None
        if self.has_video:
            self._set_phase(job, "predicting")
            predicted = self.predicted_frames(ep)
        self._set_phase(job, "encoding")
        video = outputs.overlay_frames(res.frames[0], r.trace, r.path, self.cfg.video_size)
        return {
            "policy": res.policy, "uses_trace": self.info()["uses_trace"],
            "success": bool(r.success), "steps": int(r.steps), "max_steps": int(r.max_steps),
            "trace_error": _finite(r.trace_error), "path_to_trace": _finite(r.path_to_trace),
            "trace_to_path": _finite(r.trace_to_path),
            "fps": 1.0 / res.control_dt, "image_size": list(res.image_hw),
            "trace": r.trace.tolist(), "path": r.path.tolist(),
            "frames": [encode_image(f, ".jpg", self.cfg.jpeg_quality) for f in video],
            "predicted": predicted, "timing": {k: _finite(v) for k, v in res.timing.items()},
        }

    def predicted_frames(self, ep: Episode) -> list[str] | None:
        """The model's predicted future frames for the first chunk (PNG data URLs), or None without a video head.

        The history is the first frame repeated (only the last flagged real), as
        the harness's first replanning step sees it, with the harness's first key.
        """
        bundle = self.policy.bundle
        if bundle is None or bundle.predict_video is None:
            return None
        if self._predict is None:
            self._predict = runtime.jit_model(bundle.predict_video)
        h, w = self.image_hw
        with self._render_lock:
            frame, obs = self._start(ep)
        n = self.policy.window.history
        history = jnp.broadcast_to(loader.images_to_float(frame[None, None]), (1, n, h, w, 3))
        mask = jnp.asarray(np.arange(n)[None] == n - 1)
        trace = loader.images_to_float(traces.render_uint8(ep.trace, h, w, self.policy.window.trace_thickness)[None])
        lang = jnp.asarray(bundle.embed_language([self.by_name[ep.task].language]), jnp.float32)
        scene_index = list(self.scene_groups).index(self.by_name[ep.task].scene)
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), scene_index), 0)
        keys = self.policy.window.proprio
        extra = {"proprio": observed_proprio(obs, keys)} if keys else {}
        future, _ = self._predict(history, mask, trace, lang, key, **extra)
        future = np.asarray(jnp.clip((future[0] + 1.0) * 127.5, 0, 255)).astype(np.uint8)
        return [encode_image(upscale(f, self.cfg.video_size)) for f in future]


class QueueFull(RuntimeError):
    """Too many rollouts waiting."""


def _finite(v: Any) -> Any:
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    return v
