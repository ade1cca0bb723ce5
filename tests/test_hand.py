"""The second embodiment (a floating two-finger hand): its scene, its look, its expert demos as actionless video."""

import contextlib
import dataclasses
import io
import json
import os
from types import SimpleNamespace

import h5py
import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sva_jax.data import generate, hdf5, loader, windows
from sva_jax.sim import camera as camera_lib
from sva_jax.sim import env as env_lib
from sva_jax.sim import expert as expert_lib
from sva_jax.sim import hand as hand_lib
from sva_jax.sim import scene as scene_lib
from sva_jax.suite import categories, get_suite

TASK = "open_the_drawer_of_the_cabinet"
OPEN = categories.FIXTURES["wooden_cabinet"].joint.on_threshold
PANDA_BODIES = ("robot_base", *(f"link{i}" for i in range(1, 8)))
AFTER = 6  # the hand's demos go on this many steps after their success (generate --after-success)


@pytest.fixture(scope="module")
def hand_scene():
    return scene_lib.build_scene(get_suite("tiny"), embodiment="hand")


def _body(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)


def _site_frame(scene, site):
    d = mujoco.MjData(scene.mj_model)
    d.qpos[:] = scene.home_qpos
    mujoco.mj_forward(scene.mj_model, d)
    return d, d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()


def test_hand_scene_has_no_arm_and_the_pandas_grip(hand_scene, tiny_physics_env):
    m, panda = hand_scene.mj_model, tiny_physics_env.scene
    assert hand_scene.embodiment == "hand" and panda.embodiment == "panda"
    assert all(_body(m, n) < 0 for n in PANDA_BODIES) and all(_body(panda.mj_model, n) >= 0 for n in PANDA_BODIES)
    assert m.nu == 6 and len(hand_scene.arm_qpos_adr) == 4  # x, y, z, yaw servos and the two fingers
    # Home: the TCP where the Panda's waits, pointing down, fingers open.
    d, pos, rot = _site_frame(hand_scene, hand_scene.ee_site)
    np.testing.assert_allclose(pos, scene_lib.HOME_EE, atol=1e-6)
    np.testing.assert_allclose(rot, scene_lib.down_rotation(), atol=1e-6)
    np.testing.assert_allclose(d.qpos[hand_scene.finger_qpos_adr], scene_lib.FINGER_MAX)
    # Only the finger pads touch anything, and they sit where the Panda's do relative to the TCP.
    hand_bodies = {i for i in range(m.nbody) if m.body_rootid[i] == _body(m, "hand_mount")}
    colliding = [g for g in range(m.ngeom) if m.geom_bodyid[g] in hand_bodies and (m.geom_contype[g] or m.geom_conaffinity[g])]
    assert sorted(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in colliding) == ["left_pad", "right_pad"]
    dp, pos_p, rot_p = _site_frame(panda, panda.ee_site)
    for side in ("left_pad", "right_pad"):
        gh = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, side)
        gp = mujoco.mj_name2id(panda.mj_model, mujoco.mjtObj.mjOBJ_GEOM, side)
        np.testing.assert_allclose(rot.T @ (d.geom_xpos[gh] - pos), rot_p.T @ (dp.geom_xpos[gp] - pos_p), atol=1e-6)
        np.testing.assert_allclose(m.geom_size[gh], panda.mj_model.geom_size[gp])
    # Moving the Cartesian joints moves the TCP by exactly that much, and yaw turns it about its own point.
    d.qpos[hand_scene.arm_qpos_adr] = [0.1, -0.05, -0.2, 0.4]
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.site_xpos[hand_scene.ee_site], scene_lib.HOME_EE + [0.1, -0.05, -0.2], atol=1e-6)
    c, s = np.cos(0.4), np.sin(0.4)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(d.site_xmat[hand_scene.ee_site].reshape(3, 3), rz @ scene_lib.down_rotation(), atol=1e-6)


