"""Peg-in-hole rig (seed 000, Figs. 4-6) simulated in pybullet.

The paper: peg 30 mm long, 6 mm diameter; chamferless hole 6.35 mm (clearance 0.175 mm); a Zebra
Zero arm whose PD servo follows a 5-DOF position command (x, y, z, theta1, theta2) each step; a
wrist 6-axis force sensor with "considerable sensor noise, especially in recording moments"; joint
encoders whose sensed position barely changes (< 0.025 mm) while the peg itself moves 2-3 mm under a
0.12 kgf load (gear backlash and compliance), so that the positional uncertainty is "of the order of
10 to 50 times the clearance".

Model (one pybullet client per instance, DIRECT unless ``gui``, ``physicsClientId`` everywhere).
Every parameter and the criterion that fixed it, before any learning run, is in
:class:`PegWorldConfig`; the structure:

* **Scale x10 (lengths only).** Every length in the pybullet world is 10 times the paper's (peg
  60 x 60 x 300 mm, clearance 1.75 mm); forces are not scaled (N are N), moments are reported at
  paper scale (sim moment / 10), all sensed and reported lengths are paper millimetres. Why:
  bullet's contact tolerances are absolute lengths (the contact breaking threshold, the slop below
  which penetration is not corrected), and at scale 1 they are the size of the clearance. With
  unscaled forces and masses a scaled world is the paper-scale world with every inertia 10 times
  larger (a = F / m in sim metres is 10 times the paper-scale acceleration); the peg's effective
  mass is therefore 10 x ``peg_mass_kg``.
* **Square section (deviation).** The peg is a 6 x 6 mm (paper) square bar and the hole a 6.35 x
  6.35 mm chamferless square bore, so the clearance is the paper's 0.175 mm per side. Why: bullet
  has no concave shapes and a cylinder in a polygonal bore made of boxes goes through GJK/EPA,
  whose contacts penetrated by more than the clearance; box against box uses bullet's exact
  box-box collider.
* **Hole**: a static compound of four wall boxes around the bore (``HOLE_DEPTH_MM`` deep) and a
  floor; their flat top faces at z = 0 are the surface the peg lands and slides on.
* **Peg**: a box body, no gravity (the wrist sensor is tared, and the servo holds the peg),
  friction ``friction`` with the hole, yaw held at 0 by the wrist.
* **Arm**: the 5-DOF tip frame (x, y, z, theta1 about x, theta2 about y) of a position-servoed arm.
  Each physics step it moves toward the commanded frame at most ``arm_speed_mm_s`` and
  ``arm_rate_deg_s`` (a PD servo's tracking, "resulting in some motion of the peg"), and it is
  force limited: where the wrist spring would need more than ``arm_force_limit_n`` (or
  ``arm_moment_limit_nm``) the arm stalls and is back-driven, so the load on the peg is bounded
  as on a real arm.
* **Compliant wrist (backlash and gear compliance)**: the peg hangs on the arm's tip frame through a
  spring-damper applied at the peg's centre every physics step, and a per-trial lateral offset
  (``backlash_mm``): the position in the backlash the gears happen to sit at, which the encoders
  cannot see. The force the peg feels is the spring's, so wedging and jamming come from the
  contact geometry (a tilted peg touching the bore at two points), never from a script.
* **Wrist 6-axis force/moment sensor**: the spring-damper's wrench on the peg with the sign of the
  load the peg puts on the wrist (contact pushing the peg up reads Fz > 0), forces in N, moments in
  N m about the peg's centre at paper scale, plus white noise.
* **Sensed position** (X, Y, Z mm, theta1, theta2 deg): the arm's tip frame as its encoders report
  it, i.e. shifted by the per-trial offset, plus encoder noise. The true peg differs from it by the
  offset and by the compliant deflection under load; the hole frame is the robot's nominal hole.
* **Step** = one control period of ``period_s`` = 50 ms (the paper does not give it), command held,
  ``period_s / physics_dt_s`` physics steps. A step that starts at rest (the last one moved nothing
  by more than the ``SETTLED_*`` amounts) under the same command as the last is not re-simulated:
  it would end where it starts; only the sensors are read anew (a jammed peg costs nothing).
* **Contact accuracy**: the deepest interpenetration of peg and hole seen in any physics step is
  tracked (:attr:`PegWorld.max_penetration_mm`, paper mm) so experiments can show that a wall
  stopped the peg; with the defaults it stays below 10 % of the clearance under hard pushes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_backends.tasks.peg import succeeded

SCALE = 10.0  # sim length / paper length
PEG_RADIUS_MM = 3.0  # half of the 6 mm section
PEG_LENGTH_MM = 30.0
HOLE_RADIUS_MM = 3.175  # half of the 6.35 mm bore
CLEARANCE_MM = HOLE_RADIUS_MM - PEG_RADIUS_MM  # 0.175 mm
HOLE_DEPTH_MM = 30.0  # deeper than the 25 mm of success, with a floor
WALL_THICKNESS_MM = 20.0  # flat surface around the bore: wider than the workspace clamp
# A step that moved the arm less than this (paper mm), the peg less than this (sim m) and turned it
# less than this (quaternion components) ended at rest: 1e-7 m is 1e-5 paper mm, the numerical creep
# of a peg jammed under load, 10^4 times below the clearance.
SETTLED_ARM_MM = 1e-5
SETTLED_POSITION_M = 1e-7
SETTLED_QUATERNION = 1e-6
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
    """Physical, sensor and start parameters (paper scale: mm, deg, N, N m; s), with their sources.

    Fixed before any learning run, from the paper, datasheet-level estimates of a small arm, or the
    simulation's own accuracy (the criterion is given for each):

    Attributes:
        period_s: control period (one step), held command. Not in the paper; 50 ms, the ball
            balancer's period in the same paper.
        physics_dt_s: pybullet step. Accuracy: the largest step at which the deepest penetration
            under hard pushes stays below 10 % of the clearance (0.0175 mm). Measured over 40
            trials of wiggled pushes at the force limit: 0.011 mm at 1/2000 s, 0.020 mm at
            1/1500 s and 1/1000 s (the tests hold the bound).
        solver_iterations: pybullet constraint-solver iterations per step (150 or 300 changed the
            penetration by less than 1 %).
        arm_speed_mm_s, arm_rate_deg_s: how fast the arm's servo moves its tip frame toward the
            command (20 mm/s, 20 deg/s: a cautious fine-motion speed of a small arm; a 25 mm
            insertion takes at least 25 steps).
        arm_force_limit_n, arm_moment_limit_nm: the load the arm can put on the peg before its
            servo saturates and is back-driven: 10 N (~1 kgf, a small desktop arm's payload, a
            datasheet-level estimate; twice the paper's 0.5 kgf force-penalty threshold) and
            0.3 N m (that force at the peg's 30 mm length). Accuracy agrees: a peg wedged at 20 N
            penetrated by 0.03 mm, 17 % of the clearance.
        k_lateral_n_per_mm: lateral wrist compliance; the paper's measurement: the peg moved 2-3 mm
            under 0.12 kgf (1.18 N), i.e. 0.47 N/mm at 2.5 mm.
        k_axial_n_per_mm: axial compliance, 10 x stiffer than lateral (an estimate: an arm is
            stiffer along the wrist axis than across it).
        k_rot_nm_per_rad: rotational wrist compliance. An estimate: the same 2-3 mm at the tip under
            0.12 kgf if it were taken up as rotation over a ~100 mm wrist gives ~1-2 N m/rad.
        zeta: damping ratio of the spring-dampers (a well-damped servo).
        peg_mass_kg: mass of the sim body: effective paper-scale mass 10 times this (see SCALE),
            3 kg, the reflected inertia of a small arm at its wrist (an estimate; a 1 kg effective
            mass penetrated by 0.015-0.017 mm, too close to the bound).
        friction: Coulomb coefficient peg-hole, 0.3 (dry steel on aluminium is 0.3-0.6; the lower
            end, which makes sliding over the surface possible as in the paper's Fig. 8).
        force_sigma_n, moment_sigma_nm: white noise of the wrist sensor (0.05 N, 0.002 N m: the
            paper's Fig. 5 shows noise well below its 0.12 kgf loads and larger on moments).
        position_sigma_mm, angle_sigma_deg: encoder noise of the sensed pose (0.01 mm, 0.01 deg:
            the paper's "sensed change less than 0.025 mm").
        backlash_mm: per-trial lateral offset between the sensed and the true peg position, uniform
            in a disk of this radius. The paper: uncertainty "of the order of 10 to 50 times the
            clearance ... primarily due to gear backlash"; 1.75 mm is 10 x the clearance, the low
            end, and with the compliance under load the uncertainty reaches 2-3 mm as measured.
        init_lateral_mm: initial tip position in the sensed frame, uniform in a disk of this radius
            about the nominal hole axis ("a random initial position").
        init_height_mm: (low, high) initial tip height above the surface.
        init_tilt_deg: initial tilts uniform in +-this ("and orientation").
        limits_mm, tilt_limit_deg: workspace clamp of the commanded frame, sensed frame
            (|x|, |y| <= limits[0], limits[1] <= z <= limits[2]; |tilt| <= tilt_limit_deg).
    """

    period_s: float = 0.05
    physics_dt_s: float = 1.0 / 2000.0
    solver_iterations: int = 50
    arm_speed_mm_s: float = 20.0
    arm_rate_deg_s: float = 20.0
    arm_force_limit_n: float = 10.0
    arm_moment_limit_nm: float = 0.3
    k_lateral_n_per_mm: float = 0.47
    k_axial_n_per_mm: float = 4.7
    k_rot_nm_per_rad: float = 2.0
    zeta: float = 0.7
    peg_mass_kg: float = 0.3
    friction: float = 0.3
    force_sigma_n: float = 0.05
    moment_sigma_nm: float = 0.002
    position_sigma_mm: float = 0.01
    angle_sigma_deg: float = 0.01
    backlash_mm: float = 1.75
    init_lateral_mm: float = 1.0
    init_height_mm: tuple[float, float] = (1.0, 4.0)
    init_tilt_deg: float = 2.0
    limits_mm: tuple[float, float, float] = (10.0, -30.0, 15.0)
    tilt_limit_deg: float = 10.0


def _clip(v: float, limit: float) -> float:
    """``v`` clipped to [-limit, limit]."""
    return limit if v > limit else (-limit if v < -limit else v)


HALF_LENGTH_M = PEG_LENGTH_MM * SCALE / 2000.0  # peg centre to tip, sim m


def _tip_frame(pose: list[float]) -> tuple[float, float, float, float, float, float, float]:
    """Centre (sim m) and orientation quaternion (x, y, z, w) of a peg whose tip frame is ``pose``.

    ``pose`` = (x, y, z mm, theta1 about x, theta2 about y deg), yaw 0: pybullet's Euler convention,
    q = q_y(theta2) q_x(theta1), whose z axis is (sin t2 cos t1, -sin t1, cos t2 cos t1).
    """
    r, pt = math.radians(pose[3]), math.radians(pose[4])
    cr, sr, cp, sp = math.cos(r / 2), math.sin(r / 2), math.cos(pt / 2), math.sin(pt / 2)
    ax, ay, az = math.sin(pt) * math.cos(r), -math.sin(r), math.cos(pt) * math.cos(r)
    h, m = HALF_LENGTH_M, SCALE / 1000.0
    return (
        pose[0] * m + ax * h,
        pose[1] * m + ay * h,
        pose[2] * m + az * h,
        cp * sr,
        sp * cr,
        -sp * sr,
        cp * cr,
    )


def _rotvec_between(target: Sequence[float], q: Sequence[float]) -> tuple[float, float, float]:
    """Rotation vector (world frame, rad) that turns unit quaternion ``q`` into ``target`` (x, y, z, w).

    The error quaternion is target * conj(q), taken the short way round.
    """
    ax, ay, az, aw = target
    bx, by, bz, bw = -q[0], -q[1], -q[2], q[3]
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    w = aw * bw - ax * bx - ay * by - az * bz
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return 2.0 * x, 2.0 * y, 2.0 * z
    g = 2.0 * math.atan2(s, w) / s
    return x * g, y * g, z * g


class PegWorld:
    """The peg-in-hole world: reset a trial, step a 5-DOF command, sense 11 inputs.

    Args:
        config: physical, sensor and start parameters.
        seed: seed of the trials (start, backlash) and of the noise (two streams, see :meth:`seed`).
        gui: open a pybullet GUI instead of DIRECT.

    Raises:
        RuntimeError: if pybullet cannot connect.
    """

    def __init__(
        self, config: PegWorldConfig | None = None, seed: int | None = None, gui: bool = False
    ) -> None:
        import pybullet as p  # heavy import, only when a world is built

        self._p = p
        self.config = c = config or PegWorldConfig()
        self.seed(seed)
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet could not connect")
        cid = self.client
        p.setGravity(0.0, 0.0, 0.0, physicsClientId=cid)
        p.setTimeStep(c.physics_dt_s, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSolverIterations=c.solver_iterations, physicsClientId=cid)
        self.substeps = max(1, round(c.period_s / c.physics_dt_s))
        self.hole = self._build_hole()
        r, half = _mm(PEG_RADIUS_MM), _mm(PEG_LENGTH_MM) / 2.0
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[r, r, half], physicsClientId=cid)
        self.peg = p.createMultiBody(c.peg_mass_kg, col, basePosition=[0, 0, 1.0], physicsClientId=cid)
        for body in (self.peg, self.hole):
            p.changeDynamics(body, -1, lateralFriction=c.friction, restitution=0.0, physicsClientId=cid)
        p.changeDynamics(self.peg, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
        # The peg turns about its own axis together with the gripper holding it: give that axis the
        # tilt axes' inertia (a bare 6 mm bar's axial inertia is 25 times smaller, which would make
        # the wrist's yaw spring too stiff for the physics step: explicit springs need w dt < 1).
        ixx = p.getDynamicsInfo(self.peg, -1, physicsClientId=cid)[2][0]
        inertia = (ixx, ixx, ixx)
        p.changeDynamics(self.peg, -1, localInertiaDiagonal=inertia, physicsClientId=cid)
        # Sim gains: N per sim metre = (N/mm paper) * 1000 / SCALE; N m per rad scales with the lever (x10).
        self._k = np.array([c.k_lateral_n_per_mm, c.k_lateral_n_per_mm, c.k_axial_n_per_mm]) * 1000.0 / SCALE
        self._d = 2.0 * c.zeta * np.sqrt(self._k * c.peg_mass_kg)
        self._kr = np.full(3, c.k_rot_nm_per_rad * SCALE)  # yaw (not commanded) held like the tilts
        self._dr = 2.0 * c.zeta * np.sqrt(self._kr * np.asarray(inertia))
        self._f_limit = c.arm_force_limit_n
        self._tilt_limit = c.tilt_limit_deg
        self._m_limit = c.arm_moment_limit_nm * SCALE
        self._speed_step = (
            np.array([c.arm_speed_mm_s] * 3 + [c.arm_rate_deg_s] * 2) * c.physics_dt_s
        )  # mm or deg per physics step
        self.command = np.zeros(N_COMMAND)  # last command, sensed frame
        self.arm = np.zeros(N_COMMAND)  # the arm's tip frame, true (hole) frame
        self.bias_mm = np.zeros(2)
        self.wrench = np.zeros(6)  # last true wrist load (N, paper-scale N m)
        self._settled = False  # the last step ended at rest (see step)
        self.max_penetration_mm = 0.0  # deepest peg-hole interpenetration since reset (paper mm)
        self.step_penetration_mm = 0.0  # ... during the last step
        self._closed = False

    def seed(self, seed: int | None) -> None:
        """Reseed the world: one stream draws the trials (start pose, backlash), another the noise.

        Two streams, so that the n-th trial of a seed is the same whatever controller ran the
        trials before it (learners and baselines are compared on the same trials).
        """
        trials, noise = np.random.SeedSequence(seed).spawn(2)
        self.trial_rng = np.random.default_rng(trials)
        self.rng = np.random.default_rng(noise)

    def _build_hole(self) -> int:
        p, cid = self._p, self.client
        a = _mm(HOLE_RADIUS_MM)
        hw, hz = _mm(WALL_THICKNESS_MM) / 2.0, _mm(HOLE_DEPTH_MM) / 2.0
        half_len = a + 2 * hw  # the four walls overlap at the corners, outside the bore
        shapes, positions, orientations = [], [], []
        for i in range(4):
            phi = 0.5 * math.pi * i
            shapes.append(p.GEOM_BOX)
            positions.append([(a + hw) * math.cos(phi), (a + hw) * math.sin(phi), -hz])
            orientations.append(p.getQuaternionFromEuler([0.0, 0.0, phi]))
        floor = _mm(1.0)
        shapes.append(p.GEOM_BOX)
        positions.append([0.0, 0.0, -2 * hz - floor])
        orientations.append([0.0, 0.0, 0.0, 1.0])
        extents = [[hw, half_len, hz]] * 4 + [[a + 2 * hw, a + 2 * hw, floor]]
        col = p.createCollisionShapeArray(
            shapeTypes=shapes,
            halfExtents=extents,
            collisionFramePositions=positions,
            collisionFrameOrientations=orientations,
            physicsClientId=cid,
        )
        return p.createMultiBody(0.0, col, physicsClientId=cid)

    # ----------------------------------------------------------------------------------- kinematics
    def _frame(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre position (sim m) and orientation quaternion of a peg whose tip frame is ``pose``."""
        f = _tip_frame(np.asarray(pose, dtype=float).tolist())
        return np.array(f[:3]), np.array(f[3:])

    def true_tip_mm(self) -> np.ndarray:
        """The peg tip's (bottom face centre) true position, paper mm, hole frame."""
        pos, q = self._p.getBasePositionAndOrientation(self.peg, physicsClientId=self.client)
        axis = np.asarray(self._p.getMatrixFromQuaternion(q)).reshape(3, 3)[:, 2]
        tip = np.asarray(pos) - axis * _mm(PEG_LENGTH_MM) / 2.0
        return tip * 1000.0 / SCALE

    def depth_mm(self) -> float:
        """True insertion depth of the tip below the surface (mm, paper scale; < 0 above it)."""
        return float(-self.true_tip_mm()[2])

    def lateral_offset_mm(self) -> float:
        """The true tip's largest lateral distance from the hole axis along x or y (mm, paper scale).

        The bore is square, so the peg is inside it laterally when this is at most the clearance.
        """
        return float(np.max(np.abs(self.true_tip_mm()[:2])))

    def in_bore(self) -> bool:
        """True when the tip is below the surface and within the bore laterally.

        The lateral tolerance is the clearance plus 10 % of it (the penetration the contact model
        allows, see :class:`PegWorldConfig`); a peg pushed through a wall is not in the bore.
        """
        return self.depth_mm() > 0.0 and self.lateral_offset_mm() <= 1.1 * CLEARANCE_MM

    def inserted(self) -> bool:
        """The paper's success: the tip at least 25 mm below the surface with the peg in the bore."""
        return succeeded(self.depth_mm(), self.in_bore())

    # -------------------------------------------------------------------------------------- control
    def clamp(self, command: np.ndarray) -> np.ndarray:
        """The command clipped to the workspace (mm, deg, sensed frame)."""
        c = self.config
        lo = np.array(
            [-c.limits_mm[0], -c.limits_mm[0], c.limits_mm[1], -c.tilt_limit_deg, -c.tilt_limit_deg]
        )
        hi = np.array([c.limits_mm[0], c.limits_mm[0], c.limits_mm[2], c.tilt_limit_deg, c.tilt_limit_deg])
        return np.clip(np.asarray(command, dtype=float), lo, hi)

    def _to_true(self, sensed_pose: np.ndarray) -> np.ndarray:
        """A tip frame in the sensed frame expressed in the true (hole) frame."""
        out = np.array(sensed_pose, dtype=float)
        out[:2] -= self.bias_mm
        return out

    def sensed_pose(self) -> np.ndarray:
        """The noise-free pose the encoders report (mm, deg, sensed frame)."""
        out = self.arm.copy()
        out[:2] += self.bias_mm
        return out

    def draw_trial(self) -> tuple[np.ndarray, np.ndarray]:
        """The next trial of the trial stream: (start pose in the sensed frame, backlash offset mm).

        The start: lateral position uniform in a disk of ``init_lateral_mm`` about the nominal axis,
        height uniform in ``init_height_mm``, tilts uniform in +-``init_tilt_deg``; the offset
        uniform in a disk of ``backlash_mm``. :meth:`reset` draws through this, so calling it alone
        skips a trial.
        """
        c, rng = self.config, self.trial_rng
        rho = c.init_lateral_mm * math.sqrt(rng.uniform())
        phi = rng.uniform(0.0, 2.0 * math.pi)
        start = np.array(
            [
                rho * math.cos(phi),
                rho * math.sin(phi),
                rng.uniform(*c.init_height_mm),
                rng.uniform(-c.init_tilt_deg, c.init_tilt_deg),
                rng.uniform(-c.init_tilt_deg, c.init_tilt_deg),
            ]
        )
        rho = c.backlash_mm * math.sqrt(rng.uniform())
        phi = rng.uniform(0.0, 2.0 * math.pi)
        return start, np.array([rho * math.cos(phi), rho * math.sin(phi)])

    def reset(self, command: np.ndarray | None = None, bias_mm: np.ndarray | None = None) -> np.ndarray:
        """Start a trial: peg at rest on the (random unless given) start pose; returns the sensed 11.

        Args:
            command: start tip frame in the sensed frame (x, y, z mm, theta1, theta2 deg); None draws
                the random start (lateral position in a disk, height above the surface, small tilts).
            bias_mm: lateral offset of the sensed position (sensed = true + bias); None draws it.
        """
        if command is None or bias_mm is None:
            drawn_command, drawn_bias = self.draw_trial()
            command = drawn_command if command is None else command
            bias_mm = drawn_bias if bias_mm is None else bias_mm
        self.bias_mm = np.asarray(bias_mm, dtype=float).reshape(2)
        self.command = self.clamp(command)
        self.arm = self._to_true(self.command)
        pos, q = self._frame(self.arm)
        p = self._p
        p.resetBasePositionAndOrientation(self.peg, pos.tolist(), q.tolist(), physicsClientId=self.client)
        p.resetBaseVelocity(self.peg, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.wrench = np.zeros(6)
        self._settled = False
        self.max_penetration_mm = 0.0
        self.step_penetration_mm = 0.0
        return self.sense()

    def step(self, command: np.ndarray) -> np.ndarray:
        """Servo toward ``command`` (sensed frame, clamped) for one control period; returns the sensed 11.

        The inner loop is scalar Python on purpose: it runs ``substeps`` times per step, and numpy's
        per-call overhead on 3-vectors cost three times the physics itself.
        """
        p, cid, peg = self._p, self.client, self.peg
        command = self.clamp(command)
        if self._settled and np.array_equal(command, self.command):
            # At rest under an unchanged command: the next period would end where this one did
            # (bodies at equilibrium, as a physics engine's sleeping); only the sensors read anew.
            self.step_penetration_mm = 0.0
            return self.sense()
        self.command = command
        goal = self._to_true(self.command).tolist()
        arm_before = self.arm.copy()
        pose_before = p.getBasePositionAndOrientation(peg, physicsClientId=cid)
        arm = self.arm.tolist()
        speed = self._speed_step.tolist()
        kx, ky, kz = self._k.tolist()
        dx, dy, dz = self._d.tolist()
        kr = float(self._kr[0])
        drx, dry, drz = self._dr.tolist()
        f_lim, m_lim, tilt_lim = self._f_limit, self._m_limit, self._tilt_limit
        to_mm = 1000.0 / SCALE
        deepest = 0.0
        frame = None
        force = torque = (0.0, 0.0, 0.0)
        for _ in range(self.substeps):
            moved = False
            for i in range(5):
                e = goal[i] - arm[i]
                if e != 0.0:
                    arm[i] += e if -speed[i] <= e <= speed[i] else (speed[i] if e > 0 else -speed[i])
                    moved = True
            if moved or frame is None:
                frame = _tip_frame(arm)
            cx, cy, cz, qx, qy, qz, qw = frame
            (px, py, pz), q = p.getBasePositionAndOrientation(peg, physicsClientId=cid)
            (vx, vy, vz), (wx, wy, wz) = p.getBaseVelocity(peg, physicsClientId=cid)
            sx, sy, sz = kx * (cx - px), ky * (cy - py), kz * (cz - pz)
            lx, ly, lz = _clip(sx, f_lim), _clip(sy, f_lim), _clip(sz, f_lim)
            if lx != sx or ly != sy or lz != sz:
                # The arm cannot push harder: its servo stalls and is back-driven to where it can.
                arm[0] += (lx - sx) / kx * to_mm
                arm[1] += (ly - sy) / ky * to_mm
                arm[2] += (lz - sz) / kz * to_mm
                frame = None
            ex, ey, ez = _rotvec_between((qx, qy, qz, qw), q)
            tx, ty, tz = kr * ex, kr * ey, kr * ez
            mx, my, mz = _clip(tx, m_lim), _clip(ty, m_lim), _clip(tz, m_lim)
            if mx != tx or my != ty:
                # ... and its wrist gives way as far as its joint limits.
                arm[3] = _clip(arm[3] + math.degrees((mx - tx) / kr), tilt_lim)
                arm[4] = _clip(arm[4] + math.degrees((my - ty) / kr), tilt_lim)
                frame = None
            force = (lx - dx * vx, ly - dy * vy, lz - dz * vz)
            torque = (mx - drx * wx, my - dry * wy, mz - drz * wz)
            p.applyExternalForce(peg, -1, force, (px, py, pz), p.WORLD_FRAME, physicsClientId=cid)
            p.applyExternalTorque(peg, -1, torque, p.WORLD_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            for pt in p.getContactPoints(peg, self.hole, physicsClientId=cid):
                if pt[8] < deepest:
                    deepest = pt[8]
        self.arm = np.array(arm)
        pose_after = p.getBasePositionAndOrientation(peg, physicsClientId=cid)
        self._settled = bool(
            np.max(np.abs(self.arm - arm_before)) < SETTLED_ARM_MM
            and np.max(np.abs(np.subtract(pose_after[0], pose_before[0]))) < SETTLED_POSITION_M
            and np.max(np.abs(np.subtract(pose_after[1], pose_before[1]))) < SETTLED_QUATERNION
        )
        self.step_penetration_mm = -deepest * to_mm
        self.max_penetration_mm = max(self.max_penetration_mm, self.step_penetration_mm)
        # The sensor reads the load on the wrist: minus the wrench the wrist puts on the peg.
        self.wrench = -np.array([*force, *(t / SCALE for t in torque)])
        return self.sense()

    def sense(self) -> np.ndarray:
        """The 11 sensed inputs: encoder frame (X, Y, Z mm, theta1, theta2 deg) and noisy wrench (N, N m)."""
        c, rng = self.config, self.rng
        pose = self.sensed_pose()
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
        return float(np.linalg.norm(self.sensed_pose()[:2] - self.true_tip_mm()[:2]))

    def info(self) -> dict[str, Any]:
        """Diagnostics of the current state (true tip, depth, wrench, uncertainty, penetration)."""
        return {
            "true_tip_mm": self.true_tip_mm().tolist(),
            "depth_mm": self.depth_mm(),
            "in_bore": self.in_bore(),
            "wrench": self.wrench.tolist(),
            "position_uncertainty_mm": self.position_uncertainty_mm(),
            "max_penetration_mm": self.max_penetration_mm,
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
