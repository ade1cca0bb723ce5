"""Episodes on disk in the LIBERO / robomimic HDF5 schema, written atomically, read with checks.

One file holds the demonstrations of one task (as LIBERO's files do):

  data/                               group; attrs (dataset level):
      sva_format = 1                  schema version of files this module writes
      sva_complete = True             set last, just before the file is closed
      image_origin = "top-left"       row 0 of agentview_rgb is the image top
      language_instruction, task_name str
      problem_info                    JSON {"language_instruction", "problem_name"} (LIBERO's attr)
      camera_name = "agentview"
      camera_K (3, 3)                 OpenCV intrinsics at camera_image_size
      camera_extrinsics (4, 4)        camera-to-world, MuJoCo camera frame
      camera_image_size (2,)          (height, width)
      actionless                      bool: actions must never reach training
      env_args                        JSON environment metadata (robomimic's attr)
      total, num_demos                int
  data/demo_<i>/                      attrs: num_samples = T
      actions (T, 7) float32          delta pos (3), delta axis-angle (3), gripper (1)
      states (T, S) float64           full simulator state
      rewards (T,) float32, dones (T,) uint8
      obs/agentview_rgb (T, H, W, 3) uint8
      obs/ee_pos (T, 3), obs/ee_ori (T, 3) axis-angle (as LIBERO), obs/ee_pixel (T, 2)
      obs/gripper_states (T, 2), obs/joint_states (T, 7)   float32
  mask/train, mask/valid              robomimic filter keys: byte strings b"demo_<i>"

Only ``obs/agentview_rgb`` and one of ``obs/ee_pos`` / ``obs/ee_pixel`` are
required (human video has nothing else); ``actions`` is required unless the
file is actionless. Every key that is present must have its shape.

Real LIBERO files are read too: they have no ``ee_pixel`` (computed from
``ee_pos`` with the stored or the default agentview camera), keep the language
in ``problem_info`` or only in the file name, and store images upside down.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from typing import Any, Iterable, Mapping, Sequence

import h5py
import numpy as np

from sva_jax.io import atomic_file
from sva_jax.data import traces
from sva_jax.sim import camera as camera_lib

SVA_FORMAT = 1
ACTION_DIM = 7


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names the file, demo and key."""


@dataclasses.dataclass
class DemoArrays:
    """One demonstration's arrays in memory, as the writer takes them (None = key not written).

    Read back, a demonstration is a :class:`Demo`.
    """

    images: np.ndarray  # (T, H, W, 3) uint8, row 0 = image top
    ee_pos: np.ndarray | None = None  # (T, 3) world
    actions: np.ndarray | None = None  # (T, 7)
    ee_ori: np.ndarray | None = None  # (T, 3) axis-angle
    gripper_states: np.ndarray | None = None  # (T, 2)
    joint_states: np.ndarray | None = None  # (T, 7)
    states: np.ndarray | None = None  # (T, S)
    rewards: np.ndarray | None = None  # (T,)
    dones: np.ndarray | None = None  # (T,)
    ee_pixel: np.ndarray | None = None  # (T, 2); computed from ee_pos when None


@dataclasses.dataclass(frozen=True)
class DatasetAttrs:
    """Dataset-level facts the writer stores on ``data``."""

    language: str
    task_name: str
    camera: camera_lib.Camera | None = None  # None: LIBERO's agentview at the image size
    actionless: bool = False
    env_metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)


# key -> (trailing shape, dtype kind, storage dtype); "S" is the state width, any size.
_SPECS: dict[str, tuple[tuple[Any, ...], str, Any]] = {
    "actions": ((ACTION_DIM,), "f", np.float32),
    "states": (("S",), "f", np.float64),
    "rewards": ((), "fiub", np.float32),
    "dones": ((), "fiub", np.uint8),
    "obs/agentview_rgb": (("H", "W", 3), "u", np.uint8),
    "obs/ee_pos": ((3,), "f", np.float32),
    "obs/ee_ori": ((3,), "f", np.float32),
    "obs/ee_pixel": ((2,), "f", np.float32),
    "obs/gripper_states": ((2,), "f", np.float32),
    "obs/joint_states": ((7,), "f", np.float32),
}
_EPISODE_FIELDS = {
    "actions": "actions",
    "states": "states",
    "rewards": "rewards",
    "dones": "dones",
    "obs/agentview_rgb": "images",
    "obs/ee_pos": "ee_pos",
    "obs/ee_ori": "ee_ori",
    "obs/ee_pixel": "ee_pixel",
    "obs/gripper_states": "gripper_states",
    "obs/joint_states": "joint_states",
}


