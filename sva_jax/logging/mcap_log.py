"""MCAP logging with Foxglove schemas: camera frames, traces, scalars, results.

One file per run holds protobuf channels (``foxglove.CompressedImage``,
``foxglove.ImageAnnotations``) next to JSON channels (scalars, per-episode
results), so a single ``.mcap`` opens in Foxglove with images, overlaid
traces and plots. The high-level ``mcap_protobuf.writer.Writer`` only does
protobuf, hence the low-level ``mcap.writer.Writer`` with
``mcap_protobuf.schema.register_schema`` for protobuf schemas and plain
``jsonschema`` schemas for JSON.

Conventions
  * Time: every ``log_*`` call takes ``time_ns`` (explicit, e.g. sim time)
    or ``step`` (deterministic: ``step * step_period_ns``, used in training
    so files are reproducible) and falls back to the wall clock.
  * Pixels: callers pass OpenCV-convention coordinates (centre of the
    top-left pixel at (0, 0), the convention of ``sva_jax.sim.camera``);
    Foxglove puts the top-left *corner* at (0, 0), so annotation points are
    stored shifted by ``+0.5`` and ``annotation_polylines`` shifts them back.
  * JSON has no NaN/inf: non-finite floats are written as ``null`` (valid
    JSON for Foxglove) and ``read_scalars`` turns ``null`` back into NaN.
  * Atomic: data goes to a temporary file in the target folder, renamed
    onto ``path`` on a clean close; on an exception the temporary file is
    removed, so ``path`` never holds a half-written log.
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Any, Callable, Iterable, Iterator, Mapping, Optional, Sequence

import cv2
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import register_schema

from sva_jax.io import PendingFile

FOXGLOVE_PIXEL_OFFSET = 0.5
SCALARS_SCHEMA_NAME = "sva_jax.Scalars"
JSON_SCHEMA_NAME = "sva_jax.Json"

_SCALARS_SCHEMA = {
    "type": "object",
    "title": SCALARS_SCHEMA_NAME,
    "properties": {"step": {"type": ["integer", "null"]}},
    "additionalProperties": {"type": ["number", "null"]},
}


def _to_jsonable(obj: Any) -> Any:
    """Numpy/JAX values to plain Python; non-finite floats to None (JSON has no NaN)."""
    if isinstance(obj, Mapping):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, (str, type(None))):
        return obj
    if hasattr(obj, "__array__"):  # np.ndarray, jax.Array
        array = np.asarray(obj)
        return _to_jsonable(array.item() if array.ndim == 0 else array.tolist())
    raise TypeError(f"cannot log {type(obj).__name__} as JSON")


def _timestamp(time_ns: int) -> Timestamp:
    stamp = Timestamp()
    stamp.FromNanoseconds(int(time_ns))
    return stamp


def _color(rgba: Sequence[float]) -> Color:
    r, g, b, a = (float(c) for c in rgba)
    return Color(r=r, g=g, b=b, a=a)


def encode_image(image: np.ndarray, fmt: str = "png", jpeg_quality: int = 90) -> bytes:
    """RGB (H,W,3) / gray (H,W) uint8 (or float in [0,1]) to PNG or JPEG bytes."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(np.round(image.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim == 3:
        if image.shape[-1] != 3:
            raise ValueError(f"expected RGB (H,W,3) or gray (H,W), got {image.shape}")
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim != 2:
        raise ValueError(f"expected RGB (H,W,3) or gray (H,W), got {image.shape}")
    if fmt == "png":
        ok, buf = cv2.imencode(".png", image)
    elif fmt in ("jpeg", "jpg"):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"unsupported image format {fmt!r}: use 'png' or 'jpeg'")
    if not ok:
        raise RuntimeError(f"cv2.imencode failed for format {fmt}")
    return buf.tobytes()


def decode_compressed_image(message: Any) -> np.ndarray:
    """A decoded ``foxglove.CompressedImage`` back to an RGB (H,W,3) or gray (H,W) uint8 array."""
    buf = np.frombuffer(message.data, dtype=np.uint8)
    image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"could not decode image of format {message.format!r}")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


