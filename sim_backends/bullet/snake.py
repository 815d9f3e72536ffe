"""The PIKo wheeled snake robot (seed 002; DESIGN.md "The rigs") simulated in pybullet.

Model (one pybullet client per instance, DIRECT unless ``gui``), loaded from a generated URDF:

* **Modules**: five boxes ``MODULE_LENGTH_M`` x ``MODULE_WIDTH_M`` x ``MODULE_HEIGHT_M``, 1.252 kg
  each, their centres ``PITCH_M`` = 0.150 m apart, which is also the distance between neighbouring
  joint axes. The box is shorter than the pitch so that a joint can bend to +-75 deg without the
  boxes overlapping (pybullet does not collide parent and child links, but the gap keeps the
  geometry honest). Module 0 is the **tail** (the URDF base); module 4 is the **head** (the thesis'
  "first module").
* **Joints**: between modules k and k+1 a 2-DOF joint made of two revolute joints at the same point,
  pitch (axis -y, so a positive angle lifts the next module) then yaw (axis +z), with a tiny massless-
  like link between them. Limits +-75 deg, 11.5 Nm, 28 deg/s: pybullet's POSITION_CONTROL motor with
  ``force`` = the torque limit and ``maxVelocity`` = the speed limit, plus URDF joint limits.
* **Wheels**: PIKo's passive wheels roll along the module axis and resist sideways motion; modelled as
  anisotropic Coulomb friction (low along the module's x axis, normal sideways) rather than wheel
  links, which would add 10+ bodies and slow the learning runs for no difference in a head lift.
* **Ground**: a static plane at z = 0; gravity -9.81 m/s^2; the robot starts straight on the ground.

Sensors: the joint angles (rad) and the head's position (its centre of mass, m); ``head_height_m`` is
the head centre's height above the ground (``MODULE_HEIGHT_M`` / 2 when lying flat).
"""

from __future__ import annotations

import math
import os
import tempfile
from typing import Any

import numpy as np

N_MODULES = 5
N_JOINTS = N_MODULES - 1  # 2-DOF joints
PITCH_M = 0.150  # between joint axes (DESIGN.md)
MODULE_MASS_KG = 1.252
MODULE_LENGTH_M = 0.110
MODULE_WIDTH_M = 0.080
MODULE_HEIGHT_M = 0.080
JOINT_LIMIT_RAD = math.radians(75.0)
MAX_TORQUE_NM = 11.5
MAX_SPEED_RAD_S = math.radians(28.0)
TINY_MASS_KG = 0.01  # the link between pitch and yaw: small, but not so small that the solver suffers
TINY_INERTIA = 1e-6  # kg m^2
WHEEL_FRICTION = 0.6  # sideways Coulomb coefficient of the wheel contact
ROLLING_FACTOR = 0.05  # along the module axis the friction is this fraction (a rolling passive wheel)
TIMESTEP_S = 1.0 / 240.0
GRAVITY_M_S2 = 9.81


def _box_inertia(mass: float, a: float, b: float, c: float) -> tuple[float, float, float]:
    """Principal moments (kg m^2) of a solid box with edge lengths a, b, c (m) along x, y, z."""
    return (mass * (b * b + c * c) / 12.0, mass * (a * a + c * c) / 12.0, mass * (a * a + b * b) / 12.0)


