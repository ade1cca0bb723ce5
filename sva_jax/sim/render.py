"""Pure-JAX ray-cast renderer for MJX scenes: RGB, depth and geom segmentation.

Why our own renderer: ``mjx.ray`` has no cylinders and no shading, and GL
renderers cannot run inside ``jit``/``vmap``. This one is a dense, branch-free
ray caster that batches over worlds with ``jax.vmap`` on CPU and GPU.

Design:
  * Everything static (geom types, sizes, colours, mesh face planes) is read
    once on the host from a ``mujoco.MjModel`` and closed over as constants;
    only poses (``geom_xpos``/``geom_xmat``/``cam_xpos``/``cam_xmat``) come from
    ``mjx.Data``. Closing over constants is much faster on CPU than passing
    the model as a jit argument.
  * Visible geoms are grouped by type; each type is one vectorised
    (pixels x geoms) intersection reduced to its nearest hit in one fused
    (min, argmin) pass, then the types are merged. Absent types cost nothing.
  * Every intersection returns only the *entry* distance of a convex shape.
    A shadow ray starts on (or a hair outside) its own surface, so it can
    never re-hit its own geom: no shadow acne, a tiny bias suffices.
  * Normals are computed analytically once per pixel, for the winning geom
    only (one gather of its pose, its type's formula).
  * Shading: ``colour * (ambient + diffuse * max(0, n.l) * lit)`` with one
    directional light and one hard shadow ray per pixel.

Frames of many worlds go through :class:`FrameRenderer`: one jitted program of
one fixed chunk of frames, fed from the host (see its docstring for why).

Camera geometry (primary rays, depth axis) comes from :mod:`sva_jax.sim.camera`.
Depth is the distance along the camera's viewing axis (MuJoCo's and
``camera.project``'s convention), not the ray length.

Departures from MuJoCo's GL renderer: no textures, specular, transparency,
or multiple lights; non-convex meshes render as their convex hull (what
MuJoCo collides with); planes are one-sided (visible from their +z side,
as in ``mj_ray``); heightfields and SDF geoms are not supported.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import os
import threading
import time
import types
import warnings
from typing import Any, Callable, Literal, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax

from sva_jax.sim import camera as camera_lib
from sva_jax.sim.camera import Camera

Array = Any
Vec = tuple[Array, Array, Array]  # a 3-vector as separate components (fusion-friendly)

_T = mujoco.mjtGeom
_INF = np.float32(np.inf)
_TMIN = 1e-5  # smallest accepted hit distance (m)
_SHADOW_BIAS = 1e-4  # shadow-ray origin offset along the normal (m)
_PARALLEL = 1e-12  # |d_xy|^2 below which a ray is treated as parallel to an axis


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Image size and shading. ``light_dir`` is the direction light travels (world)."""

    height: int = 128
    width: int = 128
    shadows: bool = True
    light_dir: tuple[float, float, float] = (-0.3, 0.25, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # RGB in [0, 1]
    geom_groups: tuple[int, ...] = (0, 1, 2)  # visible geom groups (MuJoCo's default)
    max_depth: float = 10.0  # hits beyond this are misses; background depth value


class Poses(NamedTuple):
    """Everything a render reads from ``mjx.Data``: geom and camera poses (leading axes: worlds / steps).

    Small (12 floats per geom and camera), so rollouts record these instead of images.
    """

    geom_xpos: Array  # (..., ngeom, 3)
    geom_xmat: Array  # (..., ngeom, 3, 3)
    cam_xpos: Array  # (..., ncam, 3)
    cam_xmat: Array  # (..., ncam, 3, 3)

    @classmethod
    def from_data(cls, data) -> Poses:
        return cls(data.geom_xpos, data.geom_xmat, data.cam_xpos, data.cam_xmat)


@dataclasses.dataclass(frozen=True)
class _GeomGroup:
    """All visible geoms of one type, as host constants."""

    type: int
    ids: np.ndarray  # (G,) int32 geom ids
    size: np.ndarray  # (G, 3) float32 geom_size
    planes: np.ndarray | None = None  # (G, F, 4) mesh face planes (n, c): n.x <= c inside


# ----------------------------------------------------------------------------
# Host-side model preprocessing
# ----------------------------------------------------------------------------


def _geom_rgba(m: mujoco.MjModel, g: int) -> np.ndarray:
    """MuJoCo's rule: geom rgba wins unless it is the default and a material is set."""
    rgba = np.asarray(m.geom_rgba[g], np.float32)
    mat = int(m.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, (0.5, 0.5, 0.5, 1.0)):
        rgba = np.asarray(m.mat_rgba[mat], np.float32)
    return rgba


def _dedupe_planes(planes: np.ndarray, scale: float) -> np.ndarray:
    """Merge coplanar faces (a triangulated polygon gives one half-space, not many)."""
    kept: list[np.ndarray] = []
    for p in planes:
        if not any(
            np.abs(p[:3] - q[:3]).max() < 1e-4 and abs(p[3] - q[3]) < 1e-5 * scale for q in kept
        ):
            kept.append(p)
    return np.stack(kept)


def mesh_planes(m: mujoco.MjModel, mesh_id: int) -> np.ndarray:
    """Outward face planes (F, 4) = (nx, ny, nz, c), ``n.x <= c`` inside, in the mesh frame.

    Planes come from ``mesh_face``; a non-convex mesh falls back to the planes
    of its convex hull (half-space intersection can only describe a convex body).
    """
    vadr, nv = int(m.mesh_vertadr[mesh_id]), int(m.mesh_vertnum[mesh_id])
    fadr, nf = int(m.mesh_faceadr[mesh_id]), int(m.mesh_facenum[mesh_id])
    verts = np.asarray(m.mesh_vert[vadr : vadr + nv], np.float64)
    faces = np.asarray(m.mesh_face[fadr : fadr + nf])
    centre = verts.mean(axis=0)
    scale = float(np.abs(verts - centre).max()) + 1e-12
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = np.cross(b - a, c - a)
    area = np.linalg.norm(n, axis=1)
    ok = area > 1e-12 * scale * scale
    n = n[ok] / area[ok, None]
    off = np.einsum("fk,fk->f", n, a[ok])
    flip = np.einsum("fk,k->f", n, centre) > off  # orient outward, whatever the winding
    n[flip], off[flip] = -n[flip], -off[flip]
    outside = verts @ n.T - off[None, :]
    if outside.max() > 1e-4 * scale:
        from scipy.spatial import ConvexHull  # jax depends on scipy

        eq = ConvexHull(verts).equations  # n.x + e <= 0 inside
        n, off = eq[:, :3], -eq[:, 3]
    planes = np.concatenate([n, off[:, None]], axis=1)
    return _dedupe_planes(planes, scale).astype(np.float32)


def _build_groups(m: mujoco.MjModel, groups: tuple[int, ...]) -> tuple[list[_GeomGroup], np.ndarray]:
    """Visible geoms grouped by type, and the (ngeom, 3) colour table."""
    colours = np.zeros((max(m.ngeom, 1), 3), np.float32)
    by_type: dict[int, list[int]] = {}
    for g in range(m.ngeom):
        rgba = _geom_rgba(m, g)
        colours[g] = rgba[:3]
        if rgba[3] <= 0 or int(m.geom_group[g]) not in groups:
            continue
        gtype = int(m.geom_type[g])
        if gtype in (_T.mjGEOM_HFIELD, _T.mjGEOM_SDF):
            raise ValueError(
                f"geom {g} ({mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)}) is a "
                "heightfield/SDF, which the renderer does not support; hide its group"
            )
        by_type.setdefault(gtype, []).append(g)
    out = []
    for gtype in sorted(by_type):
        ids = np.asarray(by_type[gtype], np.int32)
        size = np.asarray(m.geom_size[ids], np.float32)
        planes = None
        if gtype == _T.mjGEOM_MESH:
            per = [mesh_planes(m, int(m.geom_dataid[g])) for g in ids]
            fmax = max(p.shape[0] for p in per)
            # padding planes 0.x <= 1 never constrain the ray
            planes = np.tile(np.array([0, 0, 0, 1], np.float32), (len(ids), fmax, 1))
            for i, p in enumerate(per):
                planes[i, : p.shape[0]] = p
        out.append(_GeomGroup(gtype, ids, size, planes))
    return out, colours


# ----------------------------------------------------------------------------
# Vector helpers on component tuples
# ----------------------------------------------------------------------------


def _dot(a: Vec, b: Vec) -> Array:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _to_local(v: Vec, pos: Array, mat: Array, is_point: bool) -> Vec:
    """World vector/point -> geom frames: R^T (v - p). ``pos`` (..., 3), ``mat`` (..., 3, 3)."""
    if is_point:
        v = (v[0] - pos[..., 0], v[1] - pos[..., 1], v[2] - pos[..., 2])
    return tuple(v[0] * mat[..., 0, k] + v[1] * mat[..., 1, k] + v[2] * mat[..., 2, k] for k in range(3))


def _to_world(v: Vec, mat: Array) -> Vec:
    return tuple(v[0] * mat[..., k, 0] + v[1] * mat[..., k, 1] + v[2] * mat[..., k, 2] for k in range(3))


def _normalize(v: Vec) -> Vec:
    inv = lax.rsqrt(jnp.maximum(_dot(v, v), 1e-30))
    return (v[0] * inv, v[1] * inv, v[2] * inv)


# ----------------------------------------------------------------------------
# Entry distances in the geom frame (inf = miss). o, d broadcast to (P, G).
# ----------------------------------------------------------------------------


def _accept(t: Array, ok: Array) -> Array:
    return jnp.where(ok & (t > _TMIN), t, _INF)


def _hit_plane(o: Vec, d: Vec, size: Array) -> Array:
    """One-sided plane z = 0 (seen from +z); size[0:2] > 0 are half extents, 0 = infinite."""
    hx = jnp.where(size[:, 0] > 0, size[:, 0], _INF)
    hy = jnp.where(size[:, 1] > 0, size[:, 1], _INF)
    down = d[2] < 0
    t = -o[2] / jnp.where(down, d[2], -1.0)
    inside = (jnp.abs(o[0] + t * d[0]) <= hx) & (jnp.abs(o[1] + t * d[1]) <= hy)
    return _accept(t, down & inside)


def _sphere_entry(o: Vec, d: Vec, r: Array) -> tuple[Array, Array]:
    """Entry t and hit flag of a sphere at the origin, unit d (closest-point form, stable)."""
    b = _dot(o, d)
    q = (o[0] - b * d[0], o[1] - b * d[1], o[2] - b * d[2])
    disc = r * r - _dot(q, q)
    return -b - jnp.sqrt(jnp.maximum(disc, 0.0)), disc >= 0


def _hit_sphere(o: Vec, d: Vec, size: Array) -> Array:
    t, ok = _sphere_entry(o, d, size[:, 0])
    return _accept(t, ok)


def _hit_ellipsoid(o: Vec, d: Vec, size: Array) -> Array:
    """Scale to the unit sphere; d' is no longer unit, so keep its norm a."""
    inv = 1.0 / size
    os = (o[0] * inv[:, 0], o[1] * inv[:, 1], o[2] * inv[:, 2])
    ds = (d[0] * inv[:, 0], d[1] * inv[:, 1], d[2] * inv[:, 2])
    a = _dot(ds, ds)
    b = _dot(os, ds)
    ba = b / a
    q = (os[0] - ba * ds[0], os[1] - ba * ds[1], os[2] - ba * ds[2])
    disc = 1.0 - _dot(q, q)
    t = (-b - jnp.sqrt(jnp.maximum(a * disc, 0.0))) / a
    return _accept(t, disc >= 0)


def _infinite_cylinder(o: Vec, d: Vec, r: Array) -> tuple[Array, Array, Array]:
    """Entry/exit t through the infinite z-cylinder of radius r, and the hit flag.

    A ray parallel to the axis is inside for all t (if it starts inside) or never.
    """
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    cross = o[0] * d[1] - o[1] * d[0]
    parallel = a < _PARALLEL
    c = o[0] * o[0] + o[1] * o[1] - r * r
    disc = jnp.where(parallel, -c, a * r * r - cross * cross)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.maximum(a, _PARALLEL)
    return (-b - sq) / a_safe, (-b + sq) / a_safe, disc >= 0


def _hit_capsule(o: Vec, d: Vec, size: Array) -> Array:
    """Side of the cylinder if the hit is within |z| <= h, else the end-cap sphere on that side."""
    r, h = size[:, 0], size[:, 1]
    t_side, _, ok = _infinite_cylinder(o, d, r)
    z = o[2] + t_side * d[2]
    on_side = jnp.abs(z) <= h
    cap_z = jnp.where(z > 0, h, -h)
    t_cap, ok_cap = _sphere_entry((o[0], o[1], o[2] - cap_z), d, r)
    return _accept(jnp.where(on_side, t_side, t_cap), ok & (on_side | ok_cap))


def _slab(o: Array, d: Array, h: Array) -> tuple[Array, Array]:
    """Entry/exit t through the slab |x| <= h."""
    inv = 1.0 / jnp.where(jnp.abs(d) < _PARALLEL, _PARALLEL, d)
    mid, half = -o * inv, h * jnp.abs(inv)
    return mid - half, mid + half


def _hit_cylinder(o: Vec, d: Vec, size: Array) -> Array:
    """Convex intersection of the infinite cylinder and the slab |z| <= h."""
    r, h = size[:, 0], size[:, 1]
    t0, t1, ok = _infinite_cylinder(o, d, r)
    z0, z1 = _slab(o[2], d[2], h)
    t_in, t_out = jnp.maximum(t0, z0), jnp.minimum(t1, z1)
    return _accept(t_in, ok & (t_in <= t_out))


def _hit_box(o: Vec, d: Vec, size: Array) -> Array:
    x0, x1 = _slab(o[0], d[0], size[:, 0])
    y0, y1 = _slab(o[1], d[1], size[:, 1])
    z0, z1 = _slab(o[2], d[2], size[:, 2])
    t_in = jnp.maximum(jnp.maximum(x0, y0), z0)
    t_out = jnp.minimum(jnp.minimum(x1, y1), z1)
    return _accept(t_in, t_in <= t_out)


def _hit_mesh_world(o: Vec, d: Vec, planes_w: Array, want_face: bool) -> tuple[Array, Array | None]:
    """Convex polytope as an intersection of half-spaces, with planes already in world.

    o, d components broadcast to (P, 1); planes_w (G, F, 4). Reduces over F and,
    if ``want_face``, also returns the entering face (its plane is the normal).
    """
    o3 = tuple(x[..., None] for x in o)
    d3 = tuple(x[..., None] for x in d)
    n = (planes_w[..., 0], planes_w[..., 1], planes_w[..., 2])
    num = planes_w[..., 3] - _dot(n, o3)  # > 0: origin inside this half-space
    den = _dot(n, d3)
    # den == 0 counts as a tiny positive (exit) denominator: +huge if inside, -huge if not.
    t = num / jnp.where(den == 0, 1e-30, den)
    entering = den < 0
    t_enter = jnp.where(entering, t, -_INF)
    if want_face:
        neg_t_in, face = _nearest(-t_enter)
        t_in = -neg_t_in
    else:
        t_in, face = jnp.max(t_enter, axis=-1), None
    t_out = jnp.min(jnp.where(entering, _INF, t), axis=-1)
    return _accept(t_in, t_in <= t_out), face


_HIT: dict[int, Callable[[Vec, Vec, Array], Array]] = {
    _T.mjGEOM_PLANE: _hit_plane,
    _T.mjGEOM_SPHERE: _hit_sphere,
    _T.mjGEOM_CAPSULE: _hit_capsule,
    _T.mjGEOM_ELLIPSOID: _hit_ellipsoid,
    _T.mjGEOM_CYLINDER: _hit_cylinder,
    _T.mjGEOM_BOX: _hit_box,
}


# ----------------------------------------------------------------------------
# Local normals at a surface point p (geom frame), one geom per pixel.
# ----------------------------------------------------------------------------


def _normal_local(gtype: int, p: Vec, size: Array) -> Vec:
    x, y, z = p
    one, zero = jnp.ones_like(x), jnp.zeros_like(x)
    if gtype == _T.mjGEOM_PLANE:
        return (zero, zero, one)
    if gtype == _T.mjGEOM_SPHERE:
        return p
    if gtype == _T.mjGEOM_ELLIPSOID:
        s2 = size * size
        return (x / s2[:, 0], y / s2[:, 1], z / s2[:, 2])
    if gtype == _T.mjGEOM_CAPSULE:
        h = size[:, 1]
        return (x, y, z - jnp.clip(z, -h, h))
    if gtype == _T.mjGEOM_CYLINDER:
        r, h = size[:, 0], size[:, 1]
        rho = jnp.sqrt(x * x + y * y)
        on_cap = jnp.abs(jnp.abs(z) - h) < jnp.abs(rho - r)
        return (jnp.where(on_cap, 0.0, x), jnp.where(on_cap, 0.0, y), jnp.where(on_cap, jnp.sign(z), 0.0))
    if gtype == _T.mjGEOM_BOX:
        ex, ey, ez = jnp.abs(x) - size[:, 0], jnp.abs(y) - size[:, 1], jnp.abs(z) - size[:, 2]
        use_x = (ex >= ey) & (ex >= ez)
        use_y = ~use_x & (ey >= ez)
        use_z = ~use_x & ~use_y
        return (jnp.where(use_x, jnp.sign(x), 0.0), jnp.where(use_y, jnp.sign(y), 0.0), jnp.where(use_z, jnp.sign(z), 0.0))
    raise AssertionError(gtype)


def _nearest(t: Array, *payloads: Array) -> tuple[Array, ...]:
    """(min, argmin, payloads at argmin) over the last axis in one variadic reduction.

    One pass, so the (P, G) distances are computed once and never stored.
    """
    idx = lax.broadcasted_iota(jnp.int32, t.shape, t.ndim - 1)

    def pick(a, b):
        take_b = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
        return tuple(jnp.where(take_b, y, x) for x, y in zip(a, b))

    inits = (_INF, np.int32(0)) + tuple(np.zeros((), p.dtype) for p in payloads)
    return lax.reduce((t, idx, *payloads), inits, pick, (t.ndim - 1,))


# ----------------------------------------------------------------------------
# Renderer
# ----------------------------------------------------------------------------


class Renderer:
    """Renders one MJCF camera of an MJX model; ``render`` is pure (jit/vmap it).

    Built once on the host from the ``mujoco.MjModel`` the MJX model came from::

        r = Renderer(mj_model, RenderConfig(height=128, width=128), camera="agentview")
        frames = jax.jit(jax.vmap(r.render))(batched_data)  # rgb (B,H,W,3) uint8, ...
    """

    def __init__(self, mj_model: mujoco.MjModel, config: RenderConfig = RenderConfig(), camera: str | int | None = "agentview"):
        self.config = config
        if camera is None:
            self.camera_id = None
        elif isinstance(camera, str):
            cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if cid < 0:
                raise ValueError(f"no camera named {camera!r} in the model")
            self.camera_id = cid
        else:
            if not 0 <= camera < mj_model.ncam:
                raise ValueError(f"camera id {camera} out of range (ncam={mj_model.ncam})")
            self.camera_id = int(camera)
        self._num_geoms, self._num_cams = int(mj_model.ngeom), int(mj_model.ncam)
        self._cam_model = types.SimpleNamespace(cam_fovy=np.asarray(mj_model.cam_fovy, np.float32))  # what from_mjx reads
        self._groups, self._colours = _build_groups(mj_model, tuple(config.geom_groups))
        # per-geom tables for the winner's normal (index = geom id)
        self._size_table = np.asarray(mj_model.geom_size, np.float32).reshape(-1, 3)
        self._type_table = np.asarray(mj_model.geom_type, np.int32)
        self._mesh_slot = np.zeros(max(mj_model.ngeom, 1), np.int32)
        for grp in self._groups:
            if grp.type == _T.mjGEOM_MESH:
                self._mesh_slot[grp.ids] = np.arange(len(grp.ids), dtype=np.int32)
        light = -np.asarray(config.light_dir, np.float32)
        self._to_light = light / np.linalg.norm(light)
        if not self._groups:
            warnings.warn("Renderer: no visible geoms; every image is background")

    @property
    def visible_geoms(self) -> np.ndarray:
        """Ids of the geoms this renderer draws."""
        if not self._groups:
            return np.zeros((0,), np.int32)
        return np.sort(np.concatenate([g.ids for g in self._groups]))

    @functools.cached_property
    def fingerprint(self) -> str:
        """Digest of every constant the render program closes over: equal digests, the same program."""
        h = hashlib.sha256()
        _feed(h, vars(self))  # all attributes, so a constant added later is covered too
        return h.hexdigest()

    def pose_spec(self, batch: int) -> Poses:
        """Shapes and dtypes of ``batch`` worlds' poses as the compiled frame program takes them."""
        f32 = jnp.float32
        return Poses(
            geom_xpos=jax.ShapeDtypeStruct((batch, self._num_geoms, 3), f32),
            geom_xmat=jax.ShapeDtypeStruct((batch, self._num_geoms, 3, 3), f32),
            cam_xpos=jax.ShapeDtypeStruct((batch, self._num_cams, 3), f32),
            cam_xmat=jax.ShapeDtypeStruct((batch, self._num_cams, 3, 3), f32),
        )

    def camera(self, data) -> Camera:
        """The configured camera at the pose in ``data``."""
        if self.camera_id is None:
            raise ValueError("Renderer built with camera=None: use render_camera")
        return camera_lib.from_mjx(self._cam_model, data, self.camera_id, self.config.height, self.config.width)

    def render(self, data) -> dict[str, Array]:
        """rgb (H, W, 3) uint8, depth (H, W) float32, seg (H, W) int32 geom id (-1 background)."""
        return self.render_camera(data, self.camera(data))

    def render_camera(self, data, cam: Camera) -> dict[str, Array]:
        """Same as :meth:`render` for an explicit camera (image size from ``cam``)."""
        # camera.pixel_rays uses a 3x3 matmul: keep it out of TF32 on GPUs.
        with jax.default_matmul_precision("highest"):
            return self._render(data, cam)

    def _render(self, data, cam: Camera) -> dict[str, Array]:
        cfg = self.config
        h, w = cam.height, cam.width
        origin, dirs = camera_lib.pixel_rays(cam)
        dirs = dirs.reshape(-1, 3).astype(jnp.float32)
        xpos = data.geom_xpos.astype(jnp.float32)
        xmat = data.geom_xmat.reshape(-1, 3, 3).astype(jnp.float32)
        o: Vec = (origin[0], origin[1], origin[2])
        d: Vec = (dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3])
        n_pix = dirs.shape[0]

        if not self._groups:
            t = jnp.full((n_pix,), cfg.max_depth, jnp.float32)
            hit = jnp.zeros((n_pix,), bool)
            seg = jnp.full((n_pix,), -1, jnp.int32)
            normal = (jnp.zeros_like(t),) * 3
        else:
            t, hit, seg, normal = self._primary(o, d, xpos, xmat, cfg.max_depth)

        d_flat = (dirs[:, 0], dirs[:, 1], dirs[:, 2])
        # face-forward: shade whichever side the ray sees
        flip = jnp.where(_dot(normal, d_flat) > 0, -1.0, 1.0)
        normal = tuple(c * flip for c in normal)
        to_light = tuple(float(c) for c in self._to_light)
        lambert = jnp.maximum(_dot(normal, to_light), 0.0)
        if cfg.shadows and self._groups:
            p = tuple(o[k] + t * d_flat[k] for k in range(3))
            start = tuple(p[k] + _SHADOW_BIAS * normal[k] for k in range(3))
            lit = ~self._occluded(start, to_light, xpos, xmat, cfg.max_depth)
            lambert = jnp.where(lit, lambert, 0.0)
        shade = cfg.ambient + cfg.diffuse * lambert
        colour = jnp.asarray(self._colours)[jnp.maximum(seg, 0)] * shade[:, None]
        colour = jnp.where(hit[:, None], colour, jnp.asarray(cfg.background, jnp.float32))
        rgb = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8)

        forward = -cam.mat[:, 2]
        depth = jnp.where(hit, t * _dot(d_flat, (forward[0], forward[1], forward[2])), cfg.max_depth)
        return dict(
            rgb=rgb.reshape(h, w, 3),
            depth=depth.reshape(h, w).astype(jnp.float32),
            seg=seg.reshape(h, w),
        )

    # -- internals --------------------------------------------------------------

    def _group_t(self, grp: _GeomGroup, o: Vec, d: Vec, xpos: Array, xmat: Array, want_face: bool = False):
        """Entry distances (P, G) of one type group, and the entering face for meshes (else None)."""
        pos, mat = xpos[grp.ids], xmat[grp.ids]
        if grp.type == _T.mjGEOM_MESH:
            planes = jnp.asarray(grp.planes)
            n_l = tuple(planes[..., j] for j in range(3))
            n_w = _to_world(n_l, mat[:, None])  # elementwise, not a (TF32) dot
            c_w = planes[..., 3] + _dot(n_w, tuple(pos[:, None, j] for j in range(3)))
            return _hit_mesh_world(o, d, jnp.stack([*n_w, c_w], axis=-1), want_face)
        o_l = _to_local(o, pos, mat, is_point=True)
        d_l = _to_local(d, pos, mat, is_point=False)
        return _HIT[grp.type](o_l, d_l, jnp.asarray(grp.size)), None

    def _primary(self, o: Vec, d: Vec, xpos: Array, xmat: Array, max_depth: float):
        """Nearest hit per pixel: distance, hit flag, geom id (-1 none), world normal."""
        ts, gids = [], []
        mesh_face = None  # entering face of the nearest mesh, per pixel
        for grp in self._groups:
            t_g, face = self._group_t(grp, o, d, xpos, xmat, want_face=True)
            if face is None:
                t_k, i_k = _nearest(t_g)
            else:
                t_k, i_k, mesh_face = _nearest(t_g, face)
            ts.append(t_k)
            gids.append(jnp.asarray(grp.ids)[i_k])
        kind = jnp.argmin(jnp.stack(ts), axis=0)
        t = jnp.min(jnp.stack(ts), axis=0)
        gid = jnp.choose(kind, gids, mode="clip") if len(gids) > 1 else gids[0]
        hit = t < max_depth
        t = jnp.where(hit, t, max_depth)

        # Normal of the winning geom only: one gather of its pose, every present
        # type's formula on the same local point, select by the winner's type.
        d_flat = (d[0][:, 0], d[1][:, 0], d[2][:, 0])
        p = tuple(o[k] + t * d_flat[k] for k in range(3))
        mat = xmat[gid]
        p_l = _to_local(p, xpos[gid], mat, is_point=True)
        size = jnp.asarray(self._size_table)[gid]
        gtype = jnp.asarray(self._type_table)[gid]
        n_l = (jnp.zeros_like(t),) * 3
        for grp in self._groups:
            if grp.type == _T.mjGEOM_MESH:
                n_faces = grp.planes.shape[1]
                flat = jnp.asarray(grp.planes[..., :3].reshape(-1, 3))
                n_sel = flat[jnp.asarray(self._mesh_slot)[gid] * n_faces + mesh_face]
                n_k = (n_sel[:, 0], n_sel[:, 1], n_sel[:, 2])
            else:
                n_k = _normal_local(grp.type, p_l, size)
            is_k = gtype == grp.type
            n_l = tuple(jnp.where(is_k, n_k[j], n_l[j]) for j in range(3))
        normal = _normalize(_to_world(n_l, mat))
        return t, hit, jnp.where(hit, gid, -1), normal

    def _occluded(self, start: Vec, to_light: tuple[float, float, float], xpos: Array, xmat: Array, max_depth: float) -> Array:
        """Any hit along the shadow ray from each pixel's surface point (directional light)."""
        o = tuple(c[:, None] for c in start)
        d = tuple(jnp.float32(c) for c in to_light)
        blocked = jnp.zeros(start[0].shape, bool)
        for grp in self._groups:
            t, _ = self._group_t(grp, o, d, xpos, xmat)
            blocked = blocked | jnp.any(t < max_depth, axis=-1)
        return blocked