def test_the_hand_runs_the_pandas_plans(hand_scene, tiny_physics_env):
    """One expert: a task's plan is the same phases, anchored at the same sites, whoever carries it out."""
    m_h, m_p = hand_scene.mj_model, tiny_physics_env.mj_model
    for task in get_suite("tiny"):
        ph, pp = expert_lib.make_plan(hand_scene, task), expert_lib.make_plan(tiny_physics_env.scene, task)
        site = lambda m, i: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, int(i))
        assert [site(m_h, i) for i in ph.anchor] == [site(m_p, i) for i in pp.anchor]
        for f in ("offset", "grip", "speed", "tol", "min_steps", "max_steps", "yaw", "num_phases"):
            np.testing.assert_array_equal(getattr(ph, f), getattr(pp, f), err_msg=f)


def test_hand_action_moves_the_tcp_and_drops_roll_and_pitch(hand_scene):
    arm = env_lib.control_lib.ArmIndex.from_scene(hand_scene)
    cfg = env_lib.control_lib.ControlConfig()
    home = SimpleNamespace(qpos=np.asarray(hand_scene.home_qpos, np.float32))
    action = np.array([1.0, -0.5, 0.2, 0.9, -0.9, 0.5, 1.0], np.float32)
    ctrl = np.asarray(hand_lib.action_to_ctrl(arm, cfg, home, action))
    # x, y, z by pos_scale, yaw by rot_scale times the world-z rotation; roll and pitch have no joint.
    np.testing.assert_allclose(ctrl[hand_scene.arm_actuators], [0.05, -0.025, 0.01, 0.25], atol=1e-6)
    np.testing.assert_allclose(ctrl[hand_scene.finger_actuators], 0.0)  # +1 closes
    ctrl = np.asarray(hand_lib.action_to_ctrl(arm, cfg, home, -action))
    np.testing.assert_allclose(ctrl[hand_scene.finger_actuators], scene_lib.FINGER_MAX)
    low = SimpleNamespace(qpos=home.qpos.copy())
    low.qpos[hand_scene.arm_qpos_adr[2]] = hand_lib.RANGES[2][0]  # at the bottom of its travel
    ctrl = np.asarray(hand_lib.action_to_ctrl(arm, cfg, low, np.array([0, 0, -1.0, 0, 0, 0, 0], np.float32)))
    assert ctrl[hand_scene.arm_actuators[2]] == pytest.approx(hand_lib.RANGES[2][0])


@pytest.mark.slow
def test_hand_frame_looks_unlike_the_panda():
    """Same task, same initial objects: the Panda's arm is gone from the frame and a skin-coloured hand shows."""
    tasks = get_suite("tiny")
    frames = {}
    for emb in ("panda", "hand"):
        e = env_lib.TabletopEnv(tasks, env_lib.EnvConfig(image_size=(32, 32), embodiment=emb))
        m = e.mj_model
        d = mujoco.MjData(m)  # the env's initial state, posed on the host (no MJX kinematics to compile)
        d.qpos[:] = np.asarray(e.initial_qpos(jax.random.PRNGKey(3), e.task_arrays_list[0]))
        mujoco.mj_forward(m, d)
        data = mjx.put_data(m, d)
        out = jax.jit(e.renderer.render)(data)
        robot = {i for i in range(m.nbody) if m.body_rootid[i] == _body(m, "robot_base" if emb == "panda" else "hand_mount")}
        seg = np.asarray(out["seg"])
        frames[emb] = (np.asarray(out["rgb"]).astype(int), np.isin(m.geom_bodyid[np.maximum(seg, 0)], list(robot)) & (seg >= 0),
                       np.asarray(e.object_poses(data)))
    (rgb_p, mask_p, obj_p), (rgb_h, mask_h, obj_h) = frames["panda"], frames["hand"]
    np.testing.assert_allclose(obj_p, obj_h)  # the same objects in the same places
    assert mask_p.sum() >= 20 and mask_h.sum() >= 2
    # Where the Panda's arm was, the hand's frame shows something else (table, floor, objects).
    arm_only = mask_p & ~mask_h
    assert np.abs(rgb_p[arm_only] - rgb_h[arm_only]).sum(-1).mean() > 60
    # The hand's pixels are skin / sleeve coloured, unlike the Panda's white and grey.
    r, _, b = rgb_h[mask_h].mean(0)
    pr, _, pb = rgb_p[mask_p].mean(0)
    assert abs(r - b) > 40 and abs(pr - pb) < 15