def piko_urdf() -> str:
    """The PIKo URDF text: tail module as base, then (pitch, yaw) joint pairs to the head."""
    ixx, iyy, izz = _box_inertia(MODULE_MASS_KG, MODULE_LENGTH_M, MODULE_WIDTH_M, MODULE_HEIGHT_M)
    lim = (
        f'<limit lower="{-JOINT_LIMIT_RAD:.6f}" upper="{JOINT_LIMIT_RAD:.6f}" '
        f'effort="{MAX_TORQUE_NM}" velocity="{MAX_SPEED_RAD_S:.6f}"/>'
    )
    box = f'<box size="{MODULE_LENGTH_M} {MODULE_WIDTH_M} {MODULE_HEIGHT_M}"/>'

    def module(name: str, cx: float) -> str:
        origin = f'<origin xyz="{cx} 0 0"/>'
        return (
            f'<link name="{name}"><inertial>{origin}<mass value="{MODULE_MASS_KG}"/>'
            f'<inertia ixx="{ixx:.8f}" iyy="{iyy:.8f}" izz="{izz:.8f}" ixy="0" ixz="0" iyz="0"/>'
            f"</inertial><visual>{origin}<geometry>{box}</geometry></visual>"
            f"<collision>{origin}<geometry>{box}</geometry></collision></link>"
        )

    parts = ['<?xml version="1.0"?><robot name="piko">', module("module_0", 0.0)]
    for k in range(N_JOINTS):
        # The tail's frame is its centre; every other module's frame is its rear joint axis.
        joint_x = PITCH_M / 2.0 if k == 0 else PITCH_M
        parts.append(
            f'<link name="pitch_link_{k}"><inertial><mass value="{TINY_MASS_KG}"/>'
            f'<inertia ixx="{TINY_INERTIA}" iyy="{TINY_INERTIA}" izz="{TINY_INERTIA}" '
            'ixy="0" ixz="0" iyz="0"/></inertial></link>'
        )
        parts.append(
            f'<joint name="pitch_{k}" type="revolute"><parent link="module_{k}"/>'
            f'<child link="pitch_link_{k}"/><origin xyz="{joint_x} 0 0"/><axis xyz="0 -1 0"/>{lim}</joint>'
        )
        parts.append(module(f"module_{k + 1}", PITCH_M / 2.0))
        parts.append(
            f'<joint name="yaw_{k}" type="revolute"><parent link="pitch_link_{k}"/>'
            f'<child link="module_{k + 1}"/><origin xyz="0 0 0"/><axis xyz="0 0 1"/>{lim}</joint>'
        )
    parts.append("</robot>")
    return "".join(parts)


