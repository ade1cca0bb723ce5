"""Closed-loop, trace-steered rollouts of a whole suite as one vectorized MJX batch per scene.

Every episode (task, initial state, trace) of a scene is a world of one
batch; tasks are data (``env.task_batch``), so one compiled replanning step
serves them all. A replanning step is two jitted functions: ``plan`` reads
the frame history and lets the policy plan an action chunk; ``execute`` runs
``execute_steps`` control steps (the policy's ``control`` may override each
action, as the expert does) and returns the poses of what the next plan and
the sampled videos need. Every learned policy shares one ``execute``.
Python iterates it under a tqdm bar, renders those poses with the env's
frame renderer (``sim.render.FrameRenderer``: one compiled render program
of one chunk shape, the one data generation uses, so a machine compiles it
once) and stops when every world is done (done worlds freeze in ``env.step``).

Frames. The policy wants ``history`` frames ``stride`` steps apart, ending at
the current step. Replanning happens every ``E = execute_steps`` steps, so
only steps that are multiples of ``g = gcd(E, stride)`` can ever be history
frames: every world is rendered every ``g`` steps into a ring of
``(history - 1) * stride / g + 1`` frames, pre-filled with the first frame
(the repeated pre-start frames, flagged False in ``history_mask``), kept
on the host; each replanning step is given the ring's history frames. The
worlds sampled for videos are also rendered at every step they are active.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import sys
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from sva_jax import runtime
from sva_jax.data import loader, traces
from sva_jax.eval import metrics as eval_metrics
from sva_jax.eval.config import EvalConfig
from sva_jax.eval.episodes import Episode, EvalInputError
from sva_jax.eval.policy import EvalPolicy, PlanInput, as_eval_policy
from sva_jax.sim import env as env_lib
from sva_jax.sim import predicates
from sva_jax.sim.render import FrameRenderer, Poses
from sva_jax.suite import get_suite, scenes
from sva_jax.suite.task import Task

Array = Any


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeResult:
    index: int  # position in the episode list given to evaluate
    task: str
    trace_id: str
    seed: int
    repeat: int
    success: bool
    steps: int  # control steps taken (the episode stops when its goal holds)
    max_steps: int
    trace_error: float  # symmetric trace-following error, pixels at the model's resolution
    path_to_trace: float  # mean distance of the executed path to the trace (straying)
    trace_to_path: float  # mean distance of the trace to the executed path (coverage)
    path: np.ndarray  # (steps + 1, 2) executed EE pixels (camera.project of the EE), start included
    trace: np.ndarray  # (N, 2) steering trace pixels
    joint_values: tuple[float, ...] = ()  # final value of each joint atom of the goal (predicates.joint_values)

    def to_json(self) -> dict:
        return {
            "index": self.index, "task": self.task, "trace_id": self.trace_id, "seed": self.seed,
            "repeat": self.repeat, "success": bool(self.success), "steps": int(self.steps),
            "max_steps": int(self.max_steps), "trace_error": self.trace_error,
            "path_to_trace": self.path_to_trace, "trace_to_path": self.trace_to_path,
            "joint_values": [round(v, 4) for v in self.joint_values],
        }


@dataclasses.dataclass(frozen=True, eq=False)
class EvalResults:
    policy: str
    suite: str
    image_hw: tuple[int, int]
    control_dt: float  # seconds per control step
    episodes: list[EpisodeResult]
    frames: dict[int, np.ndarray]  # episode index -> (steps + 1, H, W, 3) uint8 for the sampled rollouts
    metrics: dict  # summary (see metrics.summarize); open-loop metrics are added by the CLI
    timing: dict


@functools.lru_cache(maxsize=8)
def scene_env(tasks: tuple[Task, ...], image_hw: tuple[int, int], shadows: bool = True,
              render_device: str = "default") -> env_lib.TabletopEnv:
    """One env per (scene tasks, image size, ...): cached so repeated evaluations reuse its compiled functions."""
    return env_lib.TabletopEnv(tasks, env_lib.EnvConfig(image_size=tuple(image_hw), render=True, shadows=shadows,
                                                        render_device=render_device))


@functools.lru_cache(maxsize=8)
def _start_fn(env: env_lib.TabletopEnv):
    """Jitted reset_to (shared by every policy evaluated in this env); its frames come from the frame renderer."""
    return jax.jit(jax.vmap(env.reset_to))


def start_worlds(env: env_lib.TabletopEnv, qpos: Array, task_batch) -> tuple[Any, np.ndarray]:
    """The worlds' first states and frames (B, H, W, 3) uint8 on the host (the evaluator and the steering page)."""
    state = _start_fn(env)(qpos, task_batch)
    return state, env.frame_renderer().render(Poses.from_data(state.data))


