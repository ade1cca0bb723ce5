"""Batched, mixed, resumable iterator over training windows from several HDF5 files.

Sampling is a pure function of (seed, epoch, position): an epoch is a fixed
sequence of (source, demo, anchor) entries built from ``seed`` and the epoch
number, and the window at a position draws its trace span from an rng seeded
by (seed, epoch, position). So the iterator state is three integers
(:meth:`Loader.get_state`), resuming reproduces the exact next batch, and
the result does not depend on the number of worker threads.

Mixing: each source contributes ``round(w_i / sum(w) * N)`` entries per epoch
(at least one when w_i > 0; N = all anchors of all sources; weights None =
in proportion to size), drawn without replacement from its anchors (cycled
when it needs more), then shuffled together. Batches run across epoch
boundaries.

Images leave the windows as uint8 and become float32 in [-1, 1] only when a
batch is assembled; ``float_images=False`` keeps them uint8, as the trainer does: its step converts
them on the device (:func:`batch_images_to_float`), which takes that work off the host's loader
threads (about 40 % of a `gpu`-preset DP-Tr batch's host time) and sends a quarter of the bytes.

Workers are threads, or with ``processes=True`` processes (started by a fork server, each with its own
read-only copy of the files and the latent tables mapped from one file each, :class:`SharedTables`). A batch's
host work is mostly Python holding the interpreter lock, and the training loop's thread needs that lock
to launch each step: on an H100 a `gpu`-preset SVA finetune step took 67 ms on a batch left on the
device and 127 ms beside twelve loader threads (``python -m sva_jax.bench loader --steps``), so the
`gpu` preset's workers are processes. The batches are the same either way.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import multiprocessing
import os
import shutil
import tempfile
import threading
import time
import weakref
from typing import Any, Sequence

import numpy as np

from sva_jax.data import hdf5, windows

STATE_KEYS = ("seed", "epoch", "position", "epoch_size")


@dataclasses.dataclass(frozen=True)
class Source:
    """One HDF5 file in the mix."""

    path: str
    weight: float | None = None  # share of each epoch; None = in proportion to the file's windows
    actionless: bool | None = None  # None = the file's flag; True = use a robot file as video only
    split: str = "train"  # filter key ("train", "valid") or "all"
    flip_vertical: bool | None = None  # see hdf5.read_dataset


def images_to_float(images: Any) -> Any:
    """uint8 images -> float32 in [-1, 1] (NumPy or JAX arrays), the model's image range."""
    return images.astype(np.float32) / 127.5 - 1.0


def batch_images_to_float(batch: dict) -> dict:
    """Every uint8 array of a batch (its images: nothing else in a batch is uint8) as :func:`images_to_float`;
    the rest as it is. The trainer's step calls it on the device, on batches the loader left in uint8."""
    return {k: images_to_float(v) if v.dtype == np.uint8 else v for k, v in batch.items()}


def images_to_unit(images: Any) -> Any:
    """Images in the model's range [-1, 1] (NumPy or JAX arrays; a decoder's may overshoot) -> float32 in
    [0, 1], clipped: the range of the metrics and of saved pictures."""
    return ((images.astype(np.float32) + 1.0) * 0.5).clip(0.0, 1.0)


