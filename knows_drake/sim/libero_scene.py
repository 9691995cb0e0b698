"""One LIBERO scene in MuJoCo: step it at 20 Hz, render its cameras on demand, read ground truth.

`LiberoScene` owns one LIBERO environment built from a BDDL file and is framework-free (no Drake);
`knows_drake.systems.libero_scene.LiberoSceneSystem` co-simulates it inside a Drake Diagram.

Conventions (all quantities in the MuJoCo world frame W, metres, radians):

- Poses are `Pose(translation, rotation)`: `X_WB` maps body-frame coordinates to W.
- End effector E is the gripper site that LIBERO's OSC controller tracks (`gripper0_grip_site`).
- Cameras. `CameraInfo.X_WC` uses the OpenCV / Drake optical convention: +x right, +y down,
  +z forward along the optical axis. `CameraInfo.X_WC_gl` is MuJoCo's own camera frame (OpenGL
  convention: +x right, +y up, looking along -z); `R_WC = R_WC_gl @ diag(1, -1, -1)`.
  `K` is the pinhole matrix for pixel centres at integer (u, v): fx = fy = (H / 2) / tan(fovy / 2),
  cx = (W - 1) / 2, cy = (H - 1) / 2 (MuJoCo's fovy is vertical; pixels are square).
- Images are upright: row 0 is the top of the picture, column 0 its left, so pixel (u, v) =
  (column, row) projects through `K` as in OpenCV. robosuite's own camera observations (what the
  LIBERO datasets and policies trained on them see) are these images flipped vertically,
  `image[::-1]` (measured: same picture up to lighting settings).
- Depth is metric z-depth along the optical axis (not ray length), float32; pixels that see
  nothing read +inf, as in Drake's depth images. It comes from the colour pass, so it is the depth
  of what the RGB image shows: behind translucent materials (the microwave's glass door, parts of
  the wine rack) it reports the surface seen through them, while segmentation labels the
  translucent geom (mujoco.Renderer, which renders depth in segmentation mode, reports the glass).
- Segmentation is an int32 instance id per pixel; `LiberoScene.instance_names[id]` names it:
  0 "background" (nothing hit), 1 "arena" (table, floor, walls), 2 "robot" (arm and mount),
  3 "gripper", then every BDDL object and fixture by its BDDL name.

Rendering uses MuJoCo's own OpenGL renderer on the raw MjModel/MjData (robosuite's offscreen
renderer is not created) with cheap settings (no multisampling, shadows or reflections), and
only when asked: each camera is rendered at most once per step for colour and depth together
(one pass yields both) and once for segmentation. With those settings each render also leaves
out the geoms whose bounding spheres lie wholly outside the camera's view (frustum culling):
`mjr_render` transforms every vertex it is given, seen or not, which on a software renderer
(Mesa's llvmpipe) is most of a render's cost, and a geom out of view leaves no trace in the
picture when nothing casts shadows or reflects (the images are the same bit for bit).

Observations are read from a synchronised MjData: after `env.step` MuJoCo's derived quantities
(body poses, contacts) are one physics substep (2 ms) behind qpos, so the scene runs `mj_forward`
once, lazily, before the first read (it changes no state, so the physics trajectory is the same
whether or not anything is read).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from knows_drake.sim.libero_setup import ensure_libero_offline
from knows_drake.sim.object_geometry import collision_geoms, geom_world_points
from knows_drake.values import (
    ACTION_SIZE,
    CAMERA_NAMES,
    CONTROL_PERIOD,
    CameraInfo,
    Contact,
    FrozenMapping,
    Pose,
)

SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
SETTLE_STEPS = 20
PROTOCOL_SEED = 7
"""SafeLIBERO protocol: env.seed(7), then 20 settling steps of SETTLE_ACTION after each reset."""

KINEMATIC_MASS = 1000.0
"""Mass (kg) `set_kinematic_object` gives a driven object (inertia scaled alike): a gripper pushing
against it then moves it by about 0.2 mm within one control step (measured), before the next step
puts it back on its path. At about 5e4 kg the physics diverged."""

KinematicPoseFn = Callable[[int], "tuple[np.ndarray, np.ndarray] | None"]
"""`pose_fn(k) -> (p_WO (3,), R_WO (3, 3))` after k policy steps, or None for "not driven"."""

BACKGROUND_ID, ARENA_ID, ROBOT_ID, GRIPPER_ID = 0, 1, 2, 3
_FIXED_INSTANCE_NAMES = ("background", "arena", "robot", "gripper")


def _frozen(array, dtype=np.float64) -> np.ndarray:
    array = np.array(array, dtype=dtype)  # always a copy: never a view into MjData
    array.flags.writeable = False
    return array


def validate_action(action) -> np.ndarray:
    """The action as a float64 (7,) array; ValueError for a wrong shape or non-finite entries."""
    try:
        action = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"action must be a numeric 7-vector: {error}") from None
    if action.shape != (ACTION_SIZE,):
        raise ValueError(f"action must have shape ({ACTION_SIZE},), got shape {action.shape}")
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action must be finite, got {action.tolist()}")
    return action


def _gl_context_class():
    """MuJoCo's GL context for the MUJOCO_GL in force now (mujoco picks it once, at import)."""
    backend = os.environ.get("MUJOCO_GL", "").lower()
    # lazy: a backend module imports only where its GL library exists
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco import GLContext
    return GLContext


