"""The PIKo wheeled snake robot of seed 002 (the thesis' Table 2.1) simulated in pybullet.

Model (one pybullet client per instance, DIRECT unless ``gui``), loaded from a generated URDF:

* **Modules**: five rigid modules, 1.252 kg each, their centres ``PITCH_M`` = 0.150 m apart, which
  is also the distance between neighbouring joint axes; module 0 is the **tail** (the URDF base),
  module 4 the **head** (the thesis' "first module"). The cross-section is ``MODULE_WIDTH_M`` x
  ``MODULE_HEIGHT_M`` = 0.130 x 0.140 m, taken to include the wheels (PIKo has a pair of wheels
  under and a pair on top of every module, so the module stands on its outline); lying flat, the
  joint axes and the module centres are 0.070 m above the ground.
* **Module shape**: a 0.150 m pitch leaves no room for a full 0.140 m tall section to bend
  +-75 deg. Two neighbours bent by an angle theta about a joint axis touch on the plane that halves
  the bend, so a point of a module at distance d along its axis from the joint axis, and h from the
  axis across it (up/down for a pitch bend, sideways for a yaw bend), clears the neighbour at every
  bend up to 75 deg only if h <= d / tan(37.5 deg) = 1.303 d. A full-section box would have to end
  ``(MODULE_HEIGHT_M / 2) tan 37.5 deg`` = 0.0537 m from each joint axis: a box only 0.0426 m long.
  The module is therefore modelled as the largest convex solid of the 0.130 x 0.140 m section that
  clears a pure pitch or pure yaw bend of +-75 deg: the full section over the middle
  ``FULL_SECTION_LENGTH_M`` = 0.0426 m (where the wheels are), tapering towards both joints at the
  clearance slope (|y|, |z| <= 1.303 d, a four-sided frustum; the section is 0.130 x 0.130 m 0.0499 m
  from the joint, where the width stops limiting), and ending ``JOINT_GAP_M`` = 0.015 m from each
  joint axis (the joint's own hardware sits in the gap and is not a collision body), so a module is
  ``MODULE_LENGTH_M`` = 0.120 m long. Flat faces, as a convex hull in pybullet. A 0.110 m long box
  0.080 m high would overlap its neighbour above a 53 deg bend, a 0.140 m high one above 32 deg.
* **Self-collision**: modules two or more apart collide with each other (curled up at 4 x 75 deg the
  head would otherwise pass 25 mm into the tail); neighbours do not: their shapes touch exactly at a
  75 deg bend by construction, and a combined pitch and yaw bend can make the frusta meet, which
  the real joint's hardware would decide (the head lift keeps yaw at 0).
* **Mass and inertia**: the Table 2.1 mass, spread uniformly over the module's solid (a modelling
  choice: no mass breakdown of servos, battery and wheels is published), centre of mass at the
  module centre; the principal moments are integrated exactly over that solid
  (:func:`module_mass_properties`).
* **Joints**: between modules k and k+1 a 2-DOF joint made of two revolute joints at the same point,
  on the modules' centre line, pitch (axis -y, so a positive angle lifts the next module) then yaw
  (axis +z), with a tiny massless-like link between them. Limits +-75 deg, 11.5 Nm, 28 deg/s:
  pybullet's POSITION_CONTROL motor with ``force`` = the torque limit and ``maxVelocity`` = the speed
  limit, plus URDF joint limits.
* **Wheels**: PIKo's passive wheels roll along the module axis and resist sideways motion; modelled as
  anisotropic Coulomb friction (low along the module's x axis, normal sideways) rather than wheel
  links, which would add 10+ bodies and slow the learning runs for no difference in a head lift.
* **Ground**: a static plane at z = 0; gravity -9.81 m/s^2; the robot starts straight on the ground.

Where each parameter comes from:

=========================================  ============================================================
module mass 1.252 kg, pitch 0.150 m,        the thesis' Table 2.1 (the mass has no unit there; kg)
+-75 deg, 11.5 Nm, 28 deg/s, section
0.130 x 0.140 m
taper slope 1/tan 37.5 deg                  derived: no overlap of neighbours at a 75 deg bend
joint gap 0.015 m (module 0.120 m long)     modelling choice (the thesis gives no module length)
uniform density, inertia of the solid       modelling choice
wheel friction 0.6 sideways, 5 % along      datasheet-level estimate (rubber-like wheel on a hard
                                            floor; a free-rolling wheel)
collision margin 1 mm, inside the shape     modelling choice (pybullet's convex-hull margin; the hull
                                            is shrunk by it so the shape it collides as is the solid)
pitch-yaw link 0.01 kg, step 1/240 s        modelling choice (light enough not to matter, heavy
                                            enough for the solver; pybullet's default step)
=========================================  ============================================================

Sensors: the joint angles (rad) and the head's position (its centre of mass, m); ``head_height_m`` is
the head centre's height above the ground (``MODULE_HEIGHT_M`` / 2 = 0.070 m when lying flat).
"""

