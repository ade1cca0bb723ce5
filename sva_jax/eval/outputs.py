"""Evaluation outputs: metrics.json, report.md, mp4 rollouts with the trace drawn over them, an MCAP log.

Open-loop evaluations add ``open_loop_windows.json``: one line per held-out
window (its file, demo, step, trace span and its own action MSE, PSNR,
SSIM). metrics.json keeps the pooled values, their 95 % intervals and the
windows' digest, so tables read one small file and a reader can still
recompute any interval from the windows.

Everything is written into a temporary folder beside the destination and
renamed onto it at the end, so a failed run leaves no partial output (and
an earlier result under the same name stays until the new one is complete).

MCAP topics (sim time, one control step = ``control_dt``):
  /episode_XXX/camera   foxglove.CompressedImage (JPEG), every ``mcap_every``-th step of a sampled rollout
  /episode_XXX/trace    foxglove.ImageAnnotations: the steering trace (red, fading like the trace image)
  /episode_XXX/path     foxglove.ImageAnnotations: the executed EE path up to that frame (cyan)
  /eval/episodes        JSON, one message per episode (task, success, steps, trace errors)
  /eval/metrics         JSON, the summary
"""

from __future__ import annotations

import json
import math
import os
import warnings
from typing import Any

import cv2
import numpy as np

from sva_jax.data import traces
from sva_jax.io import atomic_dir
from sva_jax.logging.mcap_log import McapLogger
from sva_jax.sim import camera as camera_lib

PATH_RGB = (0, 255, 255)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def _fade_rgba(points: np.ndarray) -> np.ndarray:
    """Per-point colours of a trace: red falling 1.0 -> 0.5 with arc length, as in the trace image."""
    seg = np.hypot(*np.diff(points, axis=0).T) if len(points) > 1 else np.zeros(0)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = arc / arc[-1] if arc[-1] > 0 else np.zeros_like(arc)
    red = traces.FADE_START + (traces.FADE_END - traces.FADE_START) * s
    return np.stack([red, np.zeros_like(red), np.zeros_like(red), np.ones_like(red)], axis=1)