def initial_qpos(env: env_lib.TabletopEnv, episode: Episode, task_id: int) -> np.ndarray:
    """The episode's starting configuration: its stored state, or ``env.reset``'s sample for its seed."""
    nq, nv, nu = env.mj_model.nq, env.mj_model.nv, env.mj_model.nu
    if episode.init_state is not None:
        flat = np.asarray(episode.init_state, np.float64)
        if flat.shape == (nq,):
            return flat.astype(np.float32)
        if flat.shape == (nq + nv + nu,):
            return np.asarray(env.split_full_state(flat)[0], np.float32)
        raise EvalInputError(
            f"{episode.trace_id or episode.task}: init_state has {flat.size} values; scene "
            f"{env.scene.name!r} needs qpos ({nq}) or qpos+qvel+ctrl ({nq + nv + nu})"
        )
    return np.asarray(env.initial_qpos(jax.random.PRNGKey(episode.seed), env.task_arrays_list[task_id]), np.float32)


def _history_layout(window, execute_steps: int) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(g, ring length, ring positions of the history frames, their offsets in steps before now)."""
    g = math.gcd(execute_steps, window.stride)
    per = window.stride // g
    ring = (window.history - 1) * per + 1
    positions = np.arange(window.history) * per
    offsets = (window.history - 1 - np.arange(window.history)) * window.stride
    return g, ring, positions, offsets


# A replanning step is two compiled programs: ``plan`` (the policy's, once per replan) and ``execute`` (the
# control steps of the env, which depend on the policy only through its ``control`` function). Every learned
# policy passes its chunk through the same ``control``, so one execute program per scene batch serves them
# all: compiled once per process and, through JAX's persistent cache, loaded by the next evaluation on the
# machine. Most of a replanning step's compile is the MJX physics of the execute program (BUILD_NOTES.md).
_PROGRAMS: dict = {}  # key -> (owner kept alive with its key, jitted program)


def _cached(key: tuple, owner: Any, build: Callable[[], Any]):
    """The program stored under ``key`` if ``owner`` (what it closes over) is the one it was built for, else
    ``build()``'s, stored; the oldest of 16 is dropped."""
    hit = _PROGRAMS.get(key)
    if hit is not None and hit[0] is owner:
        return hit[1]
    if len(_PROGRAMS) >= 16:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    _PROGRAMS[key] = (owner, build())
    return _PROGRAMS[key][1]


def _make_replan(env, policy: EvalPolicy, execute_steps: int, video_worlds: np.ndarray):
    """``(plan, execute, ring)``: the jitted programs of a replanning step, reused for the same env, policy (plan)
    or ``control`` (execute), execute_steps and video worlds, so evaluating again hits the compiled programs."""
    g, ring, positions, offsets = _history_layout(policy.window, execute_steps)
    videos = tuple(np.asarray(video_worlds).tolist())
    plan = _cached(("plan", env, id(policy), int(execute_steps)), policy,
                   lambda: _build_plan(env, policy, execute_steps, offsets))
    execute = _cached(("execute", env, policy.control, int(execute_steps), g, videos), policy.control,
                      lambda: _build_execute(env, policy.control, execute_steps, g, np.asarray(videos, np.int32)))
    return plan, execute, _Ring(ring, positions)


def _build_plan(env, policy: EvalPolicy, execute_steps: int, offsets: np.ndarray):
    """``plan(loop, history, trace_img, lang, key) -> (carry, actions (B, execute_steps, 7))``."""

    def plan(loop, history, trace_img, lang, key):
        state, carry, t = loop
        mask = jnp.broadcast_to((t - offsets) >= 0, history.shape[:2])
        obs = PlanInput(state=state, history=loader.images_to_float(history), history_mask=mask,
                        trace=trace_img, lang=lang)
        carry, chunk = policy.plan(env, carry, obs, key)
        return carry, chunk[:, :execute_steps]

    return runtime.jit_model(plan)  # the policy's networks: no MJX