from __future__ import annotations

import itertools
import math
import os
import tempfile
from typing import Any

import numpy as np

N_MODULES = 5
N_JOINTS = N_MODULES - 1  # 2-DOF joints
PITCH_M = 0.150  # between joint axes (Table 2.1)
MODULE_MASS_KG = 1.252  # Table 2.1
MODULE_WIDTH_M = 0.130  # Table 2.1
MODULE_HEIGHT_M = 0.140  # Table 2.1
JOINT_LIMIT_RAD = math.radians(75.0)  # Table 2.1
MAX_TORQUE_NM = 11.5  # Table 2.1, max continuous joint torque
MAX_SPEED_RAD_S = math.radians(28.0)  # Table 2.1
JOINT_GAP_M = 0.015  # a module's end face from the joint axis (modelling choice, see the docstring)
TAPER_SLOPE = 1.0 / math.tan(JOINT_LIMIT_RAD / 2.0)  # half-extent per m from the joint axis: 1.303
MODULE_LENGTH_M = PITCH_M - 2.0 * JOINT_GAP_M  # 0.120 m
FULL_SECTION_LENGTH_M = PITCH_M - MODULE_HEIGHT_M / TAPER_SLOPE  # 0.0426 m: 2 x (H/2) tan 37.5 deg
COLLISION_MARGIN_M = 0.001  # pybullet's margin around a convex hull; the hull is shrunk by it
TINY_MASS_KG = 0.01  # the link between pitch and yaw: small, but not so small that the solver suffers
TINY_INERTIA = 1e-6  # kg m^2
WHEEL_FRICTION = 0.6  # sideways Coulomb coefficient of the wheel contact
ROLLING_FACTOR = 0.05  # along the module axis the friction is this fraction (a rolling passive wheel)
TIMESTEP_S = 1.0 / 240.0
GRAVITY_M_S2 = 9.81


def module_profile(inset_m: float = 0.0) -> list[tuple[float, float, float]]:
    """The module solid as stations along its axis, rear end to front end.

    Each station is (x m from the module centre, half-width m, half-height m); between stations the
    half-extents change linearly, so the solid is the loft of these rectangles (flat faces, convex).
    Half-extents are min(section / 2, slope x d) - inset, d the distance from the nearer joint axis,
    from ``JOINT_GAP_M`` + inset to the centre.

    Args:
        inset_m: move every face of the solid inwards by this much, m (>= 0), for a collision shape
            that pybullet's margin grows back to the solid.

    Raises:
        ValueError: for a negative inset, or if the constants leave no solid (a gap beyond the point
            where the full section starts, or an inset that eats the module).
    """
    if inset_m < 0.0:
        raise ValueError(f"inset must be >= 0, got {inset_m}")
    k, r = TAPER_SLOPE, inset_m
    # The taper face |h| = k d moved inwards by r along its normal is |h| = k d - r sqrt(1 + k^2).
    taper_r = r * math.hypot(1.0, k)
    d_end = JOINT_GAP_M + r
    d_width = (MODULE_WIDTH_M / 2.0 - r + taper_r) / k  # where the taper reaches the full width
    d_height = (MODULE_HEIGHT_M / 2.0 - r + taper_r) / k  # ... and the full height
    if not d_end < d_width <= d_height < PITCH_M / 2.0:
        raise ValueError(
            f"no module solid: end {d_end:.4f} m, full width {d_width:.4f} m, full height "
            f"{d_height:.4f} m from the joint, half pitch {PITCH_M / 2.0:.4f} m"
        )

    def half(d: float) -> tuple[float, float]:
        taper = k * d - taper_r
        return min(MODULE_WIDTH_M / 2.0 - r, taper), min(MODULE_HEIGHT_M / 2.0 - r, taper)

    rear = [(d - PITCH_M / 2.0, *half(d)) for d in (d_end, d_width, d_height)]
    return rear + [(-x, hw, hh) for x, hw, hh in reversed(rear)]


def module_vertices(inset_m: float = 0.0) -> np.ndarray:
    """Corners of the module solid about its centre, shape (24, 3), m (see :func:`module_profile`)."""
    return np.array(
        [(x, sy * hw, sz * hh) for x, hw, hh in module_profile(inset_m) for sy, sz in _CORNERS], dtype=float
    )


_CORNERS = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))  # a station's corners, counter-clockwise


def module_obj(inset_m: float = 0.0) -> str:
    """The module solid as Wavefront OBJ text (outward-facing quads), m."""
    verts = module_vertices(inset_m)
    n = len(verts) // 4
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in verts]
    for i in range(n - 1):  # side faces between consecutive stations
        for j in range(4):
            a0, a1 = 4 * i + j + 1, 4 * i + (j + 1) % 4 + 1
            lines.append(f"f {a0} {a0 + 4} {a1 + 4} {a1}")
    lines.append("f 1 4 3 2")  # rear end face (normal -x)
    last = 4 * (n - 1)
    lines.append(f"f {last + 1} {last + 2} {last + 3} {last + 4}")  # front end face (normal +x)
    return "\n".join(lines) + "\n"


