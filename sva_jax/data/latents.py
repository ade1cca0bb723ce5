"""Cached VAE posteriors of every dataset frame, for the latent stages (pretrain / finetune of SVA / UVA).

The VAE is frozen after its stage, so encoding the 2 x 4 history / future
frames of every training window on every step repeats the same work: at the
``gpu`` preset it was most of the step's FLOPs. Instead each frame of each
file is encoded once into its posterior moments (mean, log-variance stacked
on the channel axis, float32) and the loader hands those to the step, which
draws ``mean + exp(logvar / 2) * noise`` itself, exactly the draw it would
have made from the images (:func:`draw`). Trace images depend on the
window's sampled span and are still encoded in the step.

Layout: ``{data folder}/latents/{fingerprint}/{file stem}.npz``, one array
per demo (``T x n x n x 2C``). The fingerprint hashes the VAE's weights, its
config and the frame size, so a new VAE (another run, a retrained stage)
never reads stale latents; files are written atomically and a complete one
is reused by any run with the same VAE.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from sva_jax.data import hdf5, windows
from sva_jax.io import atomic_file
from sva_jax.models import vae as vae_lib

Array = Any
FORMAT = "sva_jax.latents/1"


def fingerprint(vae_params: Any, vae_cfg: Any, image_hw: tuple[int, int]) -> str:
    """16 hex digits identifying (VAE weights, VAE config, frame size)."""
    h = hashlib.sha256()
    h.update(json.dumps({"format": FORMAT, "vae": dataclasses.asdict(vae_cfg), "hw": list(image_hw)},
                        sort_keys=True).encode())
    for leaf in jax.tree.leaves(vae_params):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()[:16]


def cache_path(data_path: str, key: str) -> str:
    """Where the latents of one HDF5 file live for a VAE fingerprint ``key``."""
    folder, name = os.path.split(os.path.abspath(data_path))
    return os.path.join(folder, "latents", key, os.path.splitext(name)[0] + ".npz")


def draw(moments: Array, key: Array | None) -> Array:
    """Posterior moments (..., 2C) -> a latent (..., C): the mean, or a reparameterized draw with ``key``."""
    mean, logvar = jnp.split(jnp.asarray(moments, jnp.float32), 2, axis=-1)
    return mean if key is None else vae_lib.sample(key, mean, logvar)


def load(path: str) -> dict[str, np.ndarray]:
    """demo name -> (T, n, n, 2C) float32 moments."""
    with np.load(path) as z:
        return {k: np.asarray(z[k]) for k in z.files}


def _complete(path: str, demos: Sequence[str]) -> bool:
    if not os.path.exists(path):
        return False
    try:
        with np.load(path) as z:
            return set(demos) <= set(z.files)
    except (OSError, ValueError):
        return False


def ensure(
    paths: Sequence[str],
    encode: Callable[[np.ndarray], np.ndarray],
    key: str,
    image_hw: tuple[int, int],
    batch: int = 256,
    progress: bool = True,
) -> list[dict[str, np.ndarray]]:
    """The latent tables of ``paths`` (encoding and writing the missing ones), in the same order.

    ``encode``: uint8 frames (N, H, W, 3) -> moments (N, n, n, 2C); called on
    chunks of ``batch`` frames (one compiled shape) cut from all of a file's
    frames end to end, so only a file's last chunk is padded (per demo, a
    demo's 50-odd frames were padded to 256), and the next chunk is sent
    while the last one's moments come back.
    """
    tables = []
    for path in paths:
        out = cache_path(path, key)
        with hdf5.read_dataset(path) as ds:
            demos = list(ds.demos)
            if not _complete(out, demos):
                lengths = [ds.demos[name].num_samples for name in demos]
                frames = np.concatenate([windows.resize_frames(ds.frames(name, np.arange(n)), image_hw)
                                         for name, n in zip(demos, lengths)])
                moments = _encode_all(encode, frames, batch, f"latents {os.path.basename(path)}", progress)
                table = dict(zip(demos, np.split(moments, np.cumsum(lengths)[:-1])))
                os.makedirs(os.path.dirname(out), exist_ok=True)
                with atomic_file(out) as tmp:
                    with open(tmp, "wb") as f:
                        np.savez(f, **table)
        tables.append(load(out))
    return tables


def _encode_all(encode: Callable[[np.ndarray], np.ndarray], frames: np.ndarray, batch: int, desc: str,
                progress: bool) -> np.ndarray:
    """``encode`` of every frame, in chunks of ``batch`` (the last padded with copies of the last frame), one
    chunk in flight while the previous one is copied back."""
    n = len(frames)
    parts, previous = [], None
    for lo in tqdm(range(0, n, batch), desc=desc, unit="chunk", file=sys.stderr, disable=not progress):
        chunk = frames[lo : lo + batch]
        current = (len(chunk), encode(np.concatenate([chunk, np.repeat(chunk[-1:], batch - len(chunk), 0)])))
        if previous is not None:
            parts.append(np.asarray(previous[1], np.float32)[: previous[0]])
        previous = current
    if previous is not None:
        parts.append(np.asarray(previous[1], np.float32)[: previous[0]])
    return np.concatenate(parts)


__all__ = ["fingerprint", "cache_path", "draw", "load", "ensure"]
