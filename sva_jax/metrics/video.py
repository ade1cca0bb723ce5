"""Video prediction metrics: PSNR, SSIM, Fréchet distance and FVD.

Images are (..., H, W, C), uint8 (scaled to [0,1]) or float already in
[0,1]; per-frame scores are averaged over all leading axes.

PSNR of identical frames is +inf; by default each frame is capped at
``PSNR_CAP_DB`` = 100 dB so one perfect frame does not turn a mean into inf
(pass ``cap_db=None`` for the uncapped value).

FVD comes in two clearly separated flavours:
  * ``fvd(..., extractor="i3d")``: Kinetics-400 I3D logits (``i3d.py``,
    weights supplied by the user), the protocol of published FVD numbers;
  * ``fvd_surrogate``: the same Fréchet distance on features of a frozen
    function the caller passes (here: frozen-VAE spatio-temporal features).
    Its result is named "FVD-VAE (surrogate, not comparable to published
    FVD)" so the two can never be confused in tables or logs.

``fvd_interval`` bootstraps a Fréchet distance over paired clips (clip i
of the real set belongs with clip i of the generated one, e.g. one held-out
window each): both sets are resampled with the same indices and the distance
recomputed from the fixed features, so a replicate costs one covariance and
two eigendecompositions, not a feature pass. A Fréchet distance between
Gaussians fitted to N samples is biased upward as N shrinks, and a resample
holds only ~63 % distinct clips, so the replicates sit above the full-sample
value and the interval need not contain it: it measures how much the
distance moves with the choice of clips, for comparing models evaluated on
the same clips with the same seed (their replicates use the same index
sets), not an interval around the population FVD.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sva_jax.metrics.bootstrap import CONFIDENCE, bootstrap_statistic_ci

Array = Any

PSNR_CAP_DB = 100.0
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
FVD_I3D_NAME = "FVD (I3D Kinetics-400 logits)"
FVD_SURROGATE_NAME = "FVD-VAE (surrogate, not comparable to published FVD)"


def _unit_float(x: Array) -> Array:
    x = jnp.asarray(x)
    if x.dtype == jnp.uint8:
        return x.astype(jnp.float32) / 255.0
    return x.astype(jnp.float32)


def psnr_per_frame(x: Array, y: Array, cap_db: Optional[float] = PSNR_CAP_DB) -> Array:
    """PSNR in dB of each (H,W,C) frame, peak 1.0; shape = leading axes."""
    x, y = _unit_float(x), _unit_float(y)
    if x.shape != y.shape:
        raise ValueError(f"shapes differ: {x.shape} vs {y.shape}")
    mse = jnp.mean(jnp.square(x - y), axis=(-3, -2, -1))
    value = jnp.where(mse > 0, -10.0 * jnp.log10(jnp.where(mse > 0, mse, 1.0)), jnp.inf)
    if cap_db is not None:
        value = jnp.minimum(value, cap_db)
    return value


def psnr(x: Array, y: Array, cap_db: Optional[float] = PSNR_CAP_DB) -> Array:
    """Mean over frames of per-frame PSNR (dB); identical frames count as ``cap_db``."""
    return jnp.mean(psnr_per_frame(x, y, cap_db))


def _gaussian_window(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> np.ndarray:
    r = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(r**2) / (2.0 * sigma**2))
    return (g / g.sum()).astype(np.float32)


def _filter_valid(x: Array, g: np.ndarray) -> Array:
    """Separable 'valid' Gaussian filter over H and W of (N,H,W,C)."""
    k = len(g)
    h_out, w_out = x.shape[1] - k + 1, x.shape[2] - k + 1
    x = sum(float(g[i]) * x[:, i : i + h_out] for i in range(k))
    return sum(float(g[i]) * x[:, :, i : i + w_out] for i in range(k))


def ssim_per_frame(
    x: Array, y: Array, window: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA
) -> Array:
    """SSIM (Wang et al. 2004) of each frame: Gaussian window, K1=0.01, K2=0.03, L=1, valid region, mean over pixels and channels."""
    x, y = _unit_float(x), _unit_float(y)
    if x.shape != y.shape:
        raise ValueError(f"shapes differ: {x.shape} vs {y.shape}")
    lead, (h, w, c) = x.shape[:-3], x.shape[-3:]
    if h < window or w < window:
        raise ValueError(f"frames {h}x{w} are smaller than the {window}x{window} SSIM window")
    x = x.reshape((-1, h, w, c))
    y = y.reshape((-1, h, w, c))
    g = _gaussian_window(window, sigma)
    c1, c2 = SSIM_K1**2, SSIM_K2**2
    mu_x, mu_y = _filter_valid(x, g), _filter_valid(y, g)
    var_x = _filter_valid(x * x, g) - mu_x**2
    var_y = _filter_valid(y * y, g) - mu_y**2
    cov = _filter_valid(x * y, g) - mu_x * mu_y
    num = (2.0 * mu_x * mu_y + c1) * (2.0 * cov + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    return jnp.mean(num / den, axis=(1, 2, 3)).reshape(lead)


def ssim(x: Array, y: Array, window: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> Array:
    """Mean over frames of per-frame SSIM (1 for identical frames)."""
    return jnp.mean(ssim_per_frame(x, y, window, sigma))


# ------------------------------------------------------------------------ Fréchet distance


def _sqrtm_psd(a: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (a + a.T))
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance_from_stats(
    mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray
) -> float:
    """||mu1-mu2||^2 + tr(S1 + S2 - 2 (S1 S2)^{1/2}), in float64.

    tr((S1 S2)^{1/2}) is computed as the sum of square roots of the
    eigenvalues of the symmetric PSD matrix S1^{1/2} S2 S1^{1/2} (same
    spectrum as S1 S2), which stays real and stable for the rank-deficient
    covariances of small sample sets, unlike a general sqrtm.
    """
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != (mu1.size, mu1.size):
        raise ValueError(f"inconsistent shapes: mu {mu1.shape}/{mu2.shape}, sigma {s1.shape}/{s2.shape}")
    root1 = _sqrtm_psd(s1)
    inner = root1 @ s2 @ root1
    eig = np.linalg.eigvalsh(0.5 * (inner + inner.T))
    tr_covmean = float(np.sum(np.sqrt(np.clip(eig, 0.0, None))))
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean)


def feature_statistics(features: Array) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D,) and unbiased covariance (D,D) of (N,D) features (N >= 2)."""
    f = np.asarray(features, dtype=np.float64)
    f = f.reshape(f.shape[0], -1)
    if f.shape[0] < 2:
        raise ValueError(f"need at least 2 feature vectors, got {f.shape[0]}")
    return f.mean(axis=0), np.cov(f, rowvar=False)