def overlay_frames(frames: np.ndarray, trace: np.ndarray, path: np.ndarray, min_size: int = 256) -> np.ndarray:
    """Upscaled frames (T, H', W', 3) uint8 with the trace image blended in and the path so far drawn."""
    h, w = frames.shape[1:3]
    scale = max(1, int(math.ceil(min_size / min(h, w))))
    big_hw = (h * scale, w * scale)
    trace_big = np.asarray(camera_lib.rescale_pixels(trace, (h, w), big_hw), np.float32)
    path_big = np.asarray(camera_lib.rescale_pixels(path, (h, w), big_hw), np.float32)
    trace_img = traces.render(trace_big, *big_hw, thickness=max(2, scale))
    # Opacity follows the trace image's red (1.0 -> 0.5 along the trace), so the start reads stronger.
    alpha = 0.9 * np.clip(trace_img[..., :1], 0.0, 1.0)
    red = np.array([255.0, 0.0, 0.0], np.float32)
    out = []
    for t, frame in enumerate(frames):
        big = cv2.resize(frame, (big_hw[1], big_hw[0]), interpolation=cv2.INTER_NEAREST).astype(np.float32)
        big = np.clip(big * (1.0 - alpha) + alpha * red, 0, 255).astype(np.uint8)
        upto = path_big[: t + 1]
        if len(upto) >= 2:
            pts = np.round(upto * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(big, [pts], False, PATH_RGB, max(1, scale // 2), cv2.LINE_AA, 4)
        out.append(big)
    return np.stack(out)


def require_video_writer() -> None:
    """Fail before any rollout, not after, when mp4 writing cannot work (imageio-ffmpeg missing)."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise RuntimeError("mp4 videos need imageio-ffmpeg (pip install imageio-ffmpeg, a declared dependency "
                           "of sva_jax), or pass --videos-per-task 0") from None


def write_video(path: str, frames: np.ndarray, fps: float) -> None:
    """H.264 mp4 through imageio-ffmpeg (yuv420p, so every player opens it)."""
    import imageio.v2 as imageio

    with warnings.catch_warnings():
        # ffmpeg is started with fork+exec (subprocess), which is safe; JAX's fork warning is noise here.
        warnings.filterwarnings("ignore", message="os.fork\\(\\) was called", category=RuntimeWarning)
        _write_video(imageio, path, frames, fps)


def _write_video(imageio, path: str, frames: np.ndarray, fps: float) -> None:
    with imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1,
                            ffmpeg_log_level="error", output_params=["-pix_fmt", "yuv420p"]) as writer:
        for f in frames:
            writer.append_data(f)


def _video_name(index: int, task: str, success: bool) -> str:
    return f"{index:03d}_{task}_{'success' if success else 'fail'}.mp4"


def write_mcap(path: str, results, config: dict, mcap_every: int) -> None:
    step_ns = int(round(results.control_dt * 1e9))
    with McapLogger(path, step_period_ns=step_ns) as log:
        log.add_metadata("eval", {"policy": results.policy, "suite": results.suite,
                                  "config": json.dumps(_jsonable(config))})
        for index, frames in sorted(results.frames.items()):
            ep = results.episodes[index]
            prefix = f"/episode_{index:03d}"
            trace_poly = [(ep.trace, _fade_rgba(ep.trace), 2.0)]
            for t in sorted(set(range(0, len(frames), mcap_every)) | {len(frames) - 1}):
                log.log_image(f"{prefix}/camera", frames[t], step=t, frame_id=prefix, format="jpeg")
                log.log_annotations(f"{prefix}/trace", step=t, polylines=trace_poly)
                upto = ep.path[: t + 1]
                if len(upto) < 2:
                    upto = np.repeat(upto[:1], 2, axis=0)
                log.log_annotations(f"{prefix}/path", step=t, polylines=[(upto, (0.0, 1.0, 1.0, 1.0), 1.5)])
        for ep in results.episodes:
            log.log_json("/eval/episodes", ep.to_json(), step=ep.steps)
        log.log_json("/eval/metrics", results.metrics, step=max([e.steps for e in results.episodes] + [0]))


def format_table(metrics: dict) -> str:
    """The metrics table printed at the end of a run (plain text, also the core of report.md)."""
    def row(name: str, s: dict, err: float, steps: str) -> str:
        count = f"{s['successes']}/{s['trials']}"
        ci = f"[{s['ci_low']:.2f}, {s['ci_high']:.2f}]"
        return f"{name:45s} {count:>8s} {ci:>13s} {err:13.2f} {steps:>7s}"

    lines = [f"{'task':45s} {'success':>8s} {'95% CI':>13s} {'trace err px':>13s} {'steps':>7s}"]
    for name, m in metrics["per_task"].items():
        lines.append(row(name, m["success"], m["trace_error"], f"{m['mean_steps']:.1f}"))
    lines.append(row("overall", metrics["success"]["overall"], metrics["trace_error"], ""))
    ol = metrics.get("open_loop")
    if ol:
        lines.append("")
        lines.append(f"open loop on {ol['windows']} held-out windows (95 % bootstrap intervals): action MSE "
                     f"(normalized) {ol['action_mse']:.4f}{_ci_text(ol.get('action_mse_ci'), '.4f')}")
        if "psnr_db" in ol:
            ssim = "n/a" if ol.get("ssim") is None else f"{ol['ssim']:.3f}{_ci_text(ol.get('ssim_ci'), '.3f')}"
            lines.append(f"  PSNR {ol['psnr_db']:.2f} dB{_ci_text(ol.get('psnr_db_ci'), '.2f')}, SSIM {ssim}")
            fvd = ol.get("fvd")
            if fvd:
                lines.append(f"  {fvd['metric']}: {fvd['value']:.2f}{_ci_text(fvd.get('ci'), '.2f')}")
    return "\n".join(lines)


def _programs(timing: dict) -> str:
    """" (side by side: render 1.3 s, start 4.0 s, plan 8.1 s, execute 47.0 s)" where the timing has each
    program's compile (the programs compile at once, so their seconds add up to more than the total)."""
    programs = timing.get("compile_programs_s")
    return "" if not programs else " (side by side: " + ", ".join(f"{k} {v:.1f} s" for k, v in programs.items()) + ")"


def format_timing(timing: dict) -> str:
    """One line: rollout wall time after compilation, and throughput."""
    return (f"rollouts: {timing['worlds']} episodes, {timing['control_steps']} control steps in {timing['run_s']:.1f} s "
            f"after {timing['compile_s']:.1f} s of compilation{_programs(timing)} ({timing['episodes_per_s']:.2f} episodes/s, "
            f"{timing['control_steps'] / max(timing['run_s'], 1e-9):.0f} control steps/s)"
            + (f"; open loop {timing['open_loop_s']:.1f} s beside them (waited {timing['open_loop_waited_s']:.1f} s "
               f"after)" if "open_loop_s" in timing else ""))


def _report_md(results, metrics: dict, header: dict, videos: list[str]) -> str:
    rows = ["| task | success | 95 % Wilson CI | trace error (px) | path->trace | trace->path | mean steps |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, m in metrics["per_task"].items():
        s = m["success"]
        rows.append(f"| {name} | {s['successes']}/{s['trials']} ({s['rate'] * 100:.0f} %) | "
                    f"[{s['ci_low']:.2f}, {s['ci_high']:.2f}] | {m['trace_error']:.2f} | {m['path_to_trace']:.2f} | "
                    f"{m['trace_to_path']:.2f} | {m['mean_steps']:.1f} |")
    o = metrics["success"]["overall"]
    rows.append(f"| **overall** | {o['successes']}/{o['trials']} ({o['rate'] * 100:.0f} %) | "
                f"[{o['ci_low']:.2f}, {o['ci_high']:.2f}] | {metrics['trace_error']:.2f} | "
                f"{metrics['path_to_trace']:.2f} | {metrics['trace_to_path']:.2f} | |")
    lines = [f"# Evaluation: {header['policy']} on {header['trace_set']} traces", ""]
    lines += [f"- {k}: {v}" for k, v in header.items()]
    lines += [f"- {format_timing(results.timing)}"]
    lines += ["", f"Success (mean over tasks {metrics['success']['mean_over_tasks'] * 100:.1f} %) and trace following "
              f"(pixels at {results.image_hw[1]}x{results.image_hw[0]}; 0.5 x (path->trace + trace->path), both "
              "curves resampled by arc length):", ""] + rows
    ended: dict[str, list[str]] = {}  # where a failed episode left its goal's joints
    for e in results.episodes:
        if e.joint_values and not e.success:
            ended.setdefault(e.task, []).append(" / ".join(f"{v:.3f}" for v in e.joint_values))
    if ended:
        lines += ["", "Where the failed episodes left the goal's joint (a drawer's opening in m, a knob's angle in rad; "
                  "metrics.json `joint_values` has every episode's):", ""]
        lines += [f"- {task}: {', '.join(ended[task])}" for task in sorted(ended)]
    ol = metrics.get("open_loop")
    if ol:
        sel = ol.get("window_selection") or {}
        chosen = (f"Windows: {ol['windows']} of {sel.get('candidates', '?')} candidates, traces "
                  f"{sel.get('traces', 'policy')}, digest {sel.get('digest', '?')} (every window in "
                  f"{sel.get('file', 'n/a')}). Brackets: 95 % percentile-bootstrap intervals over windows.")
        mse = (f"- action MSE (normalized to [-1, 1] with the run's action stats): {ol['action_mse']:.4f}"
               f"{_ci_text(ol.get('action_mse_ci'), '.4f')}")
        lines += ["", f"## Open loop ({ol['windows']} held-out windows)", "", chosen, "", mse]
        if "psnr_db" in ol:
            lines.append(f"- PSNR: {ol['psnr_db']:.2f} dB{_ci_text(ol.get('psnr_db_ci'), '.2f')}")
            ssim = ("n/a (frames smaller than the window)" if ol.get("ssim") is None else
                    f"{ol['ssim']:.4f}{_ci_text(ol.get('ssim_ci'), '.4f')}")
            lines.append(f"- SSIM: {ssim}")
            fvd = ol.get("fvd")
            lines.append(f"- {fvd['metric']}: {fvd['value']:.3f}{_ci_text(fvd.get('ci'), '.3f')} "
                         f"({fvd['num_real']} vs {fvd['num_generated']} clips, {fvd.get('resamples', 0)} resamples)"
                         if fvd else "- FVD: n/a")
    if videos:
        lines += ["", "## Videos", ""] + [f"- [{v}](videos/{v})" for v in videos]
    lines += ["", "Per-episode results are in metrics.json and in eval.mcap (topic /eval/episodes).", ""]
    return "\n".join(lines)


def _ci_text(ci, fmt: str) -> str:
    return "" if not ci else f" [{ci[0]:{fmt}}, {ci[1]:{fmt}}]"


def write_listing(path: str, doc: dict, key: str) -> None:
    """JSON with the list ``doc[key]`` one item a line (a file of per-window records stays greppable)."""
    def dump(v):
        return json.dumps(_jsonable(v), allow_nan=False)

    fields = [f"{dump(k)}: {dump(v)}" for k, v in doc.items() if k != key]
    items = ",\n".join(dump(item) for item in doc[key])
    with open(path, "w") as f:
        f.write("{" + "".join(x + ", " for x in fields) + f"{dump(key)}: [\n{items}\n]}}\n")


def write_outputs(results, out_dir: str, header: dict, config: dict, mcap_every: int = 2,
                  video_size: int = 256, extra_files: dict[str, dict] | None = None) -> str:
    """Write every output of an evaluation into ``out_dir`` atomically; returns the folder.

    ``extra_files``: file name -> a document with a "windows" list (the open-loop windows), written
    beside metrics.json one window a line.
    """
    metrics = results.metrics
    with atomic_dir(out_dir) as tmp:
        os.makedirs(os.path.join(tmp, "videos"))
        videos = []
        fps = 1.0 / results.control_dt
        for index, frames in sorted(results.frames.items()):
            ep = results.episodes[index]
            name = _video_name(index, ep.task, ep.success)
            write_video(os.path.join(tmp, "videos", name), overlay_frames(frames, ep.trace, ep.path, video_size), fps)
            videos.append(name)
        doc = {"header": header, "metrics": metrics, "episodes": [e.to_json() for e in results.episodes],
               "videos": videos, "timing": results.timing, "config": config}
        with open(os.path.join(tmp, "metrics.json"), "w") as f:
            json.dump(_jsonable(doc), f, indent=1, allow_nan=False)
        for name, extra in (extra_files or {}).items():
            write_listing(os.path.join(tmp, name), extra, "windows")
        with open(os.path.join(tmp, "report.md"), "w") as f:
            f.write(_report_md(results, metrics, header, videos))
        write_mcap(os.path.join(tmp, "eval.mcap"), results, config, mcap_every)
    return os.path.abspath(out_dir)
