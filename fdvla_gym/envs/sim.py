"""The PyBullet wrapper: the only module of the package that imports pybullet.

One :class:`Sim` owns one physics client in ``DIRECT`` mode (headless). Everything else (robot,
sensors, tasks, env) talks to the simulator through this class, by body and link ids.

State queries (link and joint states) are cached until the physics state next changes (a
step, a restore, a reset of a joint or body pose, a new body or constraint): the env asks for
the same TCP pose and joint states several times per step, and each PyBullet query costs about
as much as the Python around it. The cache holds PyBullet's own tuples, so a cached answer is
bitwise the answer a fresh query gives; methods that change the state call :meth:`_changed`.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data  # noqa: F401  (kept for users extending scenes with pybullet_data assets)

from fdvla_gym.spec import PHYSICS_HZ


def asset_path(name: str) -> str:
    """Absolute path of a packaged URDF/texture in ``fdvla_gym/urdf`` (via importlib.resources)."""
    ref = resources.files("fdvla_gym") / "urdf" / name
    path = Path(str(ref))
    if not path.exists():
        raise FileNotFoundError(f"packaged asset {name!r} not found at {path}")
    return str(path)


def _floats(values) -> list:
    """``list(values)`` for PyBullet; an array's ``tolist()`` (the same doubles, faster)."""
    return values.tolist() if isinstance(values, np.ndarray) else list(values)


@dataclass(frozen=True)
class CameraImage:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray | None  # (H, W) float32 metres along the optical axis, or None
    view: np.ndarray  # (4, 4) view matrix (OpenGL, column-major flattened -> reshaped)
    proj: np.ndarray  # (4, 4) projection matrix