class BulletSnake:
    """The PIKo snake in its own pybullet client, driven by joint-angle targets.

    Args:
        gui: open a GUI client instead of DIRECT (needs a display).
        timestep_s: physics step, s.

    Raises:
        RuntimeError: if pybullet cannot connect or load the model.

    Joint order everywhere: pitch_0..pitch_3 (tail to head), then yaw_0..yaw_3.
    """

    def __init__(self, *, gui: bool = False, timestep_s: float = TIMESTEP_S) -> None:
        import pybullet as p  # lazy: importing this module does not load pybullet

        self._p = p
        self.timestep_s = float(timestep_s)
        self._cid = p.connect(p.GUI if gui else p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("bullet snake: pybullet could not connect")
        try:
            self._build()
        except Exception:
            self.close()
            raise

    # -- world ----------------------------------------------------------------------------------
    def _build(self) -> None:
        p, cid = self._p, self._cid
        p.setGravity(0.0, 0.0, -GRAVITY_M_S2, physicsClientId=cid)
        p.setTimeStep(self.timestep_s, physicsClientId=cid)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        self.ground = p.createMultiBody(0.0, plane, physicsClientId=cid)
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="piko_")
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(piko_urdf())
            self.robot = p.loadURDF(
                path,
                basePosition=(0.0, 0.0, MODULE_HEIGHT_M / 2.0),
                flags=p.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=cid,
            )
        finally:
            os.unlink(path)
        names = {
            p.getJointInfo(self.robot, j, physicsClientId=cid)[1].decode(): j
            for j in range(p.getNumJoints(self.robot, physicsClientId=cid))
        }
        self.pitch_joints = [names[f"pitch_{k}"] for k in range(N_JOINTS)]
        self.yaw_joints = [names[f"yaw_{k}"] for k in range(N_JOINTS)]
        self.joints = self.pitch_joints + self.yaw_joints
        self.module_links = [-1, *self.yaw_joints]  # a link's index is its parent joint's index
        self.head_link = self.module_links[-1]
        for link in self.module_links:
            p.changeDynamics(
                self.robot,
                link,
                lateralFriction=WHEEL_FRICTION,
                anisotropicFriction=(ROLLING_FACTOR, 1.0, 1.0),  # x: along the module = wheel rolling
                restitution=0.0,
                physicsClientId=cid,
            )
        p.changeDynamics(self.ground, -1, lateralFriction=1.0, restitution=0.0, physicsClientId=cid)
        self._targets = np.zeros(2 * N_JOINTS)
        self._apply_targets()

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self._cid >= 0:
            if self._p.isConnected(physicsClientId=self._cid):
                self._p.disconnect(physicsClientId=self._cid)
            self._cid = -1

    def __enter__(self) -> BulletSnake:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def physics_client_id(self) -> int:
        """The pybullet client of this robot (-1 once closed)."""
        return self._cid

    def reset(self) -> None:
        """Back to the start: straight on the ground, at rest, all targets 0.

        The world is rebuilt rather than restored from a snapshot: ``restoreState`` leaves the
        solver's warm-start and contact caches behind, and the same actions then give slightly
        different motions (gymnasium's determinism check catches it).
        """
        self._p.resetSimulation(physicsClientId=self._cid)
        self._build()

    # -- actuation ------------------------------------------------------------------------------
    def set_targets(self, pitch_rad: np.ndarray, yaw_rad: np.ndarray | None = None) -> None:
        """Hold the joints at these angles (rad, clipped to +-75 deg) from now on; yaw defaults to 0.

        Raises:
            ValueError: for the wrong number of angles or a non-finite one.
        """
        pitch = np.asarray(pitch_rad, dtype=float).reshape(-1)
        yaw = np.zeros(N_JOINTS) if yaw_rad is None else np.asarray(yaw_rad, dtype=float).reshape(-1)
        if pitch.size != N_JOINTS or yaw.size != N_JOINTS:
            raise ValueError(f"need {N_JOINTS} pitch and {N_JOINTS} yaw angles")
        targets = np.concatenate([pitch, yaw])
        if not np.all(np.isfinite(targets)):
            raise ValueError(f"non-finite joint target {targets.tolist()}")
        self._targets = np.clip(targets, -JOINT_LIMIT_RAD, JOINT_LIMIT_RAD)
        self._apply_targets()

    def _apply_targets(self) -> None:
        p = self._p
        for j, target in zip(self.joints, self._targets, strict=True):
            # The servo: a position loop whose torque saturates at 11.5 Nm and speed at 28 deg/s.
            p.setJointMotorControl2(
                self.robot,
                j,
                p.POSITION_CONTROL,
                targetPosition=float(target),
                force=MAX_TORQUE_NM,
                maxVelocity=MAX_SPEED_RAD_S,
                physicsClientId=self._cid,
            )

    def step(self, duration_s: float) -> None:
        """Advance the physics by ``duration_s`` (rounded to whole steps, at least one)."""
        for _ in range(max(1, round(duration_s / self.timestep_s))):
            self._p.stepSimulation(physicsClientId=self._cid)

    # -- sensors --------------------------------------------------------------------------------
    def joint_angles(self) -> np.ndarray:
        """Measured angles (rad): pitch_0..3 then yaw_0..3."""
        states = self._p.getJointStates(self.robot, self.joints, physicsClientId=self._cid)
        return np.array([s[0] for s in states])

    def joint_rates(self) -> np.ndarray:
        """Measured rates (rad/s), same order as :meth:`joint_angles`."""
        states = self._p.getJointStates(self.robot, self.joints, physicsClientId=self._cid)
        return np.array([s[1] for s in states])

    def joint_torques(self) -> np.ndarray:
        """Motor torques applied in the last step (Nm), same order as :meth:`joint_angles`."""
        states = self._p.getJointStates(self.robot, self.joints, physicsClientId=self._cid)
        return np.array([s[3] for s in states])

    def module_positions(self) -> np.ndarray:
        """Centres of mass of the modules, tail first, shape (5, 3), m."""
        p, cid = self._p, self._cid
        out = [p.getBasePositionAndOrientation(self.robot, physicsClientId=cid)[0]]
        for link in self.module_links[1:]:
            out.append(
                p.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=cid)[0]
            )
        return np.array(out, dtype=float)

    def head_position(self) -> np.ndarray:
        """The head module's centre of mass (x, y, z), m."""
        state = self._p.getLinkState(
            self.robot, self.head_link, computeForwardKinematics=True, physicsClientId=self._cid
        )
        return np.array(state[0], dtype=float)

    def head_height_m(self) -> float:
        """Height of the head's centre above the ground, m."""
        return float(self.head_position()[2])

    def info(self) -> dict[str, Any]:
        """The documented build: masses (kg), limits (rad, Nm, rad/s) read back from pybullet."""
        p, cid = self._p, self._cid
        masses = [p.getDynamicsInfo(self.robot, link, physicsClientId=cid)[0] for link in self.module_links]
        limits = []
        for j in self.joints:
            ji = p.getJointInfo(self.robot, j, physicsClientId=cid)
            limits.append({"lower": ji[8], "upper": ji[9], "effort": ji[10], "velocity": ji[11]})
        return {"module_masses_kg": masses, "joint_limits": limits}