_CULL_MARGIN = 1e-3
"""[m] added to each geom's bounding radius before it is culled (rounding, never a seen pixel)."""


class _OffscreenRenderer:
    """MuJoCo's OpenGL renderer with one pass for colour + depth and one for segmentation.

    `mujoco.Renderer` reads colour or depth per render call; reading both buffers of one
    `mjr_render` halves the cost when both are wanted. Conversions match mujoco.Renderer's.
    """

    def __init__(self, model, height: int, width: int, *, fast: bool, cull: bool | None = None):
        import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

        self._mujoco = mujoco
        # Frustum culling leaves the picture unchanged only without shadows and reflections.
        self.cull = fast if cull is None else bool(cull) and fast
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image size {height}x{width} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        if fast:
            model.vis.quality.offsamples = 0  # read when the MjrContext is made
        self._model = model
        self._height, self._width = height, width
        self._gl = _gl_context_class()(width, height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # reverse z: precise
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        if fast:
            self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._option.geomgroup[0] = 0  # collision meshes hidden, as robosuite renders
        self._option.sitegroup[:] = 0  # sites are markers, not objects
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        extent = model.stat.extent
        self.near = float(model.vis.map.znear * extent)
        self.far = float(model.vis.map.zfar * extent)
        # mujoco.Renderer's reverse-z linearisation, coefficients in float32 like glFrustum.
        zfar, znear = np.float32(self.far), np.float32(self.near)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        self._depth_c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._depth_d = float(np.float32(-0.5) * d)

    def _render(self, data, camera_id: int, segmentation: bool):
        mujoco = self._mujoco
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self._model,
            data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        if self.cull:
            self._hide_geoms_out_of_view(data, camera_id)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self._scene, self._context)

    def _hide_geoms_out_of_view(self, data, camera_id: int) -> None:
        """Marks as mjGEOM_NONE (which mjr_render skips) every model geom of the scene whose
        bounding sphere (geom_rbound about geom_xpos, as MuJoCo's collision broad phase uses it)
        lies wholly outside the fixed camera's view frustum, near and far planes included."""
        mujoco, scene = self._mujoco, self._scene
        geom_object = mujoco.mjtObj.mjOBJ_GEOM
        slots, ids = [], []
        for i in range(scene.ngeom):
            geom = scene.geoms[i]
            if geom.objtype == geom_object:
                slots.append(i)
                ids.append(geom.objid)
        if not ids:
            return
        ids = np.asarray(ids)
        radius = self._model.geom_rbound[ids] + _CULL_MARGIN
        # Centres in MuJoCo's camera frame (x right, y up, looking along -z).
        R_WC = data.cam_xmat[camera_id].reshape(3, 3)
        x, y, z = ((data.geom_xpos[ids] - data.cam_xpos[camera_id]) @ R_WC).T
        depth = -z
        ty = math.tan(math.radians(float(self._model.cam_fovy[camera_id])) / 2)
        tx = ty * self._width / self._height
        outside = (
            (depth + radius < self.near)
            | (depth - radius > self.far)
            | ((np.abs(x) - tx * depth) / math.hypot(1.0, tx) > radius)
            | ((np.abs(y) - ty * depth) / math.hypot(1.0, ty) > radius)
        )
        # rbound 0: a plane (unbounded) or a geom MuJoCo gives no bounding sphere: always drawn.
        outside &= self._model.geom_rbound[ids] > 0
        for k in np.flatnonzero(outside):
            scene.geoms[slots[k]].type = mujoco.mjtGeom.mjGEOM_NONE

    def color_and_depth(self, data, camera_id: int) -> tuple[np.ndarray, np.ndarray]:
        self._render(data, camera_id, segmentation=False)
        rgb = np.empty((self._height, self._width, 3), dtype=np.uint8)
        z_buffer = np.empty((self._height, self._width), dtype=np.float32)
        self._mujoco.mjr_readPixels(rgb, z_buffer, self._rect, self._context)
        depth = (self._depth_d / (z_buffer.astype(np.float64) + self._depth_c)).astype(np.float32)
        depth[depth >= np.float32(self.far) * np.float32(0.999)] = np.inf
        return rgb[::-1], depth[::-1]  # OpenGL reads bottom row first

    def geom_ids(self, data, camera_id: int) -> np.ndarray:
        """Geom id per pixel, -1 where no geom is seen."""
        mujoco = self._mujoco
        self._render(data, camera_id, segmentation=True)
        rgb = np.empty((self._height, self._width, 3), dtype=np.uint8)
        self._mujoco.mjr_readPixels(rgb, None, self._rect, self._context)
        rgb = rgb.astype(np.int64)
        segment_ids = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16)  # 0: nothing
        segment_to_geom = np.full(self._scene.ngeom + 1, -1, dtype=np.int64)
        for i in range(self._scene.ngeom):
            geom = self._scene.geoms[i]
            if geom.segid >= 0 and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                segment_to_geom[geom.segid + 1] = geom.objid
        segment_ids = np.clip(segment_ids, 0, self._scene.ngeom)
        return segment_to_geom[segment_ids][::-1]

    def close(self):
        if self._gl is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._gl = None


