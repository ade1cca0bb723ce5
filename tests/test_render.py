"""The pure-JAX renderer against independent references: MuJoCo's own ray caster
(mj_multiRay: hit geom, distance and surface normal per pixel), MuJoCo's GL
segmentation, and camera.project."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sva_jax.sim import camera as camera_lib
from sva_jax.sim.render import Renderer, RenderConfig

H = W = 48
CONFIG = RenderConfig(height=H, width=W, light_dir=(0.4, 0.3, -1.0), background=(0.1, 0.2, 0.3))
VISIBLE_GROUPS = np.array([1, 1, 1, 0, 0, 0], np.uint8)  # groups 0-2, as CONFIG


def _prism_vertices(sides=16, radius=0.04, half_height=0.04) -> str:
    a = np.arange(sides) * 2 * np.pi / sides
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    v = np.concatenate([np.c_[ring, -half_height * np.ones(sides)], np.c_[ring, half_height * np.ones(sides)]])
    return " ".join(f"{x:.6f}" for x in v.ravel())


# Every geom type on a finite floor; contacts off (only kinematics matter here).
# "hidden" (group 3) and "invisible" (alpha 0) would cover the sphere if drawn.
SCENE = f"""
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <mesh name="prism" vertex="{_prism_vertices()}"/>
    <material name="red" rgba="0.8 0.2 0.2 1"/>
  </asset>
  <worldbody>
    <light directional="true" dir="0.4 0.3 -1"/>
    <geom name="floor" type="plane" size="1 1 0.1" rgba="0.8 0.8 0.8 1"/>
    <camera name="front" pos="0.6 0 0.5" xyaxes="0 1 0 -0.6 0 0.8" fovy="45"/>
    <body name="sphere" pos="0 -0.15 0.05"><freejoint/>
      <geom name="sphere" type="sphere" size="0.05" rgba="0.9 0.3 0.2 1"/>
      <geom name="hidden" type="box" size="0.08 0.08 0.08" group="3" rgba="0 1 0 1"/>
      <geom name="invisible" type="sphere" size="0.07" rgba="0 1 0 0"/>
    </body>
    <body name="capsule" pos="0.15 -0.15 0.05" euler="0 60 0"><freejoint/>
      <geom name="capsule" type="capsule" size="0.03 0.05" rgba="0.2 0.8 0.3 1"/></body>
    <body name="ellipsoid" pos="-0.15 0 0.03"><freejoint/>
      <geom name="ellipsoid" type="ellipsoid" size="0.06 0.04 0.03" rgba="0.2 0.3 0.9 1"/></body>
    <body name="cylinder" pos="0 0 0.05"><freejoint/>
      <geom name="cylinder" type="cylinder" size="0.04 0.05" rgba="0.9 0.8 0.1 1"/></body>
    <body name="box" pos="0.15 0.02 0.03" euler="0 0 30"><freejoint/>
      <geom name="box" type="box" size="0.05 0.04 0.03" material="red"/></body>
    <body name="mesh" pos="0 0.17 0.04"><freejoint/>
      <geom name="mesh" type="mesh" mesh="prism" rgba="0.7 0.3 0.8 1"/></body>
  </worldbody>
</mujoco>"""

TYPED_GEOMS = ("floor", "sphere", "capsule", "ellipsoid", "cylinder", "box", "mesh")


def _world_qpos(m: mujoco.MjModel) -> np.ndarray:
    """Two worlds: the model's pose, and one with every object moved and turned."""
    q0 = m.qpos0.copy()
    q1 = q0.copy()
    rng = np.random.default_rng(0)
    for j in range(m.njnt):
        a = m.jnt_qposadr[j]
        q1[a : a + 2] += rng.uniform(-0.03, 0.03, 2)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, axis, 0.6)
        q1[a + 3 : a + 7] = quat
    q1[m.jnt_qposadr[m.body("sphere").jntadr[0]] + 2] += 0.03  # lift the sphere
    return np.stack([q0, q1])


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(SCENE)
    mx = mjx.put_model(m)
    qpos = _world_qpos(m)
    forward = jax.jit(jax.vmap(lambda q: mjx.forward(mx, mjx.make_data(mx).replace(qpos=q))))
    data = forward(jnp.asarray(qpos, jnp.float32))
    renderer = Renderer(m, CONFIG, camera="front")
    images = jax.tree.map(np.asarray, jax.jit(jax.vmap(renderer.render))(data))
    mj_datas = []
    for q in qpos:
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        mj_datas.append(d)
    return dict(m=m, data=data, renderer=renderer, images=images, mj_datas=mj_datas)