class Sim:
    """A headless PyBullet world at ``physics_hz`` with deterministic solver settings.

    Args:
        physics_hz: physics rate; >= 240 Hz keeps contacts and the F/T reading steady.
        solver_iterations: constraint solver iterations (>= 50 avoids F/T jitter).
        renderer: ``"tiny"`` (TinyRenderer, CPU) or ``"egl"`` (EGL plugin; llvmpipe on CPU).
    """

    def __init__(
        self, physics_hz: int = PHYSICS_HZ, solver_iterations: int = 60, renderer: str = "tiny"
    ) -> None:
        if physics_hz < 240:
            raise ValueError(f"physics_hz must be >= 240 for steady contacts, got {physics_hz}")
        if renderer not in ("tiny", "egl"):
            raise ValueError(f"renderer must be 'tiny' or 'egl', got {renderer!r}")
        self.client = p.connect(p.DIRECT)
        self.physics_hz = physics_hz
        self.dt = 1.0 / physics_hz
        p.resetSimulation(physicsClientId=self.client)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.dt,
            numSolverIterations=solver_iterations,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            physicsClientId=self.client,
        )
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        self._renderer = p.ER_TINY_RENDERER
        self._egl_plugin = None
        if renderer == "egl":
            import pkgutil

            egl = pkgutil.get_loader("eglRenderer")
            self._egl_plugin = p.loadPlugin(
                egl.get_filename() if egl else "eglRendererPlugin",
                "_eglRendererPlugin",
                physicsClientId=self.client,
            )
            self._renderer = p.ER_BULLET_HARDWARE_OPENGL
        self._closed = False
        self._version = 0  # bumped by every change of the physics state
        self._cache: dict[tuple, tuple] = {}  # query -> (state version, PyBullet's answer)

    # ------------------------------------------------------------------ query cache

    def _changed(self) -> None:
        """The physics state changed: cached link and joint states are stale."""
        self._version += 1

    def _cached(self, key: tuple) -> tuple | None:
        """A state query's answer cached at the current state version, or None."""
        entry = self._cache.get(key)
        return entry[1] if entry is not None and entry[0] == self._version else None

    def joint_states_raw(self, body: int, joints: tuple[int, ...]) -> tuple:
        """PyBullet's ``getJointStates`` tuples (position, velocity, reaction wrench, motor
        torque) per joint, cached until the state changes. ``joints`` must be a tuple."""
        key = ("joints", body, joints)
        states = self._cached(key)
        if states is None:
            states = tuple(p.getJointStates(body, joints, physicsClientId=self.client))
            self._cache[key] = (self._version, states)
        return states

    def link_state_raw(self, body: int, link: int, velocity: bool = False) -> tuple:
        """PyBullet's ``getLinkState`` tuple (forward kinematics computed, link velocity with
        ``velocity``), cached until the state changes."""
        key = ("link", body, link, velocity)
        state = self._cached(key)
        if state is None:
            state = p.getLinkState(
                body,
                link,
                computeLinkVelocity=int(velocity),
                computeForwardKinematics=1,
                physicsClientId=self.client,
            )
            self._cache[key] = (self._version, state)
        return state

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        if not self._closed:
            if self._egl_plugin is not None:
                p.unloadPlugin(self._egl_plugin, physicsClientId=self.client)
            p.disconnect(physicsClientId=self.client)
            self._closed = True

    def __del__(self) -> None:  # a forgotten env must not leak its physics server
        try:
            self.close()
        except Exception:
            pass

    def save_state(self) -> int:
        return p.saveState(physicsClientId=self.client)

    def restore_state(self, state_id: int) -> None:
        p.restoreState(stateId=state_id, physicsClientId=self.client)
        self._changed()

    def step(self) -> None:
        p.stepSimulation(physicsClientId=self.client)
        self._version += 1  # _changed(), inlined: this runs at the physics rate

    # ------------------------------------------------------------------ bodies

    def load_urdf(
        self,
        name: str,
        base_position=(0, 0, 0),
        base_orientation=(0, 0, 0, 1),
        fixed_base: bool = True,
    ) -> int:
        self._changed()
        return p.loadURDF(
            asset_path(name),
            basePosition=base_position,
            baseOrientation=base_orientation,
            useFixedBase=fixed_base,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=self.client,
        )

    def create_box(
        self,
        half_extents,
        position,
        orientation=(0, 0, 0, 1),
        mass: float = 0.0,
        rgba=(0.7, 0.7, 0.7, 1),
        collide: bool = True,
    ) -> int:
        """A box body; ``mass=0`` makes it static."""
        self._changed()
        col = (
            p.createCollisionShape(
                p.GEOM_BOX, halfExtents=half_extents, physicsClientId=self.client
            )
            if collide
            else -1
        )
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba, physicsClientId=self.client
        )
        return p.createMultiBody(
            baseMass=mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=position,
            baseOrientation=orientation,
            physicsClientId=self.client,
        )

    def create_compound(
        self,
        boxes: list[
            tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, ...]]
        ],
        position,
        orientation=(0, 0, 0, 1),
        mass: float = 0.0,
    ) -> int:
        """A static/dynamic body made of boxes: ``[(half_extents, local_position, rgba), ...]``."""
        self._changed()
        half = [b[0] for b in boxes]
        pos = [b[1] for b in boxes]
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * len(boxes),
            halfExtents=half,
            collisionFramePositions=pos,
            physicsClientId=self.client,
        )
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * len(boxes),
            halfExtents=half,
            visualFramePositions=pos,
            rgbaColors=[b[2] for b in boxes],
            physicsClientId=self.client,
        )
        return p.createMultiBody(
            baseMass=mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=position,
            baseOrientation=orientation,
            physicsClientId=self.client,
        )

    def create_slider_body(
        self,
        base_half_extents,
        base_position,
        cap_half_extents,
        cap_offset: float,
        cap_mass: float,
        travel: float,
        base_rgba=(0.9, 0.8, 0.1, 1),
        cap_rgba=(0.85, 0.05, 0.05, 1),
        cap_shape: str = "cylinder",
    ) -> int:
        """A static box housing with a cap on a vertical prismatic joint (joint 0), e.g. a push
        button or a board on mounts.

        The cap rests at joint position 0 and can be pushed down by ``travel`` metres; only the
        forces the task applies move it (no default motor). ``cap_shape``: ``"cylinder"``
        (radius ``cap_half_extents[0]``, height ``2 * cap_half_extents[2]``) or ``"box"``.
        """
        if cap_shape not in ("cylinder", "box"):
            raise ValueError(f"cap_shape must be 'cylinder' or 'box', got {cap_shape!r}")
        self._changed()
        base = self._box_shapes(base_half_extents, base_rgba)
        if cap_shape == "box":
            cap = self._box_shapes(cap_half_extents, cap_rgba)
        else:
            radius, height = cap_half_extents[0], 2 * cap_half_extents[2]
            cap = (
                p.createCollisionShape(
                    p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=self.client
                ),
                p.createVisualShape(
                    p.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=cap_rgba,
                    physicsClientId=self.client,
                ),
            )  # fmt: skip
        body = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=base[0],
            baseVisualShapeIndex=base[1],
            basePosition=base_position,
            linkMasses=[cap_mass],
            linkCollisionShapeIndices=[cap[0]],
            linkVisualShapeIndices=[cap[1]],
            linkPositions=[(0, 0, cap_offset)],
            linkOrientations=[(0, 0, 0, 1)],
            linkInertialFramePositions=[(0, 0, 0)],
            linkInertialFrameOrientations=[(0, 0, 0, 1)],
            linkParentIndices=[0],
            linkJointTypes=[p.JOINT_PRISMATIC],
            linkJointAxis=[(0, 0, 1)],
            physicsClientId=self.client,
        )
        p.changeDynamics(
            body, 0, jointLowerLimit=-travel, jointUpperLimit=0.0, physicsClientId=self.client
        )
        p.setJointMotorControl2(body, 0, p.VELOCITY_CONTROL, force=0.0, physicsClientId=self.client)
        return body

    def _box_shapes(self, half_extents, rgba) -> tuple[int, int]:
        """(collision, visual) shape ids of a box."""
        col = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=half_extents, physicsClientId=self.client
        )
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba, physicsClientId=self.client
        )
        return col, vis

    def set_dynamics(self, body: int, link: int = -1, **kwargs) -> None:
        """Forward to ``changeDynamics`` (lateralFriction, restitution, contactStiffness, ...)."""
        p.changeDynamics(body, link, physicsClientId=self.client, **kwargs)

    def set_color(self, body: int, link: int, rgba) -> None:
        p.changeVisualShape(body, link, rgbaColor=rgba, physicsClientId=self.client)

    def load_texture(self, path: str) -> int:
        return p.loadTexture(path, physicsClientId=self.client)

    def set_texture(self, body: int, link: int, texture_id: int) -> None:
        p.changeVisualShape(body, link, textureUniqueId=texture_id, physicsClientId=self.client)

    def body_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        key = ("base", body)
        pose = self._cached(key)
        if pose is None:
            pose = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            self._cache[key] = (self._version, pose)
        return np.asarray(pose[0]), np.asarray(pose[1])

    def reset_body_pose(self, body: int, position, orientation=(0, 0, 0, 1)) -> None:
        p.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=self.client)
        self._changed()

    def num_joints(self, body: int) -> int:
        return p.getNumJoints(body, physicsClientId=self.client)

    def joint_index_by_name(self, body: int) -> dict[str, int]:
        return {
            p.getJointInfo(body, j, physicsClientId=self.client)[1].decode(): j
            for j in range(self.num_joints(body))
        }

    def link_index_by_name(self, body: int) -> dict[str, int]:
        return {
            p.getJointInfo(body, j, physicsClientId=self.client)[12].decode(): j
            for j in range(self.num_joints(body))
        }

    def link_mass(self, body: int, link: int) -> float:
        return float(p.getDynamicsInfo(body, link, physicsClientId=self.client)[0])

    def link_local_com(self, body: int, link: int) -> np.ndarray:
        """Centre of mass of a link in its URDF link frame."""
        return np.asarray(p.getDynamicsInfo(body, link, physicsClientId=self.client)[3])

    def attach_fixed(
        self,
        parent_body: int,
        parent_link: int,
        child_body: int,
        parent_offset=(0, 0, 0),
        max_force: float = 1e4,
    ) -> int:
        """Rigidly attach ``child_body`` (its base) to a link, e.g. a load hung on the tool."""
        self._changed()
        cid = p.createConstraint(
            parent_body,
            parent_link,
            child_body,
            -1,
            p.JOINT_FIXED,
            (0, 0, 0),
            list(parent_offset),
            (0, 0, 0),
            physicsClientId=self.client,
        )
        p.changeConstraint(cid, maxForce=max_force, physicsClientId=self.client)
        return cid

    def remove_constraint(self, cid: int) -> None:
        p.removeConstraint(cid, physicsClientId=self.client)
        self._changed()

    # ------------------------------------------------------------------ joints

    def reset_joints(self, body: int, joints, positions, velocities=None) -> None:
        velocities = np.zeros(len(joints)) if velocities is None else velocities
        for j, q, qd in zip(joints, positions, velocities):
            p.resetJointState(body, j, float(q), float(qd), physicsClientId=self.client)
        self._changed()

    def disable_motors(self, body: int, joints) -> None:
        """Turn off PyBullet's default velocity motors so joints are torque driven."""
        p.setJointMotorControlArray(
            body,
            list(joints),
            p.VELOCITY_CONTROL,
            forces=[0.0] * len(joints),
            physicsClientId=self.client,
        )

    def joint_states(self, body: int, joints) -> tuple[np.ndarray, np.ndarray]:
        states = self.joint_states_raw(body, tuple(joints))
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def set_torques(self, body: int, joints, torques) -> None:
        p.setJointMotorControlArray(
            body,
            joints,
            p.TORQUE_CONTROL,
            forces=torques.tolist(),
            physicsClientId=self.client,
        )

    def set_joint_force(self, body: int, joint: int, force: float) -> None:
        p.setJointMotorControl2(
            body, joint, p.TORQUE_CONTROL, force=float(force), physicsClientId=self.client
        )

    def apply_force(self, body: int, link: int, force, position) -> None:
        """Apply a world-frame force [N] at a world point on a link for the next physics step."""
        p.applyExternalForce(
            body, link, list(force), list(position), p.WORLD_FRAME, physicsClientId=self.client
        )

    def release_joint(self, body: int, joint: int) -> None:
        p.setJointMotorControl2(
            body, joint, p.VELOCITY_CONTROL, force=0.0, physicsClientId=self.client
        )

    def joint_position(self, body: int, joint: int) -> tuple[float, float]:
        s = self.joint_states_raw(body, (joint,))[0]
        return float(s[0]), float(s[1])

    def enable_ft_sensor(self, body: int, joint: int) -> None:
        p.enableJointForceTorqueSensor(body, joint, True, physicsClientId=self.client)

    def joint_reaction_wrench(self, body: int, joint: int) -> np.ndarray:
        """(6,) reaction force/torque of a joint with the F/T sensor enabled (joint frame)."""
        return np.array(self.joint_states_raw(body, (joint,))[0][2])

    def inverse_dynamics(self, body: int, q, qd, qdd) -> np.ndarray:
        return np.asarray(
            p.calculateInverseDynamics(
                body, _floats(q), _floats(qd), _floats(qdd), physicsClientId=self.client
            )
        )

    def mass_matrix(self, body: int, q) -> np.ndarray:
        return np.asarray(p.calculateMassMatrix(body, _floats(q), physicsClientId=self.client))

    def jacobian(self, body: int, link: int, q, local_point=(0, 0, 0)) -> np.ndarray:
        """(6, n_dof) geometric Jacobian (linear; angular) of ``local_point`` on ``link``."""
        zeros = [0.0] * len(q)
        lin, ang = p.calculateJacobian(
            body, link, list(local_point), _floats(q), zeros, zeros, physicsClientId=self.client
        )
        return np.array(lin + ang)  # the rows of both, stacked

    def link_pose(self, body: int, link: int, velocity: bool = False):
        """World pose of a link's URDF frame: (pos (3,), quat xyzw (4,)[, lin vel, ang vel])."""
        s = self.link_state_raw(body, link, velocity)
        if velocity:
            return np.asarray(s[4]), np.asarray(s[5]), np.asarray(s[6]), np.asarray(s[7])
        return np.asarray(s[4]), np.asarray(s[5])

    def inverse_kinematics(
        self, body: int, link: int, position, orientation, rest_poses, iterations: int = 50
    ):
        return np.asarray(
            p.calculateInverseKinematics(
                body,
                link,
                list(position),
                list(orientation),
                restPoses=list(rest_poses),
                maxNumIterations=iterations,
                residualThreshold=1e-5,
                physicsClientId=self.client,
            )
        )

    # ------------------------------------------------------------------ contacts

    def contacts(
        self, body_a: int, body_b: int, link_a: int | None = None, link_b: int | None = None
    ) -> list[tuple]:
        kwargs = {}
        if link_a is not None:
            kwargs["linkIndexA"] = link_a
        if link_b is not None:
            kwargs["linkIndexB"] = link_b
        return p.getContactPoints(bodyA=body_a, bodyB=body_b, physicsClientId=self.client, **kwargs)

    @staticmethod
    def contact_normal_force(contact: tuple) -> float:
        return float(contact[9])

    # ------------------------------------------------------------------ math helpers

    @staticmethod
    def quat_to_matrix(quat) -> np.ndarray:
        return np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)

    @staticmethod
    def euler_to_quat(euler) -> np.ndarray:
        return np.asarray(p.getQuaternionFromEuler(euler))

    # ------------------------------------------------------------------ rendering

    def render(
        self,
        eye,
        target,
        up,
        fov_deg: float,
        width: int,
        height: int,
        near: float,
        far: float,
        depth: bool = False,
        light_direction=(0.4, -0.6, 1.0),
        light_color=(1.0, 1.0, 1.0),
        light_ambient: float = 0.6,
        light_diffuse: float = 0.5,
    ) -> CameraImage:
        """Render one camera with shadows off (rendering dominates step time)."""
        view = p.computeViewMatrix(eye, target, up, physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(
            fov_deg, width / height, near, far, physicsClientId=self.client
        )
        flags = p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, depth_buf, _ = p.getCameraImage(
            width,
            height,
            viewMatrix=view,
            projectionMatrix=proj,
            renderer=self._renderer,
            shadow=0,
            lightDirection=list(light_direction),
            lightColor=list(light_color),
            lightAmbientCoeff=light_ambient,
            lightDiffuseCoeff=light_diffuse,
            lightSpecularCoeff=0.05,
            flags=flags,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
        depth_m = None
        if depth:
            zbuf = np.asarray(depth_buf, dtype=np.float32).reshape(height, width)
            depth_m = (far * near / (far - (far - near) * zbuf)).astype(np.float32)
        return CameraImage(
            rgb=np.ascontiguousarray(rgb),
            depth=depth_m,
            view=np.asarray(view, dtype=np.float64).reshape(4, 4, order="F"),
            proj=np.asarray(proj, dtype=np.float64).reshape(4, 4, order="F"),
        )

    # ------------------------------------------------------------------ visual queries (appended)

    def visual_rgba(self, body: int, link: int = -1) -> np.ndarray:
        """(4,) current RGBA colour of the first visual shape of a body link."""
        for shape in p.getVisualShapeData(body, physicsClientId=self.client):
            if shape[1] == link:
                return np.asarray(shape[7], dtype=float)
        raise ValueError(f"body {body} has no visual shape on link {link}")
