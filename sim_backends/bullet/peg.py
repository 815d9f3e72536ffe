"""Peg-in-hole rig (seed 000, Figs. 4-6; DESIGN.md "The rigs") simulated in pybullet.

The paper: peg 30 mm long, 6 mm diameter; chamferless hole 6.35 mm (clearance 0.175 mm); a Zebra Zero
arm whose PD servo follows a 5-DOF position command (x, y, z, theta1, theta2) each step; a wrist 6-axis
force sensor with "considerable sensor noise, especially in recording moments"; joint encoders whose
sensed position barely changes (< 0.025 mm) while the peg itself moves 2-3 mm under a 0.12 kgf load
(gear backlash and compliance), so the sensed position is uncertain by "10 to 50 times the clearance".

Model (one pybullet client per instance, DIRECT unless ``gui``, ``physicsClientId`` everywhere):

* **Scale x10 (lengths only).** Every length in the pybullet world is 10 times the paper's: peg
  radius 30 mm, length 300 mm, hole inscribed radius 31.75 mm, clearance 1.75 mm. Why: bullet's
  contact and penetration tolerances (collision margins of ~1 mm order, the default contact
  breaking threshold of 20 mm, allowed penetration of a few 0.1 mm at the default ERP) are of the
  order of the real 0.175 mm clearance, so at scale 1 the peg jams or slips through the wall
  depending on solver noise rather than geometry. Forces are *not* scaled (N are N), moments are
  reported at paper scale (sim moment / 10, the lever arms being 10 times longer), and all sensed
  and reported lengths are paper millimetres (sim metres * 1000 / 10).
* **Square section (deviation).** The peg is a 6 x 6 mm (paper) square bar, 30 mm long, and the hole
  a chamferless 6.35 x 6.35 mm square bore, so the clearance is the paper's 0.175 mm per side along x
  and y. Why: pybullet has no concave primitives, and a cylindrical peg in a polygonal bore of boxes
  (tried first: 16 sides) penetrated the walls by ~0.2-0.5 mm (paper scale), i.e. more than the
  clearance, with GJK/EPA cylinder-box contacts; bullet's box-box collider does not.
* **Hole**: a fixed compound of four wall boxes around the bore, 28 mm (paper) deep, and a floor;
  the flat top faces at z = 0 are the surface the peg slides on.
* **Peg**: a box body, 100 g, no gravity (the sensor is tared and the servo holds the peg, so the
  weight would only offset Fz), lateral friction 0.3 with the hole; yaw held at 0 by the servo.
* **Compliant 5-DOF end effector**: the commanded pose is a frame at the peg's tip (x, y, z, tilt
  theta1 about x, theta2 about y, yaw held at 0). The arm is stiff and its encoders report this
  commanded frame; the peg hangs on it through a spring-damper (backlash and gear compliance):
  lateral 0.47 N/mm (2.5 mm under 0.12 kgf, the paper's measurement), axial 4.7 N/mm, rotational
  2 N m/rad (paper scale; 0.2 let an edge contact flip the peg over), damped at zeta ~ 0.7, applied
  at the peg's centre every physics step (1/480 s, 50 solver iterations, peg 100 g).
* **Wrist 6-axis force/moment sensor**: the spring-damper's wrench on the peg, with the sign of the
  load the peg puts on the wrist (contact pushing the peg up reads Fz > 0), forces in N, moments in
  N m about the peg's centre at paper scale, plus white noise (0.05 N, 0.002 N m).
* **Sensed position** (X, Y, Z mm, theta1, theta2 deg): the encoder frame = the commanded tip frame
  plus a per-trial lateral backlash offset (uniform in a disk of ``bias_mm``) plus encoder noise.
  The true peg differs from it by the offset plus the compliant deflection under load; with the
  defaults this uncertainty reaches 10-50x the clearance in contact (tests measure it).
* **Step** = one control period of ``period_s`` = 50 ms (the paper does not give it): 24 physics
  steps of 1/480 s with the command held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.tasks.peg import SUCCESS_DEPTH_MM

SCALE = 10.0  # sim length / paper length
PEG_RADIUS_MM = 3.0  # half of the 6 mm section
PEG_LENGTH_MM = 30.0
HOLE_RADIUS_MM = 3.175  # half of the 6.35 mm bore
CLEARANCE_MM = HOLE_RADIUS_MM - PEG_RADIUS_MM  # 0.175 mm
HOLE_DEPTH_MM = 28.0  # deeper than the 25 mm of success, with a floor
HOLE_SIDES = 4  # a square bore: box walls only (see the module docstring)
WALL_THICKNESS_MM = 10.0
PEG_MASS_KG = 0.1
FRICTION = 0.3
PHYSICS_DT_S = 1.0 / 480.0
N_SENSED = 11
N_COMMAND = 5
SENSED_NAMES = (
    "X_mm",
    "Y_mm",
    "Z_mm",
    "theta1_deg",
    "theta2_deg",
    "Fx_N",
    "Fy_N",
    "Fz_N",
    "Mx_Nm",
    "My_Nm",
    "Mz_Nm",
)
COMMAND_NAMES = ("x_mm", "y_mm", "z_mm", "theta1_deg", "theta2_deg")


def _mm(x_mm: float) -> float:
    """Paper millimetres to sim metres."""
    return x_mm * SCALE / 1000.0


@dataclass(frozen=True)
class PegWorldConfig:
    """Physical, sensor and start parameters (paper scale: mm, deg, N, N m; s).

    Attributes:
        period_s: control period (one step), held command.
        k_lateral_n_per_mm, k_axial_n_per_mm: translational compliance of the peg on the wrist.
        k_rot_nm_per_rad: rotational compliance (paper-scale N m per rad).
        zeta: damping ratio of the spring-dampers.
        force_sigma_n, moment_sigma_nm: white noise of the force/moment sensor.
        position_sigma_mm, angle_sigma_deg: encoder noise of the sensed pose.
        bias_mm: per-trial lateral backlash offset of the sensed position, uniform in a disk.
        init_lateral_mm: initial tip offset from the hole axis, uniform in a disk.
        init_height_mm: (low, high) initial tip height above the surface.
        init_tilt_deg: initial tilts uniform in +-this.
        limits_mm, tilt_limit_deg: workspace clamp of the commanded tip frame (|x|,|y| <= limits[0],
            limits[1] <= z <= limits[2]).
    """

    period_s: float = 0.05
    k_lateral_n_per_mm: float = 0.47
    k_axial_n_per_mm: float = 4.7
    k_rot_nm_per_rad: float = 2.0
    zeta: float = 0.7
    force_sigma_n: float = 0.05
    moment_sigma_nm: float = 0.002
    position_sigma_mm: float = 0.01
    angle_sigma_deg: float = 0.01
    bias_mm: float = 0.5
    init_lateral_mm: float = 1.0
    init_height_mm: tuple[float, float] = (1.0, 4.0)
    init_tilt_deg: float = 2.0
    limits_mm: tuple[float, float, float] = (10.0, -30.0, 15.0)
    tilt_limit_deg: float = 10.0


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a unit (x, y, z, w) quaternion, shortest way."""
    if q[3] < 0.0:
        q = -q
    s = float(np.linalg.norm(q[:3]))
    if s < 1e-12:
        return 2.0 * q[:3]
    return q[:3] / s * 2.0 * math.atan2(s, q[3])