def _expected(key: str) -> str:
    trailing = _SPECS[key][0]
    return "(" + ", ".join(["T", *map(str, trailing)]) + ")"


def _check(file: str, demo: str, key: str, shape: tuple[int, ...], dtype: np.dtype, length: int | None) -> None:
    """Raise DatasetError unless an array fits the schema for ``key`` (T = ``length`` when given)."""
    trailing, kinds, _ = _SPECS[key]
    where = f"{file}: data/{demo}/{key}"
    fits = len(shape) == 1 + len(trailing) and all(
        isinstance(want, str) or got == want for got, want in zip(shape[1:], trailing)
    )
    if not fits:
        raise DatasetError(f"{where} has shape {tuple(shape)}, expected {_expected(key)}")
    if length is not None and shape[0] != length:
        raise DatasetError(
            f"{where} has shape {tuple(shape)}, expected {_expected(key)} with T = {length} "
            "(the length of obs/agentview_rgb)"
        )
    if dtype.kind not in kinds or (key == "obs/agentview_rgb" and dtype != np.uint8):
        want = "uint8" if key == "obs/agentview_rgb" else {"f": "float", "fiub": "numeric"}[kinds]
        raise DatasetError(f"{where} has dtype {dtype}, expected {want}")


def synthetic_episode(
    length: int = 40,
    image_hw: tuple[int, int] = (32, 32),
    seed: int = 0,
    camera: camera_lib.Camera | None = None,
) -> DemoArrays:
    """A small, fully populated episode for tests and benchmarks (no simulator needed).

    The end effector moves along a smooth curve that stays inside the image;
    frame ``t`` has red = t % 256 everywhere and a white top row, so tests
    can tell which frames a window took and whether images are upright.
    """
    rng = np.random.default_rng(seed)
    cam = (camera or camera_lib.agentview()).resized(*image_hw)
    height, width = image_hw
    s = np.linspace(0.0, 1.0, length)
    a, b = rng.uniform(0.2, 0.8, 2), rng.uniform(0.2, 0.8, 2)
    bend = rng.uniform(-0.15, 0.15)
    xy = a[None] + s[:, None] * (b - a)[None] + bend * np.sin(np.pi * s)[:, None] * np.array([1.0, -1.0])
    pixels = np.stack([xy[:, 0] * (width - 1), xy[:, 1] * (height - 1)], axis=1)
    origin, rays = camera_lib.pixel_rays(cam)
    rays = np.asarray(rays, np.float64)
    x0, y0 = np.floor(pixels[:, 0]).astype(int), np.floor(pixels[:, 1]).astype(int)
    fx, fy = (pixels[:, 0] - x0)[:, None], (pixels[:, 1] - y0)[:, None]
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    top = (1 - fx) * rays[y0, x0] + fx * rays[y0, x1]
    bottom = (1 - fx) * rays[y1, x0] + fx * rays[y1, x1]
    ray = (1 - fy) * top + fy * bottom
    ee_pos = np.asarray(origin)[None] + rng.uniform(0.9, 1.1) * ray  # subpixel: between pixel-centre rays
    images = np.zeros((length, height, width, 3), np.uint8)
    images[..., 0] = (np.arange(length) % 256)[:, None, None]
    images[:, 0, :, :] = 255
    actions = rng.uniform(-1.0, 1.0, (length, ACTION_DIM)).astype(np.float32)
    actions[:, 6] = np.where(s < 0.5, -1.0, 1.0)
    rewards = np.zeros(length, np.float32)
    rewards[-1] = 1.0
    return DemoArrays(
        images=images,
        ee_pos=ee_pos.astype(np.float32),
        actions=actions,
        ee_ori=rng.normal(0.0, 0.1, (length, 3)).astype(np.float32),
        gripper_states=rng.uniform(0.0, 0.04, (length, 2)).astype(np.float32),
        joint_states=rng.normal(0.0, 0.5, (length, 7)).astype(np.float32),
        states=rng.normal(0.0, 1.0, (length, 12)),
        rewards=rewards,
        dones=(rewards > 0).astype(np.uint8),
    )


# ----------------------------------------------------------------------------- writer