def _feed(h, x) -> None:
    """Hash a renderer constant: arrays by dtype, shape and bytes; containers and dataclasses by their parts."""
    if isinstance(x, np.ndarray):
        h.update(f"{x.dtype}{x.shape}".encode())
        h.update(np.ascontiguousarray(x).tobytes())
    elif isinstance(x, dict):
        for k in sorted(x):
            h.update(repr(k).encode())
            _feed(h, x[k])
    elif isinstance(x, (list, tuple)):
        h.update(f"{type(x).__name__}{len(x)}".encode())
        for y in x:
            _feed(h, y)
    elif dataclasses.is_dataclass(x):
        _feed(h, {f.name: getattr(x, f.name) for f in dataclasses.fields(x)})
    elif isinstance(x, types.SimpleNamespace):
        _feed(h, vars(x))
    else:
        h.update(repr(x).encode())


# ----------------------------------------------------------------------------
# Chunked rendering of many frames
# ----------------------------------------------------------------------------

# Frames per call of the compiled frame program (part of the program, so one constant per backend, never
# the caller's batch). GPU: on the H100 batches of 90 and 256 render at the same rate (48.9k / 49.3k frames/s
# at 128x128), so throughput is flat well before that; 64 frames (1 M primary rays, ~60 per CUDA core) should
# be on that plateau (not measured), and a call's padding (< 64 frames) is small next to a 90-world ring or a
# data batch's thousands of frames. CPU: the cost grows with the frames (no parallelism left to fill), so a
# small chunk keeps padding cheap where few frames are rendered at a time (the steering page's one world).
FRAME_CHUNK = {"gpu": 64, "cpu": 8}