class LiberoScene:
    """One LIBERO environment (BDDL task) with on-demand sensing and privileged ground truth.

    Usage: `scene.reset(init_state)`, then alternate reads (`rgb`, `depth`, `segmentation`,
    `camera_info`, `X_WE`, `gripper_qpos`, `arm_joint_positions`, `object_poses`, `contacts`,
    `success`) and `step`.
    Reads are cached until the next `step`, `reset` or `set_object_pose`; images are rendered
    only when asked for. Not thread-safe; the GL context belongs to the creating thread.
    `set_kinematic_object` drives an object along a scripted path (a moving obstacle).

    The model is built once and reset softly (mj_resetData, LIBERO's placement sampling, the
    init state): after the settling steps this gave bit-identical states to LIBERO's default
    hard reset (model rebuilt from XML) at a fraction of the cost (0.1 s instead of 3-10 s).
    """

    def __init__(
        self,
        bddl_file: str | os.PathLike,
        *,
        image_size: int | tuple[int, int] = 128,
        cameras: Sequence[str] = CAMERA_NAMES,
        fast_rendering: bool = True,
    ):
        """`image_size` is (height, width) or one number for square images, for all cameras."""
        ensure_libero_offline()
        from libero.libero.envs.env_wrapper import ControlEnv  # lazy: robosuite, seconds

        self._bddl_file = Path(bddl_file)
        if not self._bddl_file.is_file():
            raise ValueError(f"BDDL file {self._bddl_file} does not exist")
        height, width = (image_size, image_size) if np.isscalar(image_size) else image_size
        if int(height) <= 0 or int(width) <= 0:
            raise ValueError(f"image_size must be positive, got {image_size}")
        self._image_height, self._image_width = int(height), int(width)
        self._fast_rendering = fast_rendering
        self._frustum_culling = True
        # OffScreenRenderEnv minus robosuite's renderer and camera observations: the scene
        # renders itself, only when asked. ignore_done: episode length is the caller's business.
        self._env = ControlEnv(
            bddl_file_name=str(self._bddl_file),
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            hard_reset=False,
            ignore_done=True,
        )
        self._model = self._env.sim.model._model
        self._data = self._env.sim.data._data
        for camera in cameras:
            if camera not in self._all_camera_names():
                raise ValueError(
                    f"unknown camera {camera!r}; this scene has {self._all_camera_names()}"
                )
        self._camera_ids = {camera: int(self._model.camera(camera).id) for camera in cameras}
        self._index_bodies_and_geoms()
        self._renderer: _OffscreenRenderer | None = None
        # Objects driven by set_kinematic_object: name -> pose function, and the subtree bodies'
        # (ids, masses, inertias) to restore when the object is released.
        self._kinematic: dict[str, KinematicPoseFn] = {}
        self._kinematic_saved: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._episode_index = -1  # no episode until reset()
        self._step_count = 0
        self._invalidate()

    # ---------------------------------------------------------------- set-up helpers

    def _all_camera_names(self) -> tuple[str, ...]:
        return tuple(self._model.camera(i).name for i in range(self._model.ncam))

    def _index_bodies_and_geoms(self):
        import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

        model, env = self._model, self._env.env
        robot = env.robots[0]
        self._movable_object_names = tuple(env.objects_dict)
        self._fixture_names = tuple(env.fixtures_dict)
        self._instance_names = (
            *_FIXED_INSTANCE_NAMES,
            *self._movable_object_names,
            *self._fixture_names,
        )
        self._object_root_body = {name: int(env.obj_body_id[name]) for name in env.obj_body_id}

        def in_subtree(body: int, root: int) -> bool:
            while body != 0:
                if body == root:
                    return True
                body = int(model.body_parentid[body])
            return root == 0

        gripper_root = model.body(robot.gripper.root_body).id
        robot_root = model.body(robot.robot_model.root_body).id
        body_instance = np.full(model.nbody, ARENA_ID, dtype=np.int32)
        for body in range(model.nbody):
            if in_subtree(body, gripper_root):
                body_instance[body] = GRIPPER_ID
            elif in_subtree(body, robot_root):
                body_instance[body] = ROBOT_ID
        for name, root in self._object_root_body.items():
            instance = self._instance_names.index(name)
            for body in range(model.nbody):
                if in_subtree(body, root):
                    body_instance[body] = instance
        # Index 0 stands for "no geom" (-1), so lookups are geom_instance[geom_id + 1].
        self._geom_instance = np.concatenate(
            [[BACKGROUND_ID], body_instance[model.geom_bodyid]]
        ).astype(np.int32)
        self._geom_names = tuple(model.geom(g).name or f"geom{g}" for g in range(model.ngeom))
        self._eef_site = int(model.site(robot.controller.eef_name).id)
        self._gripper_qpos_indices = np.array(robot._ref_gripper_joint_pos_indexes, dtype=int)
        self._arm_qpos_indices = np.array(robot._ref_joint_pos_indexes, dtype=int)
        self._free_joint = {}
        for name in self._movable_object_names:
            joint = model.joint(env.objects_dict[name].joints[-1])
            if int(joint.type[0]) == mujoco.mjtJoint.mjJNT_FREE:
                self._free_joint[name] = (int(joint.qposadr[0]), int(joint.dofadr[0]))

    # ---------------------------------------------------------------- properties

    @property
    def bddl_file(self) -> Path:
        return self._bddl_file

    @property
    def language_instruction(self) -> str:
        return self._env.language_instruction

    @property
    def movable_object_names(self) -> tuple[str, ...]:
        """BDDL (:objects ...) names: free-floating objects, obstacles included in SafeLIBERO."""
        return self._movable_object_names

    @property
    def fixture_names(self) -> tuple[str, ...]:
        """BDDL (:fixtures ...) names: cabinets, stoves, tables-top furniture (welded to W)."""
        return self._fixture_names

    @property
    def instance_names(self) -> tuple[str, ...]:
        """Segmentation labels: `instance_names[id]` names instance id `id`."""
        return self._instance_names

    def instance_id(self, name: str) -> int:
        if name not in self._instance_names:
            raise ValueError(f"unknown instance {name!r}; known: {self._instance_names}")
        return self._instance_names.index(name)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self._camera_ids)

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of every rendered image."""
        return self._image_height, self._image_width

    @property
    def step_count(self) -> int:
        """Control steps since the last reset (settling steps not counted)."""
        return self._step_count

    @property
    def episode_index(self) -> int:
        """How many resets this scene has done, minus one (-1 before the first reset)."""
        return self._episode_index

    @property
    def env(self):
        """The LIBERO env (escape hatch; changing its state bypasses this scene's caches)."""
        return self._env

    @property
    def model(self):
        """The raw MjModel (read-only by convention)."""
        return self._model

    @property
    def data(self):
        """The raw MjData (read-only by convention; may be one substep unsynchronised)."""
        return self._data

    # ---------------------------------------------------------------- episode control

    def _invalidate(self):
        self._needs_forward = True
        self._color_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._segmentation_cache: dict[str, np.ndarray] = {}
        self._camera_info_cache: dict[str, CameraInfo] = {}
        self._success: bool | None = None

    def _require_episode(self):
        if self._episode_index < 0:
            raise RuntimeError("LiberoScene: call reset() before stepping or reading the scene")

    def _synchronise(self):
        self._require_episode()
        if self._needs_forward:
            import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

            mujoco.mj_forward(self._model, self._data)
            self._needs_forward = False

    def reset(
        self,
        init_state=None,
        *,
        seed: int = PROTOCOL_SEED,
        settle_steps: int = SETTLE_STEPS,
    ) -> None:
        """Starts an episode: env.seed(seed), env.reset(), the init state, then settling steps.

        `init_state` is a flat MuJoCo state `[time, qpos, qvel]` (a row of a LIBERO init file);
        None keeps the placement LIBERO samples. Reproducible: the same arguments give the same
        state. Note that env.seed seeds numpy's global RNG (LIBERO samples placements from it).
        """
        if init_state is not None:
            init_state = np.asarray(init_state, dtype=np.float64)
            expected = (self._env.get_sim_state().size,)
            if init_state.shape != expected or not np.all(np.isfinite(init_state)):
                raise ValueError(
                    f"init_state must be a finite flat MuJoCo state of shape {expected} "
                    f"for this scene, got shape {init_state.shape}"
                )
        if settle_steps < 0:
            raise ValueError(f"settle_steps must be >= 0, got {settle_steps}")
        for name in tuple(self._kinematic):
            self._release_kinematic(name)
        self._env.seed(int(seed))
        self._env.reset()
        # A hard reset rebuilds the gripper model, whose command filter starts at zero.
        self._env.env.robots[0].gripper.current_action[:] = 0.0
        if init_state is not None:
            self._env.set_init_state(init_state)
        for _ in range(settle_steps):
            self._env.step(np.array(SETTLE_ACTION))
        self._episode_index += 1
        self._step_count = 0
        self._invalidate()

    def step(self, action) -> None:
        """Exactly one env.step (one 20 Hz control step, 25 physics substeps)."""
        action = validate_action(action)
        self._require_episode()
        for name, pose_fn in self._kinematic.items():
            self._drive_kinematic(name, pose_fn)
        _, _, done, _ = self._env.step(action)
        self._step_count += 1
        self._invalidate()
        self._success = bool(done)  # LIBERO's own check, as the standard evaluation reads it

    def set_object_pose(self, name: str, X_WO: Pose | np.ndarray) -> None:
        """Places a movable object kinematically: free-joint pose set, velocity zeroed.

        Call it between steps (e.g. every step for a scripted moving obstacle); the next step's
        physics starts from this pose.
        """
        import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

        self._require_episode()
        if name not in self._free_joint:
            raise ValueError(
                f"{name!r} is not a movable object with a free joint; "
                f"movable objects: {tuple(self._free_joint)}"
            )
        X_WO = X_WO if isinstance(X_WO, Pose) else Pose.from_matrix(X_WO)
        R = X_WO.rotation
        if not (
            np.all(np.isfinite(X_WO.matrix()))
            and np.allclose(R.T @ R, np.eye(3), atol=1e-6)
            and np.linalg.det(R) > 0
        ):
            raise ValueError("X_WO must be a finite rigid transform (orthonormal rotation)")
        quaternion_wxyz = np.empty(4)
        mujoco.mju_mat2Quat(quaternion_wxyz, R.reshape(-1))
        qpos_address, dof_address = self._free_joint[name]
        self._data.qpos[qpos_address : qpos_address + 3] = X_WO.translation
        self._data.qpos[qpos_address + 3 : qpos_address + 7] = quaternion_wxyz
        self._data.qvel[dof_address : dof_address + 6] = 0.0
        self._invalidate()
        self._synchronise()

    # ---------------------------------------------------------------- kinematic objects

    def set_kinematic_object(self, name: str, pose_fn: KinematicPoseFn | None) -> None:
        """Drives a movable object along a scripted path, e.g. a moving obstacle.

        `pose_fn(k)` gives the pose `(p_WO, R_WO)` the object has after k policy steps (k =
        `step_count`, 0 right after `reset`), or None while it is not driven. Before each
        `step` the object's free joint is set to `pose_fn(k)`, with the linear velocity that
        carries it to `pose_fn(k + 1)` in the step (angular velocity zero). While driven it is
        given a mass of KINEMATIC_MASS and its weight is cancelled by an applied force, so it
        flies straight and contacts cannot take it off the path (a pushing gripper displaces it
        by well under a millimetre within a step, and the next step puts it back). Where
        `pose_fn(k)` is None, the object has its normal mass and gravity for that step.

        Takes effect at once: the object is put at `pose_fn(step_count)`. `pose_fn=None` stops
        driving the object; `reset` stops driving every object. Driven objects are expected to
        be out of contact with resting surfaces (lift them a millimetre or two).
        """
        self._require_episode()
        if name not in self._free_joint:
            raise ValueError(
                f"{name!r} is not a movable object with a free joint; "
                f"movable objects: {tuple(self._free_joint)}"
            )
        if pose_fn is None:
            self._release_kinematic(name)
        else:
            if not callable(pose_fn):
                raise TypeError("pose_fn must be callable (step -> (p_WO, R_WO) or None) or None")
            self._kinematic[name] = pose_fn
            self._drive_kinematic(name, pose_fn)
        self._invalidate()
        self._synchronise()

    @property
    def kinematic_object_names(self) -> tuple[str, ...]:
        """Objects currently driven by `set_kinematic_object`."""
        return tuple(self._kinematic)

    def _subtree_bodies(self, name: str) -> np.ndarray:
        root = self._object_root_body[name]
        bodies = []
        for body in range(self._model.nbody):
            walk = body
            while walk not in (0, root):
                walk = int(self._model.body_parentid[walk])
            if walk == root:
                bodies.append(body)
        return np.array(bodies, dtype=int)

    def _make_heavy(self, name: str) -> None:
        if name in self._kinematic_saved:
            return
        bodies = self._subtree_bodies(name)
        model = self._model
        self._kinematic_saved[name] = (
            bodies,
            model.body_mass[bodies].copy(),
            model.body_inertia[bodies].copy(),
        )
        scale = KINEMATIC_MASS / max(float(model.body_mass[bodies].sum()), 1e-9)
        model.body_mass[bodies] *= scale
        model.body_inertia[bodies] *= scale
        # Cancel the weight at each body's centre of mass (xfrc_applied acts there). MuJoCo's own
        # gravity compensation cannot be switched on at run time in a model compiled without it.
        self._data.xfrc_applied[bodies] = 0.0
        self._data.xfrc_applied[bodies, 2] = -model.body_mass[bodies] * model.opt.gravity[2]

    def _make_normal(self, name: str) -> None:
        saved = self._kinematic_saved.pop(name, None)
        if saved is None:
            return
        bodies, masses, inertias = saved
        self._model.body_mass[bodies] = masses
        self._model.body_inertia[bodies] = inertias
        self._data.xfrc_applied[bodies] = 0.0

    def _release_kinematic(self, name: str) -> None:
        self._kinematic.pop(name, None)
        self._make_normal(name)

    def _drive_kinematic(self, name: str, pose_fn: KinematicPoseFn) -> None:
        import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

        def pose_at(step: int) -> Pose | None:
            pose = pose_fn(step)
            if pose is None:
                return None
            pose = Pose(*pose)
            R = pose.rotation
            if not (
                np.all(np.isfinite(pose.matrix()))
                and np.allclose(R.T @ R, np.eye(3), atol=1e-6)
                and np.linalg.det(R) > 0
            ):
                raise ValueError(f"pose_fn({step}) for {name!r} is not a finite rigid transform")
            return pose

        now = pose_at(self._step_count)
        if now is None:
            self._make_normal(name)
            return
        following = pose_at(self._step_count + 1)
        velocity = (
            np.zeros(3)
            if following is None
            else (following.translation - now.translation) / CONTROL_PERIOD
        )
        self._make_heavy(name)
        quaternion_wxyz = np.empty(4)
        mujoco.mju_mat2Quat(quaternion_wxyz, now.rotation.reshape(-1))
        qpos_address, dof_address = self._free_joint[name]
        self._data.qpos[qpos_address : qpos_address + 3] = now.translation
        self._data.qpos[qpos_address + 3 : qpos_address + 7] = quaternion_wxyz
        self._data.qvel[dof_address : dof_address + 3] = velocity
        self._data.qvel[dof_address + 3 : dof_address + 6] = 0.0
        self._needs_forward = True

    # ---------------------------------------------------------------- state readers

    def mujoco_state(self) -> np.ndarray:
        """The flat MuJoCo state `[time, qpos, qvel]`, as LIBERO init files store it."""
        self._require_episode()
        return _frozen(self._env.get_sim_state())

    def X_WE(self) -> Pose:
        """End-effector pose: the grip site that LIBERO's OSC controller tracks."""
        self._synchronise()
        return Pose(self._data.site_xpos[self._eef_site], self._data.site_xmat[self._eef_site])

    def end_effector_velocity(self) -> np.ndarray:
        """E's spatial velocity in the world frame, [v_WE; w_WE] (m/s, rad/s): the motion the
        OSC carries into the next control step."""
        self._synchronise()
        import mujoco  # lazy: ~0.8 s to import, and it reads MUJOCO_GL once, at import

        twist = np.zeros(6)  # MuJoCo's order: rotation first
        mujoco.mj_objectVelocity(
            self._model, self._data, mujoco.mjtObj.mjOBJ_SITE, self._eef_site, twist, 0
        )
        return _frozen(np.concatenate([twist[3:], twist[:3]]))

    def gripper_qpos(self) -> np.ndarray:
        """The two finger joint positions (LIBERO's robot0_gripper_qpos), metres."""
        self._require_episode()
        return _frozen(self._data.qpos[self._gripper_qpos_indices])

    def arm_joint_positions(self) -> np.ndarray:
        """The arm's seven joint positions (robot0_joint1 ... robot0_joint7), radians."""
        self._require_episode()
        return _frozen(self._data.qpos[self._arm_qpos_indices])

    def gripper_opening(self) -> float:
        """Distance between the fingers, metres (finger 1 qpos minus finger 2 qpos)."""
        q = self.gripper_qpos()
        return float(q[0] - q[1])

    def _body_pose(self, body: int) -> Pose:
        return Pose(self._data.xpos[body], self._data.xmat[body])

    def object_pose(self, name: str) -> Pose:
        """X_WO of a BDDL object's or fixture's root body."""
        if name not in self._object_root_body:
            raise ValueError(f"unknown object {name!r}; known: {tuple(self._object_root_body)}")
        self._synchronise()
        return self._body_pose(self._object_root_body[name])

    def object_poses(self) -> Mapping[str, Pose]:
        """X_WO of every movable BDDL object (privileged ground truth), keyed by BDDL name."""
        self._synchronise()
        return FrozenMapping(
            {
                name: self._body_pose(self._object_root_body[name])
                for name in self._movable_object_names
            }
        )

    def fixture_poses(self) -> Mapping[str, Pose]:
        """X_WF of every BDDL fixture's root body."""
        self._synchronise()
        return FrozenMapping(
            {name: self._body_pose(self._object_root_body[name]) for name in self._fixture_names}
        )

    def geom_ids(self, instance: str) -> np.ndarray:
        """The MuJoCo geoms of an instance: an object or fixture by BDDL name, "gripper" or
        "robot"."""
        instance_id = self.instance_id(instance)
        return np.flatnonzero(self._geom_instance[1:] == instance_id)

    def geometry_points(self, instance: str, *, collision_only: bool = True) -> np.ndarray:
        """World-frame points on an instance's geoms (mesh vertices, box corners, samples on
        round primitives), whose convex hull is the instance's geometry: privileged ground truth
        for ellipsoid fits."""
        self._synchronise()
        geoms = self.geom_ids(instance)
        if collision_only:
            geoms = collision_geoms(self._model, geoms)
        return geom_world_points(self._model, self._data, geoms)

    def contacts(self) -> tuple[Contact, ...]:
        """Active contacts between robot or gripper geoms and BDDL objects or fixtures."""
        self._synchronise()
        data = self._data
        found = []
        first_object_id = len(_FIXED_INSTANCE_NAMES)
        for i in range(data.ncon):
            contact = data.contact[i]
            if contact.exclude != 0:
                continue
            g1, g2 = int(contact.geom1), int(contact.geom2)
            i1, i2 = self._geom_instance[g1 + 1], self._geom_instance[g2 + 1]
            if i1 in (ROBOT_ID, GRIPPER_ID) and i2 >= first_object_id:
                robot_geom, robot_instance, object_geom, object_instance = g1, i1, g2, i2
            elif i2 in (ROBOT_ID, GRIPPER_ID) and i1 >= first_object_id:
                robot_geom, robot_instance, object_geom, object_instance = g2, i2, g1, i1
            else:
                continue
            found.append(
                Contact(
                    robot_geom=self._geom_names[robot_geom],
                    robot_part=self._instance_names[robot_instance],
                    object_name=self._instance_names[object_instance],
                    object_geom=self._geom_names[object_geom],
                    distance=float(contact.dist),
                    p_W=tuple(float(x) for x in contact.pos),
                )
            )
        return tuple(found)

    def success(self) -> bool:
        """LIBERO's goal predicates: after a step, the value env.step computed; else checked now."""
        self._require_episode()
        if self._success is None:
            self._synchronise()
            self._success = bool(self._env.check_success())
        return self._success

    # ---------------------------------------------------------------- cameras

    def _camera_id(self, camera: str) -> int:
        if camera not in self._camera_ids:
            raise ValueError(f"unknown camera {camera!r}; this scene renders {self.camera_names}")
        return self._camera_ids[camera]

    def _ensure_renderer(self) -> _OffscreenRenderer:
        if self._renderer is None:
            self._renderer = _OffscreenRenderer(
                self._model, self._image_height, self._image_width, fast=self._fast_rendering,
                cull=self._frustum_culling,
            )  # fmt: skip
        return self._renderer

    @property
    def frustum_culling(self) -> bool:
        """Whether renders leave out the geoms out of the camera's view (the default with
        fast_rendering; it changes no pixel, only the cost). Settable, e.g. to measure it."""
        if self._renderer is not None:
            return self._renderer.cull
        return self._frustum_culling and self._fast_rendering

    @frustum_culling.setter
    def frustum_culling(self, value: bool) -> None:
        self._frustum_culling = bool(value)
        if self._renderer is not None:
            self._renderer.cull = self._frustum_culling and self._fast_rendering
        # Images are rendered anew from now on (the same pixels: only what they cost differs).
        self._color_cache, self._segmentation_cache = {}, {}

    def rendered(self, camera: str) -> bool:
        """Whether `camera`'s colour image of this step is rendered already (reading `rgb`
        or `depth` now costs no render)."""
        return self._camera_id(camera) is not None and camera in self._color_cache

    def camera_info(self, camera: str) -> CameraInfo:
        """Intrinsics and world pose of `camera` now (the wrist camera moves every step)."""
        camera_id = self._camera_id(camera)
        cached = self._camera_info_cache.get(camera)
        if cached is not None:
            return cached
        self._synchronise()
        model, data = self._model, self._data
        if np.any(model.cam_sensorsize[camera_id] > 0):
            raise ValueError(
                f"camera {camera!r} uses sensor-size intrinsics, which are unsupported"
            )
        height, width = self._image_height, self._image_width
        fovy_deg = float(model.cam_fovy[camera_id])
        focal = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
        K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
        p_WC = data.cam_xpos[camera_id]
        R_WC_gl = data.cam_xmat[camera_id].reshape(3, 3)
        extent = model.stat.extent
        info = CameraInfo(
            name=camera,
            width=width,
            height=height,
            fovy_deg=fovy_deg,
            K=K,
            X_WC=Pose(p_WC, R_WC_gl @ np.diag([1.0, -1.0, -1.0])),
            X_WC_gl=Pose(p_WC, R_WC_gl),
            near=float(model.vis.map.znear * extent),
            far=float(model.vis.map.zfar * extent),
        )
        self._camera_info_cache[camera] = info
        return info

    def _color_and_depth(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        camera_id = self._camera_id(camera)
        cached = self._color_cache.get(camera)
        if cached is None:
            self._synchronise()
            rgb, depth = self._ensure_renderer().color_and_depth(self._data, camera_id)
            cached = (_frozen(rgb, np.uint8), _frozen(depth, np.float32))
            self._color_cache[camera] = cached
        return cached

    def rgb(self, camera: str) -> np.ndarray:
        """(H, W, 3) uint8, upright. Rendered together with `depth` (one pass gives both)."""
        return self._color_and_depth(camera)[0]

    def depth(self, camera: str) -> np.ndarray:
        """(H, W) float32 metric z-depth, +inf where nothing is seen."""
        return self._color_and_depth(camera)[1]

    def segmentation(self, camera: str) -> np.ndarray:
        """(H, W) int32 instance ids; names in `instance_names`."""
        camera_id = self._camera_id(camera)
        cached = self._segmentation_cache.get(camera)
        if cached is None:
            self._synchronise()
            geom_ids = self._ensure_renderer().geom_ids(self._data, camera_id)
            cached = _frozen(self._geom_instance[geom_ids + 1], np.int32)
            self._segmentation_cache[camera] = cached
        return cached

    def object_mask(self, camera: str, name: str) -> np.ndarray:
        """(H, W) bool: pixels of instance `name` (a BDDL object, "robot", "gripper", ...)."""
        return self.segmentation(camera) == self.instance_id(name)

    # ---------------------------------------------------------------- lifetime

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> LiberoScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
