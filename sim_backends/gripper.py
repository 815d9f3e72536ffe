"""Analytic two-finger gripper holding a thin-walled can (seed 001 section 2; docs/icd.md "The rigs").

Physics, integrated with fixed sub-steps of at most ``substep_s`` (parameters and the reasons for
them in :mod:`hil.config.gripper`):

* finger drive: closing speed v (mm/s, positive closes the gap), v' = (v* - v) / tau with
  v* = K_v (u - F / stall_force_per_V), solved exactly over each sub-step (u held: zero-order hold,
  F held over the sub-step). The gear is self-locking: v* >= 0 for u >= 0, so 0 V stops the fingers
  (after coasting for ~tau) and holds the gap, and the grip force with it; u < 0 opens at K_v u.
  End stops at gap 0 and gap_max (inelastic);
* contact: squeeze = can width - gap, grip force F = k * squeeze (both contacts together). The can
  wall is elastic-plastic with linear hardening: once F would exceed crush_force + H d (d the
  permanent deformation), the wall yields (return mapping: the excess squeeze becomes deformation),
  so the can's width shrinks for good and a re-closed gripper meets it at a smaller gap;
* the can, vertically, on the two contacts (Coulomb, two contacts): it sticks while
  |m g + P| <= 2 mu_s F (P the experimenter's pull, positive down); otherwise it slides with
  m a = m g + P - sign(w) 2 F (mu_k + mu_v |w|), integrated implicitly in the rate-strengthening part.
  A can that slides contact_length (either way) from where it was put leaves the pads: dropped.
  Opened fingers (F = 0) let it fall freely, off the pads within ~0.1 s. A dropped can gives no
  force until the experimenter puts it back (see :class:`~hil.config.gripper.DisturbanceConfig`);
* the experimenter holds a can put between the fingers until the grip can carry its weight
  (2 mu_s F >= m g), changes the extra mass and pulls or pushes the can, as scripted.

Sensors (what the rig would report): the slip sensor is a roller encoder: it reads the magnitude of
the can's mean slip velocity over the interval since the previous sample, with count jitter while it
turns, quantised, clipped to its range, and 0 when the can is out of the roller's reach; the force
sensor is a strain gauge on one finger: Gaussian noise, the failure offset, quantised, clipped to
0..2500 mN; the finger gap comes from the drive's encoder. ``contact`` is the firmware's contact bit
(true force > 0). ``crush_button`` is the paper's operator button, pressed by the simulator while the
force exceeds the crush force or the can deformed since the previous sample. ``dropped`` is a
simulation-only truth channel (1 while no can is between the fingers): a real rig has no such sensor,
and the task infers a drop from the force falling to zero.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

import sim_backends.gripper_kernels as _k
from hil.common.errors import BackendError
from hil.core.backend import Command, Fault, Reading, SimulatedBackend
from learners.jit import compiled
from sim_backends.faults import FaultInjector
from sim_backends.gripper_sensors import BLOCK, GripperSensorModel, gripper_spec

if TYPE_CHECKING:
    from hil.config.gripper import DisturbanceConfig, GripperSimConfig
    from hil.core.clock import Clock

SENSOR_NAMES = ("slip_mm_s", "force_mN", "finger_gap_mm", "contact", "crush_button", "dropped")
SLIP, FORCE, GAP, CONTACT, CRUSH, DROPPED = range(6)

# Where the can is: held between the open fingers by the experimenter, carried by the grip (it may
# slip), or away (dropped, or not yet put back).
HELD, GRIPPED, AWAY = range(3)

# Random numbers are drawn in blocks: one numpy call per few thousand ticks instead of three per tick.
# The "paper" experimenter is drawn this many seconds ahead at a time.
_CHUNK_S = 30.0
# Minor displacements keep this far (s) from a major one, so that the major one stands alone.
_MAJOR_GUARD_S = 0.5


class Experimenter:
    """The scripted experimenter: extra mass and manual displacements, as functions of trial time.

    Events are played in time order; the "paper" pattern is drawn ``_CHUNK_S`` ahead at a time from
    three generators of its own (majors, minors, masses), so it depends on the seed only, never on
    how often the rig is read or on the sensor noise.
    """

    def __init__(self, config: DisturbanceConfig, seed: int) -> None:
        self.config = config
        # A pulse is (start_s, end_s, amplitude_mN, pi / duration_s).
        self.pulses: list[tuple[float, float, float, float]] = sorted(
            (s, s + d, a * 1000.0, math.pi / d) for s, a, d in config.pulses
        )
        self.masses: list[tuple[float, float]] = sorted(config.mass_changes, key=lambda e: e[0])
        self._pulse_i = 0  # pulses before this index have ended
        self._mass_i = 0  # the next mass change to play
        self.horizon_s = math.inf
        if config.script == "paper":
            self.horizon_s = 0.0
            majors, minors, masses = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
            self._rng_major, self._rng_minor, self._rng_mass = majors, minors, masses
            self._major_k = 0
            self._next_minor_s = float(minors.uniform(*config.minor_every_s))
            self._next_mass_s = float(masses.uniform(*config.mass_every_s))

    # -- the "paper" pattern ---------------------------------------------------------------------
    def _major_time(self, k: int) -> float:
        c = self.config
        return c.major_at_s if k == 0 else c.major_at_s + k * c.major_every_s

    def _near_major(self, t: float) -> bool:
        c = self.config
        if not math.isfinite(c.major_at_s):
            return False
        if math.isfinite(c.major_every_s):
            k0 = max(0, math.floor((t - c.major_at_s) / c.major_every_s))
            candidates: tuple[int, ...] = (k0, k0 + 1)
        else:
            candidates = (0,)
        for k in candidates:
            tm = self._major_time(k)
            if tm - _MAJOR_GUARD_S < t < tm + c.major_duration_s + _MAJOR_GUARD_S:
                return True
        return False

    def ensure(self, until_s: float) -> None:
        """Draw the pattern far enough to cover trial times up to ``until_s``."""
        if until_s < self.horizon_s:
            return
        c = self.config
        new_pulses: list[tuple[float, float, float, float]] = []
        new_masses: list[tuple[float, float]] = []
        while self.horizon_s <= until_s:
            end = self.horizon_s + _CHUNK_S
            while True:
                t = self._major_time(self._major_k)
                if not t < end:
                    break
                amp = c.major_N * (1.0 + 0.1 * (2.0 * float(self._rng_major.random()) - 1.0))
                d = c.major_duration_s
                new_pulses.append((t, t + d, amp * 1000.0, math.pi / d))
                self._major_k += 1
                if not math.isfinite(c.major_every_s):
                    self._major_k = 1 << 62  # only one major pull
                    break
            while self._next_minor_s < end:
                t = self._next_minor_s
                r = self._rng_minor
                amp = float(r.uniform(*c.minor_N))
                d = float(r.uniform(*c.minor_duration_s))
                if float(r.random()) < c.minor_up_fraction:
                    amp = -amp
                if not self._near_major(t) and d > 0.0:
                    new_pulses.append((t, t + d, amp * 1000.0, math.pi / d))
                self._next_minor_s += float(r.uniform(*c.minor_every_s))
            while self._next_mass_s < end:
                mass = float(self._rng_mass.uniform(0.0, 40.0))
                if c.mass_step_g > 0:
                    mass = min(40.0, round(mass / c.mass_step_g) * c.mass_step_g)
                new_masses.append((self._next_mass_s, mass))
                self._next_mass_s += float(self._rng_mass.uniform(*c.mass_every_s))
            self.horizon_s = end
        # New events all start at or after the old horizon, later than anything already played, so
        # the played prefix (and the indices into it) survive the re-sort.
        self.pulses = sorted(self.pulses + new_pulses)
        self.masses = sorted(self.masses + new_masses, key=lambda e: e[0])

    # -- queries (trial time only moves forward) --------------------------------------------------
    def next_mass_time(self) -> float:
        """Trial time of the next mass change, s (inf if none)."""
        return self.masses[self._mass_i][0] if self._mass_i < len(self.masses) else math.inf

    def take_mass(self, t: float) -> float | None:
        """The extra mass (g) set by changes due at or before ``t`` (the last one), None if none."""
        mass = None
        masses = self.masses
        i = self._mass_i
        while i < len(masses) and masses[i][0] <= t:
            mass = masses[i][1]
            i += 1
        self._mass_i = i
        return mass

    def pulse_active(self, t0: float, t1: float) -> bool:
        """True if any pulse acts during (t0, t1)."""
        pulses = self.pulses
        i = self._pulse_i
        while i < len(pulses) and pulses[i][1] <= t0:
            i += 1
        self._pulse_i = i
        while i < len(pulses) and pulses[i][0] < t1:
            if pulses[i][1] > t0:
                return True
            i += 1
        return False

    def pulse_mN(self, t: float) -> float:
        """The experimenter's force on the can at trial time ``t``, mN (positive down)."""
        pulses = self.pulses
        i = self._pulse_i
        while i < len(pulses) and pulses[i][1] <= t:
            i += 1
        self._pulse_i = i
        total = 0.0
        while i < len(pulses) and pulses[i][0] <= t:
            start, end, amp, w = pulses[i]
            if t < end:
                total += amp * math.sin(w * (t - start))
            i += 1
        return total

    def events(self, until_s: float) -> tuple[list[tuple[float, float]], list[tuple[float, float, float]]]:
        """The script up to ``until_s``: mass changes (t_s, extra_g) and pulses (start_s, N, duration_s)."""
        self.ensure(until_s)
        masses = [m for m in self.masses if m[0] <= until_s]
        pulses = [(s, a / 1000.0, e - s) for s, e, a, _ in self.pulses if s <= until_s]
        return masses, pulses


