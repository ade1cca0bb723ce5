"""Open-loop metrics on held-out windows: action MSE, and PSNR / SSIM / FVD of predicted future frames.

Windows are cut from the held-out (``mask/valid``) demos with the policy's
own ``WindowSpec`` (``windows.cut_window``: same history padding, trace
spans and action normalization as training). Action MSE compares the
policy's actions and the demo's, both NORMALIZED with ``bundle.action_stats``,
over valid chunk steps (``metrics.action_mse``). With ``bundle.predict_video``
the predicted future frames are compared with the true ones (PSNR, SSIM over
valid future frames) and FVD is computed: I3D with user weights, else the
frozen-VAE surrogate (named as such in the result).

Which windows (``window_traces``): ``"policy"`` draws ``num`` anchors of the
held-out demos and the trace span the policy was trained with
(``WindowSpec.trace_span``); ``"beyond"`` keeps only anchors whose demo goes
on after the last predicted frame and draws a variable span that ends after
it, whatever the policy's own span, so every policy of a comparison (the
fixed-span ablation included) sees the same windows with the same traces,
the paper's protocol for the trace-encoding ablation. Either way the choice
is a function of the demos, the window geometry (history, future, stride,
chunk, image size) and the seed, and is recorded: every window's
(file, demo, step, trace span) in ``open_loop_windows.json`` and their
digest in the summary.

Intervals: every window has its own action MSE (over its valid steps), PSNR
and SSIM (over its valid future frames); the reported value pools them
(``metrics.weighted_mean`` with the valid counts as weights, equal to the
pooled metric) and its 95 % interval is ``metrics.bootstrap_ci`` over
windows. FVD is a distance between two sets, not a mean: its interval is
``metrics.fvd_interval``, the distance recomputed on ``metrics.FVD_RESAMPLES``
paired resamples of the windows' features.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any, Sequence

import jax
import numpy as np

from sva_jax import metrics as metrics_lib
from sva_jax import runtime
from sva_jax.data import hdf5, loader, traces, windows
from sva_jax.eval.episodes import EvalInputError
from sva_jax.eval.metrics import vae_video_features
from sva_jax.metrics.bootstrap import CONFIDENCE, RESAMPLES
from sva_jax.metrics.video import SSIM_WINDOW

WINDOW_TRACES = ("policy", "beyond")
WINDOWS_FILE = "open_loop_windows.json"
WINDOWS_FORMAT = "sva_jax.open_loop_windows/1"
_MAX_SPAN_DRAWS = 100  # "beyond": each draw ends after the last predicted frame with probability >= 1/2


def _last_future(t: int, num_steps: int, spec: windows.WindowSpec) -> int:
    """The control step of a window's last predicted frame (clamped to the episode, as the windows are)."""
    return min(num_steps - 1, t + spec.future * spec.stride)


def extends_beyond(span: tuple[int, int], t: int, num_steps: int, spec: windows.WindowSpec) -> bool:
    """Whether a trace span ends after the last predicted frame of the window at ``t``."""
    return span[1] > _last_future(t, num_steps, spec)


def _beyond_rng(seed: int, k: int, t: int, num_steps: int, spec: windows.WindowSpec) -> list[int]:
    """The first rng seed ``[seed, k, a]`` whose variable span ends after the window's last predicted frame."""
    for a in range(_MAX_SPAN_DRAWS):
        rng = [seed, k, a]
        span = traces.sample_span(traces.make_rng(rng), t, num_steps, spec.history, spec.future, spec.stride,
                                  "variable")
        if extends_beyond(span, t, num_steps, spec):
            return rng
    raise RuntimeError(f"no trace span beyond step {_last_future(t, num_steps, spec)} in {_MAX_SPAN_DRAWS} draws")