# Where the frame program runs: JAX's default backend, or the host's CPU even on a GPU machine. On a GPU
# the program takes minutes to compile (4.3 min on an H100, 6.7 min on an H200 host: BUILD_NOTES.md, "The
# `gpu` recipe") and then renders ~49k frames/s; the CPU compiles it in seconds and renders far fewer. So
# "cpu" wins wherever a process renders fewer frames than a GPU compile's worth (the tiny suite's data
# and evaluations: thousands), "default" for large generations (LIBERO-90: hundreds of thousands).
RenderDevice = Literal["default", "cpu"]


def frame_chunk(backend: str | None = None) -> int:
    """The chunk of :data:`FRAME_CHUNK` for ``backend`` (default: JAX's default backend)."""
    backend = backend or jax.default_backend()
    return FRAME_CHUNK["cpu" if backend == "cpu" else "gpu"]


def _platform(device: RenderDevice) -> str | None:
    """The JAX platform a :data:`RenderDevice` names (None: the default backend)."""
    if device not in ("default", "cpu"):
        raise ValueError(f"render device must be 'default' or 'cpu', got {device!r}")
    return None if device == "default" or jax.default_backend() == "cpu" else "cpu"


def _host_cpus() -> list:
    """This process's CPU devices (one, or one per core: ``runtime.configure(host_render=True)``)."""
    try:
        return jax.local_devices(backend="cpu")
    except RuntimeError as err:  # JAX_PLATFORMS without cpu: that backend is never started
        raise ValueError(f"render device 'cpu' needs JAX's CPU backend, which is not started here "
                         f"(JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS', '')!r}: add cpu) ({err})") from None