def _build_execute(env, control: Callable, execute_steps: int, g: int, video_worlds: np.ndarray):
    """``execute(loop, actions) -> (loop, out)``: ``execute_steps`` control steps in blocks of ``g``."""
    blocks = execute_steps // g
    has_video = len(video_worlds) > 0

    def execute(loop, actions):
        state, carry, t = loop

        def control_step(c, i):
            st, pc = c
            pc, action = control(env, pc, st, actions[:, i])
            new = jax.vmap(env.step)(st, action)
            out = {"ee_pixel": new.obs["ee_pixel"], "active": ~st.done}
            if has_video:
                out["video_poses"] = jax.tree.map(lambda x: x[video_worlds], Poses.from_data(new.data))
            return (new, pc), out

        def block(c, k):
            c, rec = jax.lax.scan(control_step, c, k * g + jnp.arange(g))
            return c, (rec, Poses.from_data(c[0].data))

        (state, carry), (rec, ring_poses) = jax.lax.scan(block, (state, carry), jnp.arange(blocks))
        rec = jax.tree.map(lambda x: x.reshape((execute_steps,) + x.shape[2:]), rec)
        out = dict(rec, ring_poses=ring_poses, done=state.done, success=state.success, step=state.step)
        return (state, carry, t + execute_steps), out

    # The loop carry is consumed by the next call: donate it so a long run reuses its buffers.
    return jax.jit(execute, donate_argnums=(0,))


@dataclasses.dataclass(frozen=True)
class _Ring:
    """The frame ring's length and where the policy's history frames sit in it (see the module docstring)."""

    length: int
    positions: np.ndarray

    def start(self, frame0: np.ndarray) -> np.ndarray:
        """(B, length, H, W, 3): every slot holds the first frame (the pre-start frames)."""
        return np.repeat(frame0[:, None], self.length, axis=1)

    def push(self, frames: np.ndarray, new: np.ndarray) -> np.ndarray:
        """The ring after a replanning step's block-end frames ``new`` (B, blocks, H, W, 3)."""
        return np.concatenate([frames, new], axis=1)[:, -self.length :]

    def history(self, frames: np.ndarray) -> np.ndarray:
        return frames[:, self.positions]


