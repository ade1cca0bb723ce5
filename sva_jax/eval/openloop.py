"""Open-loop metrics on held-out windows: action MSE, and PSNR / SSIM / FVD of predicted future frames.

Windows are cut from the held-out (``mask/valid``) demos with the policy's
own ``WindowSpec`` (``windows.cut_window``: same history padding, trace
spans and action normalization as training). Action MSE compares the
policy's actions and the demo's, both NORMALIZED with ``bundle.action_stats``,
over valid chunk steps (``metrics.action_mse``). With ``bundle.predict_video``
the predicted future frames are compared with the true ones (PSNR, SSIM over
valid future frames) and FVD is computed: I3D with user weights, else the
frozen-VAE surrogate (named as such in the result).
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np

from sva_jax import metrics as metrics_lib
from sva_jax.data import hdf5, loader, windows
from sva_jax.eval.episodes import EvalInputError
from sva_jax.eval.metrics import vae_video_features
from sva_jax.metrics.video import SSIM_WINDOW


def sample_windows(paths: Sequence[str], spec: windows.WindowSpec, num: int, seed: int, stats,
                   split: str = "valid") -> list[windows.Window]:
    """``num`` windows drawn without replacement from every anchor of the held-out demos (all if fewer)."""
    entries = []
    datasets = []
    try:
        for p in paths:
            ds = hdf5.read_dataset(p)
            datasets.append(ds)
            for name in ds.split(split):
                for t in windows.anchors(ds.demos[name].num_samples, spec):
                    entries.append((len(datasets) - 1, name, int(t)))
        if not entries:
            raise EvalInputError(f"no held-out windows in {list(paths)} (split {split!r})")
        rng = np.random.default_rng([seed, 7])
        pick = rng.choice(len(entries), size=min(num, len(entries)), replace=False)
        out = []
        for k, j in enumerate(sorted(pick.tolist())):
            d, name, t = entries[j]
            out.append(windows.cut_window(datasets[d], name, t, spec, rng=[seed, k], action_stats=stats))
        return out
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


def open_loop_metrics(bundle, paths: Sequence[str], num_windows: int = 256, batch_size: int = 32, seed: int = 0,
                      i3d_weights: str | None = None) -> dict[str, Any]:
    """Action MSE (normalized) and, for video models, PSNR / SSIM / FVD on held-out windows."""
    spec = bundle.window
    stats = bundle.action_stats
    wins = sample_windows(paths, spec, num_windows, seed, stats)
    act = jax.jit(bundle.act)
    video = jax.jit(bundle.predict_video) if bundle.predict_video is not None else None
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    preds, targets, masks = [], [], []
    fut_pred, fut_true, fut_mask = [], [], []
    for b, (batch, real) in enumerate(_batches(wins, batch_size)):
        history = loader.images_to_float(np.stack([w.history for w in batch]))
        hmask = np.stack([w.history_mask for w in batch])
        trace = loader.images_to_float(np.stack([w.trace for w in batch]))
        lang = np.asarray(bundle.embed_language([w.language for w in batch]), np.float32)
        k_act, k_vid = jax.random.split(jax.random.fold_in(key, b))
        pred = np.asarray(act(history, hmask, trace, lang, k_act), np.float32)[:real]
        if pred.shape[1:] != (spec.chunk, 7):
            raise ValueError(f"bundle.act returned {pred.shape[1:]} per window, expected ({spec.chunk}, 7)")
        preds.append(np.asarray(stats.normalize(pred), np.float32))
        targets.append(np.stack([w.actions for w in batch[:real]]))
        masks.append(np.stack([w.action_mask for w in batch[:real]]))
        if video is not None:
            future, _ = video(history, hmask, trace, lang, k_vid)
            fut_pred.append(np.clip((np.asarray(future, np.float32)[:real] + 1.0) * 0.5, 0.0, 1.0))
            fut_true.append(np.stack([w.future for w in batch[:real]]).astype(np.float32) / 255.0)
            fut_mask.append(np.stack([w.future_mask for w in batch[:real]]))
    mse = metrics_lib.action_mse(np.concatenate(preds), np.concatenate(targets), np.concatenate(masks))
    out: dict[str, Any] = {
        "windows": len(wins),
        "action_mse": float(mse["mse"]),
        "action_mse_per_dim": np.asarray(mse["mse_per_dim"]).tolist(),
        "action_steps": int(mse["num_steps"]),
    }
    if video is None:
        return out
    gen, real_v, fmask = np.concatenate(fut_pred), np.concatenate(fut_true), np.concatenate(fut_mask)
    if gen.shape != real_v.shape:
        raise ValueError(f"predict_video returned {gen.shape[1:]} per window, the windows have {real_v.shape[1:]}")
    psnr = np.asarray(metrics_lib.psnr_per_frame(gen, real_v))
    out["psnr_db"] = float(psnr[fmask].mean())
    if min(gen.shape[2:4]) >= SSIM_WINDOW:
        out["ssim"] = float(np.asarray(metrics_lib.ssim_per_frame(gen, real_v))[fmask].mean())
    else:
        out["ssim"] = None  # frames smaller than the SSIM window
    if len(gen) < 2:
        out["fvd"] = None
    elif i3d_weights:
        variables = metrics_lib.load_i3d_params(i3d_weights)
        repeat = max(1, 16 // gen.shape[1])  # 4 predicted frames -> the 16-frame clip of UVA's protocol
        out["fvd"] = metrics_lib.fvd(real_v, gen, extractor="i3d", i3d_variables=variables, frame_repeat=repeat)
    elif bundle.encode_frames is not None:
        out["fvd"] = metrics_lib.fvd_surrogate(real_v, gen, vae_video_features(bundle.encode_frames))
    else:
        out["fvd"] = None
    return out
