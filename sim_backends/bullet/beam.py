"""Ball-on-beam rig (seed 000, Fig. 9; docs/icd.md "The rigs") simulated in pybullet.

The same rig as :mod:`sim_backends.beam`, with the ball's dynamics left to a rigid-body engine
instead of the closed-form x'' = (5/7)(x th'^2 - g sin th) - c x':

* **World** (one pybullet client per instance, DIRECT unless ``gui``), built from primitives: a fixed
  base at the pivot and one link, the beam, on a revolute joint about its centre. The beam link is a
  compound of boxes: the 0.4064 m plate, two fences 0.5 mm either side of the ball (a groove, so
  the ball rolls along the beam axis only and, with no lateral force, never touches them), and two
  end stops whose faces stop the ball centre at +-end_m. The plate's top lies one ball radius below
  the pivot axis, so the ball centre moves on the axis like the analytic model's point ball (a beam
  pivoted below its surface would add a -d th'' term to the ball's acceleration).
* **Ball**: a 1 in steel sphere (pybullet gives it a solid sphere's inertia, hence the 5/7), rolling
  on the plate by Coulomb friction; restitution 0 everywhere, so the end stops are inelastic.
  pybullet's own velocity damping is off; instead a force along the beam of (7/5) m (-c x' + roughness)
  is applied at the centre every step, which is exactly the analytic model's rolling resistance
  -c x' and surface random walk once the 5/7 of rolling is taken out.
* **Motor** (docs/icd.md): th'' = (K u - th') / tau with u held between writes. The rate state is
  integrated exactly over each step and imposed as the target of pybullet's velocity motor with a
  large force limit: the amplifier-driven motor is stiff, so the ball's load does not slow the beam,
  as in the analytic model. Chosen over torque control because a torque would need the beam's
  inertia and a motor constant that DESIGN does not give, and would still have to reproduce tau.
* **Bumpers** at +-bumper_deg: joint limits of the revolute joint, plus the motor's rate state zeroed
  while it pushes into a bumper (inelastic: the beam stops dead and stays, as in the analytic model).

Time: the physics advances in whole ``timestep_s`` steps to the injected clock's ``now()`` at every
read and write (it lags the clock by less than one step). Sensors are the analytic beam's, sample
for sample: the same spec, noise, outliers, quantisation, block-drawn random numbers and
:class:`~sim_backends.faults.FaultInjector`. An end-contact switch closes while the ball centre is
within ``END_CONTACT_TOL_M`` of its end stop (pybullet lets a resting ball sink a fraction of a
millimetre into the stop, where the analytic ball sits exactly at +-end_m).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import pybullet as p

from hil.common.errors import BackendError
from hil.core.backend import Command, Fault
from sim_backends.beam_sensors import BeamSensorModel, beam_spec
from sim_backends.bullet.client import BulletClientBackend
from sim_backends.faults import FaultInjector

if TYPE_CHECKING:
    from hil.config.bullet import BulletBeamConfig
    from hil.core.clock import Clock

BALL_RADIUS_M = 0.0127  # 1 in steel ball
BEAM_LENGTH_M = 0.4064  # 16 in
PLATE_HALF_WIDTH_M = 0.015
PLATE_HALF_THICKNESS_M = 0.005
FENCE_CLEARANCE_M = 0.0005  # each side of the ball
FENCE_HALF_THICKNESS_M = 0.0015
STOP_HALF_THICKNESS_M = 0.0025
BEAM_MASS_KG = 0.33  # aluminium plate 0.4064 x 0.03 x 0.01 m; irrelevant while the motor is stiff
PIVOT_HEIGHT_M = 0.5  # no floor: the height only keeps the scene readable in the GUI
MOTOR_FORCE_NM = 200.0  # far above what the ball's load needs: the motor imposes the rate
END_CONTACT_TOL_M = 0.0002  # a resting ball sinks ~0.01 mm into the stop; an arriving one a little more
ROLLING_MASS_FACTOR = 7.0 / 5.0  # force at the centre of a rolling solid sphere per unit m a

SENSOR_NAMES = ("ball_position_m", "beam_angle_rad", "left_contact", "right_contact")
POSITION, ANGLE, LEFT, RIGHT = range(4)


class BulletBeam(BeamSensorModel, BulletClientBackend):
    """The ball-on-beam rig in pybullet behind the backend contract.

    Args:
        config: physical, sensor, initial-state and pybullet parameters.
        clock: the loop's clock; the physics is advanced to ``clock.now()`` on every read and write.
        seed: seed of the sensor-noise, roughness and initial-state generator.

    Raises:
        BackendError: if pybullet cannot connect (e.g. ``gui`` without a display).
    """

    label = "bullet beam"

    end_contact_tol_m = END_CONTACT_TOL_M

    def __init__(self, config: BulletBeamConfig, *, clock: Clock, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        ph = config.physics
        self._k = ph.rate_at_full_rad_s / ph.voltage_max_V  # rad/s per V, steady-state beam rate gain
        self._end = ph.end_m
        self._bumper = math.radians(ph.bumper_deg)
        self._umax = ph.voltage_max_V
        self._h = config.timestep_s
        self.spec = beam_spec(ph, self._bumper)
        self._sensor_setup()
        self._opened = False
        self._cid = -1
        self._rng = np.random.default_rng(seed)
        self._injector = FaultInjector(self.spec, self._rng)
        self._connect()
        self.reset(seed)

    # -- contract ------------------------------------------------------------------------------
    def write(self, command: Command) -> None:
        """Hold ``command``'s motor voltage from now on (clamped to the amplifier's +-voltage_max_V).

        Raises:
            BackendError: before ``open``, or for a non-finite voltage (the previous one stays).
        """
        if not self._opened:
            raise BackendError("bullet beam: write() before open()")
        self._sync()  # the previous command acted until this very moment (zero-order hold)
        u = float(command.values[0]) if command.enable else 0.0
        if not math.isfinite(u):
            raise BackendError(f"bullet beam: non-finite motor voltage {u!r}")
        self._u = min(max(u, -self._umax), self._umax)

    def reset(self, seed: int | None = None) -> None:
        """Rebuild the world with the ball at the configured start (drawn from the seeded generator).

        The world is rebuilt rather than repositioned so that no contact cache survives a reset:
        the same seed gives the same readings.
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        init = self.config.initial
        x0 = init.position_m
        if init.position_spread_m > 0:
            x0 += float(self._rng.uniform(-init.position_spread_m, init.position_spread_m))
        x0 = min(max(x0, -self._end), self._end)
        th0 = min(max(math.radians(init.angle_deg), -self._bumper), self._bumper)
        self._build_world(x0, init.velocity_m_s, th0)
        self._u = 0.0
        self._w_cmd = 0.0  # motor rate state of th'' = (K u - th') / tau, rad/s
        self._restart_clock()
        self._injector.rng = self._rng  # frame loss and noise bursts draw from the sim's generator
        self._injector.reset(self._t)
        self._refill()

    def inject(self, fault: Fault) -> None:
        """Schedule ``fault`` (see :meth:`FaultInjector.inject` for what is raised)."""
        self._injector.inject(fault)

    @property
    def truth(self) -> dict[str, float]:
        """True state: time s, ball position m and velocity m/s along the beam, beam angle rad and
        rate rad/s, held motor voltage V, and the ball's sideways offset m (0 in a working groove)."""
        x, v, th, w, y = self._state()
        return {
            "t": self._t,
            "ball_position_m": x,
            "ball_velocity_m_s": v,
            "beam_angle_rad": th,
            "beam_rate_rad_s": w,
            "motor_voltage_V": self._u,
            "ball_lateral_m": y,
        }

    # -- world ---------------------------------------------------------------------------------
    def _build_world(self, x0: float, v0: float, th0: float) -> None:
        cid = self._cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -self.config.physics.g_m_s2, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self._h,
            numSubSteps=0,
            numSolverIterations=self.config.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        r = BALL_RADIUS_M
        groove = r + FENCE_CLEARANCE_M
        stop_x = self._end + r + STOP_HALF_THICKNESS_M  # stop face at end_m + r: the ball centre at end_m
        boxes = [
            (
                (BEAM_LENGTH_M / 2, PLATE_HALF_WIDTH_M, PLATE_HALF_THICKNESS_M),
                (0.0, 0.0, -r - PLATE_HALF_THICKNESS_M),
            ),
            ((BEAM_LENGTH_M / 2, FENCE_HALF_THICKNESS_M, r), (0.0, groove + FENCE_HALF_THICKNESS_M, 0.0)),
            ((BEAM_LENGTH_M / 2, FENCE_HALF_THICKNESS_M, r), (0.0, -groove - FENCE_HALF_THICKNESS_M, 0.0)),
            ((STOP_HALF_THICKNESS_M, groove, r), (stop_x, 0.0, 0.0)),
            ((STOP_HALF_THICKNESS_M, groove, r), (-stop_x, 0.0, 0.0)),
        ]
        beam_shape = p.createCollisionShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(boxes),
            halfExtents=[list(h) for h, _ in boxes],
            collisionFramePositions=[list(c) for _, c in boxes],
            physicsClientId=cid,
        )
        pivot = (0.0, 0.0, PIVOT_HEIGHT_M)
        self._beam = p.createMultiBody(
            baseMass=0.0,
            basePosition=pivot,
            linkMasses=[BEAM_MASS_KG],
            linkCollisionShapeIndices=[beam_shape],
            linkVisualShapeIndices=[-1],
            linkPositions=[[0.0, 0.0, 0.0]],
            linkOrientations=[[0.0, 0.0, 0.0, 1.0]],
            linkInertialFramePositions=[[0.0, 0.0, 0.0]],
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]],
            linkParentIndices=[0],
            linkJointTypes=[p.JOINT_REVOLUTE],
            # About -y, so that a positive angle lifts the +x end (the analytic sign: x'' = -g sin th).
            linkJointAxis=[[0.0, -1.0, 0.0]],
            physicsClientId=cid,
        )
        p.changeDynamics(
            self._beam,
            0,
            jointLowerLimit=-self._bumper,
            jointUpperLimit=self._bumper,
            jointLimitForce=1e4,
            lateralFriction=self.config.ball_friction,
            restitution=0.0,
            linearDamping=0.0,
            angularDamping=0.0,
            jointDamping=0.0,
            physicsClientId=cid,
        )
        p.resetJointState(self._beam, 0, th0, 0.0, physicsClientId=cid)
        ball_shape = p.createCollisionShape(p.GEOM_SPHERE, radius=r, physicsClientId=cid)
        c, s = math.cos(th0), math.sin(th0)
        self._ball = p.createMultiBody(
            baseMass=self.config.ball_mass_kg,
            baseCollisionShapeIndex=ball_shape,
            basePosition=(pivot[0] + x0 * c, pivot[1], pivot[2] + x0 * s),
            physicsClientId=cid,
        )
        p.changeDynamics(
            self._ball,
            -1,
            lateralFriction=self.config.ball_friction,
            restitution=0.0,
            rollingFriction=0.0,
            spinningFriction=0.0,
            linearDamping=0.0,
            angularDamping=0.0,
            physicsClientId=cid,
        )
        # Rolling without slipping from the start: v along the beam, spin v / r about the groove normal.
        p.resetBaseVelocity(self._ball, (v0 * c, 0.0, v0 * s), (0.0, v0 / r, 0.0), physicsClientId=cid)
        self._pivot = pivot

    # -- physics -------------------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Simulate ``dt_s`` seconds with the held voltage, in whole pybullet steps.

        Raises:
            BackendError: once closed.
        """
        n = self._steps_due(dt_s)
        if n == 0:
            return
        cid, beam, ball = self._cid, self._beam, self._ball
        h = self._h
        ph = self.config.physics
        e = math.exp(-h / ph.tau_s)
        w_ss = self._k * self._u
        bumper = self._bumper
        push = ROLLING_MASS_FACTOR * self.config.ball_mass_kg
        c = ph.ball_damping_per_s
        kick = ph.roughness_m_s_sqrt_s * math.sqrt(h) / h  # velocity kick per step, as an acceleration
        px, _, pz = self._pivot
        control = p.setJointMotorControl2
        velocity_control = p.VELOCITY_CONTROL
        for rough in self._roughness(n):
            th, _w, _, _ = p.getJointState(beam, 0, physicsClientId=cid)
            # Exact solution of th'' = (K u - th')/tau over h, u held (the analytic beam's motor).
            w = w_ss + (self._w_cmd - w_ss) * e
            if (th >= bumper and w > 0) or (th <= -bumper and w < 0):
                w = 0.0  # inelastic bumper: the beam stops dead and stays while pushed into it
            self._w_cmd = w
            control(beam, 0, velocity_control, targetVelocity=w, force=MOTOR_FORCE_NM, physicsClientId=cid)
            (bx, _, bz), _ = p.getBasePositionAndOrientation(ball, physicsClientId=cid)
            (vx, _, vz), _ = p.getBaseVelocity(ball, physicsClientId=cid)
            ct, st = math.cos(th), math.sin(th)
            xd = vx * ct + vz * st + _w * ((bz - pz) * ct - (bx - px) * st)  # x' in the beam frame
            f = push * (kick * rough - c * xd)
            p.applyExternalForce(
                ball, -1, (f * ct, 0.0, f * st), (bx, 0.0, bz), p.WORLD_FRAME, physicsClientId=cid
            )
            p.stepSimulation(physicsClientId=cid)

    def _state(self) -> tuple[float, float, float, float, float]:
        """Ball position m and velocity m/s along the beam, beam angle rad and rate rad/s, lateral m."""
        cid = self._cid
        if cid < 0:
            raise BackendError("bullet beam: closed")
        th, w, _, _ = p.getJointState(self._beam, 0, physicsClientId=cid)
        (bx, by, bz), _ = p.getBasePositionAndOrientation(self._ball, physicsClientId=cid)
        (vx, _, vz), _ = p.getBaseVelocity(self._ball, physicsClientId=cid)
        px, py, pz = self._pivot
        ct, st = math.cos(th), math.sin(th)
        dx, dz = bx - px, bz - pz
        x = dx * ct + dz * st
        v = vx * ct + vz * st + w * (dz * ct - dx * st)
        return x, v, th, w, by - py

    def _true_position_angle(self) -> tuple[float, float]:
        x, _, th, _, _ = self._state()
        return x, th


__all__ = ["BulletBeam"]