def _render_replan(frames: FrameRenderer, out: dict, video_worlds: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """A replanning step's frames in one call of the frame renderer: the ring's block-end frames
    (B, blocks, H, W, 3) and, per video world, the frames of the steps it was active in."""
    ring_poses = out["ring_poses"]  # leaves (blocks, B, ...)
    blocks, n = ring_poses.geom_xpos.shape[:2]
    parts = [Poses(*(np.swapaxes(x, 0, 1).reshape((n * blocks,) + x.shape[2:]) for x in ring_poses))]
    active = out["active"]
    for k, v in enumerate(video_worlds):
        parts.append(Poses(*(x[active[:, v], k] for x in out["video_poses"])))
    rgb = frames.render(Poses(*(np.concatenate(leaves) for leaves in zip(*parts))))
    counts = [len(p.geom_xpos) for p in parts]
    ring_rgb, *video = np.split(rgb, np.cumsum(counts)[:-1])
    return ring_rgb.reshape((n, blocks) + rgb.shape[1:]), video


def _compile_side_by_side(jobs: dict[str, Callable[[], Any]]) -> tuple[dict, dict, float]:
    """Run every compile job at once, one thread each (XLA compiles outside the GIL, so a scene's programs
    take about the longest one's time rather than the sum): (each job's result, each one's seconds, the
    wall seconds of the whole)."""
    def timed(job):
        t = time.perf_counter()
        result = job()
        return result, time.perf_counter() - t

    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(len(jobs), thread_name_prefix="eval-compile") as pool:
        futures = {name: pool.submit(timed, job) for name, job in jobs.items()}
        done = {name: f.result() for name, f in futures.items()}
    return ({n: r for n, (r, _) in done.items()}, {n: s for n, (_, s) in done.items()},
            time.perf_counter() - t0)


def _video_worlds(episodes: Sequence[Episode], members: Sequence[int], per_task: int) -> np.ndarray:
    """World indices (within a scene batch) of the first ``per_task`` episodes of each task."""
    seen: dict[str, int] = {}
    picked = []
    for w, i in enumerate(members):
        name = episodes[i].task
        if seen.get(name, 0) < per_task:
            seen[name] = seen.get(name, 0) + 1
            picked.append(w)
    return np.asarray(picked, np.int32)


@dataclasses.dataclass(frozen=True, eq=False)
class _SceneInputs:
    """One scene's batch: its episodes (``members``, indices into the episode list) as worlds."""

    index: int  # position of the scene in the suite (seeds its policy sampling)
    name: str
    env: env_lib.TabletopEnv
    members: list[int]
    task_ids: np.ndarray  # (B,) int32
    qpos: np.ndarray  # (B, nq) float32
    task_batch: Any  # env.task_batch, max_steps capped by EvalConfig.max_steps
    trace_img: Array  # (B, H, W, 3) float32 in [-1, 1]
    lang: Array  # (B, D) float32
    video_worlds: np.ndarray  # world indices whose frames are kept


@dataclasses.dataclass(frozen=True, eq=False)
class _SceneRollout:
    """What one scene's closed-loop run produced, per world."""

    members: list[int]
    success: np.ndarray  # (B,) bool
    steps: np.ndarray  # (B,) control steps taken
    limits: np.ndarray  # (B,) step limits
    paths: list[np.ndarray]  # (steps + 1, 2) executed EE pixels, start included
    joints: list[tuple[float, ...]]  # final values of the goal's joint atoms (predicates.joint_values)
    frames: dict[int, np.ndarray]  # episode index -> (steps + 1, H, W, 3) uint8
    compile_s: dict[str, float]  # per program: render, start, plan, execute (seconds, cache hits included)
    compile_wall_s: float  # the wall seconds of compiling them side by side (_compile_side_by_side)
    replans: int


def _check_inputs(policy: EvalPolicy, episodes: Sequence[Episode], cfg: EvalConfig) -> tuple[str, Sequence[Task]]:
    """(suite name, its tasks) once every episode is known to fit the policy and the suite."""
    suite = cfg.suite or (policy.bundle.suite if policy.bundle is not None else None)
    if suite is None:
        raise EvalInputError("no suite: set EvalConfig.suite (--suite)")
    if not episodes:
        raise EvalInputError("no episodes to evaluate")
    if policy.window.chunk < cfg.execute_steps:
        raise EvalInputError(f"--execute-steps {cfg.execute_steps} exceeds the policy's action chunk "
                             f"({policy.window.chunk})")
    try:
        suite_tasks = get_suite(suite)
    except KeyError as err:
        raise EvalInputError(f"--suite: {err.args[0]}") from None
    by_name = {t.name: t for t in suite_tasks}
    for e in episodes:
        if e.task not in by_name:
            raise EvalInputError(f"{e.trace_id or 'episode'}: unknown task {e.task!r}; suite {suite!r} has "
                                 f"{sorted(by_name)}")
        if tuple(e.image_hw) != policy.image_hw:
            raise EvalInputError(f"{e.trace_id or e.task}: trace is at {e.image_hw}, the policy sees {policy.image_hw}")
    return suite, suite_tasks


def _scene_inputs(policy: EvalPolicy, episodes: Sequence[Episode], suite_tasks: Sequence[Task],
                  cfg: EvalConfig) -> list[_SceneInputs]:
    """One batch per scene that has episodes: start states, step limits, trace images, instructions."""
    by_name = {t.name: t for t in suite_tasks}
    h, w = policy.image_hw
    out = []
    for index, (scene_name, scene_tasks) in enumerate(scenes(suite_tasks).items()):
        members = [i for i, e in enumerate(episodes) if by_name[e.task].scene == scene_name]
        if not members:
            continue
        env = scene_env(tuple(scene_tasks), policy.image_hw, cfg.shadows, cfg.render_device)
        task_ids = np.array([env.task_index(episodes[i].task) for i in members], np.int32)
        task_batch = env.task_batch(task_ids.tolist())
        if cfg.max_steps is not None:
            task_batch = dataclasses.replace(task_batch, max_steps=jnp.minimum(task_batch.max_steps, cfg.max_steps))
        trace_img = loader.images_to_float(np.stack(
            [traces.render_uint8(episodes[i].trace, h, w, policy.window.trace_thickness) for i in members]))
        lang = policy.embed_language([by_name[episodes[i].task].language for i in members])
        out.append(_SceneInputs(
            index=index, name=scene_name, env=env, members=members, task_ids=task_ids,
            qpos=np.stack([initial_qpos(env, episodes[i], tid) for i, tid in zip(members, task_ids)]),
            task_batch=task_batch, trace_img=trace_img, lang=jnp.asarray(lang, jnp.float32),
            video_worlds=_video_worlds(episodes, members, cfg.videos_per_task)))
    return out


def _rollout_scene(policy: EvalPolicy, scene: _SceneInputs, cfg: EvalConfig) -> _SceneRollout:
    """Compile (timed apart) and run one scene's batch until every world is done or at its step limit."""
    env, n = scene.env, len(scene.members)
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), scene.index)
    qpos = jnp.asarray(scene.qpos)
    frames = env.frame_renderer()
    # Lowered from the inputs' shapes alone, each from the one before's output shapes, then compiled side by
    # side (a minute and more on a GPU: the execute program's MJX physics, the plan program's networks).
    plan, execute, ring = _make_replan(env, policy, cfg.execute_steps, scene.video_worlds)
    start = _start_fn(env).trace(qpos, scene.task_batch)
    h, w = policy.image_hw
    history = jax.ShapeDtypeStruct((n, len(ring.positions), h, w, 3), jnp.uint8)
    carry0 = policy.init(env, scene.task_ids)
    loop = (start.out_info, carry0, jnp.int32(0))
    plan = plan.trace(loop, history, scene.trace_img, scene.lang, key)
    carry, actions = plan.out_info
    execute = execute.trace((loop[0], carry, loop[2]), actions)
    programs, compile_s, compile_wall_s = _compile_side_by_side(
        {"render": frames.compile, "start": start.lower().compile, "plan": plan.lower().compile,
         "execute": execute.lower().compile})
    start, plan, execute = programs["start"], programs["plan"], programs["execute"]
    state = start(qpos, scene.task_batch)
    frame0 = frames.render(Poses.from_data(state.data))
    ring_frames = ring.start(frame0)
    loop = (state, carry0, jnp.int32(0))
    paths = [[p] for p in np.asarray(state.obs["ee_pixel"])]
    video = {int(v): [np.asarray(frame0[v])] for v in scene.video_worlds}
    limits = np.asarray(scene.task_batch.max_steps)
    out = {"success": np.asarray(state.success), "step": np.asarray(state.step)}
    bar = tqdm(range(int(math.ceil(int(limits.max()) / cfg.execute_steps))), unit="replan", file=sys.stderr,
               desc=f"eval {scene.name} ({n} worlds)", disable=not cfg.progress)
    replans = 0
    for r in bar:
        carry, actions = plan(loop, ring.history(ring_frames), scene.trace_img, scene.lang, jax.random.fold_in(key, r))
        loop, out = execute((loop[0], carry, loop[2]), actions)
        out = jax.device_get(out)
        new_frames, video_frames = _render_replan(frames, out, scene.video_worlds)
        ring_frames = ring.push(ring_frames, new_frames)
        _append_steps(out, paths, video, video_frames, scene.video_worlds)
        replans += 1
        bar.set_postfix(done=f"{int(out['done'].sum())}/{n}", success=int(out["success"].sum()))
        if out["done"].all():
            break
    bar.close()
    return _SceneRollout(
        members=scene.members, success=np.asarray(out["success"], bool), steps=np.asarray(out["step"]),
        limits=limits, paths=[np.asarray(p, np.float32) for p in paths],
        joints=predicates.joint_values(scene.task_batch.goal, jax.device_get(loop[0].data.qpos)),
        frames={scene.members[v]: np.stack(f) for v, f in video.items()},
        compile_s=compile_s, compile_wall_s=compile_wall_s, replans=replans)