class PegWorld:
    """The peg-in-hole world: reset a trial, step a 5-DOF command, sense 11 inputs.

    Args:
        config: physical, sensor and start parameters.
        seed: seed of the start, backlash and noise generator.
        gui: open a pybullet GUI instead of DIRECT.

    Raises:
        RuntimeError: if pybullet cannot connect.
    """

    def __init__(
        self, config: PegWorldConfig | None = None, seed: int | None = None, gui: bool = False
    ) -> None:
        import pybullet as p  # heavy import, only when a world is built

        self._p = p
        self.config = config or PegWorldConfig()
        self.rng = np.random.default_rng(seed)
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet could not connect")
        cid = self.client
        p.setGravity(0.0, 0.0, 0.0, physicsClientId=cid)
        p.setTimeStep(PHYSICS_DT_S, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSolverIterations=50, physicsClientId=cid)
        self.substeps = max(1, round(self.config.period_s / PHYSICS_DT_S))
        self.hole = self._build_hole()
        r, half = _mm(PEG_RADIUS_MM), _mm(PEG_LENGTH_MM) / 2.0
        # A square-section peg (box): bullet's dedicated box-box collider resolves the 1.75 mm (sim)
        # clearance; cylinder-vs-box contacts (GJK/EPA) penetrated by ~the clearance in trials.
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[r, r, half], physicsClientId=cid)
        self.peg = p.createMultiBody(PEG_MASS_KG, col, basePosition=[0, 0, 1.0], physicsClientId=cid)
        for body in (self.peg, self.hole):
            p.changeDynamics(body, -1, lateralFriction=FRICTION, restitution=0.0, physicsClientId=cid)
        p.changeDynamics(self.peg, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
        inertia = p.getDynamicsInfo(self.peg, -1, physicsClientId=cid)[2]
        c = self.config
        # Sim gains: N per sim metre = (N/mm paper) * 1000 / SCALE; N m per rad scales with the lever (x10).
        self._k = np.array([c.k_lateral_n_per_mm, c.k_lateral_n_per_mm, c.k_axial_n_per_mm]) * 1000.0 / SCALE
        self._d = 2.0 * c.zeta * np.sqrt(self._k * PEG_MASS_KG)
        # Yaw (not commanded) is held 10 times stiffer than the tilts: friction must not spin the peg.
        self._kr = np.array([1.0, 1.0, 10.0]) * c.k_rot_nm_per_rad * SCALE
        self._dr = 2.0 * c.zeta * np.sqrt(self._kr * np.asarray(inertia))
        self.command = np.zeros(N_COMMAND)
        self.bias_mm = np.zeros(2)
        self.wrench = np.zeros(6)  # last true wrist load (N, paper-scale N m)
        self._closed = False

    def _build_hole(self) -> int:
        p, cid = self._p, self.client
        a = _mm(HOLE_RADIUS_MM)
        hw, hz = _mm(WALL_THICKNESS_MM) / 2.0, _mm(HOLE_DEPTH_MM) / 2.0
        half_len = a + 2 * hw  # the four walls overlap at the corners, outside the bore
        shapes, positions, orientations = [], [], []
        for i in range(HOLE_SIDES):
            phi = 0.5 * math.pi * i
            shapes.append(p.GEOM_BOX)
            positions.append([(a + hw) * math.cos(phi), (a + hw) * math.sin(phi), -hz])
            orientations.append(p.getQuaternionFromEuler([0.0, 0.0, phi]))
        floor = _mm(1.0)
        shapes.append(p.GEOM_BOX)
        positions.append([0.0, 0.0, -2 * hz - floor])
        orientations.append([0.0, 0.0, 0.0, 1.0])
        extents = [[hw, half_len, hz]] * HOLE_SIDES + [[a + 2 * hw, a + 2 * hw, floor]]
        col = p.createCollisionShapeArray(
            shapeTypes=shapes,
            halfExtents=extents,
            collisionFramePositions=positions,
            collisionFrameOrientations=orientations,
            physicsClientId=cid,
        )
        return p.createMultiBody(0.0, col, physicsClientId=cid)

    # ----------------------------------------------------------------------------------- kinematics
    def _target_frame(self, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre position (sim m) and orientation quaternion of the peg commanded by ``command``."""
        q = np.asarray(
            self._p.getQuaternionFromEuler([math.radians(command[3]), math.radians(command[4]), 0.0])
        )
        axis = np.asarray(self._p.getMatrixFromQuaternion(q)).reshape(3, 3)[:, 2]
        tip = np.array([_mm(command[0]), _mm(command[1]), _mm(command[2])])
        return tip + axis * _mm(PEG_LENGTH_MM) / 2.0, q

    def true_tip_mm(self) -> np.ndarray:
        """The peg tip's (bottom face centre) true position, paper mm, hole frame."""
        pos, q = self._p.getBasePositionAndOrientation(self.peg, physicsClientId=self.client)
        axis = np.asarray(self._p.getMatrixFromQuaternion(q)).reshape(3, 3)[:, 2]
        tip = np.asarray(pos) - axis * _mm(PEG_LENGTH_MM) / 2.0
        return tip * 1000.0 / SCALE

    def depth_mm(self) -> float:
        """True insertion depth of the tip below the surface (mm, paper scale; < 0 above it)."""
        return float(-self.true_tip_mm()[2])

    def inserted(self) -> bool:
        """True at the paper's success depth (25 mm)."""
        return self.depth_mm() >= SUCCESS_DEPTH_MM

    # -------------------------------------------------------------------------------------- control
    def clamp(self, command: np.ndarray) -> np.ndarray:
        """The command clipped to the workspace (mm, deg)."""
        c = self.config
        lo = np.array(
            [-c.limits_mm[0], -c.limits_mm[0], c.limits_mm[1], -c.tilt_limit_deg, -c.tilt_limit_deg]
        )
        hi = np.array([c.limits_mm[0], c.limits_mm[0], c.limits_mm[2], c.tilt_limit_deg, c.tilt_limit_deg])
        return np.clip(np.asarray(command, dtype=float), lo, hi)

    def reset(self, command: np.ndarray | None = None, bias_mm: np.ndarray | None = None) -> np.ndarray:
        """Start a trial: peg at rest on the (random unless given) commanded pose; returns the sensed 11.

        Args:
            command: initial tip frame (x, y, z mm, theta1, theta2 deg); None draws the paper's random
                start (lateral offset in a disk, height above the surface, small tilts).
            bias_mm: lateral backlash offset of the sensed position; None draws it.
        """
        c, rng = self.config, self.rng
        if command is None:
            rho = c.init_lateral_mm * math.sqrt(rng.uniform())
            phi = rng.uniform(0.0, 2.0 * math.pi)
            command = np.array(
                [
                    rho * math.cos(phi),
                    rho * math.sin(phi),
                    rng.uniform(*c.init_height_mm),
                    rng.uniform(-c.init_tilt_deg, c.init_tilt_deg),
                    rng.uniform(-c.init_tilt_deg, c.init_tilt_deg),
                ]
            )
        if bias_mm is None:
            rho = c.bias_mm * math.sqrt(rng.uniform())
            phi = rng.uniform(0.0, 2.0 * math.pi)
            bias_mm = np.array([rho * math.cos(phi), rho * math.sin(phi)])
        self.bias_mm = np.asarray(bias_mm, dtype=float).reshape(2)
        self.command = self.clamp(command)
        pos, q = self._target_frame(self.command)
        p = self._p
        p.resetBasePositionAndOrientation(self.peg, pos.tolist(), q.tolist(), physicsClientId=self.client)
        p.resetBaseVelocity(self.peg, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.wrench = np.zeros(6)
        return self.sense()

    def step(self, command: np.ndarray) -> np.ndarray:
        """Hold ``command`` (clamped) for one control period; returns the sensed 11 inputs."""
        p, cid = self._p, self.client
        self.command = self.clamp(command)
        target_pos, target_q = self._target_frame(self.command)
        wrench = np.zeros(6)
        for _ in range(self.substeps):
            pos, q = p.getBasePositionAndOrientation(self.peg, physicsClientId=cid)
            v, w = p.getBaseVelocity(self.peg, physicsClientId=cid)
            force = self._k * (target_pos - np.asarray(pos)) - self._d * np.asarray(v)
            q_inv = np.array([-q[0], -q[1], -q[2], q[3]])
            err = _rotvec(_quat_mul(target_q, q_inv))
            torque = self._kr * err - self._dr * np.asarray(w)
            p.applyExternalForce(self.peg, -1, force.tolist(), pos, p.WORLD_FRAME, physicsClientId=cid)
            p.applyExternalTorque(self.peg, -1, torque.tolist(), p.WORLD_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            wrench = np.concatenate([force, torque])
        # The sensor reads the load on the wrist: minus the wrench the wrist puts on the peg.
        self.wrench = -wrench * np.array([1, 1, 1, 1 / SCALE, 1 / SCALE, 1 / SCALE])
        return self.sense()

    def sense(self) -> np.ndarray:
        """The 11 sensed inputs: encoder frame (X, Y, Z mm, theta1, theta2 deg) and noisy wrench (N, N m)."""
        c, rng = self.config, self.rng
        pose = self.command.copy()
        pose[:2] += self.bias_mm
        pose[:3] += rng.normal(0.0, c.position_sigma_mm, 3)
        pose[3:] += rng.normal(0.0, c.angle_sigma_deg, 2)
        noise = np.concatenate([rng.normal(0.0, c.force_sigma_n, 3), rng.normal(0.0, c.moment_sigma_nm, 3)])
        return np.concatenate([pose, self.wrench + noise])

    def contact_force_n(self) -> float:
        """Sum of the contact normal forces between peg and hole now (N), for diagnostics."""
        pts = self._p.getContactPoints(self.peg, self.hole, physicsClientId=self.client)
        return float(sum(pt[9] for pt in pts))

    def position_uncertainty_mm(self) -> float:
        """Lateral distance between the noise-free sensed tip and the true tip (mm)."""
        sensed = self.command[:2] + self.bias_mm
        return float(np.linalg.norm(sensed - self.true_tip_mm()[:2]))

    def info(self) -> dict[str, Any]:
        """Diagnostics of the current state (true tip, depth, wrench, uncertainty)."""
        return {
            "true_tip_mm": self.true_tip_mm().tolist(),
            "depth_mm": self.depth_mm(),
            "wrench": self.wrench.tolist(),
            "position_uncertainty_mm": self.position_uncertainty_mm(),
        }

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if not self._closed:
            self._closed = True
            self._p.disconnect(physicsClientId=self.client)

    def __enter__(self) -> PegWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
