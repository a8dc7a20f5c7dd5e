"""UR5e arm with a wrist F/T sensor and a compliant Cartesian impedance controller.

The controller runs at physics rate and commands joint torques::

    tau = J^T (K (x_target - x) - D xdot) + g(q) + c(q, qd)

with the translational/rotational stiffness ``K`` in N/m and Nm/rad. Because the arm is
compliant, pushing the target into a surface produces a physical contact force of about
``K * penetration`` that the F/T sensor reads: this is what makes force informative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fdvla_gym.envs import geometry as geo
from fdvla_gym.envs.sim import Sim
from fdvla_gym.spec import JOINT_NAMES

# UR5e DH parameters (Universal Robots): a [m], d [m], alpha [rad]
UR5E_DH_A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
UR5E_DH_D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
UR5E_DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

# Tool pointing down, elbow up, above the table centre.
HOME_JOINTS = np.array([np.pi, -1.9, 1.9, -1.571, -1.571, 0.0])


def dh_forward_kinematics(q: np.ndarray, flange_to_tcp: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) base->flange (or ->TCP with ``flange_to_tcp``) transform from the DH table."""
    transform = np.eye(4)
    for theta, a, d, alpha in zip(q, UR5E_DH_A, UR5E_DH_D, UR5E_DH_ALPHA):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        transform = transform @ np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0, sa, ca, d],
                [0, 0, 0, 1],
            ]
        )
    if flange_to_tcp is not None:
        transform = transform @ flange_to_tcp
    return transform


@dataclass
class ControllerGains:
    """Cartesian impedance gains; defaults give a compliant but accurate arm."""

    # v1: a stiff arm, closer to a position-controlled UR5e, so that contact force depends on
    # the hidden compliance of what it touches rather than on the arm's own spring
    translational_stiffness: float = 8000.0  # N/m
    rotational_stiffness: float = 40.0  # Nm/rad
    translational_damping_ratio: float = 1.0
    rotational_damping_ratio: float = 1.0
    # effective masses used to turn damping ratios into damping (kg, kg m^2)
    translational_mass: float = 3.0
    rotational_inertia: float = 0.1


