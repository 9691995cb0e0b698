"""LiberoSceneSystem: a LIBERO scene in MuJoCo, co-simulated as a 20 Hz Drake block."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from knows_drake.sim.libero_scene import PROTOCOL_SEED, LiberoScene, validate_action
from knows_drake.values import ACTION_SIZE, AGENTVIEW, CONTROL_PERIOD, WRIST, FrozenMapping, Pose

# Output-port prefixes of the two standard cameras; any other camera keeps its MuJoCo name.
_PORT_PREFIX = {AGENTVIEW: "agentview", WRIST: "wrist"}


def camera_port_prefix(camera: str) -> str:
    """The prefix of a camera's image ports: agentview_rgb, wrist_depth, <name>_segmentation."""
    return _PORT_PREFIX.get(camera, camera)


def _rigid_transform(pose: Pose) -> RigidTransform:
    return RigidTransform(RotationMatrix(pose.rotation), pose.translation)


class LiberoSceneSystem(LeafSystem):
    """Steps a LiberoScene once per 20 Hz tick and publishes its sensors and ground truth.

    Input port: action (7-D LIBERO delta action).
    Output ports, none with direct feedthrough from the action:
      agentview_rgb, agentview_depth, agentview_segmentation, wrist_rgb, wrist_depth,
      wrist_segmentation (read-only numpy arrays; see knows_drake.sim.libero_scene for
      orientation, units and labels), cameras (read-only mapping: MuJoCo camera name ->
      CameraInfo with K, X_WC), X_WE (RigidTransform), V_WE (E's spatial velocity [v_WE; w_WE],
      m/s and rad/s), gripper (2 finger joint positions, m),
      q_arm (the arm's 7 joint positions, rad), object_poses (read-only mapping: BDDL name ->
      RigidTransform X_WO), contacts (tuple of Contact), success (1.0 once LIBERO's goal
      predicates hold, else 0.0).
    Outputs are computed only when evaluated, so an unconnected image port renders nothing.

    Timing (the loop's convention, knows_drake.systems): at tick t_k = k * 0.05 s the outputs
    describe the env after k steps, and the update at t_k steps it with the action read at t_k.

    Co-simulation with external state: the physics lives in the MuJoCo env, not in the Context.
    The Context holds only [episode index, step count] and the action of the latest update. The
    update itself only records them; the env performs that step (one env.step) the first time
    anything reads the next observation, at the latest in the next tick's update. So every reader
    at t_k, including other systems' updates at the same instant, sees the state after k steps.
    One Context per system: the env cannot be copied or rewound, and a Context that disagrees
    with the env raises RuntimeError. Start episodes with ResetEpisode(); read the scene itself
    (not through ports) only via SyncScene(), which applies a step still owed.
    """

    def __init__(self, scene: LiberoScene):
        super().__init__()
        self._scene = scene
        self._action = self.DeclareVectorInputPort("action", ACTION_SIZE)
        # Default: whatever episode and step the scene is at when the system is built.
        self._progress = self.DeclareDiscreteState(
            np.array([scene.episode_index, scene.step_count], dtype=float)
        )
        self._pending_action = self.DeclareDiscreteState(ACTION_SIZE)
        state = {
            self.discrete_state_ticket(self._progress),
            self.discrete_state_ticket(self._pending_action),
        }

        def declare_abstract(name, model_value, read):
            def calc(context, output):
                self._SyncScene(context)
                output.set_value(read())

            self.DeclareAbstractOutputPort(
                name, lambda: AbstractValue.Make(model_value), calc, prerequisites_of_calc=state
            )

        def declare_vector(name, size, read):
            def calc(context, output):
                self._SyncScene(context)
                output.SetFromVector(read())

            self.DeclareVectorOutputPort(name, size, calc, prerequisites_of_calc=state)

        height, width = scene.image_size
        for camera in scene.camera_names:
            prefix = camera_port_prefix(camera)
            declare_abstract(
                f"{prefix}_rgb",
                np.zeros((height, width, 3), np.uint8),
                lambda camera=camera: scene.rgb(camera),
            )
            declare_abstract(
                f"{prefix}_depth",
                np.zeros((height, width), np.float32),
                lambda camera=camera: scene.depth(camera),
            )
            declare_abstract(
                f"{prefix}_segmentation",
                np.zeros((height, width), np.int32),
                lambda camera=camera: scene.segmentation(camera),
            )
        declare_abstract(
            "cameras",
            FrozenMapping({}),
            lambda: FrozenMapping({c: scene.camera_info(c) for c in scene.camera_names}),
        )
        declare_abstract("X_WE", RigidTransform(), lambda: _rigid_transform(scene.X_WE()))
        declare_vector("V_WE", 6, scene.end_effector_velocity)
        declare_vector("gripper", 2, scene.gripper_qpos)
        declare_vector("q_arm", 7, scene.arm_joint_positions)
        declare_abstract(
            "object_poses",
            FrozenMapping({}),
            lambda: FrozenMapping(
                {name: _rigid_transform(X) for name, X in scene.object_poses().items()}
            ),
        )
        declare_abstract("contacts", (), scene.contacts)
        declare_vector("success", 1, lambda: [1.0 if scene.success() else 0.0])
        self.DeclarePeriodicDiscreteUpdateEvent(CONTROL_PERIOD, 0.0, self._Step)

    @property
    def scene(self) -> LiberoScene:
        return self._scene

    def SyncScene(self, root_context) -> LiberoScene:
        """The scene, brought to the step that `root_context` describes.

        After a simulation the env may still owe the last recorded action; read the scene
        directly only through this (the output ports sync by themselves).
        """
        self._SyncScene(self.GetMyContextFromRoot(root_context))
        return self._scene

    def ResetEpisode(self, root_context, init_state=None, *, seed: int = PROTOCOL_SEED) -> None:
        """Resets the scene (LiberoScene.reset) and this system's state; sets time to 0.

        Call `simulator.Initialize()` afterwards so that the 20 Hz ticks restart at t = 0.
        """
        context = self.GetMyMutableContextFromRoot(root_context)
        self._scene.reset(init_state, seed=seed)
        context.SetDiscreteState(
            self._progress, np.array([self._scene.episode_index, 0], dtype=float)
        )
        context.SetDiscreteState(self._pending_action, np.zeros(ACTION_SIZE))
        root_context.SetTime(0.0)

    def AdoptScene(self, root_context) -> None:
        """Makes the Context describe the scene as it is now (after a reset done on the scene
        itself, e.g. a benchmark scenario's reset); sets time to 0.

        Call `simulator.Initialize()` afterwards so that the 20 Hz ticks restart at t = 0.
        """
        context = self.GetMyMutableContextFromRoot(root_context)
        progress = np.array([self._scene.episode_index, self._scene.step_count], dtype=float)
        context.SetDiscreteState(self._progress, progress)
        context.SetDiscreteState(self._pending_action, np.zeros(ACTION_SIZE))
        root_context.SetTime(0.0)

    def _SyncScene(self, context) -> None:
        """Brings the env to the step the Context describes (applies the pending action)."""
        episode, step = (int(x) for x in context.get_discrete_state(self._progress).value())
        scene = self._scene
        if scene.episode_index == episode and scene.step_count == step:
            return
        if scene.episode_index == episode and scene.step_count == step - 1:
            scene.step(context.get_discrete_state(self._pending_action).value())
            return
        raise RuntimeError(
            f"LiberoSceneSystem: the Context is at episode {episode}, step {step}, but the "
            f"MuJoCo env is at episode {scene.episode_index}, step {scene.step_count}. The "
            "physics lives in the env: use one Context, do not rewind it, do not step or reset "
            "the scene directly, and start episodes with ResetEpisode()."
        )

    def _Step(self, context, discrete_state):
        action = validate_action(self._action.Eval(context))  # may read our outputs: fine
        self._SyncScene(context)
        episode, step = context.get_discrete_state(self._progress).value()
        discrete_state.set_value(self._progress, np.array([episode, step + 1]))
        discrete_state.set_value(self._pending_action, action)
