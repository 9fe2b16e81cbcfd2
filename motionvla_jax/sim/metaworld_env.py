"""Meta-World v3 as this project sees it: tasks and instructions, frames, the 7-D action mapping, camera, renderer.

One home for the conventions that the data generator, the closed-loop evaluator and the motion-sample script share
(facts: shared/docs/SIMULATORS_AND_DATA.md §2):

* Frames. Meta-World's world frame has the arm reaching along +y with its left at -x; the project's standard is
  +x forward, +y left, +z up, so ``(x, y, z)_std = (y, -x, z)_world``.
* Action. The environment takes ``[dx, dy, dz, grip]`` per 80 Hz physics step: xyz in [-1, 1] times 1 cm (world
  frame), grip an effort where +1 closes. The project's 7-D action is ``(dxyz in metres, standard frame; zero
  rotation; gripper absolute, 1 = open)``. One dataset step stands for ``SUBSTEPS`` = 8 physics steps (10 Hz): its
  xyz is the sum of the 8 clipped commands, so a policy applies ``action / 8`` on each of the 8 sub-steps.
* Rendering. A ``mujoco.Renderer`` per environment (never gymnasium's private viewer: black frames once a process
  holds two environments), shadows, reflections and MSAA off (5-8x faster on llvmpipe). Meta-World's named cameras
  render upside down and are flipped; the default free camera looks at the table from the front-left and renders
  upright.

metaworld, gymnasium and mujoco are imported when an environment is built (the ``sample`` extra), never at module
import, so the constants are usable without them.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np

# task -> natural-language instruction (task-level language, as in Meta-World's own task descriptions)
TASKS: dict[str, str] = {
    "reach-v3": "reach to the goal position",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-v3": "press the button from the front",
    "door-open-v3": "open the door",
    "door-close-v3": "close the door",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
    "handle-press-v3": "press the handle down",
    "plate-slide-v3": "slide the plate into the goal",
    "faucet-open-v3": "turn the faucet on",
    "faucet-close-v3": "turn the faucet off",
    "coffee-button-v3": "press the button on the coffee machine",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "basketball-v3": "put the ball into the basket",
    "coffee-push-v3": "push the mug under the coffee machine",
    "hammer-v3": "hammer the nail into the wall",
}
SIM_HZ = 80.0  # MuJoCo timestep 0.0025 s x frame_skip 5
SUBSTEPS = 8  # physics steps per dataset/policy step
CONTROL_HZ = SIM_HZ / SUBSTEPS  # 10 Hz
ACTION_SCALE_M = 0.01  # metres of mocap motion per unit of xyz command per physics step
MAX_SIM_STEPS = 500  # Meta-World's max_path_length
MAX_POLICY_STEPS = -(-MAX_SIM_STEPS // SUBSTEPS)  # 63 policy steps cover Meta-World's 500 physics steps
STATE_DIM = 8  # hand xyz, hand quaternion (x, y, z, w) relative to the nominal pose, finger opening
# Rotation taking world-frame vectors to the standard frame: (x, y, z)_std = (y, -x, z)_world.
WORLD_TO_STD = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


class SimError(ValueError):
    """Bad simulator input (unknown task, bad size, bad action), one line naming what was wrong."""


def check_tasks(tasks) -> tuple[str, ...]:
    """Validated task names (each must have an instruction in ``TASKS``), in the given order, no duplicates."""
    tasks = tuple(tasks)
    if not tasks:
        raise SimError("no Meta-World tasks given")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise SimError(f"unknown Meta-World task(s) {', '.join(unknown)}; known: {', '.join(TASKS)}")
    if len(set(tasks)) != len(tasks):
        raise SimError(f"a Meta-World task is named twice: {', '.join(tasks)}")
    return tasks


def to_standard_xyz(world: np.ndarray) -> np.ndarray:
    world = np.asarray(world)
    return np.stack([world[..., 1], -world[..., 0], world[..., 2]], axis=-1)


def to_world_xyz(std: np.ndarray) -> np.ndarray:
    std = np.asarray(std)
    return np.stack([-std[..., 1], std[..., 0], std[..., 2]], axis=-1)


def clip_command(command: np.ndarray) -> np.ndarray:
    """Expert commands exceed the action box (pick-place reaches 2.34); the environment clips, so do we."""
    return np.clip(np.asarray(command, np.float64), -1.0, 1.0)


def gripper_open(effort: np.ndarray) -> np.ndarray:
    """Meta-World grip effort (+1 closes) -> the project's absolute gripper (1 = open): 1 - clip(effort, 0, 1)."""
    return 1.0 - np.clip(np.asarray(effort, np.float64), 0.0, 1.0)