def _append_steps(out: dict, paths: list[list], video: dict[int, list], video_frames: list[np.ndarray],
                  video_worlds: np.ndarray) -> None:
    """Add a replanning step's executed steps (``out["active"]`` (E, B)) to the worlds' paths, and the video
    worlds' frames of those steps (``_render_replan``) to their videos."""
    active = out["active"]
    for b in range(len(paths)):
        if active[:, b].any():
            paths[b].extend(out["ee_pixel"][active[:, b], b])
    for v, f in zip(video_worlds, video_frames):
        video[int(v)].extend(f)


def _episode_results(episodes: Sequence[Episode], rollouts: Sequence[_SceneRollout],
                     num_resample: int) -> list[EpisodeResult]:
    """Every episode's result, in the order of ``episodes``, scored with ``eval.metrics.trace_errors``."""
    world = {i: (r, b) for r in rollouts for b, i in enumerate(r.members)}
    order = range(len(episodes))
    paths = [world[i][0].paths[world[i][1]] for i in order]
    trace_arrays = [np.asarray(e.trace, np.float32) for e in episodes]
    errors = eval_metrics.trace_errors(paths, trace_arrays, num_resample)
    results = []
    for i in order:
        r, b = world[i]
        e = episodes[i]
        results.append(EpisodeResult(
            index=i, task=e.task, trace_id=e.trace_id, seed=e.seed, repeat=e.repeat,
            success=bool(r.success[b]), steps=int(r.steps[b]), max_steps=int(r.limits[b]),
            trace_error=float(errors["trace_error"][i]), path_to_trace=float(errors["path_to_trace"][i]),
            trace_to_path=float(errors["trace_to_path"][i]), joint_values=r.joints[b], path=paths[i],
            trace=trace_arrays[i]))
    return results


