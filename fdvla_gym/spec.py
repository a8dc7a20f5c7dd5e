"""Shared facts about observations, actions and dataset features.

Every part of the package (envs, data, agents) takes these names and sizes from here, so the
observation an env produces, the columns a dataset stores and the tensors an agent consumes agree.

Env observation (``gymnasium.spaces.Dict``)::

    obs["images"]["main"]    (H, W, 3) uint8     fixed workspace camera
    obs["images"]["wrist"]   (H, W, 3) uint8     camera on the tool
    obs["depth"][cam]        (H, W) float32 [m]  only with obs_mode "rgbd" / "pointcloud"
    obs["point_cloud"]       (N_points, 3) float32, robot base frame, workspace-cropped;
                             only with obs_mode "pointcloud"
    obs["state"]             (STATE_DIM,) float32, order STATE_NAMES; (20,) without the
                             torque entries with joint_torque="none" (state_names(profile))
    obs["force"]             (force_window, 6) float32 wrench [N, Nm] in the tool frame, newest
                             last; absent with force_sensor="none"
    obs["instruction"]       str

Training sample from :class:`fdvla_gym.data.DemoDataset` (LeRobot feature names, raw units;
agents normalise with the dataset stats themselves)::

    "observation.images.main"   (3, H, W) float32 in [0, 1]   ((T_obs, 3, H, W) if n_obs_steps > 1)
    "observation.images.wrist"  (3, H, W) float32 in [0, 1]
    "observation.state"         (STATE_DIM,)  ((T_obs, STATE_DIM) if n_obs_steps > 1)
    "observation.force"         (force_window, 6)
    "observation.point_cloud"   (N_points, 3)   when the dataset has it
    "action"                    (chunk_size, ACTION_DIM)
    "action_is_pad"             (chunk_size,) bool, True past the episode end
    "task"                      str, the instruction
"""

from __future__ import annotations

import numpy as np

CAMERA_NAMES: tuple[str, ...] = ("main", "wrist")

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow",
    "wrist_1",
    "wrist_2",
    "wrist_3",
)

STATE_NAMES: tuple[str, ...] = (
    *(f"{j}.pos" for j in JOINT_NAMES),
    *(f"{j}.vel" for j in JOINT_NAMES),
    *(f"{j}.torque" for j in JOINT_NAMES),
    "tcp.x",
    "tcp.y",
    "tcp.z",
    "tcp.qx",
    "tcp.qy",
    "tcp.qz",
    "tcp.qw",
    "gripper",
)
STATE_DIM: int = len(STATE_NAMES)  # 26, with joint torques (joint_torque "ur5e" / "ideal")

JOINT_TORQUE_PROFILES: tuple[str, ...] = ("ur5e", "ideal", "none")


def state_names(joint_torque: str = "ur5e") -> tuple[str, ...]:
    """Names of ``obs["state"]`` for a joint-torque profile (``"none"``: no ``.torque`` entries)."""
    if joint_torque not in JOINT_TORQUE_PROFILES:
        raise ValueError(
            f"joint_torque must be one of {JOINT_TORQUE_PROFILES}, got {joint_torque!r}"
        )
    if joint_torque == "none":
        return tuple(n for n in STATE_NAMES if not n.endswith(".torque"))
    return STATE_NAMES


ACTION_NAMES: tuple[str, ...] = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")
ACTION_DIM: int = len(ACTION_NAMES)  # 7

WRENCH_NAMES: tuple[str, ...] = ("fx", "fy", "fz", "tx", "ty", "tz")

CONTROL_HZ: int = 20
PHYSICS_HZ: int = 240
# Sensor samples at physics rate; the default window is the last 0.1 s.
DEFAULT_FORCE_WINDOW: int = 24
DEFAULT_IMAGE_SIZE: int = 128
DEFAULT_POINT_CLOUD_SIZE: int = 1024

OBS_MODES: tuple[str, ...] = ("state", "rgb", "rgbd", "pointcloud")
FORCE_SENSOR_PROFILES: tuple[str, ...] = ("ur5e", "ideal", "none")
# who labels: "vision" the force expert as the ladder runs it (its camera-grade estimate of the
# part, InsertPlug's socket off by 0.5-5 mm, found by touch; CleanWhiteboard's lanes in a random
# order); "exact" the same expert knowing the part's true pose and planning from the observation
# (the lanes from the outer one nearest the TCP), so that a label is a function of what the
# cameras and the encoders show (a teacher with privileged state, as in Chen et al. 2019,
# "Learning by Cheating"; the learner never reads it)
TEACHERS: tuple[str, ...] = ("vision", "exact")
APPEARANCE_MODES: tuple[str, ...] = ("default", "novel_background", "visual_perturbation")

# Dataset feature keys (LeRobot naming).
IMAGE_FEATURES: tuple[str, ...] = tuple(f"observation.images.{c}" for c in CAMERA_NAMES)
# a camera's first image of the episode, as a training sample and a policy input name it
# (``observation.images.<cam>@start``; not a recorded feature: the episode's frame 0)
START_VIEW_SUFFIX = "@start"


def start_view(camera: str) -> str:
    """The view name of ``camera``'s first image of the episode."""
    return camera + START_VIEW_SUFFIX


STATE_FEATURE = "observation.state"
FORCE_FEATURE = "observation.force"
FORCE_TRUE_FEATURE = "observation.force_true"
POINT_CLOUD_FEATURE = "observation.point_cloud"
ACTION_FEATURE = "action"

# Short task names used by the CLIs -> registered env ids.
TASK_NAMES: tuple[str, ...] = ("InsertPlug", "CleanWhiteboard", "PressButton")


def validate_action(action) -> np.ndarray:
    """(ACTION_DIM,) finite numeric action -> float64 clipped to [-1, 1].

    Raises ``ValueError`` naming the problem (not numeric, wrong shape, NaN / inf entries).
    The env and every deploy robot check actions through this one function.
    """
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action must be a numeric array of shape ({ACTION_DIM},): {err}") from err
    if arr.shape != (ACTION_DIM,):
        raise ValueError(
            f"action must have shape ({ACTION_DIM},) ({', '.join(ACTION_NAMES)}), "
            f"got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr)).tolist()
        raise ValueError(f"action contains non-finite values (NaN or inf) at indices {bad}")
    return np.clip(arr, -1.0, 1.0)


def example_observation(
    image_size: int = DEFAULT_IMAGE_SIZE,
    seed: int = 0,
    instruction: str = "press the emergency stop button",
) -> dict:
    """A random observation with the env's layout (both cameras, 26-d state, force window):
    for latency benchmarks and agent tests that need no simulator."""
    rng = np.random.default_rng(seed)
    size = (image_size, image_size, 3)
    return {
        "images": {c: rng.integers(0, 256, size, dtype=np.uint8) for c in CAMERA_NAMES},
        "state": rng.standard_normal(STATE_DIM).astype(np.float32),
        "force": rng.standard_normal((DEFAULT_FORCE_WINDOW, 6)).astype(np.float32),
        "instruction": instruction,
    }


# a training batch's per-sample noise seeds, (B,) int64, added by the trainer
# (fdvla_gym.train.data_order.PositionedDataset): an agent that draws training noise draws each
# sample's from its seed, so the noise is the same however the batch is split over processes
SAMPLE_SEED_KEY = "train.sample_seed"
