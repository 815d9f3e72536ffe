"""Two-finger gripper holding a can (seed 001 section 2) simulated in pybullet.

The same rig as :mod:`sim_backends.gripper`, with the can's contact and friction left to a rigid-body
engine:

* **World** (one pybullet client per instance, DIRECT unless ``gui``): a fixed base with two
  prismatic fingers (box pads ``contact_length_mm`` long) closing along x, and a can (a cylinder of
  ``can_diameter_mm``, mass ``can_mass_g`` + the extra mass, changeable with
  :meth:`BulletGripper.set_extra_mass_g`) standing upright between them under gravity, and a floor.
* **Drive**: the analytic model's stall-force drive, closing speed v' = (v* - v) / tau with
  v* = K_v (u - F / stall_force_mN_per_V) (F the measured grip force, self-locking: v* >= 0 for
  u >= 0), integrated exactly per step and imposed, half on each finger, as the target of
  pybullet's velocity motors with a force limit.
* **Contact**: soft contacts, stiffness per contact point chosen so that the two pads in series
  give the analytic ``contact_stiffness_mN_per_mm`` once a pad rests flat on the can (4 points);
  Coulomb friction ``mu_static`` (pads 1, can mu: Bullet multiplies the two).
  Bullet's friction is Coulomb with one coefficient (``mu_kinetic`` is not used). The pads' rate
  strengthening, which bullet lacks, is an analytic overlay: while the grip carries the can, a
  force -2 mu_per_mm_s F w (mN; w the can's speed along gravity, mm/s) acts on it, applied
  explicitly before each step (stable: 2 mu_v F h / m < 1 for the defaults). Without it a can
  whose load exceeds the grip accelerates freely: at a 1.5 N grip the paper's 1.4 N major pull
  drops it (with it, the can slides ~20 mm and stays; the analytic can slides ~2 mm). The bullet
  can still slides further than the analytic one, and it is 100 mm tall, so it leaves the pads
  after ~70 mm of slide where the analytic can leaves after ``contact_length_mm``.
* **Experimenter**: the analytic gripper's own :class:`sim_backends.gripper.Experimenter`, built
  from the same ``[backend.disturbance]`` table and seed rule (``disturbance.seed``, else the
  backend's seed) and played on the backend's trial time (whole pybullet steps since ``reset``),
  so lockstep runs are deterministic. It holds a can put between the fingers (a fixed constraint)
  until the grip can carry its weight (2 mu_static F >= m g), then lets go; it sets the scripted
  extra mass (``changeDynamics`` mass) at the first step at or after its time; while the grip
  carries the can, it pulls (down) or pushes (up) with the script's force, applied to the can's
  centre along gravity before every physics step (``applyExternalForce``: bullet clears it after
  each step). A can that leaves the pads (its top below them, or its bottom above them) is
  dropped: the experimenter takes it aside (off the fingers, on the floor) and puts it back
  between the fingers, held again, once ``replace_after_s`` has passed since the drop and the gap
  is at least the can diameter plus ``replace_clearance_mm`` (the analytic rule, with the rigid
  can's diameter: a deformed can must still fit the undeformed bullet shape).
* **Crushing: an analytic overlay.** The can is a rigid body in bullet, and its collision shape
  cannot yield. The analytic model's elastic-plastic wall is therefore kept as state beside the
  world: after every step, when the grip force F measured from the contact normals exceeds the
  yield force crush_force_mN + crush_hardening_mN_per_mm d (d the permanent deformation, mm), the
  analytic return mapping adds (F - yield) / (k + H) to d. The geometry does not shrink, so the
  force is not capped by the yield as in the analytic model; it is limited by the drive's stall
  force instead (at full voltage both end at 2500 mN with d = 2.5 mm with the defaults). The
  deformation persists through drops (the same can is put back) until ``reset``.

Sensors as the analytic gripper's (the same code: the sample of
:func:`sim_backends.gripper_kernels.gripper_step` on this world's state): force is the sum
of the normal forces between one finger and the can; slip is the mean speed of the can along
gravity relative to the fingers over the sample interval while the roller reaches it; the gap comes
from the joint positions; ``contact`` is force > 0; ``crush_button`` is the analytic rule: 1 while
the grip force exceeds ``crush_force_mN`` or when the deformation grew since the previous sample;
``dropped`` is 1 from a drop until the can is put back. The force-offset failure of the analytic
config is not modelled (use a fault of kind ``offset``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import pybullet as p

import sim_backends.gripper_kernels as _k
from hil.common.errors import BackendError
from hil.core.backend import Command, Fault, Reading
from sim_backends.bullet.client import BulletClientBackend
from sim_backends.faults import FaultInjector
from sim_backends.gripper import Experimenter
from sim_backends.gripper_sensors import GripperSensorModel, gripper_spec

if TYPE_CHECKING:
    from hil.config.bullet import BulletGripperConfig
    from hil.core.clock import Clock

SENSOR_NAMES = ("slip_mm_s", "force_mN", "finger_gap_mm", "contact", "crush_button", "dropped")

BASE_HEIGHT_M = 0.3  # pad centres above the floor
PAD_HALF_THICKNESS_M = 0.005
PAD_HALF_WIDTH_M = 0.02
FINGER_MASS_KG = 0.05
CAN_HEIGHT_M = 0.1
# Bullet keeps CONTACT_POINTS points between a pad and the can, each with the contact stiffness:
# 2 k / CONTACT_POINTS per point makes the two pads in series the analytic k.
CONTACT_POINTS = 4
CONTACT_DAMPING = 2.5  # N s/m per point
HOLD_FORCE_N = 100.0  # the experimenter's hand
ASIDE_M = (0.5, 0.0, CAN_HEIGHT_M / 2.0 + 0.001)  # where a can that is away stands: on the floor, aside
SLIP_DEADBAND_MM_S = 0.05  # a resting can's solver jitter does not turn the roller


class BulletGripper(GripperSensorModel, BulletClientBackend):
    """The two-finger gripper and its can in pybullet behind the backend contract.

    Args:
        config: physics, sensor, initial-state and pybullet parameters.
        clock: the loop's clock; the physics is advanced to ``clock.now()`` on every read and write.
        seed: seed of the sensor noise.

    Raises:
        BackendError: if pybullet cannot connect (e.g. ``gui`` without a display).
    """

    label = "bullet gripper"

    def __init__(self, config: BulletGripperConfig, *, clock: Clock, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        ph = config.physics
        n = config.noise
        self._h = config.timestep_s
        self._stall_inv = 0.0 if math.isinf(ph.stall_force_mN_per_V) else 1.0 / ph.stall_force_mN_per_V
        self._umin, self._umax = ph.voltage_min_V, ph.voltage_max_V
        self.spec = gripper_spec(ph, n)
        self._sensor_model(_k.pack_sensor_parameters(ph, n))  # the analytic gripper's sensors
        self._opened = False
        self._cid = -1
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._injector = FaultInjector(self.spec, self._rng)
        self._connect()
        self.reset(seed)

    # -- contract ------------------------------------------------------------------------------
    def write(self, command: Command) -> None:
        """Hold ``command``'s motor voltage from now on (clamped to the amplifier's range).

        Raises:
            BackendError: before ``open``, or for a non-finite voltage (the previous one stays).
        """
        if not self._opened:
            raise BackendError("bullet gripper: write() before open()")
        self._sync()
        u = float(command.values[0]) if command.enable else 0.0
        if not math.isfinite(u):
            raise BackendError(f"bullet gripper: non-finite motor voltage {u!r}")
        self._u = min(max(u, self._umin), self._umax)

    def reset(self, seed: int | None = None) -> None:
        """Rebuild the world: fingers at the initial gap, a fresh (undeformed) can held between
        them; the experimenter's script restarts at trial time 0 (replayed identically unless
        ``seed`` changes it)."""
        if seed is not None:
            self._seed = seed
            self._rng = np.random.default_rng(seed)
        cfg = self.config
        init = cfg.initial
        script_seed = cfg.disturbance.seed if cfg.disturbance.seed is not None else self._seed
        self.experimenter = Experimenter(cfg.disturbance, script_seed)
        self._trial_steps = 0  # pybullet steps since reset: the experimenter's trial time
        self._away_since = 0.0  # trial time of the last drop, s (a can not present is put in later)
        self._deform = 0.0  # permanent deformation of the can wall (analytic overlay), mm
        self._deform_sampled = 0.0  # ... at the previous sample
        self._pull = 0.0  # the experimenter's force on the can in the last step, mN (positive down)
        self._extra_g = init.extra_mass_g
        gap = min(max(init.gap_mm, 0.0), self.config.physics.gap_max_mm)
        self._build_world(gap, init.can_present)
        self._u = 0.0
        self._v = 0.0  # closing speed state of the drive, mm/s
        self._force = 0.0  # grip force (normal force on one finger), mN
        self._roller = 0.0  # can travel along gravity since the previous sample, mm
        self._slip_reading = 0.0
        self._restart_clock()
        self._sample_t = self._t
        self._injector.rng = self._rng
        self._injector.reset(self._t)
        self._refill()

    def inject(self, fault: Fault) -> None:
        """Schedule ``fault`` (see :meth:`FaultInjector.inject`)."""
        self._injector.inject(fault)

    def set_extra_mass_g(self, grams: float) -> None:
        """Put ``grams`` of extra mass into the can (from now on; the physics is first advanced)."""
        if not (math.isfinite(grams) and grams >= 0.0):
            raise BackendError(f"bullet gripper: extra mass must be finite and >= 0, got {grams!r}")
        if self._cid >= 0 and self._opened:
            self._sync()
        self._set_mass(float(grams))

    def _set_mass(self, grams: float) -> None:
        """Set the extra mass without advancing the physics (the script calls it mid-step)."""
        self._extra_g = grams
        if self._cid >= 0:
            p.changeDynamics(self._can, -1, mass=self._mass_kg(), physicsClientId=self._cid)

    @property
    def truth(self) -> dict[str, float]:
        """True state: time and trial time s, gap mm, closing speed mm/s, grip force mN, the
        overlay's deformation mm and can width mm, can height and vertical speed (mm, mm/s,
        relative to where it is put), extra and total mass g, the experimenter's force mN
        (positive down), held and dropped flags.

        Raises:
            BackendError: once closed (the world is gone with the pybullet client).
        """
        if self._cid < 0:
            raise BackendError("bullet gripper: truth after close()")
        z, w = self._can_z_w()
        ph = self.config.physics
        return {
            "t": self._t,
            "trial_time_s": self._trial_steps * self._h,
            "motor_voltage_V": self._u,
            "finger_gap_mm": self._gap_mm(),
            "finger_speed_mm_s": self._v,
            "grip_force_mN": self._force,
            "crush_deformation_mm": self._deform,
            "can_width_mm": ph.can_diameter_mm - self._deform,
            "crushing": 1.0 if self._force > ph.crush_force_mN else 0.0,
            "can_height_mm": z,
            "can_velocity_mm_s": w,
            "extra_mass_g": self._extra_g,
            "mass_g": ph.can_mass_g + self._extra_g,
            "disturbance_mN": self._pull,
            "held_by_experimenter": 1.0 if self._hold >= 0 else 0.0,
            "dropped": 1.0 if self._dropped() else 0.0,
        }

    # -- world ---------------------------------------------------------------------------------
    def _mass_kg(self) -> float:
        return (self.config.physics.can_mass_g + self._extra_g) / 1000.0

    def _build_world(self, gap_mm: float, can_present: bool) -> None:
        cid = self._cid
        ph = self.config.physics
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -ph.g_m_s2, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self._h, numSubSteps=0, deterministicOverlappingPairs=1, physicsClientId=cid
        )
        floor = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        p.createMultiBody(0.0, floor, physicsClientId=cid)
        half_len = ph.contact_length_mm / 2000.0
        self._pad_half_len = half_len
        pad = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=(PAD_HALF_THICKNESS_M, PAD_HALF_WIDTH_M, half_len),
            physicsClientId=cid,
        )
        open_half = ph.gap_max_mm / 2000.0 + PAD_HALF_THICKNESS_M  # pad centre at q = 0 (fully open)
        self._fingers = p.createMultiBody(
            baseMass=0.0,
            basePosition=(0.0, 0.0, BASE_HEIGHT_M),
            linkMasses=[FINGER_MASS_KG, FINGER_MASS_KG],
            linkCollisionShapeIndices=[pad, pad],
            linkVisualShapeIndices=[-1, -1],
            linkPositions=[[-open_half, 0.0, 0.0], [open_half, 0.0, 0.0]],
            linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * 2,
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * 2,
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * 2,
            linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_PRISMATIC, p.JOINT_PRISMATIC],
            linkJointAxis=[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],  # positive q closes
            physicsClientId=cid,
        )
        q0 = (ph.gap_max_mm - gap_mm) / 2000.0
        for link in (0, 1):
            p.changeDynamics(
                self._fingers,
                link,
                jointLowerLimit=0.0,
                jointUpperLimit=ph.gap_max_mm / 2000.0,
                lateralFriction=1.0,
                restitution=0.0,
                linearDamping=0.0,
                angularDamping=0.0,
                physicsClientId=cid,
            )
            p.resetJointState(self._fingers, link, q0, 0.0, physicsClientId=cid)
        radius = ph.can_diameter_mm / 2000.0
        can_shape = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=radius, height=CAN_HEIGHT_M, physicsClientId=cid
        )
        x0, _, z0 = (0.0, 0.0, BASE_HEIGHT_M) if can_present else ASIDE_M
        self._can = p.createMultiBody(
            baseMass=self._mass_kg(),
            baseCollisionShapeIndex=can_shape,
            basePosition=(x0, 0.0, z0),
            physicsClientId=cid,
        )
        p.changeDynamics(
            self._can,
            -1,
            lateralFriction=ph.mu_static,
            restitution=0.0,
            linearDamping=0.0,
            angularDamping=0.0,
            contactStiffness=ph.contact_stiffness_mN_per_mm * 2.0 / CONTACT_POINTS,  # mN/mm = N/m
            contactDamping=CONTACT_DAMPING,
            physicsClientId=cid,
        )
        self._z0 = BASE_HEIGHT_M
        self._hold = -1
        self._away = not can_present
        if can_present:
            self._grab()

    def _grab(self) -> None:
        """The experimenter's hand: a fixed constraint holding the can where it is put."""
        cid = self._cid
        self._hold = p.createConstraint(
            self._can, -1, -1, -1, p.JOINT_FIXED, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
            (0.0, 0.0, BASE_HEIGHT_M), physicsClientId=cid,
        )  # fmt: skip
        p.changeConstraint(self._hold, maxForce=HOLD_FORCE_N, physicsClientId=cid)

    def _move_can(self, position: tuple[float, float, float]) -> None:
        """Teleport the can, upright and at rest (the experimenter's hand)."""
        cid = self._cid
        p.resetBasePositionAndOrientation(self._can, position, (0.0, 0.0, 0.0, 1.0), physicsClientId=cid)
        p.resetBaseVelocity(self._can, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=cid)

    # -- physics -------------------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Simulate ``dt_s`` seconds with the held voltage, in whole pybullet steps.

        Raises:
            BackendError: once closed.
        """
        n = self._steps_due(dt_s)
        if n == 0:
            return
        cid, fingers = self._cid, self._fingers
        ph = self.config.physics
        dist = self.config.disturbance
        h = self._h
        script = self.experimenter
        te0 = self._trial_steps * h
        script.ensure(te0 + n * h)
        next_mass = script.next_mass_time()
        pulsing = script.pulse_active(te0, te0 + n * h)
        k, fc, hard = ph.contact_stiffness_mN_per_mm, ph.crush_force_mN, ph.crush_hardening_mN_per_mm
        fit_gap = ph.can_diameter_mm + dist.replace_clearance_mm
        mu_v2 = 2.0 * ph.mu_per_mm_s
        e = math.exp(-h / ph.tau_s)
        kv, u = ph.speed_per_V_mm_s, self._u
        limit = 2.0 * ph.stall_force_mN_per_V * ph.voltage_max_V / 1000.0 if self._stall_inv else 1e3
        weight = self._mass_kg() * ph.g_m_s2 * 1000.0  # mN
        reach = ph.can_diameter_mm + ph.roller_reach_mm
        for _ in range(n):
            ts = self._trial_steps * h  # trial time at the start of this step
            self._trial_steps += 1
            if ts >= next_mass:
                new = script.take_mass(ts)
                if new is not None:
                    self._set_mass(new)
                    weight = self._mass_kg() * ph.g_m_s2 * 1000.0
                next_mass = script.next_mass_time()
            if self._away and ts + h - self._away_since >= dist.replace_after_s and self._gap_mm() >= fit_gap:
                self._move_can((0.0, 0.0, BASE_HEIGHT_M))  # the experimenter puts it back
                self._grab()
                self._away = False
            pull = 0.0
            if self._hold < 0 and not self._away:
                if pulsing:
                    pull = script.pulse_mN(ts + 0.5 * h)  # the analytic model's mid-step value
                # The pads' rate strengthening (not in bullet's Coulomb friction): -2 mu_v F w, mN.
                (_, _, vz), _ = p.getBaseVelocity(self._can, physicsClientId=cid)
                # The net force along gravity, mN, positive down (vz is up: a falling can is braked).
                down = pull + mu_v2 * self._force * vz * 1000.0
                if down != 0.0:
                    pos, _ = p.getBasePositionAndOrientation(self._can, physicsClientId=cid)
                    p.applyExternalForce(
                        self._can, -1, (0.0, 0.0, -down / 1000.0), pos, p.WORLD_FRAME, physicsClientId=cid
                    )
            self._pull = pull
            vs = kv * (u - self._force * self._stall_inv)
            if ph.self_locking and (u >= 0.0 and vs < 0.0):
                vs = 0.0
            elif ph.self_locking and u < 0.0:
                vs = kv * u
            self._v = vs + (self._v - vs) * e
            q_rate = self._v / 2000.0  # each finger moves half the gap rate, m/s
            for link in (0, 1):
                p.setJointMotorControl2(
                    fingers, link, p.VELOCITY_CONTROL, targetVelocity=q_rate, force=limit,
                    physicsClientId=cid,
                )  # fmt: skip
            p.stepSimulation(physicsClientId=cid)
            force = self._force = self._measure_force()
            # The analytic wall's yield (return mapping) on the measured force: see the docstring.
            yield_mN = fc + hard * self._deform
            if force > yield_mN:
                self._deform += (force - yield_mN) / (k + hard)
            if self._hold >= 0 and force > 0.0 and 2.0 * ph.mu_static * force >= weight:
                p.removeConstraint(self._hold, physicsClientId=cid)  # the grip carries: let go
                self._hold = -1
            if not self._away and self._off_pads():
                if self._hold >= 0:
                    p.removeConstraint(self._hold, physicsClientId=cid)
                    self._hold = -1
                self._move_can(ASIDE_M)  # dropped: the experimenter takes it aside
                self._away = True
                self._away_since = ts + h
                self._force = 0.0
                continue
            if not self._away and self._hold < 0 and self._gap_mm() <= reach:
                (_, _, vz), _ = p.getBaseVelocity(self._can, physicsClientId=cid)
                w = -vz * 1000.0  # mm/s, positive down (slipping out with gravity)
                if abs(w) > SLIP_DEADBAND_MM_S:
                    self._roller += w * h

    def _measure_force(self) -> float:
        points = p.getContactPoints(self._fingers, self._can, 0, -1, physicsClientId=self._cid)
        return 1000.0 * sum(pt[9] for pt in points)

    def _gap_mm(self) -> float:
        ql = p.getJointState(self._fingers, 0, physicsClientId=self._cid)[0]
        qr = p.getJointState(self._fingers, 1, physicsClientId=self._cid)[0]
        return self.config.physics.gap_max_mm - 1000.0 * (ql + qr)

    def _can_z_w(self) -> tuple[float, float]:
        (_, _, z), _ = p.getBasePositionAndOrientation(self._can, physicsClientId=self._cid)
        (_, _, vz), _ = p.getBaseVelocity(self._can, physicsClientId=self._cid)
        return 1000.0 * (z - self._z0), 1000.0 * vz

    def _dropped(self) -> bool:
        return self._away or self._off_pads()

    def _off_pads(self) -> bool:
        """The can has left the pads: its top below them (slid out) or its bottom above them."""
        (_, _, z), _ = p.getBasePositionAndOrientation(self._can, physicsClientId=self._cid)
        half = CAN_HEIGHT_M / 2.0
        return z + half < BASE_HEIGHT_M - self._pad_half_len or z - half > BASE_HEIGHT_M + self._pad_half_len

    # -- sensors (sim_backends.gripper_sensors, the analytic gripper's model) --------------------
    def _sample(self) -> Reading:
        """The analytic gripper's sensor model (its kernel's sample) on this world's state."""
        st = self._st
        st[_k.S_T] = self._t
        st[_k.S_GAP] = self._gap_mm()
        st[_k.S_FORCE] = self._force
        st[_k.S_DEFORM] = self._deform
        st[_k.S_ROLLER] = self._roller
        st[_k.S_CAN] = _k.AWAY if self._dropped() else _k.GRIPPED  # (the sample asks: dropped?)
        reading = super()._sample()
        self._roller = st.item(_k.S_ROLLER)  # the encoder counts from the sample on
        return reading


__all__ = ["SENSOR_NAMES", "BulletGripper"]