class Loader:
    """Iterator of batches: dict of fixed-shape NumPy arrays, prefetched by background threads.

    Batch keys (B = batch_size): history (B,h',H,W,3), future (B,h,H,W,3),
    trace (B,H,W,3) [float32 in [-1, 1], or uint8; with ``frame_latents`` history and
    future are (B,frames,n,n,2C) float32 VAE moments]; history_mask (B,h'),
    future_mask (B,h), action_mask (B,chunk), has_actions (B,) bool;
    actions (B,chunk,7) float32 (normalized with ``action_stats``; exactly 0
    for actionless sources); language_id (B,) int32 into ``languages``;
    source_id (B,) int32 into ``sources``; t (B,) and trace_span (B,2) int32; with ``spec.proprio``,
    proprio (B, D) float32 (normalized with ``proprio_stats``, computed from the train split when not given).
    ``frames_read`` = (k, m): history holds only the last k frames and future the first m
    (:func:`windows.cut_window`); the same windows otherwise. ``processes``: the ``num_workers`` workers are
    processes instead of threads (see the module docstring); the same batches.
    """

    def __init__(
        self,
        sources: Sequence[Source],
        spec: windows.WindowSpec = windows.WindowSpec(),
        batch_size: int = 8,
        seed: int = 0,
        action_stats: windows.ActionStats | None = None,
        num_workers: int = 1,
        prefetch: int = 2,
        float_images: bool = True,
        load_images: bool = False,
        frame_latents: Sequence[dict | None] | None = None,
        frames_read: tuple[int, int] | None = None,
        proprio_stats: windows.ActionStats | None = None,
        processes: bool = False,
    ):
        if not sources:
            raise ValueError("Loader needs at least one source")
        self.sources = tuple(sources)
        self.spec = spec
        self.batch_size = int(batch_size)
        self.float_images = float_images
        self.prefetch = int(prefetch)
        self.frames_read = None if frames_read is None else tuple(int(v) for v in frames_read)
        self.load_images = load_images
        self._shared: SharedTables | None = None
        # Per source: demo -> cached VAE moments of its frames (history / future become latents), or None.
        self.frame_latents = tuple(frame_latents) if frame_latents is not None else (None,) * len(self.sources)
        if len(self.frame_latents) != len(self.sources):
            raise ValueError(f"frame_latents has {len(self.frame_latents)} entries for {len(self.sources)} sources")
        self._datasets: list[hdf5.Dataset] = []
        try:
            for s in self.sources:
                self._datasets.append(
                    hdf5.read_dataset(s.path, load_images=load_images, flip_vertical=s.flip_vertical,
                                      actionless=s.actionless)
                )
            self._setup(seed, action_stats, num_workers, proprio_stats, processes)
        except BaseException:
            self.close()
            raise

    def _setup(self, seed: int, action_stats: windows.ActionStats | None, num_workers: int,
               proprio_stats: windows.ActionStats | None = None, processes: bool = False) -> None:
        sizes = {self.spec.image_hw or d.info.image_hw for d in self._datasets}
        if len(sizes) > 1:
            listing = ", ".join(f"{d.info.path}: {d.info.image_hw}" for d in self._datasets)
            raise ValueError(f"sources have different image sizes ({listing}); set WindowSpec.image_hw")
        self.image_hw = sizes.pop()
        has_robot = any(not d.info.actionless for d in self._datasets)
        if action_stats is None and has_robot:
            action_stats = windows.ActionStats.from_datasets(self._datasets, split="train")
        self.action_stats = action_stats
        if proprio_stats is None and has_robot and self.spec.proprio:
            proprio_stats = windows.proprio_stats(self._datasets, self.spec.proprio, split="train")
        self.proprio_stats = proprio_stats
        self.languages = hdf5.languages(self._datasets)
        self._language_id = [self.languages.index(d.info.language) for d in self._datasets]

        self._entries = []  # per source: (demo index, t) pairs
        self._demo_names = []
        for source, dataset in zip(self.sources, self._datasets):
            names = dataset.split(source.split)
            pairs = [
                np.stack([np.full(len(a), i), a], axis=1)
                for i, name in enumerate(names)
                if len(a := windows.anchors(dataset.demos[name].num_samples, self.spec))
            ]
            if not pairs:
                raise ValueError(f"{source.path}: split {source.split!r} has no episode long enough for a window")
            self._entries.append(np.concatenate(pairs).astype(np.int64))
            self._demo_names.append(names)
        counts = np.array([len(e) for e in self._entries])
        weights = np.array([counts[i] if s.weight is None else s.weight for i, s in enumerate(self.sources)], float)
        if np.any(weights < 0) or weights.sum() <= 0:
            raise ValueError(f"source weights must be >= 0 with a positive sum, got {weights.tolist()}")
        share = np.round(weights / weights.sum() * counts.sum()).astype(np.int64)
        self._per_epoch = np.where(weights > 0, np.maximum(share, 1), 0)  # a tiny weight still appears
        self.epoch_size = int(self._per_epoch.sum())
        self.seed = int(seed)
        self._epoch_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._epoch_lock = threading.Lock()  # workers of adjacent epochs share the cache
        self._state = {"epoch": 0, "position": 0}
        self._pool = None
        if self.prefetch and processes:
            self._shared = SharedTables(self.frame_latents)
            recipe = dict(sources=self.sources, spec=self.spec, batch_size=self.batch_size, seed=self.seed,
                          action_stats=self.action_stats, float_images=self.float_images,
                          load_images=self.load_images, frames_read=self.frames_read,
                          proprio_stats=self.proprio_stats, frame_latents=self._shared.handles)
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload([__name__])  # the server imports this once; each worker forks from it
            self._pool = concurrent.futures.ProcessPoolExecutor(max(1, num_workers), mp_context=context,
                                                                initializer=_start_worker, initargs=(recipe,))
        elif self.prefetch:
            self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, num_workers))
        self._inflight: collections.deque = collections.deque()
        self._next_submit = dict(self._state)

    # -- the pure part: what is at (epoch, position)

    def _epoch(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """(source id, entry index) of every position of an epoch; adjacent epochs stay cached."""
        with self._epoch_lock:
            cached = self._epoch_cache.get(epoch)
            if cached is None:
                cached = self._build_epoch(epoch)
                self._epoch_cache = {k: v for k, v in self._epoch_cache.items() if k in (epoch - 1, epoch + 1)}
                self._epoch_cache[epoch] = cached
            return cached

    def _build_epoch(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng([self.seed, epoch, 0x5EED])
        src, ent = [], []
        for i, need in enumerate(self._per_epoch):
            have = len(self._entries[i])
            reps = -(-int(need) // have) if need else 0
            order = np.concatenate([rng.permutation(have) for _ in range(reps)] or [np.zeros(0, np.int64)])
            src.append(np.full(need, i, np.int64))
            ent.append(order[:need])
        mix = rng.permutation(self.epoch_size)
        return np.concatenate(src)[mix], np.concatenate(ent)[mix]

    def _advance(self, state: dict, count: int) -> dict:
        position = state["position"] + count
        return {"epoch": state["epoch"] + position // self.epoch_size, "position": position % self.epoch_size}

    def _window(self, epoch: int, position: int) -> tuple[int, windows.Window]:
        sources, entries = self._epoch(epoch)
        source_id = int(sources[position])
        demo_index, t = self._entries[source_id][entries[position]]
        rng = np.random.default_rng([self.seed, epoch, position, 1])
        window = windows.cut_window(
            self._datasets[source_id], self._demo_names[source_id][demo_index], int(t), self.spec, rng,
            self.action_stats, self.frame_latents[source_id], self.frames_read, self.proprio_stats,
        )
        return source_id, window

    def batch_at(self, state: dict) -> dict:
        """The batch that starts at ``state`` ({"epoch", "position"}), computed now."""
        items = []
        cursor = {"epoch": int(state["epoch"]), "position": int(state["position"])}
        for _ in range(self.batch_size):
            items.append(self._window(cursor["epoch"], cursor["position"]))
            cursor = self._advance(cursor, 1)
        return self._collate(items)

    def _collate(self, items: list[tuple[int, windows.Window]]) -> dict:
        ws = [w for _, w in items]
        batch = {
            "history": np.stack([w.history for w in ws]),
            "future": np.stack([w.future for w in ws]),
            "trace": np.stack([w.trace for w in ws]),
            "history_mask": np.stack([w.history_mask for w in ws]),
            "future_mask": np.stack([w.future_mask for w in ws]),
            "actions": np.stack([w.actions for w in ws]).astype(np.float32),
            "action_mask": np.stack([w.action_mask for w in ws]),
            "has_actions": np.array([w.has_actions for w in ws]),
            "language_id": np.array([self._language_id[s] for s, _ in items], np.int32),
            "source_id": np.array([s for s, _ in items], np.int32),
            "t": np.array([w.t for w in ws], np.int32),
            "trace_span": np.array([w.trace_span for w in ws], np.int32),
        }
        if self.spec.proprio:
            batch["proprio"] = np.stack([w.proprio for w in ws]).astype(np.float32)
        if self.float_images:
            for key in ("history", "future", "trace"):
                if batch[key].dtype == np.uint8:  # cached latents are floats already
                    batch[key] = images_to_float(batch[key])
        return batch

    # -- the iterator

    def __iter__(self) -> "Loader":
        return self

    def __next__(self) -> dict:
        if self._pool is None:
            batch = self.batch_at(self._state)
        else:
            self._fill()
            future = self._inflight.popleft()
            batch = future.result()
        self._state = self._advance(self._state, self.batch_size)
        if self._pool is not None:
            self._fill()
        return batch

    def _fill(self) -> None:
        while len(self._inflight) < self.prefetch:
            if self._shared is not None:  # a worker process: its own loader, told the seed and the position
                future = self._pool.submit(_worker_batch, self.seed, dict(self._next_submit))
            else:
                future = self._pool.submit(self.batch_at, dict(self._next_submit))
            self._inflight.append(future)
            self._next_submit = self._advance(self._next_submit, self.batch_size)

    def get_state(self) -> dict:
        """JSON-able state of the next batch :meth:`__next__` returns (prefetched batches not counted)."""
        return {"seed": self.seed, **self._state, "epoch_size": self.epoch_size}

    def set_state(self, state: dict) -> None:
        """Continue from a :meth:`get_state` result: the next batch is the one that followed it."""
        missing = [k for k in STATE_KEYS if k not in state]
        if missing:
            raise ValueError(f"loader state lacks {missing}; expected keys {list(STATE_KEYS)}")
        if int(state["epoch_size"]) != self.epoch_size:
            raise ValueError(
                f"loader state is for an epoch of {state['epoch_size']} windows, these sources give "
                f"{self.epoch_size}: the data or window spec changed since it was saved"
            )
        for future in self._inflight:
            future.cancel()
        concurrent.futures.wait(list(self._inflight))
        self._inflight.clear()
        self._use_seed(int(state["seed"]))
        self._state = {"epoch": int(state["epoch"]), "position": int(state["position"])}
        self._next_submit = dict(self._state)

    def _use_seed(self, seed: int) -> None:
        """Sample from ``seed`` from now on (the cached epochs were another seed's)."""
        if seed != self.seed:
            self.seed, self._epoch_cache = seed, {}

    def close(self) -> None:
        """Stop the workers, delete the shared tables and close the files."""
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        shared = getattr(self, "_shared", None)
        if shared is not None:
            shared.close()
            self._shared = None
        for dataset in self._datasets:
            dataset.close()

    def __enter__(self) -> "Loader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SharedTables:
    """Latent tables (per source: demo -> (T, ...) array, or None) written once, one ``.npy`` file per source
    in a temporary folder, for worker processes to map read-only: the pages are the system's file cache, one
    copy for every process, with no size limit of its own (a container's ``/dev/shm`` is often 64 MB, less
    than a suite's tables). ``handles``: what a worker needs to :meth:`attach` (picklable). The creator
    deletes the folder with :meth:`close` (also at interpreter exit)."""

    def __init__(self, tables: Sequence[dict | None]):
        self.folder = tempfile.mkdtemp(prefix="sva_jax_tables_")
        self._cleanup = weakref.finalize(self, shutil.rmtree, self.folder, ignore_errors=True)
        self.handles: list[tuple | None] = []
        try:
            for i, table in enumerate(tables):
                self.handles.append(None if table is None else self._share(table, f"{i}.npy"))
        except BaseException:
            self.close()
            raise

    def _share(self, table: dict, name: str) -> tuple:
        names = list(table)
        arrays = [np.asarray(table[n]) for n in names]
        dtype, tail = arrays[0].dtype, arrays[0].shape[1:]
        if any(a.dtype != dtype or a.shape[1:] != tail for a in arrays):
            raise ValueError(f"a latent table's arrays differ in dtype or frame shape ({dtype}, {tail} first)")
        lengths = [len(a) for a in arrays]
        path = os.path.join(self.folder, name)
        flat = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=(sum(lengths),) + tail)
        np.concatenate(arrays, out=flat)
        flat.flush()
        del flat
        return path, names, lengths

    @staticmethod
    def attach(handle: tuple | None) -> dict | None:
        """demo -> read-only view of a handle's table (mapped, not read)."""
        if handle is None:
            return None
        path, names, lengths = handle
        flat = np.load(path, mmap_mode="r")
        return dict(zip(names, np.split(flat, np.cumsum(lengths)[:-1])))

    def close(self) -> None:
        self._cleanup()


_WORKER: dict = {}  # in a worker process: its loader


def _start_worker(recipe: dict) -> None:
    """A worker process's initializer: a loader of its own (no workers) on the parent's sources, statistics
    and shared latent tables, so :func:`_worker_batch` computes exactly the parent's ``batch_at``. JAX, which
    host-side helpers use here and there (rescaling trace pixels), is kept to the CPU: a worker never takes
    memory on the parent's accelerator."""
    import jax

    jax.config.update("jax_platforms", "cpu")
    tables = [SharedTables.attach(h) for h in recipe.pop("frame_latents")]
    _WORKER["loader"] = Loader(prefetch=0, frame_latents=tables, **recipe)


def _worker_batch(seed: int, state: dict) -> dict:
    loader = _WORKER["loader"]
    loader._use_seed(seed)  # set_state may have given the parent another seed
    return loader.batch_at(state)


def measure_throughput(loader: Loader, num_batches: int = 20, warmup: int = 2) -> dict:
    """Windows per second the loader delivers (after ``warmup`` batches), for benchmarks."""
    for _ in range(warmup):
        next(loader)
    start = time.perf_counter()
    for _ in range(num_batches):
        next(loader)
    seconds = time.perf_counter() - start
    windows_done = num_batches * loader.batch_size
    return {
        "windows_per_s": windows_done / seconds,
        "batches_per_s": num_batches / seconds,
        "seconds": seconds,
        "windows": windows_done,
        "batch_size": loader.batch_size,
    }