class GripperSim(GripperSensorModel, SimulatedBackend):
    """The two-finger gripper and its can as an analytic model behind the backend contract.

    Args:
        config: physics, sensors, experimenter and initial state.
        clock: the loop's clock; the physics is advanced to ``clock.now()`` on every read and write.
        seed: seed of the sensor noise (and of the experimenter unless its config pins one).
    """

    def __init__(self, config: GripperSimConfig, *, clock: Clock, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        p = config.physics
        n = config.noise
        self._kv = p.speed_per_V_mm_s
        self._tau = p.tau_s
        self._stall_inv = 0.0 if math.isinf(p.stall_force_mN_per_V) else 1.0 / p.stall_force_mN_per_V
        self._k = p.contact_stiffness_mN_per_mm
        self._fc = p.crush_force_mN
        self._hard = p.crush_hardening_mN_per_mm
        self._gap_max = p.gap_max_mm
        self._umin, self._umax = p.voltage_min_V, p.voltage_max_V
        self.spec = gripper_spec(p, n)
        self._opened = False
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._injector = FaultInjector(self.spec, np.random.default_rng(seed))
        self.reset(seed)

    # -- contract ------------------------------------------------------------------------------
    def open(self) -> None:
        self._opened = True
        self._t = self._clock.now()
        self._sample_t = self._t

    def close(self) -> None:
        if self._opened:
            self.safe()
        self._opened = False

    def safe(self) -> None:
        """0 V: the self-locking drive stops the fingers and holds the grip (dropping the can is
        never the safe choice)."""
        self._sync()
        self._u = 0.0

    def read(self) -> Reading:
        if not self._opened:
            raise BackendError("gripper sim: read() before open()")
        self._sync()
        return self._sample()

    def write(self, command: Command) -> None:
        if not self._opened:
            raise BackendError("gripper sim: write() before open()")
        self._sync()  # the previous command acted until this very moment (zero-order hold)
        u = float(command.values[0]) if command.enable else 0.0
        if not math.isfinite(u):
            raise BackendError(f"gripper sim: non-finite motor voltage {u!r}")
        self._u = min(max(u, self._umin), self._umax)  # the amplifier saturates

    def reset(self, seed: int | None = None) -> None:
        """Back to the initial state with a fresh can; the experimenter's script restarts at trial
        time 0 (replayed identically unless ``seed`` changes it)."""
        if seed is not None:
            self._seed = seed
            self._rng = np.random.default_rng(seed)
        cfg = self.config
        p = cfg.physics
        init = cfg.initial
        script_seed = cfg.disturbance.seed if cfg.disturbance.seed is not None else self._seed
        self.experimenter = Experimenter(cfg.disturbance, script_seed)
        self._gap = min(max(init.gap_mm, 0.0), p.gap_max_mm)
        self._v = 0.0
        self._u = 0.0
        self._deform = 0.0
        self._width = p.can_diameter_mm
        self._extra_g = init.extra_mass_g
        self._ramp = (0.0, 0.0, 0.0, False)  # extra mass ramp: from g, to g, start s, active
        self._can = HELD if init.can_present else AWAY
        self._away_since = 0.0
        self._z = 0.0
        self._w = 0.0
        self._roller = 0.0
        self._force = 0.0
        self._te = 0.0
        self._t = self._clock.now()
        self._sample_t = self._t
        self._slip_reading = 0.0
        self._deform_sampled = 0.0
        self._injector.rng = self._rng  # frame loss and noise bursts draw from the sim's generator
        self._injector.reset(self._t)
        self._refill()
        # A can put between fingers that already squeeze it is carried (or crushed) from the start.
        self._contact_update()

    def inject(self, fault: Fault) -> None:
        self._injector.inject(fault)

    @property
    def truth(self) -> dict[str, float]:
        p = self.config.physics
        mass = p.can_mass_g + self._extra_g
        pull = self.experimenter.pulse_mN(self._te) if self._can == GRIPPED else 0.0
        present = self._can != AWAY
        return {
            "t": self._t,
            "trial_time_s": self._te,
            "motor_voltage_V": self._u,
            "finger_gap_mm": self._gap,
            "finger_speed_mm_s": self._v,
            "can_width_mm": self._width,
            "penetration_mm": max(0.0, self._width - self._gap) if present else 0.0,
            "grip_force_mN": self._force,
            "crush_deformation_mm": self._deform,
            "crushing": 1.0 if self._force > self._fc else 0.0,
            "extra_mass_g": self._extra_g,
            "mass_g": mass,
            "disturbance_mN": pull,
            "load_mN": mass * p.g_m_s2 + pull,
            "friction_capacity_mN": 2.0 * p.mu_static * self._force,
            "slip_velocity_mm_s": self._w,
            "slid_mm": self._z,
            "held_by_experimenter": 1.0 if self._can == HELD else 0.0,
            "dropped": 0.0 if present else 1.0,
        }

    # -- physics -------------------------------------------------------------------------------
    def _sync(self) -> None:
        dt = self._clock.now() - self._t
        if dt > 0:
            self.advance(dt)

    def _contact_update(self) -> None:
        """Grip force (and yielding) for the current gap; the experimenter lets go once it carries."""
        p = self.config.physics
        if self._can == AWAY:
            self._force = 0.0
            return
        squeeze = self._width - self._gap
        force = self._k * squeeze if squeeze > 0.0 else 0.0
        yield_mN = self._fc + self._hard * self._deform
        if force > yield_mN:
            dd = (force - yield_mN) / (self._k + self._hard)
            self._deform += dd
            self._width = p.can_diameter_mm - self._deform
            force = yield_mN + self._hard * dd
        self._force = force
        if (
            self._can == HELD
            and force > 0.0
            and 2.0 * p.mu_static * force >= (p.can_mass_g + self._extra_g) * p.g_m_s2
        ):
            self._can = GRIPPED

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` seconds with the held voltage, in equal sub-steps <= ``substep_s``."""
        if dt_s <= 0:
            return
        cfg = self.config
        p = cfg.physics
        dist = cfg.disturbance
        n = max(1, math.ceil(dt_s / cfg.substep_s - 1e-9))
        h = dt_s / n
        te0 = self._te
        te1 = te0 + dt_s
        script = self.experimenter
        script.ensure(te1)
        next_mass = script.next_mass_time()
        pulsing = script.pulse_active(te0, te1)
        ramp_s = dist.mass_ramp_s
        ramp_from, ramp_to, ramp_t0, ramping = self._ramp

        e = math.exp(-h / self._tau)
        relax = self._tau * (1.0 - e)
        kv, stall_inv, k, fc, hard = self._kv, self._stall_inv, self._k, self._fc, self._hard
        locking = self.config.physics.self_locking
        gap_max = self._gap_max
        diameter = p.can_diameter_mm
        mu_s2, mu_k2, mu_v2 = 2.0 * p.mu_static, 2.0 * p.mu_kinetic, 2.0 * p.mu_per_mm_s
        mu_pk2 = 2.0 * p.mu_creep_peak
        v_creep, v_weak = p.creep_speed_mm_s, p.weakening_speed_mm_s
        creep_slope2 = (mu_pk2 - mu_s2) / v_creep  # 2 d(mu)/d|w| in the creep band, per mm/s
        rubber = p.friction == "rubber"
        g = p.g_m_s2
        length = p.contact_length_mm
        reach = p.roller_reach_mm
        replace_after = dist.replace_after_s
        clearance = dist.replace_clearance_mm
        can_g = p.can_mass_g
        u = self._u
        v_open = kv * u  # opening (u < 0): the drive runs free, the grip only helps it
        gap, v, force, deform, width = self._gap, self._v, self._force, self._deform, self._width
        can, z, w, roller, extra = self._can, self._z, self._w, self._roller, self._extra_g
        mass = can_g + extra
        weight = mass * g  # g * m/s^2 = mN
        acc = 1000.0 / mass  # mm/s^2 per mN

        for i in range(n):
            ts = te0 + i * h
            if ts >= next_mass:
                new = script.take_mass(ts)
                if new is not None:
                    if ramp_s > 0.0:  # the experimenter lowers the weight in (or lifts it out)
                        ramp_from, ramp_to, ramp_t0, ramping = extra, new, ts, True
                    else:
                        extra = new
                        mass = can_g + extra
                        weight = mass * g
                        acc = 1000.0 / mass
                next_mass = script.next_mass_time()
            if ramping:
                frac = (ts + h - ramp_t0) / ramp_s
                if frac >= 1.0:
                    frac, ramping = 1.0, False
                extra = ramp_from + (ramp_to - ramp_from) * frac
                mass = can_g + extra
                weight = mass * g
                acc = 1000.0 / mass
            # Drive: exact over the sub-step for the target speed set by the force at its start.
            if u >= 0.0:
                vs = kv * (u - force * stall_inv)
                if vs < 0.0 and locking:
                    vs = 0.0  # self-locking: the load stalls the drive but cannot back-drive it
            elif locking:
                vs = v_open
            else:
                vs = kv * (u - force * stall_inv)  # back-drivable: the squeeze helps it open
            v1 = vs + (v - vs) * e
            gap -= vs * h + (v - vs) * relax
            if gap <= 0.0:
                gap = 0.0
                if v1 > 0.0:
                    v1 = 0.0
            elif gap >= gap_max:
                gap = gap_max
                if v1 < 0.0:
                    v1 = 0.0
            v = v1
            if can == AWAY:
                force = 0.0
                if ts + h - self._away_since >= replace_after and gap >= width + clearance:
                    can, z, w = HELD, 0.0, 0.0  # the experimenter puts the can back
                continue
            # Contact, with the can wall yielding beyond its (hardening) crush force.
            squeeze = width - gap
            if squeeze > 0.0:
                force = k * squeeze
                yield_mN = fc + hard * deform
                if force > yield_mN:
                    dd = (force - yield_mN) / (k + hard)
                    deform += dd
                    width = diameter - deform
                    force = yield_mN + hard * dd
            else:
                force = 0.0
            if can == HELD:
                if force > 0.0 and mu_s2 * force >= weight:
                    can = GRIPPED  # the grip carries the can: the experimenter lets go
                continue
            load = (weight + script.pulse_mN(ts + 0.5 * h)) if pulsing else weight
            if w == 0.0 and -mu_s2 * force <= load <= mu_s2 * force:
                continue  # static friction holds
            sign = 1.0 if w > 0.0 or (w == 0.0 and load > 0.0) else -1.0
            aw = w * sign
            if not rubber:
                # Coulomb part explicit, rate-strengthening part implicit (stiff when gripped hard).
                w1 = (w + h * acc * (load - sign * mu_k2 * force)) / (1.0 + h * acc * mu_v2 * force)
            elif aw < v_creep:
                # Creep band: mu rises from mu_static to mu_creep_peak, implicit (stiff at a hard
                # grip: time constant ~3 ms at 1 N on a 70 g can).
                w1 = (w + h * acc * (load - sign * mu_s2 * force)) / (
                    1.0 + h * acc * (creep_slope2 + mu_v2) * force
                )
                if w1 * sign > v_creep:  # left the band within the sub-step: continue explicitly
                    w1 = w + h * acc * (load - sign * (mu_pk2 + mu_v2 * aw) * force)
            else:
                # Past the peak the rubber's friction weakens towards mu_kinetic (explicit: the
                # weakening is destabilising, never stiff).
                mu2 = mu_k2 + (mu_pk2 - mu_k2) * math.exp(-(aw - v_creep) / v_weak) + mu_v2 * aw
                w1 = w + h * acc * (load - sign * mu2 * force)
            if w1 * sign < 0.0:
                w1 = 0.0  # friction stopped the can within the sub-step
            dz = 0.5 * (w + w1) * h
            z += dz
            w = w1
            if gap <= width + reach:
                roller += dz
            if z >= length or z <= -length:
                can, force, w = AWAY, 0.0, 0.0  # off the pads: dropped
                self._away_since = ts + h

        self._gap, self._v, self._force, self._deform, self._width = gap, v, force, deform, width
        self._can, self._z, self._w, self._roller, self._extra_g = can, z, w, roller, extra
        self._ramp = (ramp_from, ramp_to, ramp_t0, ramping)
        self._te = te1
        self._t += dt_s

    # -- sensors (sim_backends.gripper_sensors) -------------------------------------------------
    def _true_gap_mm(self) -> float:
        return self._gap

    def _gap_limit_mm(self) -> float:
        return self._gap_max

    def _crush_force_mN(self) -> float:
        return self._fc

    def _can_dropped(self) -> bool:
        return self._can == AWAY

    def _force_offset_mN(self) -> float:
        cfg = self.config
        return cfg.force_offset_mN if self._te >= cfg.force_offset_from_s else 0.0


def _slot(i: int, doc: str) -> property:
    """An attribute of GripperSim kept as element ``i`` of FastGripperSim's state array."""

    def get(self: FastGripperSim) -> float:
        return self._st.item(i)  # a Python float (indexing gives a numpy scalar, slow to compute with)

    def set_(self: FastGripperSim, value: float) -> None:
        self._st[i] = value

    return property(get, set_, doc=doc)


class FastGripperSim(GripperSim):
    """:class:`GripperSim` on the fast core: a read's sub-steps and its sample in one compiled call.

    The same model and results (bit for bit; :mod:`sim_backends.gripper_kernels`): the state that
    :meth:`GripperSim.advance` and the sensors carry lives in one float64 array, which the kernel
    updates in place; the attributes of the reference (``_gap``, ``_force``, ...) are views of it,
    so everything else (truth, reset, the contact update, safe, write) is GripperSim's own code.
    Built by :func:`sim_backends.create_analytic` when :func:`hil.core.numerics.fast` is True.
    """

    _gap = _slot(_k.S_GAP, "finger gap, mm")
    _v = _slot(_k.S_V, "closing speed, mm/s")
    _force = _slot(_k.S_FORCE, "true grip force, mN")
    _deform = _slot(_k.S_DEFORM, "permanent deformation of the can, mm")
    _width = _slot(_k.S_WIDTH, "can width, mm")
    _z = _slot(_k.S_Z, "distance slid, mm")
    _w = _slot(_k.S_W, "slip velocity, mm/s")
    _roller = _slot(_k.S_ROLLER, "roller travel since the last sample, mm")
    _extra_g = _slot(_k.S_EXTRA, "extra mass, g")
    _away_since = _slot(_k.S_AWAY_SINCE, "trial time the can left the pads, s")
    _te = _slot(_k.S_TE, "trial time, s")
    _t = _slot(_k.S_T, "backend time, s")
    _u = _slot(_k.S_U, "held motor voltage, V")
    _sample_t = _slot(_k.S_SAMPLE_T, "backend time of the last sample, s")
    _slip_reading = _slot(_k.S_SLIP_READING, "last slip reading, mm/s")
    _deform_sampled = _slot(_k.S_DEFORM_SAMPLED, "deformation at the last sample, mm")

    def __init__(self, config: GripperSimConfig, *, clock: Clock, seed: int = 0) -> None:
        self._st = np.zeros(_k.S_SIZE)
        self._normal_block = np.zeros((BLOCK, 3))
        self._script_of: Experimenter | None = None  # whose events _pulses and _masses hold
        self._pulses = np.zeros((0, 4))
        self._masses = np.zeros((0, 2))
        self._kernel = compiled(_k.gripper_step)
        super().__init__(config, clock=clock, seed=seed)
        self._prm = _k.pack_parameters(config, kv=self._kv, stall_inv=self._stall_inv)
        # Compile (or load from numba's cache) now, on a copy of the state that asks for nothing:
        # the first call costs ~0.5 s, which would otherwise land in the loop's first tick.
        idle = self._st.copy()
        idle[_k.S_DT] = idle[_k.S_SAMPLE] = 0.0
        self._kernel(idle, self._prm, self._pulses, self._masses, self._normal_block, np.empty(6))

    @property
    def _can(self) -> int:
        """Where the can is: HELD, GRIPPED or AWAY."""
        return int(self._st.item(_k.S_CAN))

    @_can.setter
    def _can(self, value: int) -> None:
        self._st[_k.S_CAN] = value

    @property
    def _ramp(self) -> tuple[float, float, float, bool]:
        """The extra mass ramp: from g, to g, start s, active."""
        st = self._st
        return (
            float(st[_k.S_RAMP_FROM]),
            float(st[_k.S_RAMP_TO]),
            float(st[_k.S_RAMP_T0]),
            bool(st[_k.S_RAMPING]),
        )

    @_ramp.setter
    def _ramp(self, value: tuple[float, float, float, bool]) -> None:
        self._st[_k.S_RAMP_FROM : _k.S_RAMPING + 1] = value

    @property
    def _draw(self) -> int:
        """Draws of the normal block used so far."""
        return int(self._st.item(_k.S_DRAW))

    @_draw.setter
    def _draw(self, value: int) -> None:
        self._st[_k.S_DRAW] = value

    def _refill(self) -> None:
        # The same draws as GripperSensorModel._refill, kept as an array for the kernel.
        self._normal_block = self._rng.standard_normal((BLOCK, 3))
        self._draw = 0

    def _step(self, dt_s: float, values: np.ndarray | None) -> None:
        """Advance ``dt_s`` (if positive), then sample into ``values`` unless None: one kernel call.

        Scalars go in and out of the state array one element at a time, as Python floats: numpy
        scalars (what indexing returns) would make every comparison in the script's queries slow.
        """
        st = self._st
        script = self.experimenter
        if dt_s > 0:
            te1 = st.item(_k.S_TE) + dt_s
            if te1 >= script.horizon_s:
                script.ensure(te1)  # (Experimenter.pulse_active is the kernel's, on the arrays)
            if (
                script is not self._script_of
                or len(script.pulses) != len(self._pulses)
                or len(script.masses) != len(self._masses)
            ):
                self._pulses = np.array(script.pulses, dtype=float).reshape(-1, 4)
                self._masses = np.array(script.masses, dtype=float).reshape(-1, 2)
                self._script_of = script
            st[_k.S_DT] = dt_s
            st[_k.S_PULSE_I] = script._pulse_i
            st[_k.S_MASS_I] = script._mass_i
        else:
            st[_k.S_DT] = 0.0
        if values is None:
            st[_k.S_SAMPLE] = 0.0
            values = st  # unused by the kernel: any float64 vector of the same type
        else:
            st[_k.S_SAMPLE] = 1.0
            if st.item(_k.S_DRAW) >= BLOCK:
                self._refill()
        self._kernel(st, self._prm, self._pulses, self._masses, self._normal_block, values)
        if dt_s > 0:
            script._pulse_i = int(st.item(_k.S_PULSE_I))
            script._mass_i = int(st.item(_k.S_MASS_I))

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` seconds with the held voltage (GripperSim.advance, compiled)."""
        if dt_s <= 0:
            return
        self._step(dt_s, None)

    def write(self, command: Command) -> None:
        # GripperSim.write with the state array read and written directly (its properties cost
        # ~0.1 us an access, a third of a write).
        if not self._opened:
            raise BackendError("gripper sim: write() before open()")
        st = self._st
        dt_s = self._clock.now() - st.item(_k.S_T)
        if dt_s > 0:
            self._step(dt_s, None)  # the previous command acted until this very moment
        u = float(command.values[0]) if command.enable else 0.0
        if not math.isfinite(u):
            raise BackendError(f"gripper sim: non-finite motor voltage {u!r}")
        st[_k.S_U] = min(max(u, self._umin), self._umax)  # the amplifier saturates

    def read(self) -> Reading:
        if not self._opened:
            raise BackendError("gripper sim: read() before open()")
        values = np.empty(6)
        self._step(self._clock.now() - self._st.item(_k.S_T), values)
        return self._injector.reading(self._st.item(_k.S_T), values)

    def _sample(self) -> Reading:
        values = np.empty(6)
        self._step(0.0, values)
        return self._injector.reading(self._st.item(_k.S_T), values)


__all__ = ["SENSOR_NAMES", "Experimenter", "FastGripperSim", "GripperSim"]