def _frechet_distance_gram(a: np.ndarray, b: np.ndarray) -> float:
    """The same distance through the (N, M) cross-Gram matrix, for fewer samples than dimensions.

    With centred, scaled samples X = (a - mean) / sqrt(N-1), Y likewise, S1 = X'X and S2 = Y'Y; the
    non-zero eigenvalues of S1 S2 are the squared singular values of X Y', so
    tr((S1 S2)^{1/2}) is the nuclear norm of X Y' and tr(S1) = ||X||_F^2: one
    (N, M) singular value decomposition instead of two (D, D) eigendecompositions.
    """
    x = (a - a.mean(axis=0)) / np.sqrt(len(a) - 1)
    y = (b - b.mean(axis=0)) / np.sqrt(len(b) - 1)
    diff = a.mean(axis=0) - b.mean(axis=0)
    tr_covmean = float(np.sum(np.linalg.svd(x @ y.T, compute_uv=False)))
    return float(diff @ diff + np.sum(x * x) + np.sum(y * y) - 2.0 * tr_covmean)


def frechet_distance(features_a: Array, features_b: Array) -> float:
    """Fréchet distance between Gaussians fitted to two sets of feature vectors (N,D) and (M,D).

    Where both sets have fewer vectors than dimensions (I3D's 400 logits of a
    few hundred clips) it is computed exactly through their cross-Gram matrix.
    """
    a = np.asarray(features_a, np.float64)
    b = np.asarray(features_b, np.float64)
    a, b = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
    if min(len(a), len(b)) >= 2 and a.shape[1] == b.shape[1] and max(len(a), len(b)) < a.shape[1]:
        return _frechet_distance_gram(a, b)
    return frechet_distance_from_stats(*feature_statistics(a), *feature_statistics(b))


# ------------------------------------------------------------------------------------- FVD

MAX_FEATURE_DIM = 4096


FVD_RESAMPLES = 200  # replicates of a bootstrapped FVD (each one costs two D x D eigendecompositions)


def _batched_features(videos: Array, feature_fn: Callable[[Array], Array], batch_size: int) -> np.ndarray:
    videos = videos if isinstance(videos, jax.Array) else np.asarray(videos)
    out = [
        np.asarray(feature_fn(videos[i : i + batch_size]), dtype=np.float64).reshape(
            min(batch_size, len(videos) - i), -1
        )
        for i in range(0, len(videos), batch_size)
    ]
    return np.concatenate(out, axis=0)