class UR5e:
    """The arm, its tool and its controller.

    Args:
        sim: the simulator.
        tool: ``"pusher"``, ``"eraser"`` or ``"plug"`` (one URDF per tool).
        base_position: where the robot base stands in the world.
    """

    def __init__(
        self,
        sim: Sim,
        tool: str,
        base_position=(0.0, 0.0, 0.0),
        gains: ControllerGains | None = None,
    ):
        self.sim = sim
        self.tool = tool
        self.body = sim.load_urdf(f"ur5e_{tool}.urdf", base_position=base_position, fixed_base=True)
        joints = sim.joint_index_by_name(self.body)
        links = sim.link_index_by_name(self.body)
        self.arm_joints = [joints[f"{n}_joint"] for n in JOINT_NAMES]
        self.sensor_joint = joints["ft_sensor_joint"]
        self.flange_link = links["flange"]
        self.tool_link = links["tool_mount"]
        self.tcp_link = links["tcp"]
        self.wrist_camera_link = links["wrist_camera"]
        self.n_dof = len(self.arm_joints)
        # one query reads the arm joints and the sensor joint (its reaction wrench)
        self._state_joints = (*self.arm_joints, self.sensor_joint)
        # all non-fixed joints are the arm joints, in order: inverse dynamics takes exactly those
        self.base_position = np.asarray(base_position, dtype=float)
        sim.enable_ft_sensor(self.body, self.sensor_joint)
        sim.disable_motors(self.body, self.arm_joints)
        # mass beyond the sensor (tool + mount) for gravity compensation of the reading
        self.tool_mass = (
            sim.link_mass(self.body, self.tool_link)
            + sim.link_mass(self.body, self.tcp_link)
            + sim.link_mass(self.body, self.wrist_camera_link)
        )
        # centre of mass of what hangs beyond the sensor, in the sensor (tool mount) frame
        self.tool_com_in_sensor_frame = sim.link_local_com(self.body, self.tool_link)
        self.gains = gains or ControllerGains()
        self._set_gain_matrices()
        self.home_joints = HOME_JOINTS.copy()
        self.target_pos = np.zeros(3)
        self.target_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._ref_pos = np.zeros(3)
        self._ref_pending = 0  # feed-forward increments not yet added to _ref_pos
        self._ff_lin = np.zeros(3)
        self._ff_ang = np.zeros(3)
        self._ff_steps_left = 0
        self.gripper = 0.0
        self.last_torques = np.zeros(self.n_dof)
        self.flange_to_tcp = self._flange_to_tcp()
        # refresh per control step (12 physics steps at 240/20 Hz) or on a new target
        self.model_refresh_steps = 12
        self._zeros = [0.0] * self.n_dof
        self._jac: np.ndarray | None = None
        self._steps_since_refresh = 0

    def _set_gain_matrices(self) -> None:
        g = self.gains
        kt, kr = g.translational_stiffness, g.rotational_stiffness
        self._k_diag = np.array([kt, kt, kt, kr, kr, kr])
        self._zeta = np.array(
            [g.translational_damping_ratio] * 3 + [g.rotational_damping_ratio] * 3
        )
        # until the first model refresh: damping for nominal effective masses
        nominal = np.array([g.translational_mass] * 3 + [g.rotational_inertia] * 3)
        self._damping = 2.0 * self._zeta * np.sqrt(self._k_diag * nominal)
        self._no_ff = np.zeros(6)

    def _flange_to_tcp(self) -> np.ndarray:
        flange_pos, flange_quat = self.sim.link_pose(self.body, self.flange_link)
        tcp_pos, tcp_quat = self.sim.link_pose(self.body, self.tcp_link)
        return np.linalg.inv(geo.pose_matrix(flange_pos, flange_quat)) @ geo.pose_matrix(
            tcp_pos, tcp_quat
        )

    # ------------------------------------------------------------------ state

    def reset(self, joints: np.ndarray | None = None) -> None:
        q = self.home_joints if joints is None else np.asarray(joints, dtype=float)
        self.sim.reset_joints(self.body, self.arm_joints, q)
        self.target_pos, self.target_quat = self.tcp_pose()
        self._ref_pos = self.target_pos.copy()
        self._ref_pending = 0
        self._ff_lin = np.zeros(3)
        self._ff_ang = np.zeros(3)
        self._ff_steps_left = 0
        self.gripper = 0.0
        self.last_torques = np.zeros(self.n_dof)
        self._jac = None

    def solve_ik(
        self, position: np.ndarray, quaternion: np.ndarray, tolerance_m: float = 1e-3
    ) -> np.ndarray:
        """Joint angles that put the TCP at the pose (elbow up, near the home posture)."""
        self.sim.reset_joints(self.body, self.arm_joints, self.home_joints)
        q = self.home_joints
        for _ in range(4):
            q = self.sim.inverse_kinematics(
                self.body, self.tcp_link, position, quaternion, self.home_joints, iterations=100
            )[: self.n_dof]
            self.sim.reset_joints(self.body, self.arm_joints, q)
            pos, _ = self.tcp_pose()
            if np.linalg.norm(pos - position) < tolerance_m:
                break
        return np.asarray(q, dtype=float)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Arm joint positions and velocities (n_dof,) each."""
        states = self.sim.joint_states_raw(self.body, self._state_joints)[: self.n_dof]
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) in the world and orientation quaternion (xyzw)."""
        return self.sim.link_pose(self.body, self.tcp_link)

    def tool_frame_rotation(self) -> np.ndarray:
        _, quat = self.sim.link_pose(self.body, self.tool_link)
        return self.sim.quat_to_matrix(quat)

    # ------------------------------------------------------------------ control

    def set_target(
        self, position: np.ndarray, quaternion: np.ndarray, duration_s: float | None = None
    ) -> None:
        """New impedance target. With ``duration_s`` the reference moves to it linearly over that
        time with matching velocity feed-forward (no tracking lag in free motion)."""
        position = np.asarray(position, dtype=float)
        quaternion = geo.normalize_quat(np.asarray(quaternion, dtype=float))
        if duration_s is None or duration_s <= 0:
            self._ref_pos = position.copy()
            self._ref_pending = 0
            self._ff_lin = np.zeros(3)
            self._ff_ang = np.zeros(3)
            self._ff_steps_left = 0
        else:
            steps = max(int(round(duration_s / self.sim.dt)), 1)
            self._ff_lin = (position - self._reference()) / (steps * self.sim.dt)
            self._ff_ang = geo.quat_error(quaternion, self.target_quat) / (steps * self.sim.dt)
            self._ff_steps_left = steps
        self.target_pos = position
        self.target_quat = quaternion
        self._jac = None  # the pose error changed: refresh the linearisation

    def _reference(self) -> np.ndarray:
        """The moving position reference: ``_ref_pos`` plus the feed-forward increments of the
        physics steps since it was last read, added one at a time (the same additions in the
        same order as adding each at its step; the last step of a move overwrites them all)."""
        while self._ref_pending:
            self._ref_pos = self._ref_pos + self._ff_lin * self.sim.dt
            self._ref_pending -= 1
        return self._ref_pos

    def apply_control(self) -> np.ndarray:
        """Compute and apply the impedance torques for one physics step; returns them.

        The Jacobian ``J``, task-space inertia, pose error and gravity/Coriolis torques are
        refreshed every ``model_refresh_steps`` physics steps (and after every new target) and
        linearised in between (e ~ e_ref + shift - J dq). Expanding the law around the refresh
        point leaves two 6x6 mat-vecs per physics step::

            tau = c0 + slope * k - A q - B qd,   A = J^T K J,  B = J^T D J
        """
        sim = self.sim
        moving = self._ff_steps_left > 0
        if moving:
            self._ff_steps_left -= 1
            if self._ff_steps_left:  # the reference moves on by ff * dt (added when read)
                self._ref_pending += 1
            else:
                self._ref_pos = self.target_pos.copy()
                self._ref_pending = 0
        q, qd = self.joint_state()
        if self._steps_since_refresh >= self.model_refresh_steps or self._jac is None:
            self._refresh_model(q, qd)
        else:
            self._shift_steps += moving
        torques = self._c0 + self._slope * self._shift_steps - self._a @ q - self._b @ qd
        if moving:
            torques += self._d_ff
        torques = np.minimum(np.maximum(torques, _NEG_EFFORT_LIMITS), EFFORT_LIMITS)
        sim.set_torques(self.body, self.arm_joints, torques)
        self.last_torques = torques
        self._steps_since_refresh += 1
        return torques

    def _refresh_model(self, q: np.ndarray, qd: np.ndarray) -> None:
        sim = self.sim
        jac = sim.jacobian(self.body, self.tcp_link, q)
        pos, quat = self.tcp_pose()
        # the orientation reference trails the target like the position reference
        rot_err = (
            geo.quat_error(self.target_quat, quat) - self._ff_ang * self._ff_steps_left * sim.dt
        )
        err_ref = np.concatenate([self._reference() - pos, rot_err])
        bias = sim.inverse_dynamics(self.body, q, qd, self._zeros)
        # damping from the task-space inertia Lambda = (J M^-1 J^T)^-1: a critically damped
        # response in every direction whatever the arm's configuration
        mass = sim.mass_matrix(self.body, q)
        try:
            lam = np.linalg.inv(jac @ np.linalg.solve(mass, jac.T))
            self._damping = (
                2.0 * self._zeta * np.sqrt(self._k_diag * np.maximum(lam.diagonal(), 1e-4))
            )
        except np.linalg.LinAlgError:
            pass
        jt_k = jac.T * self._k_diag
        jt_d = jac.T * self._damping
        self._a = jt_k @ jac
        self._b = jt_d @ jac
        self._c0 = jt_k @ err_ref + bias + self._a @ q
        # while the reference moves, the error grows by ff * dt per physics step
        ff = np.concatenate([self._ff_lin, self._ff_ang])
        self._slope = jt_k @ (ff * sim.dt)
        self._d_ff = jt_d @ ff
        self._shift_steps = 0
        self._jac = jac
        self._steps_since_refresh = 0

    def raw_sensor_wrench(self) -> np.ndarray:
        """(6,) reaction wrench at the sensor joint, in the joint (= tool) frame."""
        return np.array(self.raw_sensor_reading())

    def raw_sensor_reading(self) -> tuple[float, ...]:
        """:meth:`raw_sensor_wrench` as PyBullet's tuple (the sensor's per-physics-step read)."""
        return self.sim.joint_states_raw(self.body, self._state_joints)[self.n_dof][2]

    def tool_quat_raw(self) -> tuple[float, float, float, float]:
        """Tool-mount (sensor frame) world orientation, xyzw, as PyBullet's tuple."""
        return self.sim.link_state_raw(self.body, self.tool_link)[5]


EFFORT_LIMITS = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
_NEG_EFFORT_LIMITS = -EFFORT_LIMITS