@dataclasses.dataclass(frozen=True)
class WindowChoice:
    """The open-loop windows of an evaluation and how they were chosen."""

    windows: tuple  # windows.Window, in (file, demo, step) order
    files: tuple[str, ...]  # the demo file (base name) of each window
    traces: str  # one of WINDOW_TRACES
    candidates: int  # anchors the windows were drawn from

    def records(self) -> list[dict]:
        """(file, demo, step, trace span) of every window: what the digest covers."""
        return [{"file": f, "demo": w.demo, "t": int(w.t), "trace_span": [int(v) for v in w.trace_span]}
                for f, w in zip(self.files, self.windows)]

    @property
    def digest(self) -> str:
        """A short hash of :meth:`records`: equal digests, equal windows with equal traces."""
        text = json.dumps(self.records(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def sample_windows(paths: Sequence[str], spec: windows.WindowSpec, num: int, seed: int, stats,
                   split: str = "valid", window_traces: str = "policy") -> WindowChoice:
    """``num`` windows drawn without replacement from the held-out demos' anchors (all if fewer).

    ``window_traces`` "policy": every anchor, the policy's own trace span; "beyond": anchors whose demo
    continues after the last predicted frame, a variable span that ends after it (see the module doc).
    """
    if window_traces not in WINDOW_TRACES:
        raise EvalInputError(f"--window-traces {window_traces!r}: expected one of {list(WINDOW_TRACES)}")
    cut_spec = spec if window_traces == "policy" else dataclasses.replace(spec, trace_span="variable")
    entries = []
    datasets = []
    try:
        for p in paths:
            ds = hdf5.read_dataset(p)
            datasets.append(ds)
            for name in ds.split(split):
                steps = ds.demos[name].num_samples
                for t in windows.anchors(steps, spec):
                    if window_traces == "policy" or _last_future(int(t), steps, spec) < steps - 1:
                        entries.append((len(datasets) - 1, name, int(t)))
        if not entries:
            beyond = "" if window_traces == "policy" else " whose demo goes on after the last predicted frame"
            raise EvalInputError(f"no held-out windows{beyond} in {list(paths)} (split {split!r})")
        rng = np.random.default_rng([seed, 7])
        pick = rng.choice(len(entries), size=min(num, len(entries)), replace=False)
        out, files = [], []
        for k, j in enumerate(sorted(pick.tolist())):
            d, name, t = entries[j]
            steps = datasets[d].demos[name].num_samples
            key = [seed, k] if window_traces == "policy" else _beyond_rng(seed, k, t, steps, spec)
            out.append(windows.cut_window(datasets[d], name, t, cut_spec, rng=key, action_stats=stats))
            files.append(os.path.basename(paths[d]))
        return WindowChoice(tuple(out), tuple(files), window_traces, len(entries))
    except hdf5.DatasetError as err:
        raise EvalInputError(str(err)) from None
    finally:
        for ds in datasets:
            ds.close()


def _batches(items: list, size: int):
    """Fixed-size batches (the last padded by repeating its final item) and the count of real items."""
    for lo in range(0, len(items), size):
        chunk = items[lo : lo + size]
        yield chunk + [chunk[-1]] * (size - len(chunk)), len(chunk)


@dataclasses.dataclass(frozen=True)
class OpenLoopResult:
    summary: dict[str, Any]  # metrics.json's "open_loop": pooled values, their 95 % intervals, the window digest
    per_window: list[dict]  # one record per window (WINDOWS_FILE): where it is and its own values

    def windows_doc(self) -> dict:
        return {"format": WINDOWS_FORMAT, "digest": self.summary["window_selection"]["digest"],
                "windows": self.per_window}


def _mean_and_ci(values: np.ndarray, weights: np.ndarray, seed: int) -> tuple[float, list[float] | None]:
    ci = metrics_lib.bootstrap_ci(values, weights, seed=seed)
    return metrics_lib.weighted_mean(values, weights), None if ci is None else list(ci)


def _per_frame_mean(per_frame: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, T) per-frame values -> (N,) mean over each window's valid frames (NaN where none is valid)."""
    count = mask.sum(axis=1)
    total = np.where(mask, per_frame, 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _fvd_features(bundle, real: np.ndarray, gen: np.ndarray, i3d_weights: str | None):
    """(real features, generated features, metric name, extractor) or None where no FVD can be computed."""
    if i3d_weights:
        variables = metrics_lib.load_i3d_params(i3d_weights)
        repeat = max(1, 16 // gen.shape[1])  # 4 predicted frames -> the 16-frame clip of UVA's protocol
        fn = metrics_lib.make_i3d_feature_fn(variables, frame_repeat=repeat)
        return fn(real), fn(gen), metrics_lib.FVD_I3D_NAME, "i3d"
    if bundle.encode_frames is not None:
        fn = vae_video_features(bundle.encode_frames)
        return (metrics_lib.video_features(real, fn), metrics_lib.video_features(gen, fn),
                metrics_lib.FVD_SURROGATE_NAME, "surrogate")
    return None


def open_loop_metrics(bundle, paths: Sequence[str], num_windows: int = 256, batch_size: int = 32, seed: int = 0,
                      i3d_weights: str | None = None, window_traces: str = "policy",
                      fvd_resamples: int = metrics_lib.FVD_RESAMPLES) -> OpenLoopResult:
    """Action MSE (normalized) and, for video models, PSNR / SSIM / FVD on held-out windows, with intervals."""
    spec = bundle.window
    stats = bundle.action_stats
    choice = sample_windows(paths, spec, num_windows, seed, stats, window_traces=window_traces)
    wins = list(choice.windows)
    act = runtime.jit_model(bundle.act)
    video = runtime.jit_model(bundle.predict_video) if bundle.predict_video is not None else None
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    preds, targets, masks = [], [], []
    fut_pred, fut_true, fut_mask = [], [], []
    for b, (batch, real) in enumerate(_batches(wins, batch_size)):
        history = loader.images_to_float(np.stack([w.history for w in batch]))
        hmask = np.stack([w.history_mask for w in batch])
        trace = loader.images_to_float(np.stack([w.trace for w in batch]))
        lang = np.asarray(bundle.embed_language([w.language for w in batch]), np.float32)
        k_act, k_vid = jax.random.split(jax.random.fold_in(key, b))
        extra = {"proprio": np.stack([w.proprio for w in batch])} if spec.proprio else {}  # environment units
        pred = np.asarray(act(history, hmask, trace, lang, k_act, **extra), np.float32)[:real]
        if pred.shape[1:] != (spec.chunk, 7):
            raise ValueError(f"bundle.act returned {pred.shape[1:]} per window, expected ({spec.chunk}, 7)")
        preds.append(np.asarray(stats.normalize(pred), np.float32))
        targets.append(np.stack([w.actions for w in batch[:real]]))
        masks.append(np.stack([w.action_mask for w in batch[:real]]))
        if video is not None:
            future, _ = video(history, hmask, trace, lang, k_vid, **extra)
            fut_pred.append(loader.images_to_unit(np.asarray(future)[:real]))
            fut_true.append(np.stack([w.future for w in batch[:real]]).astype(np.float32) / 255.0)
            fut_mask.append(np.stack([w.future_mask for w in batch[:real]]))
    pred, target, amask = np.concatenate(preds), np.concatenate(targets), np.concatenate(masks)
    mse = metrics_lib.action_mse(pred, target, amask)
    per_window_mse = np.asarray(jax.vmap(lambda p, t, m: metrics_lib.action_mse(p, t, m)["mse"])(pred, target, amask),
                                np.float64)
    steps = amask.sum(axis=1)
    _, mse_ci = _mean_and_ci(per_window_mse, steps, seed)
    records = [dict(r, action_mse=float(v), action_steps=int(n))
               for r, v, n in zip(choice.records(), per_window_mse, steps)]
    out: dict[str, Any] = {
        "windows": len(wins),
        "action_mse": float(mse["mse"]),
        "action_mse_ci": mse_ci,
        "action_mse_per_dim": np.asarray(mse["mse_per_dim"]).tolist(),
        "action_steps": int(mse["num_steps"]),
        "window_selection": {"traces": choice.traces, "candidates": choice.candidates, "digest": choice.digest,
                             "file": WINDOWS_FILE},
        "bootstrap": {"unit": "window", "confidence": CONFIDENCE, "resamples": RESAMPLES, "fvd_resamples": fvd_resamples, "seed": seed},
    }
    if video is None:
        return OpenLoopResult(out, records)
    gen, real_v, fmask = np.concatenate(fut_pred), np.concatenate(fut_true), np.concatenate(fut_mask)
    if gen.shape != real_v.shape:
        raise ValueError(f"predict_video returned {gen.shape[1:]} per window, the windows have {real_v.shape[1:]}")
    frames = fmask.sum(axis=1)
    psnr = _per_frame_mean(np.asarray(metrics_lib.psnr_per_frame(gen, real_v), np.float64), fmask)
    out["psnr_db"], out["psnr_db_ci"] = _mean_and_ci(psnr, frames, seed)
    ssim = np.full(len(wins), np.nan)
    if min(gen.shape[2:4]) >= SSIM_WINDOW:
        ssim = _per_frame_mean(np.asarray(metrics_lib.ssim_per_frame(gen, real_v), np.float64), fmask)
        out["ssim"], out["ssim_ci"] = _mean_and_ci(ssim, frames, seed)
    else:
        out["ssim"], out["ssim_ci"] = None, None  # frames smaller than the SSIM window
    for r, p, s_, n in zip(records, psnr, ssim, frames):
        r.update(psnr_db=float(p), ssim=float(s_), future_frames=int(n))
    features = _fvd_features(bundle, real_v, gen, i3d_weights) if len(gen) >= 2 else None
    if features is None:
        out["fvd"] = None
    else:
        real_f, gen_f, metric, extractor = features
        out["fvd"] = metrics_lib.fvd_from_features(real_f, gen_f, metric, extractor)
        ci = metrics_lib.fvd_interval(real_f, gen_f, resamples=fvd_resamples, seed=seed) if fvd_resamples else None
        out["fvd"].update(ci=None if ci is None else list(ci), resamples=fvd_resamples)
    return OpenLoopResult(out, records)