def _world(data, b):
    return jax.tree.map(lambda x: x[b], data)


def _geom_id(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def _mj_raycast(scene, b):
    """MuJoCo's C ray caster through our pixel centres: geom id, distance, normal, per pixel."""
    m, d = scene["m"], scene["mj_datas"][b]
    cam = scene["renderer"].camera(_world(scene["data"], b))
    origin, dirs = camera_lib.pixel_rays(cam)
    origin = np.asarray(origin, np.float64)
    dirs = np.asarray(dirs, np.float64).reshape(-1, 3)
    n = dirs.shape[0]
    geomid = np.zeros(n, np.int32)
    dist = np.zeros(n)
    normal = np.zeros((n, 3))
    mujoco.mj_multiRay(m, d, origin, dirs.ravel(), VISIBLE_GROUPS, 1, -1, geomid, dist, normal.reshape(-1), n, 100.0)
    forward = -np.asarray(cam.mat)[:, 2]
    return dict(origin=origin, dirs=dirs, geomid=geomid, dist=dist, normal=normal, zdepth=dist * (dirs @ forward))


def test_shapes_dtypes_and_worlds_differ(scene):
    img = scene["images"]
    assert img["rgb"].shape == (2, H, W, 3) and img["rgb"].dtype == np.uint8
    assert img["depth"].shape == (2, H, W) and img["depth"].dtype == np.float32
    assert img["seg"].shape == (2, H, W) and img["seg"].dtype == np.int32
    assert (img["seg"][0] != img["seg"][1]).mean() > 0.02
    assert np.abs(img["rgb"][0].astype(int) - img["rgb"][1]).mean() > 1.0


def test_every_geom_type_visible_hidden_ones_not(scene):
    m, seg = scene["m"], scene["images"]["seg"]
    for b in range(2):
        present = set(np.unique(seg[b]).tolist())
        for name in TYPED_GEOMS:
            assert _geom_id(m, name) in present, (b, name)
        assert _geom_id(m, "hidden") not in present and _geom_id(m, "invisible") not in present
        assert -1 in present  # beyond the floor's edge
    assert set(scene["renderer"].visible_geoms.tolist()) == {_geom_id(m, n) for n in TYPED_GEOMS}


def test_segmentation_and_depth_match_mj_ray(scene):
    """Per pixel, the same ray in MuJoCo's C ray caster hits the same geom at the same depth."""
    img = scene["images"]
    for b in range(2):
        ref = _mj_raycast(scene, b)
        seg = img["seg"][b].ravel()
        assert (seg == ref["geomid"]).mean() >= 0.995, b
        both = (seg == ref["geomid"]) & (seg >= 0)
        err = np.abs(img["depth"][b].ravel() - ref["zdepth"])[both]
        assert np.percentile(err, 99) < 1e-4 and np.median(err) < 1e-5, (b, err.max())
        bg = seg < 0
        np.testing.assert_allclose(img["depth"][b].ravel()[bg], CONFIG.max_depth)
        assert (img["rgb"][b].reshape(-1, 3)[bg] == np.round(np.array(CONFIG.background) * 255)).all()


def test_shading_matches_reference_lambert_with_shadows(scene):
    """RGB from MuJoCo's normals and C shadow rays: colour * (ambient + diffuse * max(0, n.l) * lit)."""
    m, img = scene["m"], scene["images"]
    to_light = -np.asarray(CONFIG.light_dir) / np.linalg.norm(CONFIG.light_dir)
    for b in range(2):
        ref = _mj_raycast(scene, b)
        d = scene["mj_datas"][b]
        hit = ref["geomid"] >= 0
        lit = np.zeros(len(hit), bool)
        for i in np.flatnonzero(hit):
            p = ref["origin"] + ref["dist"][i] * ref["dirs"][i] + 1e-4 * ref["normal"][i]
            lit[i] = mujoco.mj_ray(m, d, p, to_light, VISIBLE_GROUPS, 1, -1, np.zeros(1, np.int32)) < 0
        colours = np.array([m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g] for g in range(m.ngeom)])
        lambert = np.maximum(ref["normal"] @ to_light, 0.0) * lit
        shade = CONFIG.ambient + CONFIG.diffuse * lambert
        expected = np.round(np.clip(colours[ref["geomid"], :3] * shade[:, None], 0, 1) * 255)
        rgb = img["rgb"][b].reshape(-1, 3).astype(float)
        close = np.abs(rgb - expected).max(axis=1) <= 2
        assert close[hit].mean() >= 0.97, (b, close[hit].mean())

        # Shadows: blocked floor pixels are darker than lit floor pixels (same material, same normal).
        floor = ref["geomid"] == _geom_id(m, "floor")
        shadowed, sunny = floor & ~lit, floor & lit
        assert shadowed.sum() >= 10 and sunny.sum() >= 10, b
        assert np.median(rgb[shadowed].sum(1)) < 0.7 * np.median(rgb[sunny].sum(1))
        assert np.mean(rgb[shadowed].sum(1) < rgb[sunny].sum(1).min()) >= 0.95


