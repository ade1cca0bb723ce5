"""The MJX tabletop environment: Brax-style pure ``reset`` / ``step`` over a State pytree.

One :class:`TabletopEnv` serves every task of one scene (one MuJoCo model);
the task of a world is data (:class:`TaskArrays`), so a batch of worlds can
mix tasks: ``jax.vmap(env.reset)(keys, tasks)`` and ``jax.vmap(env.step)``.

The MJX model is closed over by the jitted functions rather than passed as
an argument (passing it was ~30x slower on CPU). A world whose episode is
done is frozen: later steps leave its state unchanged, so a batch can run
until its slowest world finishes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sva_jax.sim import camera as camera_lib
from sva_jax.sim import control as control_lib
from sva_jax.sim import geometry
from sva_jax.sim import hand as hand_lib
from sva_jax.sim import predicates
from sva_jax.sim import scene as scene_lib
from sva_jax.sim._mjx import mjx
from sva_jax.suite import categories
from sva_jax.suite.task import Task, support_height

Array = Any


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    image_size: tuple[int, int] = (128, 128)  # (H, W) of the agentview observation
    render: bool = True  # build the renderer (env.render); False for physics-only batches
    physics: scene_lib.PhysicsConfig = scene_lib.PhysicsConfig()
    control: control_lib.ControlConfig = control_lib.ControlConfig()
    shadows: bool = True
    embodiment: str = "panda"  # who acts: the Panda, or "hand" (sva_jax.sim.hand; same actions, no arm)
    # where frame_renderer's program runs: the default backend, or the host CPU (render.RenderDevice: no
    # minutes-long GPU compile, for sessions that render thousands of frames, not hundreds of thousands)
    render_device: str = "default"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TaskArrays:
    """Everything task-specific about a world, as arrays (stackable over a batch)."""

    task_id: Array  # () int32: index into the env's task list
    region_lo: Array  # (n_obj, 3): x, y, yaw lower bounds (table coordinates)
    region_hi: Array  # (n_obj, 3)
    support_z: Array  # (n_obj,) height above the table top of the surface each object starts on (a fixture's top; 0: the table)
    present: Array  # (n_obj,) bool: the object takes part in this task (else parked)
    fixture_init: Array  # (n_art,) initial articulation values
    goal: predicates.GoalArrays
    max_steps: Array  # () int32


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """One world (or a batch of worlds, with a leading axis on every leaf)."""

    data: mjx.Data
    obs: dict
    reward: Array  # 1.0 at every step where the goal holds (LIBERO's sparse reward)
    done: Array  # success or step limit reached; a done world no longer changes
    success: Array  # the goal held at some step of the episode
    step: Array  # control steps taken
    task: TaskArrays


class TabletopEnv:
    """A scene's environment. Build once on the host; use its pure functions under jit/vmap."""

    def __init__(self, tasks: Sequence[Task], config: EnvConfig = EnvConfig()):
        self.config = config
        self.tasks = tuple(tasks)
        self.scene = scene_lib.build_scene(self.tasks, config.physics, config.image_size, config.embodiment)
        self.mj_model = self.scene.mj_model
        self.mjx_model = mjx.put_model(self.mj_model)
        self.arm = control_lib.ArmIndex.from_scene(self.scene)
        sc = self.scene
        self.object_names = sc.object_names
        self.articulated = [n for n in sc.fixture_names if sc.entities[n].qpos_adr >= 0]
        self._obj_qadr = np.array([sc.entities[n].qpos_adr for n in self.object_names], np.int32)
        self._obj_base = np.array([categories.OBJECTS[sc.entities[n].category].base_offset for n in self.object_names], np.float32)
        self._park = np.array(
            [[scene_lib.PARK_X, 0.3 * i, scene_lib.TABLE_Z + b] for i, b in enumerate(self._obj_base)], np.float32
        ).reshape(-1, 3)
        self._art_qadr = np.array([sc.entities[n].qpos_adr for n in self.articulated], np.int32)
        self._home_qpos = sc.home_qpos.astype(np.float32)
        self._home_ctrl = np.zeros(self.mj_model.nu, np.float32)
        self._home_ctrl[sc.arm_actuators] = self.arm.home
        self._home_ctrl[sc.finger_actuators] = scene_lib.FINGER_MAX
        self.task_arrays_list = [self.task_arrays(t, i) for i, t in enumerate(self.tasks)]
        self.renderer = None
        if config.render:
            from sva_jax.sim import render as render_lib

            self.renderer = render_lib.Renderer(
                self.mj_model,
                render_lib.RenderConfig(height=config.image_size[0], width=config.image_size[1], shadows=config.shadows),
                camera="agentview",
            )

    # ----------------------------------------------------------------- tasks
    def task_index(self, name: str) -> int:
        for i, t in enumerate(self.tasks):
            if t.name == name:
                return i
        raise KeyError(f"unknown task {name!r} in scene {self.scene.name!r}; known: {[t.name for t in self.tasks]}")

    def task_arrays(self, task: Task, task_id: int | None = None) -> TaskArrays:
        """Compile a task of this scene into arrays (host side)."""
        if task_id is None:
            task_id = self.task_index(task.name)
        names = {e.name: e for e in task.objects}
        lo = np.zeros((len(self.object_names), 3), np.float32)
        hi = np.zeros_like(lo)
        support_z = np.zeros(len(self.object_names), np.float32)
        present = np.zeros(len(self.object_names), bool)
        for i, n in enumerate(self.object_names):
            if n in names:
                r = names[n].region
                lo[i] = (r.x[0], r.y[0], r.yaw[0])
                hi[i] = (r.x[1], r.y[1], r.yaw[1])
                support_z[i] = support_height(task, names[n])
                present[i] = True
        fixtures = {e.name: e for e in task.fixtures}
        init = []
        for n in self.articulated:
            joint = categories.FIXTURES[self.scene.entities[n].category].joint
            e = fixtures.get(n)
            init.append(joint.default if e is None or e.joint_init is None else e.joint_init)
        return TaskArrays(
            task_id=np.int32(task_id), region_lo=lo, region_hi=hi, support_z=support_z, present=present,
            fixture_init=np.array(init, np.float32), goal=predicates.goal_arrays(self.scene, task),
            max_steps=np.int32(task.max_steps),
        )

    def task_batch(self, task_ids: Sequence[int]) -> TaskArrays:
        """Stack the arrays of the given tasks along a new leading (world) axis."""
        rows = [self.task_arrays_list[i] for i in task_ids]
        return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *rows)

    # --------------------------------------------------------------- dynamics
    def initial_qpos(self, rng: Array, task: TaskArrays) -> Array:
        """Robot at home, objects sampled uniformly in their regions at rest on what they start on (the table
        or a fixture's top: ``task.support_z``), fixtures at their initial values."""
        u = jax.random.uniform(rng, task.region_lo.shape)
        xyyaw = task.region_lo + u * (task.region_hi - task.region_lo)
        pos = jnp.concatenate([xyyaw[:, :2], (scene_lib.TABLE_Z + self._obj_base + task.support_z)[:, None]], axis=-1)
        pos = jnp.where(task.present[:, None], pos, self._park)
        quat = geometry.yaw_quat(jnp.where(task.present, xyyaw[:, 2], 0.0))
        qpos = jnp.asarray(self._home_qpos)
        if len(self._obj_qadr):
            idx = self._obj_qadr[:, None] + np.arange(7)[None, :]
            qpos = qpos.at[idx].set(jnp.concatenate([pos, quat], axis=-1))
        if len(self._art_qadr):
            qpos = qpos.at[self._art_qadr].set(task.fixture_init)
        return qpos

    def reset(self, rng: Array, task: TaskArrays) -> State:
        qpos = self.initial_qpos(rng, task)
        return self.reset_to(qpos, task)

    def reset_to(self, qpos: Array, task: TaskArrays) -> State:
        """Start an episode from a given configuration (e.g. a stored demo's first state)."""
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=qpos, ctrl=jnp.asarray(self._home_ctrl))
        # Kinematics suffices for observations and predicates; mjx.step runs the full forward pass.
        data = mjx.kinematics(self.mjx_model, data)
        data = mjx.camlight(self.mjx_model, mjx.com_pos(self.mjx_model, data))
        success = predicates.goal_satisfied(task.goal, data)
        return State(
            data=data, obs=self.observe(data), reward=success.astype(jnp.float32), done=jnp.array(False),
            success=success, step=jnp.int32(0), task=task,
        )

    def physics_step(self, data, action: Array):
        """One control step: IK to actuator targets, then the physics substeps."""
        if self.scene.embodiment == "hand":
            ctrl = hand_lib.action_to_ctrl(self.arm, self.config.control, data, action)
        else:
            ctrl = control_lib.action_to_ctrl(self.arm, self.config.control, data, action)
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, self.config.physics.substeps, lambda _, d: mjx.step(self.mjx_model, d), data)

    def step(self, state: State, action: Array) -> State:
        data = self.physics_step(state.data, action)
        holds = predicates.goal_satisfied(state.task.goal, data)
        step = state.step + 1
        success = state.success | holds
        new = State(
            data=data, obs=self.observe(data), reward=holds.astype(jnp.float32),
            done=success | (step >= state.task.max_steps), success=success, step=step, task=state.task,
        )
        # A finished world stays as it was (batched episodes end at different times).
        return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    # ------------------------------------------------------------ observation
    def camera(self, data) -> camera_lib.Camera:
        h, w = self.config.image_size
        return camera_lib.from_mjx(self.mjx_model, data, self.scene.camera_id, h, w)

    def camera_static(self) -> camera_lib.Camera:
        """The agentview camera as host arrays (it is fixed in the world): for dataset attributes."""
        d = mujoco.MjData(self.mj_model)
        mujoco.mj_forward(self.mj_model, d)
        cid = self.scene.camera_id
        h, w = self.config.image_size
        return camera_lib.Camera(pos=np.array(d.cam_xpos[cid]), mat=np.array(d.cam_xmat[cid]).reshape(3, 3),
                                 fovy=np.float32(self.mj_model.cam_fovy[cid]), height=h, width=w)

    def observe(self, data) -> dict:
        pos, rot = control_lib.ee_pose(self.arm, data)
        pixel, _ = camera_lib.project(self.camera(data), pos)
        return {
            "ee_pos": pos,
            "ee_ori": geometry.mat_to_axis_angle(rot),
            "gripper_states": data.qpos[self.arm.finger_qpos_adr],
            "joint_states": data.qpos[self.arm.qpos_adr],
            "ee_pixel": pixel,
        }

    def object_poses(self, data) -> Array:
        """(n_obj, 7) position and (w, x, y, z) quaternion of every object of the scene (parked ones too)."""
        if not len(self._obj_qadr):
            return jnp.zeros((0, 7), data.qpos.dtype)
        return data.qpos[self._obj_qadr[:, None] + np.arange(7)[None, :]]

    def fixture_joints(self, data) -> Array:
        """(n_art,) articulation values (drawer openings, knob angles) in ``self.articulated`` order."""
        return data.qpos[self._art_qadr]

    def render(self, data) -> Array:
        """Agentview RGB (H, W, 3) uint8 of one world, inlined into the caller's program.

        Frames of many worlds or steps go through :meth:`frame_renderer` instead (compiled once)."""
        return self._renderer().render(data)["rgb"]

    def frame_renderer(self):
        """The chunked agentview renderer (``render_lib.FrameRenderer``: ``.render(poses) -> (N, H, W, 3)``
        uint8), shared with every env of the same scene, image size and shadows, and so one compiled program."""
        from sva_jax.sim import render as render_lib

        return render_lib.frame_renderer(self._renderer(), device=self.config.render_device)

    def _renderer(self):
        if self.renderer is None:
            raise ValueError("this env was built with EnvConfig(render=False); it has no renderer")
        return self.renderer

    def full_state(self, data) -> Array:
        """The flat simulator state stored in datasets: qpos, qvel, ctrl (restores an episode start)."""
        return jnp.concatenate([data.qpos, data.qvel, data.ctrl])

    def split_full_state(self, flat: Array) -> tuple[Array, Array, Array]:
        nq, nv = self.mj_model.nq, self.mj_model.nv
        return flat[:nq], flat[nq : nq + nv], flat[nq + nv :]


def mj_data_from(env: TabletopEnv, data) -> mujoco.MjData:
    """A MuJoCo C MjData at the same configuration as one MJX world (for mujoco.Renderer, debugging)."""
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = np.asarray(data.qpos)
    d.qvel[:] = np.asarray(data.qvel)
    mujoco.mj_forward(env.mj_model, d)
    return d