def module_mass_properties() -> tuple[float, tuple[float, float, float]]:
    """Volume (m^3) and principal moments about the centre (kg m^2) of the module solid, mass 1.252 kg.

    Uniform density; integrated slab by slab along the axis: a slab at x of width a and height b
    contributes rho a b (a^2 + b^2) / 12 to Ixx, rho a b (b^2 / 12 + x^2) to Iyy and
    rho a b (a^2 / 12 + x^2) to Izz per unit length. a and b are linear between stations, so every
    integrand is a polynomial of degree 4 there and a 3-point Gauss-Legendre rule is exact.
    """
    nodes, weights = np.polynomial.legendre.leggauss(3)
    prof = module_profile()
    vol, ixx, iyy, izz = 0.0, 0.0, 0.0, 0.0
    for (x0, w0, h0), (x1, w1, h1) in itertools.pairwise(prof):
        half_len = (x1 - x0) / 2.0
        for t, wt in zip(nodes, weights, strict=True):
            f = (t + 1.0) / 2.0
            x = x0 + f * (x1 - x0)
            a, b = 2.0 * (w0 + f * (w1 - w0)), 2.0 * (h0 + f * (h1 - h0))
            dv = wt * half_len * a * b
            vol += dv
            ixx += dv * (a * a + b * b) / 12.0
            iyy += dv * (b * b / 12.0 + x * x)
            izz += dv * (a * a / 12.0 + x * x)
    rho = MODULE_MASS_KG / vol
    return vol, (rho * ixx, rho * iyy, rho * izz)


def piko_urdf(mesh_path: str) -> str:
    """The PIKo URDF text: tail module as base, then (pitch, yaw) joint pairs to the head.

    Args:
        mesh_path: the OBJ file of the module's collision and visual shape (:func:`module_obj`).
    """
    _, (ixx, iyy, izz) = module_mass_properties()
    lim = (
        f'<limit lower="{-JOINT_LIMIT_RAD:.6f}" upper="{JOINT_LIMIT_RAD:.6f}" '
        f'effort="{MAX_TORQUE_NM}" velocity="{MAX_SPEED_RAD_S:.6f}"/>'
    )
    shape = f'<mesh filename="{mesh_path}"/>'

    def module(name: str, cx: float) -> str:
        origin = f'<origin xyz="{cx} 0 0"/>'
        return (
            f'<link name="{name}"><inertial>{origin}<mass value="{MODULE_MASS_KG}"/>'
            f'<inertia ixx="{ixx:.8f}" iyy="{iyy:.8f}" izz="{izz:.8f}" ixy="0" ixz="0" iyz="0"/>'
            f"</inertial><visual>{origin}<geometry>{shape}</geometry></visual>"
            f"<collision>{origin}<geometry>{shape}</geometry></collision></link>"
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


# Built once: the collision hull is the solid shrunk by the margin pybullet grows it by again.
_MODULE_OBJ = module_obj(COLLISION_MARGIN_M)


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
        with tempfile.TemporaryDirectory(prefix="piko_") as tmp:
            mesh = os.path.join(tmp, "module.obj")
            with open(mesh, "w") as fh:
                fh.write(_MODULE_OBJ)
            path = os.path.join(tmp, "piko.urdf")
            with open(path, "w") as fh:
                fh.write(piko_urdf(mesh))
            self.robot = p.loadURDF(
                path,
                basePosition=(0.0, 0.0, MODULE_HEIGHT_M / 2.0),
                flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION,
                physicsClientId=cid,
            )
        names = {
            p.getJointInfo(self.robot, j, physicsClientId=cid)[1].decode(): j
            for j in range(p.getNumJoints(self.robot, physicsClientId=cid))
        }
        self.pitch_joints = [names[f"pitch_{k}"] for k in range(N_JOINTS)]
        self.yaw_joints = [names[f"yaw_{k}"] for k in range(N_JOINTS)]
        self.joints = self.pitch_joints + self.yaw_joints
        self.module_links = [-1, *self.yaw_joints]  # a link's index is its parent joint's index
        self.head_link = self.module_links[-1]
        for a, b in itertools.pairwise(self.module_links):
            # Neighbours touch at a 75 deg bend by construction: contact there would fight the joint.
            p.setCollisionFilterPair(self.robot, self.robot, a, b, 0, physicsClientId=cid)
        for link in self.module_links:
            p.changeDynamics(
                self.robot,
                link,
                lateralFriction=WHEEL_FRICTION,
                anisotropicFriction=(ROLLING_FACTOR, 1.0, 1.0),  # x: along the module = wheel rolling
                restitution=0.0,
                # Fixed here, not left to pybullet's default: the hull is shrunk by exactly this.
                collisionMargin=COLLISION_MARGIN_M,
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