def fvd_from_features(real: np.ndarray, generated: np.ndarray, metric: str, extractor: str) -> dict[str, Any]:
    """Result record of a Fréchet distance between feature sets, labelled with its metric name."""
    real = np.asarray(real, np.float64).reshape(len(real), -1)
    generated = np.asarray(generated, np.float64).reshape(len(generated), -1)
    if real.shape[1] != generated.shape[1]:
        raise ValueError(f"feature dims differ: {real.shape[1]} vs {generated.shape[1]}")
    if real.shape[1] > MAX_FEATURE_DIM:
        raise ValueError(
            f"{real.shape[1]}-d features give a {real.shape[1]}^2 covariance; pool them "
            f"(e.g. average over space) to <= {MAX_FEATURE_DIM} dims first"
        )
    value = frechet_distance(real, generated)
    return {
        "metric": metric,
        "value": value,
        "extractor": extractor,
        "num_real": int(real.shape[0]),
        "num_generated": int(generated.shape[0]),
        "feature_dim": int(real.shape[1]),
    }


def video_features(videos: Array, feature_fn: Callable[[Array], Array], batch_size: int = 16) -> np.ndarray:
    """(N, D) float64 features of videos (N, T, H, W, 3) through ``feature_fn``, ``batch_size`` clips a call."""
    return _batched_features(videos, feature_fn, batch_size)


def fvd_interval(real: np.ndarray, generated: np.ndarray, confidence: float = CONFIDENCE,
                 resamples: int = FVD_RESAMPLES, seed: int = 0) -> tuple[float, float] | None:
    """Percentile-bootstrap interval of the Fréchet distance over paired clips (see the module doc).

    ``real`` and ``generated`` (N, D) features, row i of each from the same
    clip pair; None for fewer than two pairs.
    """
    real = np.asarray(real, np.float64).reshape(len(real), -1)
    generated = np.asarray(generated, np.float64).reshape(len(generated), -1)
    if real.shape != generated.shape:
        raise ValueError(f"paired features must have one shape, got {real.shape} and {generated.shape}")
    from threadpoolctl import threadpool_limits

    # Hundreds of Fréchet distances of small matrices: one BLAS thread each is faster, and on a busy 2-core
    # machine 40x faster (multithreaded: 93 ms for 100 x 64 features, one thread: 2.4 ms).
    with threadpool_limits(limits=1, user_api="blas"):
        return bootstrap_statistic_ci(len(real), lambda i: frechet_distance(real[i], generated[i]), confidence,
                                      resamples, seed)


def fvd_surrogate(
    real_videos: Array,
    generated_videos: Array,
    feature_fn: Callable[[Array], Array],
    *,
    batch_size: int = 16,
) -> dict[str, Any]:
    """Fréchet distance on features of a frozen caller-supplied function (e.g. frozen-VAE latents).

    Only for comparing models inside this project: the numbers are not on
    the scale of I3D FVD, and the result says so in ``metric``.
    """
    real = _batched_features(real_videos, feature_fn, batch_size)
    gen = _batched_features(generated_videos, feature_fn, batch_size)
    return fvd_from_features(real, gen, FVD_SURROGATE_NAME, "surrogate")


def fvd(
    real_videos: Array,
    generated_videos: Array,
    *,
    extractor: str = "i3d",
    i3d_variables: Optional[Mapping[str, Any]] = None,
    feature_fn: Optional[Callable[[Array], Array]] = None,
    frame_repeat: int = 1,
    i3d_resolution: int = 224,
    batch_size: int = 8,
) -> dict[str, Any]:
    """FVD between two video sets (B,T,H,W,3), uint8 or [0,1].

    extractor="i3d": Kinetics-400 I3D logits; needs ``i3d_variables`` from
    ``i3d.load_i3d_params`` (``frame_repeat=4`` for UVA's 4-frame protocol;
    ``i3d_resolution`` other than 224 only for smoke tests).
    extractor="surrogate": ``fvd_surrogate`` with ``feature_fn``.
    """
    if extractor == "i3d":
        if i3d_variables is None:
            raise ValueError(
                "I3D FVD needs Kinetics-400 I3D weights: pass i3d_variables=load_i3d_params(path); "
                "without them use extractor='surrogate' (fvd_surrogate), which is not comparable "
                "to published FVD"
            )
        from sva_jax.metrics.i3d import make_i3d_feature_fn

        fn = make_i3d_feature_fn(
            i3d_variables, batch_size=batch_size, resolution=i3d_resolution, frame_repeat=frame_repeat
        )
        return fvd_from_features(fn(real_videos), fn(generated_videos), FVD_I3D_NAME, "i3d")
    if extractor == "surrogate":
        if feature_fn is None:
            raise ValueError("extractor='surrogate' needs feature_fn (a frozen feature function)")
        return fvd_surrogate(real_videos, generated_videos, feature_fn, batch_size=batch_size)
    raise ValueError(f"extractor must be 'i3d' or 'surrogate', got {extractor!r}")