def _write_demo(group: h5py.Group, file: str, name: str, episode: DemoArrays, camera: camera_lib.Camera | None,
                actionless: bool, image_compression: str | None) -> tuple[int, tuple[int, int]]:
    """Write one demo group after checking every array; returns (T, (H, W))."""
    images = np.asarray(episode.images)
    _check(file, name, "obs/agentview_rgb", images.shape, images.dtype, None)
    length, hw = images.shape[0], images.shape[1:3]
    if length < 1:
        raise DatasetError(f"{file}: data/{name} has no steps")
    if episode.ee_pos is None and episode.ee_pixel is None:
        raise DatasetError(f"{file}: data/{name} needs obs/ee_pos or obs/ee_pixel for its trace")
    if episode.actions is None and not actionless:
        raise DatasetError(f"{file}: data/{name}/actions is missing (only actionless datasets may omit it)")
    arrays = {}
    for key, field in _EPISODE_FIELDS.items():
        value = getattr(episode, field)
        if value is None:
            continue
        value = np.asarray(value)
        _check(file, name, key, value.shape, value.dtype, length)
        arrays[key] = value
    if "obs/ee_pixel" not in arrays:
        cam = (camera or camera_lib.agentview()).resized(*hw)
        arrays["obs/ee_pixel"] = traces.extract(cam, arrays["obs/ee_pos"])
    demo = group.create_group(name)
    demo.attrs["num_samples"] = length
    for key, value in arrays.items():
        storage = _SPECS[key][2]
        if key == "obs/agentview_rgb":
            demo.create_dataset(key, data=value, chunks=(1, *value.shape[1:]), compression=image_compression)
        else:
            demo.create_dataset(key, data=value.astype(storage))
    return length, hw


def write_episodes(
    path: str | os.PathLike,
    episodes: Iterable[DemoArrays],
    attrs: DatasetAttrs,
    masks: Mapping[str, Sequence[int | str]] | None = None,
    image_compression: str | None = None,
) -> str:
    """Write episodes as ``data/demo_0..`` to ``path``, atomically.

    The file is built under a temporary name in the same folder and moved
    into place with ``os.replace`` only once complete, so an interrupted
    write never leaves a file at ``path`` (an existing one stays untouched).
    ``masks`` maps filter-key names (e.g. "train", "valid") to demo indices
    or names. ``episodes`` may be a generator (streamed, one in memory).
    ``image_compression``: h5py filter for images ("lzf", "gzip") or None.
    """
    path = os.fspath(path)
    with atomic_file(path) as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            total, image_hw, count = 0, None, 0
            for i, episode in enumerate(episodes):
                length, hw = _write_demo(data, path, f"demo_{i}", episode, attrs.camera, attrs.actionless,
                                         image_compression)
                if image_hw is not None and hw != image_hw:
                    raise DatasetError(f"{path}: data/demo_{i}/obs/agentview_rgb is {hw}, other demos are {image_hw}")
                image_hw, total, count = hw, total + length, count + 1
            if count == 0:
                raise DatasetError(f"{path}: no episodes to write")
            cam = (attrs.camera or camera_lib.agentview()).resized(*image_hw)
            data.attrs.update(
                sva_format=SVA_FORMAT,
                image_origin="top-left",
                language_instruction=attrs.language,
                task_name=attrs.task_name,
                problem_info=json.dumps({"language_instruction": attrs.language, "problem_name": attrs.task_name}),
                camera_name="agentview",
                camera_K=cam.intrinsics(),
                camera_extrinsics=cam.extrinsics(),
                camera_image_size=np.asarray(image_hw, np.int64),
                actionless=bool(attrs.actionless),
                env_args=json.dumps(dict(attrs.env_metadata)),
                total=total,
                num_demos=count,
            )
            names = [f"demo_{i}" for i in range(count)]
            for split, members in (masks or {}).items():
                resolved = [m if isinstance(m, str) else f"demo_{int(m)}" for m in members]
                unknown = sorted(set(resolved) - set(names))
                if unknown:
                    raise DatasetError(f"{path}: mask/{split} names demos that were not written: {unknown}")
                f.create_dataset(f"mask/{split}", data=np.asarray(resolved, dtype="S"))
            data.attrs["sva_complete"] = True
    return path


# ----------------------------------------------------------------------------- reader