@pytest.fixture(scope="module")
def hand_files(tmp_path_factory):
    """``python -m sva_jax.data.generate --embodiment hand`` at tiny size: one task, two demos, 32x32, going on
    ``AFTER`` steps past the success."""
    out = str(tmp_path_factory.mktemp("hand"))
    argv = ["--suite", "tiny", "--tasks", TASK, "--demos", "2", "--valid", "1", "--image-size", "32",
            "--max-steps", "40", "--batch", "2", "--max-attempts", "1", "--embodiment", "hand", "--out", out,
            "--after-success", str(AFTER)]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        generate.main(argv)
    return out


@pytest.mark.slow
def test_hand_files_are_actionless_video_with_ee_tracks(hand_files, hand_scene):
    path = generate.task_path(hand_files, TASK, "hand")
    assert path.endswith(f"{TASK}_hand_demo.hdf5") and not os.path.exists(generate.task_path(hand_files, TASK))
    assert generate.read_manifest(hand_files) == {os.path.basename(path): "done"}
    with h5py.File(path, "r") as f:
        for demo in ("demo_0", "demo_1"):
            keys = set()
            f[f"data/{demo}"].visit(keys.add)
            assert {"obs/agentview_rgb", "obs/ee_pos", "obs/ee_pixel"} <= keys
            assert not keys & {"actions", "obs/joint_states", "obs/gripper_states"}
    with hdf5.read_dataset(path, load_images=True) as ds:
        assert ds.info.actionless and ds.info.env_metadata["embodiment"] == "hand" and ds.info.task_name == TASK
        assert ds.split("train") == ("demo_0",) and ds.split("valid") == ("demo_1",)
        for demo in ds.demos.values():
            T = demo.num_samples
            assert demo.actions is None and demo.images.shape == (T, 32, 32, 3) and demo.images.std() > 3
            # The stored pixel track is the camera module's projection of the stored TCP positions ...
            px, _ = camera_lib.project(ds.info.camera, demo.ee_pos)
            np.testing.assert_allclose(np.asarray(px), demo.ee_pixel, atol=1e-3)
            # ... and the TCP is the hand model's ee site at the stored states (after the first, MJX's
            # site positions are those of the last substep's start: within a substep's motion).
            d = mujoco.MjData(hand_scene.mj_model)
            for t, tol in ((0, 1e-5), (T // 2, 3e-3)):
                d.qpos[:] = demo.states[t, : hand_scene.mj_model.nq]
                mujoco.mj_kinematics(hand_scene.mj_model, d)
                np.testing.assert_allclose(d.site_xpos[hand_scene.ee_site], demo.ee_pos[t], atol=tol)
            assert np.ptp(demo.ee_pixel, axis=0).max() > 3  # the hand moved in the image
    # The training loader takes it as video (next to robot data): windows without actions.
    robot = os.path.join(hand_files, "robot.hdf5")
    hdf5.write_episodes(robot, [hdf5.synthetic_episode(40, (32, 32), seed=s) for s in range(2)],
                        hdf5.DatasetAttrs("stack the blocks", "stack"))
    spec = windows.WindowSpec(history=2, future=2, stride=2, chunk=8)
    with loader.Loader([loader.Source(robot), loader.Source(path, actionless=True)], spec, batch_size=16, seed=0,
                       prefetch=0) as it:
        batch = next(it)
    video = batch["source_id"] == 1
    assert video.any() and not batch["has_actions"][video].any() and not batch["action_mask"][video].any()
    assert batch["has_actions"][~video].all()


@pytest.mark.slow
def test_hand_expert_solves_the_task(hand_files, hand_scene):
    with open(os.path.join(hand_files, "generate_report.json")) as f:
        report = json.load(f)
    assert report["embodiment"] == "hand" and report["tasks"][TASK]["kept"] == 2 and report["tasks"][TASK]["failed"] == 0
    drawer = hand_scene.entities["wooden_cabinet_1"].qpos_adr
    with hdf5.read_dataset(generate.task_path(hand_files, TASK, "hand")) as ds:
        assert ds.info.env_metadata["after_success"] == AFTER
        for demo in ds.demos.values():
            # The goal first holds after step n - 1, and the demo goes on AFTER steps, every one of them done ...
            n = demo.until_done()
            assert demo.num_samples == n + AFTER and n < 40
            assert demo.rewards[n - 1] == 1.0 and not demo.rewards[: n - 1].any()
            assert demo.dones[n - 1 :].all() and not demo.dones[: n - 1].any()
            # ... because the hand pulled the drawer open (state n - 1 is the one before that step, when the goal
            # did not hold yet); then it kept acting, and the drawer stayed open.
            assert demo.states[0, drawer] < 0.01 and 0.08 < demo.states[n - 1, drawer] < OPEN
            assert (demo.states[n:, drawer] >= OPEN).all()
            assert np.abs(np.diff(demo.states[n - 1 :], axis=0)).max(axis=1).min() > 0  # every extra step moved


def test_bad_embodiment_is_one_error_line(tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        generate.main(["--embodiment", "robot", "--out", str(out)])
    lines = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(lines) == 1
    assert lines[0].startswith("error: ") and "embodiment" in lines[0] and "robot" in lines[0]
    assert not out.exists()
    with pytest.raises(ValueError, match="--embodiment"):
        generate.GenerateConfig(embodiment="robot").check()
    with pytest.raises(ValueError, match="unknown embodiment 'robot'"):
        scene_lib.build_scene(get_suite("tiny"), embodiment="robot")


def test_training_generates_the_hands_video_of_the_trained_tasks(tmp_path, monkeypatch):
    from sva_jax import config as config_lib
    from sva_jax.train import programs, trainer

    base = config_lib.preset("tiny")
    data = dataclasses.replace(base.data, data_dir=str(tmp_path), exclude_tasks=(TASK,), embodiment_video=("hand",))
    cfg = dataclasses.replace(base, data=data)
    names = [t.name for t in get_suite("tiny")]
    for name in names:  # the robot's demos are there already
        hdf5.write_episodes(generate.task_path(str(tmp_path), name), [hdf5.synthetic_episode(12, (16, 16))],
                            hdf5.DatasetAttrs(name, name))
    asked = []
    monkeypatch.setattr(generate, "generate", lambda gcfg, todo=None: asked.append((gcfg, todo)))
    trainer.ensure_dataset(cfg)
    ((gen, todo),) = asked
    trained = tuple(n for n in names if n != TASK)
    assert gen.embodiment == "hand" and gen.tasks == trained and gen.out == str(tmp_path)
    assert todo == dict.fromkeys(trained)  # the trainer's survey: no hand file there yet
    assert (gen.demos, gen.valid, gen.image_size) == (data.demos, data.valid, data.image_size)
    files = programs.data_files(cfg)
    assert files.video == tuple(generate.task_path(str(tmp_path), n, "hand") for n in trained)
    assert files.robot == tuple(generate.task_path(str(tmp_path), n) for n in trained)
    for bad in (("panda",), ("robot",)):
        with pytest.raises(ValueError, match="data.embodiment_video"):
            programs.data_files(dataclasses.replace(cfg, data=dataclasses.replace(data, embodiment_video=bad)))