def standard_action(commands: np.ndarray) -> np.ndarray:
    """float32 [7] for one dataset step from the (up to ``SUBSTEPS``) physics commands [N, 4] it stands for.

    xyz: the sum of the clipped commands times the action scale (metres moved by the mocap target), standard frame;
    rotation: zero (Meta-World has no rotation action); gripper: the open/closed state the window spends most
    sub-steps in (ties go to closed, so a grasp is never dropped by subsampling).
    """
    commands = clip_command(commands).reshape(-1, 4)
    out = np.zeros(7, np.float32)
    out[:3] = to_standard_xyz(commands[:, :3].sum(0) * ACTION_SCALE_M)
    out[6] = 1.0 if gripper_open(commands[:, 3]).mean() > 0.5 else 0.0
    return out


def command_from_action(action: np.ndarray, substeps: int = SUBSTEPS) -> np.ndarray:
    """The per-physics-step command [4] that applies one 7-D action evenly over its ``substeps`` sub-steps.

    Rotation dims are ignored (Meta-World cannot rotate the hand). The gripper is binarized at 0.5: open gets
    effort -1, closed +1.
    """
    action = np.asarray(action, np.float64).reshape(-1)
    if action.shape != (7,) or not np.all(np.isfinite(action)):
        raise SimError(f"a policy action must be 7 finite numbers, got {action.tolist()}")
    command = np.empty(4)
    command[:3] = to_world_xyz(action[:3]) / (substeps * ACTION_SCALE_M)
    command[3] = -1.0 if action[6] >= 0.5 else 1.0
    return clip_command(command)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Which view is rendered. ``name`` picks one of Meta-World's cameras (flipped upright); ``None`` = a free
    camera at ``lookat`` / ``azimuth`` / ``elevation`` (degrees) / ``distance`` (metres), which shows the
    objects of every task large enough at 64-128 px."""

    name: str | None = None
    lookat: tuple[float, float, float] = (0.0, 0.72, 0.12)
    azimuth: float = 160.0
    elevation: float = -28.0
    distance: float = 1.1

    def __post_init__(self):
        if self.name is not None and self.name not in CAMERA_NAMES:
            raise SimError(f"unknown Meta-World camera {self.name!r}; known: {', '.join(CAMERA_NAMES)}")
        if not self.distance > 0:
            raise SimError(f"camera distance must be > 0, got {self.distance}")


CAMERA_NAMES = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")


def _require_gl() -> None:
    if os.environ.get("MUJOCO_GL") is None:
        # Unset fails on a headless machine with a GLFW/X11 error; EGL works on Mesa llvmpipe.
        os.environ["MUJOCO_GL"] = "egl"


@dataclasses.dataclass(frozen=True)
class InitialState:
    """One initial state of a task: entry ``index`` of the 50 that ``metaworld.MT1(task, seed=seed)`` samples
    (object and goal positions). The same (task, seed, index) always gives the same episode start."""

    task: str
    seed: int
    index: int
    spec: object  # metaworld.Task

    @property
    def label(self) -> str:
        return f"{self.task}/seed{self.seed}/{self.index}"


INIT_STATES_PER_SEED = 50  # metaworld's _N_GOALS


def initial_states(task: str, seed: int, count: int) -> list[InitialState]:
    """``count`` initial states of ``task``: blocks of 50 from ``MT1(task, seed=seed)``, ``seed + 1``, ...

    Training data use seeds from 0, evaluation from ``EVAL_SEED`` (disjoint blocks of Meta-World's own sampler).
    """
    check_tasks([task])
    if count < 0:
        raise SimError(f"count of initial states must be >= 0, got {count}")
    _require_gl()
    import metaworld

    out: list[InitialState] = []
    block = 0
    while len(out) < count:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            bench = metaworld.MT1(task, seed=seed + block)
        for k, spec in enumerate(bench.train_tasks[:count - len(out)]):
            out.append(InitialState(task, seed + block, k, spec))
        block += 1
    return out


EVAL_SEED = 1_000_000  # first MT1 seed of evaluation initial states (training data start at 0)


class MetaWorldEnv:
    """One Meta-World task with its own renderer; ``reset(initial_state)`` starts a deterministic episode.

    ``step`` takes a raw 4-D command for one physics step; ``act`` applies a 7-D project action over
    ``SUBSTEPS`` physics steps. Use as a context manager, or call ``close``.
    """

    def __init__(self, task: str, *, image_size: int | None = 128, camera: CameraConfig = CameraConfig()):
        check_tasks([task])
        if image_size is not None and not 16 <= image_size <= 512:
            raise SimError(f"image size must be in [16, 512] px, got {image_size}")
        _require_gl()
        import metaworld

        self.task, self.image_size, self.camera = task, image_size, camera
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # The same class and arguments gym.make("Meta-World/MT1") wraps, without the random task selection.
            self._env = metaworld.ALL_V3_ENVIRONMENTS[task](reward_function_version="v2")
        self._renderer = None
        self.obs: np.ndarray | None = None
        self.sim_steps = 0

    # -- physics ---------------------------------------------------------------------------------------------
    def reset(self, initial_state: InitialState) -> np.ndarray:
        if initial_state.task != self.task:
            raise SimError(f"initial state {initial_state.label} is not of task {self.task}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._env.set_task(initial_state.spec)
            self.obs, _ = self._env.reset(seed=initial_state.seed)
        self.sim_steps = 0
        return self.obs

    def step(self, command: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """One physics step with a raw command (clipped): (obs, reward, success)."""
        if self.sim_steps >= MAX_SIM_STEPS:
            raise SimError(f"{self.task}: episode is over ({MAX_SIM_STEPS} physics steps)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.obs, reward, _, _, info = self._env.step(clip_command(command))
        self.sim_steps += 1
        return self.obs, float(reward), bool(info["success"])

    def act(self, action: np.ndarray, substeps: int = SUBSTEPS) -> bool:
        """Apply one 7-D action over ``substeps`` physics steps (fewer at the time limit); True once successful."""
        command = command_from_action(action, substeps)
        success = False
        for _ in range(substeps):
            if self.done:
                break
            _, _, ok = self.step(command)
            success = success or ok
        return success

    @property
    def done(self) -> bool:
        return self.sim_steps >= MAX_SIM_STEPS

    # -- observations ----------------------------------------------------------------------------------------
    def hand_state(self) -> np.ndarray:
        """float32 [8]: hand xyz (standard frame), hand orientation as a quaternion (x, y, z, w), finger opening.

        The orientation is the hand's rotation relative to its nominal pointing-down pose (the mocap target's
        orientation), expressed in the standard frame: near identity, so its euler angles stay far from the
        gimbal lock that the absolute pointing-down pose (pitch = 90 deg) sits on.
        """
        import mujoco

        data = self._env.unwrapped.data
        hand, nominal = np.zeros(9), np.zeros(9)
        mujoco.mju_quat2Mat(hand, data.body("hand").xquat)
        mujoco.mju_quat2Mat(nominal, data.mocap_quat[0])
        relative_world = hand.reshape(3, 3) @ nominal.reshape(3, 3).T
        relative = WORLD_TO_STD @ relative_world @ WORLD_TO_STD.T
        quat_wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(quat_wxyz, relative.reshape(-1))
        out = np.empty(STATE_DIM, np.float32)
        out[:3] = to_standard_xyz(self.obs[:3])
        out[3:7] = np.roll(quat_wxyz, -1)
        out[7] = self.obs[3]
        return out

    def render(self) -> np.ndarray:
        """uint8 [S, S, 3], upright."""
        if self.image_size is None:
            raise SimError("this environment was built without rendering (image_size=None)")
        import mujoco

        if self._renderer is None:
            model = self._env.unwrapped.model
            model.vis.quality.offsamples = 0  # no MSAA: ~2x faster on llvmpipe
            self._renderer = mujoco.Renderer(model, self.image_size, self.image_size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            if self.camera.name is None:
                cam = mujoco.MjvCamera()
                cam.type = mujoco.mjtCamera.mjCAMERA_FREE
                cam.lookat[:] = self.camera.lookat
                cam.azimuth, cam.elevation, cam.distance = (self.camera.azimuth, self.camera.elevation,
                                                            self.camera.distance)
                self._camera = cam
            else:
                self._camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera.name)
        self._renderer.update_scene(self._env.unwrapped.data, camera=self._camera)
        frame = self._renderer.render()
        # Meta-World's named cameras render upside down; the free camera is upright already.
        return np.ascontiguousarray(frame[::-1] if self.camera.name is not None else frame)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def __enter__(self) -> MetaWorldEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def expert_policy(task: str):
    """Meta-World's scripted expert for ``task`` (``policy.get_action(obs) -> [4]``)."""
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[check_tasks([task])[0]]()