@dataclasses.dataclass
class Demo:
    """One demonstration as read; small arrays in memory, images in memory or read on demand."""

    name: str
    num_samples: int
    ee_pixel: np.ndarray  # (T, 2) float32, in the (possibly flipped-back) image's pixels
    actions: np.ndarray | None  # (T, 7) float32; None for actionless datasets (never read)
    ee_pos: np.ndarray | None
    ee_ori: np.ndarray | None
    gripper_states: np.ndarray | None
    joint_states: np.ndarray | None
    states: np.ndarray | None
    rewards: np.ndarray | None
    dones: np.ndarray | None
    images: np.ndarray | None  # (T, H, W, 3) uint8 when read with load_images=True, else None

    def until_done(self) -> int:
        """Steps up to and including the first one after which the episode is done (the task first succeeds;
        a generated demo may go on past it: ``data.generate``'s ``after_success``); all without ``dones``."""
        if self.dones is None or not self.dones.any():
            return self.num_samples
        return int(np.argmax(self.dones)) + 1


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """Dataset-level facts, from our attrs or recovered from a LIBERO file."""

    path: str
    language: str
    task_name: str
    camera: camera_lib.Camera  # at the stored image size
    image_hw: tuple[int, int]
    actionless: bool
    flip_vertical: bool
    env_metadata: dict
    splits: dict  # filter key -> tuple of demo names; "train" = all demos when the file has no masks


class Dataset:
    """A read dataset: ``info``, ``demos`` by name, and frame reads for lazily loaded images.

    Keep it open while reading frames lazily (it holds the h5py file);
    use it as a context manager or call :meth:`close`.
    """

    def __init__(self, info: DatasetInfo, demos: dict[str, Demo], handle: h5py.File | None):
        self.info = info
        self.demos = demos
        self._handle = handle
        self._image_datasets: dict[str, h5py.Dataset] = {}

    def split(self, name: str = "train") -> tuple[str, ...]:
        """Demo names of a filter key; "all" for every demo."""
        if name == "all":
            return tuple(self.demos)
        if name not in self.info.splits:
            raise DatasetError(f"{self.info.path}: no mask/{name} (has: {sorted(self.info.splits)})")
        return self.info.splits[name]

    def frames(self, demo: str, indices: Sequence[int]) -> np.ndarray:
        """Images (len(indices), H, W, 3) uint8 of one demo, row 0 at the image top; repeats allowed."""
        idx = np.asarray(indices, dtype=np.int64)
        d = self.demos[demo]
        if d.images is not None:
            return d.images[idx]
        if self._handle is None:
            raise DatasetError(f"{self.info.path}: dataset is closed; cannot read frames of {demo}")
        images = self._image_datasets.get(demo)
        if images is None:
            images = self._image_datasets[demo] = self._handle[f"data/{demo}/obs/agentview_rgb"]
        # One read per frame: h5py's fancy indexing is ~300x slower than simple reads here.
        cache = {}
        for i in idx.tolist():
            if i not in cache:
                cache[i] = images[i]
        block = np.stack([cache[i] for i in idx.tolist()])
        return np.ascontiguousarray(block[:, ::-1]) if self.info.flip_vertical else block

    def close(self) -> None:
        if self._handle is not None:
            self._image_datasets.clear()
            self._handle.close()
            self._handle = None

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def languages(datasets: Sequence[Dataset]) -> tuple[str, ...]:
    """The datasets' instructions, each once, sorted: the order a batch's ``language_id`` indexes."""
    return tuple(sorted({d.info.language for d in datasets}))


def language_from_filename(path: str) -> tuple[str, str]:
    """(language, task name) the way LIBERO derives them from a file name.

    'KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5' ->
    ('put the black bowl on the plate', 'KITCHEN_SCENE1_put_the_black_bowl_on_the_plate').
    """
    stem = os.path.splitext(os.path.basename(path))[0]
    task = re.sub(r"_demo$", "", stem)
    words = task.split("_")
    while words and words[0].isupper():
        words.pop(0)
    return " ".join(words), task


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray):
        return " ".join(_text(v) for v in value.ravel())
    return str(value)


