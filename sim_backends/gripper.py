"""Analytic two-finger gripper holding a thin-walled can (seed 001 section 2; docs/icd.md "The rigs").

Physics, integrated with fixed sub-steps of at most ``substep_s`` (parameters and the reasons for
them in :mod:`hil.config.gripper`; the implementation, for both cores, is
:func:`sim_backends.gripper_kernels.gripper_step`):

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
from sim_backends.faults import FaultInjector
from sim_backends.gripper_sensors import BLOCK, GripperSensorModel, gripper_spec, slot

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
    how often the rig is read or on the sensor noise. The queries are the kernels' own
    (:mod:`sim_backends.gripper_kernels`), on ``pulse_table`` and ``mass_table``: the script as arrays.
    """

    def __init__(self, config: DisturbanceConfig, seed: int) -> None:
        self.config = config
        # A pulse is (start_s, end_s, amplitude_mN, pi / duration_s).
        self.pulses: list[tuple[float, float, float, float]] = sorted(
            (s, s + d, a * 1000.0, math.pi / d) for s, a, d in config.pulses
        )
        self.masses: list[tuple[float, float]] = sorted(config.mass_changes, key=lambda e: e[0])
        self._tables()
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
        self._tables()

    def _tables(self) -> None:
        """The script as the kernels read it (sim_backends.gripper_kernels), rebuilt as it grows:
        one row (start s, end s, amplitude mN, pi / duration 1/s) per pulse, (time s, extra g)
        per mass change, in time order."""
        self.pulse_table = np.array(self.pulses, dtype=float).reshape(-1, 4)
        self.mass_table = np.array(self.masses, dtype=float).reshape(-1, 2)

    # -- queries (trial time only moves forward) --------------------------------------------------
    def next_mass_time(self) -> float:
        """Trial time of the next mass change, s (inf if none)."""
        return _k.next_mass_time(self.mass_table, self._mass_i)

    def take_mass(self, t: float) -> float | None:
        """The extra mass (g) set by changes due at or before ``t`` (the last one), None if none."""
        i = self._mass_i
        due = self._mass_i = _k.masses_due(self.mass_table, i, t)
        return float(self.mass_table[due - 1, 1]) if due > i else None

    def pulse_active(self, t0: float, t1: float) -> bool:
        """True if any pulse acts during (t0, t1)."""
        i = self._pulse_i = _k.pulses_from(self.pulse_table, self._pulse_i, t0)
        return _k.pulse_active(self.pulse_table, i, t0, t1)

    def pulse_mN(self, t: float) -> float:
        """The experimenter's force on the can at trial time ``t``, mN (positive down)."""
        i = self._pulse_i = _k.pulses_from(self.pulse_table, self._pulse_i, t)
        return _k.pulse_sum(self.pulse_table, i, t)

    def events(self, until_s: float) -> tuple[list[tuple[float, float]], list[tuple[float, float, float]]]:
        """The script up to ``until_s``: mass changes (t_s, extra_g) and pulses (start_s, N, duration_s)."""
        self.ensure(until_s)
        masses = [m for m in self.masses if m[0] <= until_s]
        pulses = [(s, a / 1000.0, e - s) for s, e, a, _ in self.pulses if s <= until_s]
        return masses, pulses


