"""Oracles for the gripper's kernels: the formulations the project ran before each kernel became
the one implementation, kept here to check the kernels against (importable as
``gripper_oracles``: pytest puts ``tests/`` on the path).

* :class:`LoopGripperSim`: the analytic gripper with ``GripperSim.advance``'s interpreted sub-step
  loop, the experimenter's list-based queries and ``GripperSensorModel._sample`` (Python's
  ``round``, ``min``/``max``) as they were; the kernel (sim_backends/gripper_kernels.py) must
  give the same readings and truth bit for bit.
* :func:`oracle_sample`: that sensor sample as a function of the state (for the pybullet gripper).
* :class:`FilterpyGripperKalman`: the gripper's Kalman filter on filterpy's ``KalmanFilter``
  (predict, Joseph-form update, ``update_sequential``, numpy's matrix products and LAPACK's
  inverse); hil/core/gripper_kalman_kernel.py must follow it to 1e-12 relative.
* :func:`raw_filter_oracle`: RawFilter's numpy formulation (a mask of the missing values).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from hil.config.filter import GripperKalmanConfig
from hil.config.gripper import GripperSimConfig
from hil.core.backend import Reading
from hil.core.clock import Clock
from sim_backends.gripper import AWAY, GRIPPED, HELD, Experimenter, GripperSim
from sim_backends.gripper_sensors import BLOCK

GATE_USE, GATE_REJECT, GATE_RESYNC, GATE_MISSING, GATE_OUTSIDE = 0, 1, 2, 3, 4  # as hil.core.filters

# -- the experimenter's queries, on its lists of events -----------------------------------------------


def _next_mass_time(script: Experimenter) -> float:
    return script.masses[script._mass_i][0] if script._mass_i < len(script.masses) else math.inf


def _take_mass(script: Experimenter, t: float) -> float | None:
    mass = None
    masses = script.masses
    i = script._mass_i
    while i < len(masses) and masses[i][0] <= t:
        mass = masses[i][1]
        i += 1
    script._mass_i = i
    return mass


def _pulse_active(script: Experimenter, t0: float, t1: float) -> bool:
    pulses = script.pulses
    i = script._pulse_i
    while i < len(pulses) and pulses[i][1] <= t0:
        i += 1
    script._pulse_i = i
    while i < len(pulses) and pulses[i][0] < t1:
        if pulses[i][1] > t0:
            return True
        i += 1
    return False


def _pulse_mN(script: Experimenter, t: float) -> float:
    pulses = script.pulses
    i = script._pulse_i
    while i < len(pulses) and pulses[i][1] <= t:
        i += 1
    script._pulse_i = i
    total = 0.0
    while i < len(pulses) and pulses[i][0] <= t:
        start, end, amp, w = pulses[i]
        if t < end:
            total += amp * math.sin(w * (t - start))
        i += 1
    return total


def experimenter_pulse_mN(script: Experimenter, t: float) -> float:
    """``Experimenter.pulse_mN`` as it was (on the list of pulses; the cursor moves as it did)."""
    return _pulse_mN(script, t)


def experimenter_pulse_active(script: Experimenter, t0: float, t1: float) -> bool:
    """``Experimenter.pulse_active`` as it was."""
    return _pulse_active(script, t0, t1)


def experimenter_take_mass(script: Experimenter, t: float) -> float | None:
    """``Experimenter.take_mass`` as it was."""
    return _take_mass(script, t)


# -- the sensors ------------------------------------------------------------------------------------


@dataclass
class SensorState:
    """What the sample reads and writes (GripperSensorModel's attributes as they were)."""

    t: float
    sample_t: float
    roller: float
    slip_reading: float
    force: float
    deform: float
    deform_sampled: float
    gap: float
    dropped: bool
    force_offset: float = 0.0


def oracle_sample(
    s: SensorState, noise: Any, gap_limit: float, crush: float, normals: list[float]
) -> list[float]:
    """GripperSensorModel._sample as it was, on ``s`` (updated in place) with draws ``normals``."""
    n_slip, n_force, n_gap = normals
    interval = s.t - s.sample_t
    if interval > 0.0:
        slip = abs(s.roller) / interval
        if s.roller != 0.0:
            slip = abs(slip + noise.slip_sigma_mm_s * n_slip)
        q = noise.slip_quantum_mm_s
        if q > 0:
            slip = round(slip / q) * q
        slip = min(slip, noise.slip_max_mm_s)
        s.slip_reading = slip
        s.roller = 0.0
        s.sample_t = s.t
    else:
        slip = s.slip_reading
    force = s.force + noise.force_sigma_mN * n_force + s.force_offset
    q = noise.force_quantum_mN
    if q > 0:
        force = round(force / q) * q
    force = min(max(force, 0.0), noise.force_max_mN)
    gap = s.gap + noise.gap_sigma_mm * n_gap
    q = noise.gap_quantum_mm
    if q > 0:
        gap = round(gap / q) * q
    gap = min(max(gap, 0.0), gap_limit)
    crushing = s.force > crush or s.deform > s.deform_sampled
    s.deform_sampled = s.deform
    return [
        slip,
        force,
        gap,
        1.0 if s.force > 0.0 else 0.0,
        1.0 if crushing else 0.0,
        1.0 if s.dropped else 0.0,
    ]


# -- the analytic gripper ---------------------------------------------------------------------------


class LoopGripperSim(GripperSim):
    """GripperSim with its physics and sensors as they were before the kernel was the only copy."""

    def __init__(self, config: GripperSimConfig, *, clock: Clock, seed: int = 0) -> None:
        p = config.physics
        self._kv = p.speed_per_V_mm_s
        self._tau = p.tau_s
        self._stall_inv = 0.0 if math.isinf(p.stall_force_mN_per_V) else 1.0 / p.stall_force_mN_per_V
        self._k = p.contact_stiffness_mN_per_mm
        self._fc = p.crush_force_mN
        self._hard = p.crush_hardening_mN_per_mm
        self._gap_max = p.gap_max_mm
        super().__init__(config, clock=clock, seed=seed)

    def read(self) -> Reading:
        self._sync()
        return self._sample()

    def _sync(self) -> None:
        dt = self._clock.now() - self._t
        if dt > 0:
            self.advance(dt)

    def _refill(self) -> None:
        self._normals = self._rng.standard_normal((BLOCK, 3)).tolist()
        self._draw = 0

    def _sample(self) -> Reading:
        if self._draw >= BLOCK:
            self._refill()
        normals = self._normals[self._draw]
        self._draw += 1
        cfg = self.config
        s = SensorState(
            self._t,
            self._sample_t,
            self._roller,
            self._slip_reading,
            self._force,
            self._deform,
            self._deform_sampled,
            self._gap,
            self._can == AWAY,
            cfg.force_offset_mN if self._te >= cfg.force_offset_from_s else 0.0,
        )
        values = oracle_sample(s, cfg.noise, self._gap_max, self._fc, normals)
        self._sample_t, self._roller, self._slip_reading = s.sample_t, s.roller, s.slip_reading
        self._deform_sampled = s.deform_sampled
        return self._injector.reading(self._t, np.array(values))

    def _contact_update(self) -> None:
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

    @property
    def truth(self) -> dict[str, float]:
        p = self.config.physics
        mass = p.can_mass_g + self._extra_g
        pull = _pulse_mN(self.experimenter, self._te) if self._can == GRIPPED else 0.0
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

    def advance(self, dt_s: float) -> None:
        """GripperSim.advance as it was: the interpreted sub-step loop."""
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
        next_mass = _next_mass_time(script)
        pulsing = _pulse_active(script, te0, te1)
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
                new = _take_mass(script, ts)
                if new is not None:
                    if ramp_s > 0.0:  # the experimenter lowers the weight in (or lifts it out)
                        ramp_from, ramp_to, ramp_t0, ramping = extra, new, ts, True
                    else:
                        extra = new
                        mass = can_g + extra
                        weight = mass * g
                        acc = 1000.0 / mass
                next_mass = _next_mass_time(script)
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
            load = (weight + _pulse_mN(script, ts + 0.5 * h)) if pulsing else weight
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


# -- the Kalman filter ------------------------------------------------------------------------------


@dataclass
class OracleState:
    """One tick of :class:`FilterpyGripperKalman`: estimate [slip, force], its variances, the
    rejected count and the innovations (value, variance, status) of slip and force."""

    x: np.ndarray
    variance: np.ndarray
    rejected: int
    innovation: tuple[tuple[float, float, int], ...]


class FilterpyGripperKalman:
    """GripperKalmanFilter's reference core as it was: filterpy's KalmanFilter, the gate, the
    re-centring, the projection (numpy's products, LAPACK's inverse of S)."""

    def __init__(self, config: GripperKalmanConfig, period_s: float) -> None:
        self.config = config
        self.period_s = period_s
        kf = KalmanFilter(dim_x=3, dim_z=2)
        dt = period_s
        kf.F = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        kf.H = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # z = [slip, force]
        r_slip = config.slip_sigma_mm_s**2 + config.slip_quantum_mm_s**2 / 12.0
        r_force = config.force_sigma_mN**2 + config.force_quantum_mN**2 / 12.0
        kf.R = np.diag([r_slip, r_force])
        q = np.zeros((3, 3))
        q[0:2, 0:2] = Q_discrete_white_noise(2, dt=dt, var=config.force_accel_sigma_mN_s2**2)
        q[2, 2] = config.slip_step_sigma_mm_s**2
        kf.Q = q
        self.kf = kf
        self._r = (r_slip, r_force)
        self._gate2 = config.gate_sigma**2
        self.initialised = False
        self.consecutive = [0, 0]
        self.rejected_total = 0

    def load(self, x: np.ndarray, p: np.ndarray, consecutive: list[int], initialised: bool = True) -> None:
        """Start from this state (a checkpoint's x (3, 1), P (3, 3), consecutive rejections)."""
        self.kf.x = np.array(x, dtype=float).reshape(3, 1)
        self.kf.P = np.array(p, dtype=float).reshape(3, 3)
        self.consecutive = list(consecutive)
        self.initialised = initialised

    def _gate(self, i: int, z: float, innovation: float, s: float) -> int:
        if not math.isfinite(z):
            return GATE_REJECT
        if innovation * innovation <= self._gate2 * s:
            self.consecutive[i] = 0
            return GATE_USE
        self.consecutive[i] += 1
        if self.consecutive[i] > self.config.gate_max_rejects:
            self.consecutive[i] = 0
            return GATE_RESYNC
        return GATE_REJECT

    def _centre(self, slip: float | None, force: float | None) -> None:
        kf = self.kf
        c = self.config
        if force is not None:
            kf.x[0, 0], kf.x[1, 0] = force, 0.0
            kf.P[0:2, :] = 0.0
            kf.P[:, 0:2] = 0.0
            kf.P[0, 0] = self._r[1]
            kf.P[1, 1] = (c.force_accel_sigma_mN_s2 * self.period_s) ** 2
        if slip is not None:
            kf.x[2, 0] = slip
            kf.P[2, :] = 0.0
            kf.P[:, 2] = 0.0
            kf.P[2, 2] = self._r[0]

    @staticmethod
    def _innovation(value: float, variance: float, gate: int, outside: bool) -> tuple[float, float, int]:
        if not math.isfinite(value):
            return (value, variance, GATE_MISSING)
        return (value, variance, GATE_OUTSIDE if outside else gate)

    def update(self, reading: Reading) -> OracleState:
        kf = self.kf
        slip, force = float(reading.values[0]), float(reading.values[1])
        innovation: tuple[tuple[float, float, int], ...] = ()
        if not self.initialised:
            kf.x = np.zeros((3, 1))
            kf.P = np.eye(3)
            self._centre(slip if math.isfinite(slip) else 0.0, force if math.isfinite(force) else 0.0)
            self.initialised = True
            rejected = (not math.isfinite(slip)) + (not math.isfinite(force))
        else:
            kf.predict()
            x_force, _, x_slip = kf.x[:, 0].tolist()
            p_force, _, p_slip = kf.P.diagonal().tolist()
            nu_slip, s_slip = slip - x_slip, p_slip + self._r[0]
            nu_force, s_force = force - x_force, p_force + self._r[1]
            gate_slip = self._gate(0, slip, nu_slip, s_slip)
            gate_force = self._gate(1, force, nu_force, s_force)
            innovation = (
                self._innovation(nu_slip, s_slip, gate_slip, False),
                self._innovation(
                    nu_force, s_force, gate_force, not 0.0 <= x_force <= self.config.force_max_mN
                ),
            )
            ok_slip, resync_slip = gate_slip == GATE_USE, gate_slip == GATE_RESYNC
            ok_force, resync_force = gate_force == GATE_USE, gate_force == GATE_RESYNC
            if ok_slip and ok_force:
                kf.update(np.array([[slip], [force]]))
            elif ok_slip:
                kf.update_sequential(0, slip)
            elif ok_force:
                kf.update_sequential(1, force)
            if resync_slip or resync_force:
                self._centre(slip if resync_slip else None, force if resync_force else None)
            rejected = (not ok_slip and not resync_slip) + (not ok_force and not resync_force)
        x = kf.x
        if x[0, 0] < 0.0 or x[0, 0] > self.config.force_max_mN:
            x[0, 0] = min(max(x[0, 0], 0.0), self.config.force_max_mN)
        if x[2, 0] < 0.0:
            x[2, 0] = 0.0
        self.rejected_total += rejected
        return OracleState(
            np.array((x[2, 0], x[0, 0])), np.array((kf.P[2, 2], kf.P[0, 0])), int(rejected), innovation
        )


# -- the raw filter ---------------------------------------------------------------------------------


def raw_filter_oracle(values: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, int]:
    """RawFilter.update's numpy formulation: (the estimate, the rejected count); a missing value is
    the last good one."""
    x = np.array(values, dtype=float)
    bad = ~np.isfinite(x)
    x[bad] = last[bad]
    return x, int(bad.sum())