def _camera_from_attrs(file: str, attrs: Mapping[str, Any], image_hw: tuple[int, int]) -> camera_lib.Camera:
    """The stored camera (at the image size), or LIBERO's agentview when the file has none."""
    if "camera_K" not in attrs:
        return camera_lib.agentview(*image_hw)
    try:
        k = np.asarray(attrs["camera_K"], np.float64).reshape(3, 3)
        ext = np.asarray(attrs["camera_extrinsics"], np.float64).reshape(4, 4)
        cam_h, cam_w = (int(v) for v in np.asarray(attrs["camera_image_size"]).ravel()[:2])
    except (KeyError, ValueError) as err:
        raise DatasetError(
            f"{file}: data attrs camera_K / camera_extrinsics / camera_image_size are incomplete ({err})"
        ) from None
    centred = np.allclose(k[:2, 2], [0.5 * (cam_w - 1), 0.5 * (cam_h - 1)], atol=1e-3)
    if not (np.isclose(k[0, 0], k[1, 1]) and centred):
        raise DatasetError(
            f"{file}: camera_K must have fx == fy and the principal point at the image centre, got {k.tolist()}"
        )
    fovy = float(np.degrees(2.0 * np.arctan(0.5 * cam_h / k[1, 1])))
    cam = camera_lib.Camera(
        pos=np.asarray(ext[:3, 3], np.float32), mat=np.asarray(ext[:3, :3], np.float32),
        fovy=np.float32(fovy), height=cam_h, width=cam_w,
    )
    return cam.resized(*image_hw)


def _demo_sort_key(name: str) -> tuple[int, str]:
    match = re.fullmatch(r"demo_(\d+)", name)
    return (int(match.group(1)) if match else 1 << 62, name)


def read_dataset(
    path: str | os.PathLike,
    load_images: bool = False,
    flip_vertical: bool | None = None,
    actionless: bool | None = None,
    camera: camera_lib.Camera | None = None,
) -> Dataset:
    """Read and check a LIBERO / robomimic-schema file.

    ``load_images``: read every image now (and close the file) instead of on
    demand through :meth:`Dataset.frames`. ``flip_vertical``: None (default)
    flips images of files we did not write (no ``image_origin`` attr, i.e.
    LIBERO's upside-down renders) and leaves ours; True / False force it.
    ``actionless``: None uses the file's flag (absent = False); True treats a
    robot file as actionless (the paper's LIBERO-90 use), and then the
    ``actions`` key is never touched. ``camera`` overrides the stored one for
    computing a missing ``ee_pixel``.
    """
    file = os.fspath(path)
    if not os.path.exists(file):
        raise DatasetError(f"{file}: no such file")
    try:
        handle = h5py.File(file, "r")
    except OSError as err:
        raise DatasetError(f"{file}: not a readable HDF5 file ({err})") from None
    try:
        dataset = _read(file, handle, load_images, flip_vertical, actionless, camera)
    except BaseException:
        handle.close()
        raise
    if load_images:
        handle.close()
        dataset._handle = None
    return dataset


def _file_attrs(handle: h5py.File) -> dict:
    """The file's attributes and its ``data`` group's (the group's win), as read_dataset sees them."""
    return {**handle.attrs, **(handle["data"].attrs if "data" in handle else {})}


def _own_actionless(attrs: Mapping[str, Any]) -> bool:
    """The file's own ``actionless`` flag (absent: False)."""
    return bool(attrs.get("actionless", False))


def file_actionless(path: str | os.PathLike) -> bool:
    """The file's own ``actionless`` flag (read_dataset's default); True where it cannot be read."""
    try:
        with h5py.File(os.fspath(path), "r") as handle:
            return _own_actionless(_file_attrs(handle))
    except (OSError, KeyError):
        return True