class GripperSim(GripperSensorModel, SimulatedBackend):
    """The two-finger gripper and its can as an analytic model behind the backend contract.

    The physics and the sensors are :func:`sim_backends.gripper_kernels.gripper_step`, run as the
    core selected when the sim is built asks (:func:`hil.core.numerics.fast`: compiled, else the
    same function interpreted): a read's sub-steps and its sample are one call. The whole state
    lives in one float64 array, which the kernel updates in place; the attributes (``_gap``,
    ``_force``, ...) are views of it.

    Args:
        config: physics, sensors, experimenter and initial state.
        clock: the loop's clock; the physics is advanced to ``clock.now()`` on every read and write.
        seed: seed of the sensor noise (and of the experimenter unless its config pins one).
    """

    _gap = slot(_k.S_GAP, "finger gap, mm")
    _v = slot(_k.S_V, "closing speed, mm/s")
    _force = slot(_k.S_FORCE, "true grip force, mN")
    _deform = slot(_k.S_DEFORM, "permanent deformation of the can, mm")
    _width = slot(_k.S_WIDTH, "can width, mm")
    _z = slot(_k.S_Z, "distance slid, mm")
    _w = slot(_k.S_W, "slip velocity, mm/s")
    _roller = slot(_k.S_ROLLER, "roller travel since the last sample, mm")
    _extra_g = slot(_k.S_EXTRA, "extra mass, g")
    _away_since = slot(_k.S_AWAY_SINCE, "trial time the can left the pads, s")
    _te = slot(_k.S_TE, "trial time, s")
    _t = slot(_k.S_T, "backend time, s")
    _u = slot(_k.S_U, "held motor voltage, V")

    def __init__(self, config: GripperSimConfig, *, clock: Clock, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        p = config.physics
        self._umin, self._umax = p.voltage_min_V, p.voltage_max_V
        self.spec = gripper_spec(p, config.noise)
        self._sensor_model(_k.pack_parameters(config))
        self._opened = False
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._injector = FaultInjector(self.spec, np.random.default_rng(seed))
        self.reset(seed)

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
            st.item(_k.S_RAMP_FROM),
            st.item(_k.S_RAMP_TO),
            st.item(_k.S_RAMP_T0),
            bool(st.item(_k.S_RAMPING)),
        )

    @_ramp.setter
    def _ramp(self, value: tuple[float, float, float, bool]) -> None:
        self._st[_k.S_RAMP_FROM : _k.S_RAMPING + 1] = value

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
        values = np.empty(6)
        self._step(self._clock.now() - self._st.item(_k.S_T), values)
        return self._injector.reading(self._st.item(_k.S_T), values)

    def write(self, command: Command) -> None:
        if not self._opened:
            raise BackendError("gripper sim: write() before open()")
        self._sync()  # the previous command acted until this very moment (zero-order hold)
        u = float(command.values[0]) if command.enable else 0.0
        if not math.isfinite(u):
            raise BackendError(f"gripper sim: non-finite motor voltage {u!r}")
        self._st[_k.S_U] = min(max(u, self._umin), self._umax)  # the amplifier saturates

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
        st = self._st
        st[:] = 0.0  # at rest, 0 V, nothing slid or deformed, no mass ramp, trial time 0
        st[_k.S_GAP] = min(max(init.gap_mm, 0.0), p.gap_max_mm)
        st[_k.S_WIDTH] = p.can_diameter_mm
        st[_k.S_EXTRA] = init.extra_mass_g
        st[_k.S_CAN] = HELD if init.can_present else AWAY
        st[_k.S_T] = st[_k.S_SAMPLE_T] = self._clock.now()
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
            "crushing": 1.0 if self._force > p.crush_force_mN else 0.0,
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

    # -- physics (sim_backends.gripper_kernels) --------------------------------------------------
    def _sync(self) -> None:
        dt = self._clock.now() - self._st.item(_k.S_T)
        if dt > 0:
            self._step(dt, None)

    def _contact_update(self) -> None:
        """Grip force (and yielding) for the current gap; the experimenter lets go once it carries
        (the kernel's contact, for a can put between fingers that already squeeze it)."""
        st, prm = self._st, self._prm
        if self._can == AWAY:
            st[_k.S_FORCE] = 0.0
            return
        force, deform, width = _k.contact(
            st.item(_k.S_GAP),
            st.item(_k.S_WIDTH),
            st.item(_k.S_DEFORM),
            prm.item(_k.P_K),
            prm.item(_k.P_FC),
            prm.item(_k.P_HARD),
            prm.item(_k.P_DIAMETER),
        )
        st[_k.S_FORCE], st[_k.S_DEFORM], st[_k.S_WIDTH] = force, deform, width
        weight = (prm.item(_k.P_CAN_G) + st.item(_k.S_EXTRA)) * prm.item(_k.P_G)
        if self._can == HELD and _k.grips(force, prm.item(_k.P_MU_S2), weight):
            self._can = GRIPPED

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` seconds with the held voltage, in equal sub-steps <= ``substep_s``."""
        if dt_s > 0:
            self._step(dt_s, None)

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
                script.ensure(te1)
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
        self._kernel(st, self._prm, script.pulse_table, script.mass_table, self._normal_block, values)
        if dt_s > 0:
            script._pulse_i = int(st.item(_k.S_PULSE_I))
            script._mass_i = int(st.item(_k.S_MASS_I))


__all__ = ["SENSOR_NAMES", "Experimenter", "GripperSim"]