class FrameRenderer:
    """RGB frames of any number of worlds' :class:`Poses` through ONE compiled program of one shape.

    The render program is the slowest thing to compile on a GPU (minutes for one fused module). Inlined
    into each jitted caller (a rollout, a reset, a replanning step) it was compiled once per caller and
    batch shape; here it is one jitted function of a fixed chunk of ``chunk`` frames, called from a host
    loop (the last chunk padded with copies of the last pose). Every frame of a session - data generation's,
    the evaluator's start, history and video frames - goes through it, so a machine compiles it once:
    later processes load it from JAX's persistent compilation cache (same scene, size and render config:
    the same program). Get the shared instance with :func:`frame_renderer`.
    """

    def __init__(self, renderer: Renderer, chunk: int | None = None, device: RenderDevice = "default"):
        platform = _platform(device)
        # "cpu" on an accelerator machine: every CPU device of the process (runtime.configure(host_render=True)
        # gives it one per core), a call's chunk split evenly over them (``chunk`` rounded up to a multiple of
        # their number). None: wherever JAX puts arrays (the default backend's first device).
        self.devices = tuple(_host_cpus()) if platform else None
        n = len(self.devices) if self.devices else 1
        self.chunk = -(-int(chunk or frame_chunk(platform)) // n) * n
        self.image_shape = (renderer.config.height, renderer.config.width, 3)

        def render_frames(poses: Poses) -> Array:  # a named program: jit(render_frames) in compile logs
            return jax.vmap(lambda p: renderer.render(p)["rgb"])(poses)

        self.program = jax.jit(render_frames)
        self._spec = renderer.pose_spec(self.chunk)
        self._sharding = None
        if self.devices is not None:  # compiled for, and fed on, those devices: frames along the mesh's axis
            mesh = jax.sharding.Mesh(np.asarray(self.devices), ("frames",))
            self._sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("frames"))
            self._spec = Poses(*(jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self._sharding)
                                 for x in self._spec))
        self._executable = None
        self._lock = threading.Lock()  # the steering page renders from request and worker threads

    def compile(self) -> float:
        """Compile the chunk program ahead of time if not done yet; seconds it took (0.0: already compiled).

        A persistent-cache hit is a load: it shows up as the few seconds it takes."""
        with self._lock:
            if self._executable is not None:
                return 0.0
            t = time.perf_counter()
            self._executable = self.program.lower(self._spec).compile()
            return time.perf_counter() - t

    def render(self, poses: Poses) -> np.ndarray:
        """(N, H, W, 3) uint8 frames on the host of poses with a leading axis of N (host or device arrays).

        At most two chunks are on the device at once (one rendering while the previous one is copied back),
        so memory does not grow with the number of frames."""
        poses = Poses(*(np.asarray(x, np.float32) for x in poses))
        n = poses.geom_xpos.shape[0]
        out = np.empty((n, *self.image_shape), np.uint8)
        self.compile()
        previous = None
        for lo in range(0, n, self.chunk):
            part = Poses(*(_pad_rows(x[lo : lo + self.chunk], self.chunk) for x in poses))
            if self._sharding is not None:
                part = jax.device_put(part, self._sharding)
            current = (lo, self._executable(part))
            if previous is not None:
                _copy_chunk(out, *previous)
            previous = current
        if previous is not None:
            _copy_chunk(out, *previous)
        return out


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """``x`` grown to ``rows`` rows with copies of its last row (a real pose: the padding renders normally)."""
    if len(x) == rows:
        return x
    return np.concatenate([x, np.repeat(x[-1:], rows - len(x), axis=0)])