def _read(file, handle, load_images, flip_vertical, actionless, camera) -> Dataset:
    if "data" not in handle or not isinstance(handle["data"], h5py.Group):
        raise DatasetError(f"{file}: missing group 'data' (not a LIBERO / robomimic file)")
    data = handle["data"]
    attrs = _file_attrs(handle)
    if "sva_format" in attrs and not attrs.get("sva_complete", False):
        raise DatasetError(f"{file}: incomplete write (no sva_complete marker); delete it and write it again")
    names = sorted((k for k in data.keys() if isinstance(data[k], h5py.Group)), key=_demo_sort_key)
    if not names:
        raise DatasetError(f"{file}: data has no demo groups")

    is_actionless = _own_actionless(attrs) if actionless is None else bool(actionless)
    flip = (attrs.get("image_origin") is None) if flip_vertical is None else bool(flip_vertical)
    language, task_name = _language(file, attrs)

    image_hw = None
    cam = camera
    demos: dict[str, Demo] = {}
    for name in names:
        group = data[name]
        if "obs/agentview_rgb" not in group:
            raise DatasetError(f"{file}: data/{name}/obs/agentview_rgb is missing")
        images_ds = group["obs/agentview_rgb"]
        _check(file, name, "obs/agentview_rgb", images_ds.shape, images_ds.dtype, None)
        length, hw = int(images_ds.shape[0]), tuple(int(v) for v in images_ds.shape[1:3])
        if image_hw is not None and hw != image_hw:
            raise DatasetError(
                f"{file}: data/{name}/obs/agentview_rgb is {hw[0]}x{hw[1]}, "
                f"earlier demos are {image_hw[0]}x{image_hw[1]}"
            )
        image_hw = hw
        if cam is None:
            cam = _camera_from_attrs(file, attrs, image_hw)
        if "num_samples" in group.attrs and int(group.attrs["num_samples"]) != length:
            raise DatasetError(
                f"{file}: data/{name} attr num_samples = {int(group.attrs['num_samples'])}, "
                f"but obs/agentview_rgb has T = {length}"
            )

        def load(key: str, required: bool = False) -> np.ndarray | None:
            if key not in group:
                if required:
                    raise DatasetError(f"{file}: data/{name}/{key} is missing")
                return None
            ds = group[key]
            _check(file, name, key, ds.shape, ds.dtype, length)
            return np.asarray(ds[()], dtype=_SPECS[key][2])

        actions = None if is_actionless else load("actions", required=True)
        ee_pos = load("obs/ee_pos")
        ee_pixel = load("obs/ee_pixel")
        if ee_pixel is None:
            if ee_pos is None:
                raise DatasetError(
                    f"{file}: data/{name}/obs/ee_pixel is missing, and so is obs/ee_pos to compute it from"
                )
            ee_pixel = traces.extract(cam.resized(*image_hw), ee_pos)
        images = None
        if load_images:
            images = np.asarray(images_ds[()])
            if flip:
                images = np.ascontiguousarray(images[:, ::-1])
        dones = load("dones")
        demos[name] = Demo(
            name=name,
            num_samples=length,
            ee_pixel=ee_pixel.astype(np.float32),
            actions=actions,
            ee_pos=ee_pos,
            ee_ori=load("obs/ee_ori"),
            gripper_states=load("obs/gripper_states"),
            joint_states=load("obs/joint_states"),
            states=load("states"),
            rewards=load("rewards"),
            dones=None if dones is None else dones.astype(bool),
            images=images,
        )

    splits = {"train": tuple(names)}
    if "mask" in handle:
        splits = {}
        for split in handle["mask"]:
            members = tuple(_text(v) for v in np.asarray(handle["mask"][split][()]).ravel())
            unknown = sorted(set(members) - set(names))
            if unknown:
                raise DatasetError(f"{file}: mask/{split} names demos that are not in data: {unknown}")
            splits[split] = members
    env_metadata = {}
    if "env_args" in attrs:
        try:
            env_metadata = json.loads(_text(attrs["env_args"]))
        except ValueError:
            env_metadata = {"raw": _text(attrs["env_args"])}
    info = DatasetInfo(
        path=file, language=language, task_name=task_name, camera=cam.resized(*image_hw),
        image_hw=image_hw, actionless=is_actionless, flip_vertical=flip,
        env_metadata=env_metadata, splits=splits,
    )
    return Dataset(info, demos, handle)


def _language(file: str, attrs: Mapping[str, Any]) -> tuple[str, str]:
    """Language: our attr, else LIBERO's problem_info JSON, else the file name; task name: attr or file name."""
    from_name, task_from_name = language_from_filename(file)
    problem: dict = {}
    if "problem_info" in attrs:
        try:
            problem = json.loads(_text(attrs["problem_info"]))
        except ValueError:
            problem = {}
    language = attrs.get("language_instruction", problem.get("language_instruction", from_name))
    if isinstance(language, list):
        language = " ".join(map(str, language))
    # LIBERO's problem_info["problem_name"] names the scene family, not the task: use the file name.
    task_name = attrs.get("task_name", task_from_name)
    language = _text(language).strip().strip('"')
    if not language:
        raise DatasetError(f"{file}: no language instruction in attrs, problem_info or the file name")
    return language, _text(task_name)