def annotation_polylines(
    message: Any, pixel_offset: float = FOXGLOVE_PIXEL_OFFSET
) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(points (N,2) in OpenCV pixels, rgba (4,) or (N,4), thickness) per LINE_STRIP of an ImageAnnotations."""
    out = []
    for ann in message.points:
        if ann.type != PointsAnnotation.LINE_STRIP:
            continue
        pts = np.array([[p.x, p.y] for p in ann.points], dtype=np.float64).reshape(-1, 2)
        if len(ann.outline_colors):
            rgba = np.array([[c.r, c.g, c.b, c.a] for c in ann.outline_colors])
        else:
            c = ann.outline_color
            rgba = np.array([c.r, c.g, c.b, c.a])
        out.append((pts - pixel_offset, rgba, float(ann.thickness)))
    return out


class McapLogger:
    """Writes one MCAP file atomically; use as a context manager.

    Args:
      path: destination ``.mcap``; it appears only when the logger closes cleanly.
      step_period_ns: log time of ``step`` k is ``k * step_period_ns`` (1 s by
        default, so a training run reads as one step per second in Foxglove).
      flush_every_s: finish the current chunk and flush it to the temporary
        file at least this often, so long runs keep little in memory and a
        crashed run leaves recoverable chunks (``mcap recover``).
      compression: ``"zstd"``, ``"lz4"`` or ``"none"`` (per chunk).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        step_period_ns: int = 1_000_000_000,
        flush_every_s: float = 30.0,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        profile: str = "",
    ):
        self.path = os.fspath(path)
        self.step_period_ns = int(step_period_ns)
        self.flush_every_s = float(flush_every_s)
        self._pending = PendingFile(self.path, make_parents=True)
        self._file = open(self._pending.tmp, "wb")
        compression_type = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[compression]
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression_type)
            self._writer.start(profile=profile, library="sva_jax")
        except BaseException:
            self.abort()
            raise
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[int, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False

    # ------------------------------------------------------------------ setup
    def __enter__(self) -> "McapLogger":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _protobuf_channel(self, topic: str, message_class: Any) -> int:
        name = message_class.DESCRIPTOR.full_name
        return self._channel(
            topic,
            name,
            lambda: register_schema(self._writer, message_class),
            MessageEncoding.Protobuf,
        )

    def _json_channel(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> int:
        data = json.dumps(schema, sort_keys=True).encode()
        key = schema_name + ":" + data.decode()
        return self._channel(
            topic,
            key,
            lambda: self._writer.register_schema(
                name=schema_name, encoding=SchemaEncoding.JSONSchema, data=data
            ),
            MessageEncoding.JSON,
        )

    def _channel(self, topic: str, schema_key: str, register: Callable[[], int], encoding: str) -> int:
        if topic in self._channels:
            channel_id, known_key = self._channels[topic]
            if known_key != schema_key:
                raise ValueError(
                    f"topic {topic!r} already carries schema {known_key.split(':')[0]!r}; "
                    f"use another topic for {schema_key.split(':')[0]!r}"
                )
            return channel_id
        if schema_key not in self._schema_ids:
            self._schema_ids[schema_key] = register()
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=encoding, schema_id=self._schema_ids[schema_key]
        )
        self._channels[topic] = (channel_id, schema_key)
        return channel_id

    def resolve_time_ns(self, time_ns: Optional[int] = None, step: Optional[int] = None) -> int:
        """Explicit time, else deterministic step time, else the wall clock."""
        if time_ns is not None:
            return int(time_ns)
        if step is not None:
            return int(step) * self.step_period_ns
        return time.time_ns()

    def _write(self, channel_id: int, time_ns: int, data: bytes) -> None:
        if self._closed:
            raise RuntimeError("McapLogger is closed")
        seq = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = seq + 1
        self._writer.add_message(
            channel_id=channel_id, log_time=time_ns, publish_time=time_ns, data=data, sequence=seq
        )
        if time.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    # ---------------------------------------------------------------- logging
    def log_scalars(
        self,
        topic: str,
        step: Optional[int],
        values: Mapping[str, Any],
        time_ns: Optional[int] = None,
    ) -> None:
        """One JSON message ``{"step": step, name: value, ...}`` (flat, so Foxglove plots ``topic.name``)."""
        if "step" in values:
            raise ValueError("'step' is reserved in scalar messages; rename that value")
        payload = {"step": None if step is None else int(step)}
        for name, value in values.items():
            value = _to_jsonable(value)
            if value is not None and not isinstance(value, (int, float)):
                raise TypeError(f"scalar {name!r} is not a number: {value!r}")
            payload[str(name)] = value
        channel = self._json_channel(topic, SCALARS_SCHEMA_NAME, _SCALARS_SCHEMA)
        self._write(channel, self.resolve_time_ns(time_ns, step), json.dumps(payload).encode())

    def log_json(
        self,
        topic: str,
        obj: Any,
        time_ns: Optional[int] = None,
        *,
        step: Optional[int] = None,
        schema_name: str = JSON_SCHEMA_NAME,
        schema: Optional[Mapping[str, Any]] = None,
    ) -> None:
        """A JSON-able object (e.g. a per-episode result) under a permissive object schema.

        Foxglove wants every JSON message to be an object, so anything else is
        wrapped as ``{"value": obj}``.
        """
        if not isinstance(obj, Mapping):
            obj = {"value": obj}
        channel = self._json_channel(topic, schema_name, schema or {"type": "object"})
        data = json.dumps(_to_jsonable(obj), allow_nan=False).encode()
        self._write(channel, self.resolve_time_ns(time_ns, step), data)

    def log_image(
        self,
        topic: str,
        image: np.ndarray,
        time_ns: Optional[int] = None,
        frame_id: str = "camera",
        *,
        step: Optional[int] = None,
        format: str = "png",
        jpeg_quality: int = 90,
    ) -> None:
        """A camera frame as ``foxglove.CompressedImage`` (PNG lossless by default; JPEG for size)."""
        fmt = "jpeg" if format in ("jpeg", "jpg") else format
        t = self.resolve_time_ns(time_ns, step)
        msg = CompressedImage(
            timestamp=_timestamp(t),
            frame_id=frame_id,
            data=encode_image(image, fmt, jpeg_quality),
            format=fmt,
        )
        self._write(self._protobuf_channel(topic, CompressedImage), t, msg.SerializeToString())

    def log_annotations(
        self,
        topic: str,
        time_ns: Optional[int] = None,
        polylines: Iterable[tuple] = (),
        *,
        step: Optional[int] = None,
        thickness: float = 2.0,
        markers: Iterable[tuple] = (),
        pixel_offset: float = FOXGLOVE_PIXEL_OFFSET,
    ) -> None:
        """Traces / executed paths as ``foxglove.ImageAnnotations`` LINE_STRIPs.

        ``polylines``: ``(points (N,2), rgba)`` or ``(points, rgba, thickness)``;
        rgba in [0,1], shape (4,) for one colour or (N,4) per point (e.g. the
        fading red of the trace image). ``markers``: ``(points, rgba)`` or
        ``(points, rgba, size)`` drawn as POINTS. Points are OpenCV pixels.
        """
        t = self.resolve_time_ns(time_ns, step)
        msg = ImageAnnotations(timestamp=_timestamp(t))
        for kind, entries in ((PointsAnnotation.LINE_STRIP, polylines), (PointsAnnotation.POINTS, markers)):
            for entry in entries:
                pts, rgba = entry[0], entry[1]
                width = float(entry[2]) if len(entry) > 2 else float(thickness)
                pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2) + pixel_offset
                rgba = np.asarray(rgba, dtype=np.float64)
                ann = msg.points.add()
                ann.timestamp.CopyFrom(_timestamp(t))
                ann.type = kind
                ann.thickness = width
                ann.points.extend(Point2(x=float(x), y=float(y)) for x, y in pts)
                if rgba.ndim == 1:
                    ann.outline_color.CopyFrom(_color(rgba))
                else:
                    if rgba.shape != (len(pts), 4):
                        raise ValueError(f"per-point colours must be ({len(pts)}, 4), got {rgba.shape}")
                    ann.outline_color.CopyFrom(_color(rgba[0]))
                    ann.outline_colors.extend(_color(c) for c in rgba)
                if kind == PointsAnnotation.POINTS:
                    ann.fill_color.CopyFrom(ann.outline_color)
        self._write(self._protobuf_channel(topic, ImageAnnotations), t, msg.SerializeToString())

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """File-level key/value metadata (e.g. config, git hash); values become strings."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # -------------------------------------------------------------- lifecycle
    def flush(self) -> None:
        """Finish the open chunk and push it to disk (still under the temporary name)."""
        self._writer.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary, fsync, and rename the temporary file onto ``path``."""
        if self._closed:
            return
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._pending.commit()
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def abort(self) -> None:
        """Drop everything written so far: close and delete the temporary file."""
        self._closed = True
        try:
            self._file.close()
        finally:
            self._pending.discard()


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes ``json`` message encoding (mcap ships no JSON decoder)."""

    def decoder_for(self, message_encoding: str, schema: Optional[Schema]) -> Optional[Callable[[bytes], Any]]:
        if message_encoding != MessageEncoding.JSON:
            return None
        return lambda data: json.loads(data)


def read_mcap(
    path: str | os.PathLike, topics: Optional[Iterable[str] | str] = None
) -> Iterator[tuple[str, int, Any]]:
    """Yield ``(topic, log_time_ns, decoded message)`` in log-time order.

    JSON messages decode to Python objects, protobuf ones to message
    instances (see ``decode_compressed_image`` / ``annotation_polylines``).
    """
    if isinstance(topics, str):
        topics = [topics]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[JsonDecoderFactory(), ProtobufDecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=list(topics) if topics is not None else None
        ):
            yield channel.topic, message.log_time, decoded


def read_scalars(path: str | os.PathLike, topic: str) -> dict[str, np.ndarray]:
    """Columns of a scalar topic: ``step`` (int64, -1 where absent), ``log_time_ns`` and one float64 array per name.

    A name missing from some messages, or logged as null (non-finite), is NaN there.
    """
    rows = [(t, msg) for _topic, t, msg in read_mcap(path, [topic])]
    names: list[str] = []
    for _t, msg in rows:
        for name in msg:
            if name != "step" and name not in names:
                names.append(name)
    out = {
        "step": np.array([-1 if m.get("step") is None else m["step"] for _t, m in rows], dtype=np.int64),
        "log_time_ns": np.array([t for t, _m in rows], dtype=np.int64),
    }
    for name in names:
        out[name] = np.array(
            [np.nan if m.get(name) is None else float(m[name]) for _t, m in rows], dtype=np.float64
        )
    return out