def _copy_chunk(out: np.ndarray, lo: int, frames: Array) -> None:
    """Frames of one chunk into ``out`` from row ``lo`` on (a padded last chunk keeps only its real rows)."""
    k = min(len(frames), len(out) - lo)
    out[lo : lo + k] = np.asarray(frames)[:k]


_FRAME_RENDERERS: collections.OrderedDict[tuple[str, int, str], FrameRenderer] = collections.OrderedDict()
_FRAME_RENDERERS_MAX = 16
_FRAME_RENDERERS_LOCK = threading.Lock()


def frame_renderer(renderer: Renderer, chunk: int | None = None, device: RenderDevice = "default") -> FrameRenderer:
    """The process's :class:`FrameRenderer` for what ``renderer`` draws on ``device``: renderers with equal
    constants (the generator's env and the evaluator's of one scene) share one jitted function and executable."""
    platform = _platform(device)  # "cpu" on a CPU-only machine is the default: one program, not two
    key = (renderer.fingerprint, int(chunk or frame_chunk(platform)), "cpu" if platform else "default")
    with _FRAME_RENDERERS_LOCK:
        found = _FRAME_RENDERERS.get(key)
        if found is None:
            found = _FRAME_RENDERERS[key] = FrameRenderer(renderer, key[1], key[2])
            if len(_FRAME_RENDERERS) > _FRAME_RENDERERS_MAX:
                _FRAME_RENDERERS.popitem(last=False)
        _FRAME_RENDERERS.move_to_end(key)
        return found