def _timing(rollouts: Sequence[_SceneRollout], results: Sequence[EpisodeResult], wall_s: float) -> dict:
    """Compilation apart from the rollout wall time a user sees once the programs exist (host work included).

    ``compile_s`` is the wall time of compiling, summed over scenes (a scene's programs compile side by side:
    :func:`_compile_side_by_side`); ``compile_programs_s`` each program's (render, start, plan, execute)
    own seconds summed over scenes, which add up to more than ``compile_s``; and ``compile_max_program_s``
    the longest single program's compile (the budget is per program)."""
    per_program: dict[str, float] = {}
    for r in rollouts:
        for name, s in r.compile_s.items():
            per_program[name] = per_program.get(name, 0.0) + float(s)
    compile_s = float(sum(r.compile_wall_s for r in rollouts))
    run_s = wall_s - compile_s
    return {"compile_s": compile_s, "compile_programs_s": per_program,
            "compile_max_program_s": float(max(s for r in rollouts for s in r.compile_s.values())),
            "run_s": run_s, "replans": int(sum(r.replans for r in rollouts)),
            "worlds": len(results), "control_steps": int(sum(r.steps for r in results)),
            "episodes_per_s": len(results) / max(run_s, 1e-9)}


def evaluate(policy_or_bundle, episodes: Sequence[Episode], cfg: EvalConfig = EvalConfig()) -> EvalResults:
    """Run every episode closed loop (one batch per scene) and score success and trace following.

    ``policy_or_bundle``: a ``PolicyBundle``, an :class:`EvalPolicy` or "expert".
    ``cfg.suite`` names the tasks' suite (default: the bundle's). Pure
    computation: nothing is written (see :func:`sva_jax.eval.outputs.write_outputs`).
    """
    policy = as_eval_policy(policy_or_bundle, (cfg.image_size, cfg.image_size), cfg.execute_steps)
    suite, suite_tasks = _check_inputs(policy, episodes, cfg)
    t0 = time.perf_counter()
    batches = _scene_inputs(policy, episodes, suite_tasks, cfg)
    rollouts = [_rollout_scene(policy, scene, cfg) for scene in batches]
    wall_s = time.perf_counter() - t0
    results = _episode_results(episodes, rollouts, cfg.trace_resample)
    physics = batches[0].env.config.physics
    return EvalResults(
        policy=policy.name, suite=suite, image_hw=policy.image_hw,
        control_dt=float(physics.timestep * physics.substeps), episodes=results,
        frames={i: f for r in rollouts for i, f in r.frames.items()}, metrics=eval_metrics.summarize(results),
        timing=_timing(rollouts, results, wall_s),
    )