def test_no_shadows_config_lights_every_floor_pixel():
    """With shadows off, the flat floor has a single colour (so the darkening above is the shadow rays)."""
    m = mujoco.MjModel.from_xml_string(SCENE)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    r = Renderer(m, RenderConfig(height=16, width=16, shadows=False, light_dir=CONFIG.light_dir), camera="front")
    out = jax.jit(r.render)(mjx.put_data(m, d))
    seg, rgb = np.asarray(out["seg"]), np.asarray(out["rgb"])
    floor_rgb = rgb[seg == _geom_id(m, "floor")]
    assert len(floor_rgb) > 20 and (floor_rgb == floor_rgb[0]).all()


def test_segmentation_matches_mujoco_gl(scene):
    m = scene["m"]
    try:
        gl = mujoco.Renderer(m, H, W)
    except Exception as e:  # no EGL/OSMesa context on this machine
        pytest.skip(f"MuJoCo GL renderer unavailable (MUJOCO_GL=egl): {e!r}")
    try:
        gl.enable_segmentation_rendering()
        for b in range(2):
            gl.update_scene(scene["mj_datas"][b], camera="front")
            ids = gl.render()
            ref = np.where(ids[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, ids[..., 0], -1)
            agree = (ref == scene["images"]["seg"][b]).mean()
            assert agree >= 0.95, (b, agree)
    finally:
        gl.close()


def test_projected_sphere_centre_is_mask_centroid(scene):
    m, img = scene["m"], scene["images"]
    g = _geom_id(m, "sphere")
    for b in range(2):
        data = _world(scene["data"], b)
        cam = scene["renderer"].camera(data)
        pix, depth = camera_lib.project(cam, data.geom_xpos[g])
        ys, xs = np.nonzero(img["seg"][b] == g)
        assert len(xs) > 20
        np.testing.assert_allclose(np.asarray(pix), [xs.mean(), ys.mean()], atol=1.0)
        # depth at the centre pixel: the near surface, r closer along the ray than the centre
        col, row = np.round(np.asarray(pix)).astype(int)
        centre_dist = float(np.linalg.norm(data.geom_xpos[g] - cam.pos))
        expected = float(depth) * (1.0 - m.geom_size[g, 0] / centre_dist)
        assert abs(img["depth"][b, row, col] - expected) < 2e-3


def test_unknown_camera_rejected():
    m = mujoco.MjModel.from_xml_string(SCENE)
    with pytest.raises(ValueError, match="no camera named"):
        Renderer(m, CONFIG, camera="agentview")


def test_mesh_planes_merge_coplanar_faces_and_hull_nonconvex():
    from sva_jax.sim.render import mesh_planes

    m = mujoco.MjModel.from_xml_string(SCENE)
    prism = mesh_planes(m, 0)
    assert prism.shape == (18, 4)  # 16 sides + 2 caps, from 60 triangles
    # A unit cube with one corner pushed inward: concave; its convex hull is the
    # cube with that corner cut off (7 planes), and every vertex is inside it.
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    v[7] = (0.6, 0.6, 0.6)
    faces = [(0, 2, 3), (0, 3, 1), (4, 5, 7), (4, 7, 6), (0, 1, 5), (0, 5, 4),
             (2, 6, 7), (2, 7, 3), (0, 4, 6), (0, 6, 2), (1, 3, 7), (1, 7, 5)]
    xml = f"""<mujoco><asset><mesh name="dent" vertex="{' '.join(map(str, v.ravel()))}"
      face="{' '.join(str(i) for f in faces for i in f)}"/></asset>
      <worldbody><geom type="mesh" mesh="dent"/></worldbody></mujoco>"""
    m2 = mujoco.MjModel.from_xml_string(xml)
    planes = mesh_planes(m2, 0)
    assert planes.shape == (7, 4)
    verts = m2.mesh_vert[: m2.mesh_vertnum[0]]
    assert (verts @ planes[:, :3].T - planes[:, 3] <= 1e-5).all()

