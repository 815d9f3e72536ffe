"""The analytic gripper's physics and its sensor model: the one implementation, run by both cores.

:func:`gripper_step` is a read (or a write) of :class:`~sim_backends.gripper.GripperSim`: the
sub-steps of the physics over the time since the previous call, then the sensors' sample. The
reference core calls the function itself (interpreted), the fast core its machine code
(:func:`learners.jit.select`); both run the same scalar operations in source order, libm's
``exp`` and ``sin`` only, so they give the same results bit for bit
(tests/hil/core/test_numerics_gripper.py, which also keeps the original interpreted
``GripperSim.advance`` loop as an oracle). The physics and its reasons are in
:mod:`sim_backends.gripper`'s docstring: the drive solved exactly per sub-step, the elastic-plastic
contact with its return mapping, Coulomb and rubber friction with the implicit rate-strengthening
part, the drop and the experimenter putting the can back; the sensors' in
:mod:`sim_backends.gripper_sensors`. The pybullet gripper samples its sensors with the same kernel
(a call that advances 0 s), and the experimenter's queries (:class:`~sim_backends.gripper.Experimenter`)
are the helpers below, which the kernel calls too.

Layouts:

* ``prm`` (constants, :func:`pack_parameters`): ``P_*`` below.
* ``st`` (the simulator's whole state, :class:`GripperSim` keeps it there): ``S_*`` below; the
  can's state (HELD, GRIPPED, AWAY) and the flags as floats.
* ``pulses``: one row (start s, end s, amplitude mN, pi / duration 1/s) per pulse, in time order
  (:attr:`Experimenter.pulse_table`); ``masses``: one row (time s, extra mass g) per mass change
  (:attr:`Experimenter.mass_table`).
* ``normals``: the sensors' block of standard normal draws, (BLOCK, 3): slip, force, gap.
* ``values``: the sample's six channels (sim_backends.gripper.SENSOR_NAMES), written by a sample.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from learners.jit import helper, kernel

HELD, GRIPPED, AWAY = 0.0, 1.0, 2.0  # as sim_backends.gripper

# prm
(
    P_KV,
    P_STALL_INV,
    P_K,
    P_FC,
    P_HARD,
    P_LOCKING,
    P_GAP_MAX,
    P_DIAMETER,
    P_MU_S2,
    P_MU_K2,
    P_MU_V2,
    P_MU_PK2,
    P_V_CREEP,
    P_V_WEAK,
    P_CREEP_SLOPE2,
    P_RUBBER,
    P_G,
    P_LENGTH,
    P_REACH,
    P_REPLACE_AFTER,
    P_CLEARANCE,
    P_CAN_G,
    P_RAMP_S,
    P_TAU,
    P_SUBSTEP,
    P_SLIP_SIGMA,
    P_SLIP_QUANTUM,
    P_SLIP_MAX,
    P_FORCE_SIGMA,
    P_FORCE_QUANTUM,
    P_FORCE_MAX,
    P_GAP_SIGMA,
    P_GAP_QUANTUM,
    P_FORCE_OFFSET,
    P_FORCE_OFFSET_FROM,
) = range(35)
P_SIZE = 35

# st: GripperSim's state (its attributes of the same names), then the call's inputs: the time to
# advance (dt, s) and whether to sample; and the script's two cursors (Experimenter._pulse_i,
# _mass_i), which the kernel moves as the experimenter's own queries do.
(
    S_GAP,
    S_V,
    S_FORCE,
    S_DEFORM,
    S_WIDTH,
    S_CAN,
    S_Z,
    S_W,
    S_ROLLER,
    S_EXTRA,
    S_AWAY_SINCE,
    S_RAMP_FROM,
    S_RAMP_TO,
    S_RAMP_T0,
    S_RAMPING,
    S_TE,
    S_T,
    S_U,
    S_SAMPLE_T,
    S_SLIP_READING,
    S_DEFORM_SAMPLED,
    S_DRAW,
    S_DT,
    S_SAMPLE,
    S_PULSE_I,
    S_MASS_I,
) = range(26)
S_SIZE = 26

_WHOLE = 4503599627370496.0  # 2**52: every double at least this large is a whole number


def pack_sensor_parameters(physics: Any, noise: Any, prm: np.ndarray | None = None) -> np.ndarray:
    """The sensor model's constants (``P_FC``, ``P_GAP_MAX``, the noise, no force offset) from a
    gripper's :class:`~hil.config.gripper.GripperPhysics` and :class:`~hil.config.gripper.GripperNoise`,
    into ``prm`` (a new array of ``P_SIZE`` zeros if None): all the pybullet gripper's sample needs."""
    if prm is None:
        prm = np.zeros(P_SIZE)
    prm[P_FC] = physics.crush_force_mN
    prm[P_GAP_MAX] = physics.gap_max_mm
    prm[P_SLIP_SIGMA] = noise.slip_sigma_mm_s
    prm[P_SLIP_QUANTUM] = noise.slip_quantum_mm_s
    prm[P_SLIP_MAX] = noise.slip_max_mm_s
    prm[P_FORCE_SIGMA] = noise.force_sigma_mN
    prm[P_FORCE_QUANTUM] = noise.force_quantum_mN
    prm[P_FORCE_MAX] = noise.force_max_mN
    prm[P_GAP_SIGMA] = noise.gap_sigma_mm
    prm[P_GAP_QUANTUM] = noise.gap_quantum_mm
    prm[P_FORCE_OFFSET] = 0.0
    prm[P_FORCE_OFFSET_FROM] = math.inf
    return prm


def pack_parameters(config: Any) -> np.ndarray:
    """The kernel's constants from the analytic sim's config (a
    :class:`~hil.config.gripper.GripperSimConfig`): physics, experimenter, sensors, force offset."""
    p = config.physics
    disturbance = config.disturbance
    prm = pack_sensor_parameters(p, config.noise)
    prm[P_KV] = p.speed_per_V_mm_s
    # An infinite stall force: the drive's speed does not drop under load.
    prm[P_STALL_INV] = 0.0 if math.isinf(p.stall_force_mN_per_V) else 1.0 / p.stall_force_mN_per_V
    prm[P_K] = p.contact_stiffness_mN_per_mm
    prm[P_HARD] = p.crush_hardening_mN_per_mm
    prm[P_LOCKING] = 1.0 if p.self_locking else 0.0
    prm[P_DIAMETER] = p.can_diameter_mm
    mu_s2 = 2.0 * p.mu_static
    mu_pk2 = 2.0 * p.mu_creep_peak
    prm[P_MU_S2] = mu_s2
    prm[P_MU_K2] = 2.0 * p.mu_kinetic
    prm[P_MU_V2] = 2.0 * p.mu_per_mm_s
    prm[P_MU_PK2] = mu_pk2
    prm[P_V_CREEP] = p.creep_speed_mm_s
    prm[P_V_WEAK] = p.weakening_speed_mm_s
    prm[P_CREEP_SLOPE2] = (mu_pk2 - mu_s2) / p.creep_speed_mm_s  # 2 d(mu)/d|w| in the creep band
    prm[P_RUBBER] = 1.0 if p.friction == "rubber" else 0.0
    prm[P_G] = p.g_m_s2
    prm[P_LENGTH] = p.contact_length_mm
    prm[P_REACH] = p.roller_reach_mm
    prm[P_REPLACE_AFTER] = disturbance.replace_after_s
    prm[P_CLEARANCE] = disturbance.replace_clearance_mm
    prm[P_CAN_G] = p.can_mass_g
    prm[P_RAMP_S] = disturbance.mass_ramp_s
    prm[P_TAU] = p.tau_s
    prm[P_SUBSTEP] = config.substep_s
    prm[P_FORCE_OFFSET] = config.force_offset_mN
    prm[P_FORCE_OFFSET_FROM] = config.force_offset_from_s
    return prm


# -- the experimenter's script (Experimenter's queries, and the kernel's) --------------------------


@helper
def pulses_from(pulses: np.ndarray, i: int, t: float) -> int:
    """The cursor ``i`` moved past the pulses that have ended by trial time ``t`` (s)."""
    n = pulses.shape[0]
    while i < n and float(pulses[i, 1]) <= t:
        i += 1
    return i


@helper
def pulse_active(pulses: np.ndarray, i: int, t0: float, t1: float) -> bool:
    """True if a pulse from cursor ``i`` on (none before it acts after ``t0``) acts during (t0, t1)."""
    n = pulses.shape[0]
    while i < n and float(pulses[i, 0]) < t1:
        if float(pulses[i, 1]) > t0:
            return True
        i += 1
    return False


@helper
def pulse_sum(pulses: np.ndarray, i: int, t: float) -> float:
    """The experimenter's force on the can at trial time ``t``, mN (positive down): the sum of the
    half-sine pulses from cursor ``i`` on (as moved by :func:`pulses_from` to ``t``) acting at ``t``."""
    n = pulses.shape[0]
    total = 0.0
    while i < n:
        start = float(pulses[i, 0])
        if start > t:
            break
        if t < float(pulses[i, 1]):
            total += half_sine(float(pulses[i, 2]), float(pulses[i, 3]), start, t)
        i += 1
    return total


@helper
def half_sine(amplitude: float, w: float, start: float, t: float) -> float:
    """A pulse's force at trial time ``t`` (s) within it: amplitude sin(w (t - start)), mN (w = pi /
    duration, 1/s)."""
    return amplitude * math.sin(w * (t - start))


@helper
def masses_due(masses: np.ndarray, i: int, t: float) -> int:
    """The cursor ``i`` moved past the mass changes due at or before trial time ``t`` (s); the last
    of them (if it moved) is the extra mass now."""
    n = masses.shape[0]
    while i < n and float(masses[i, 0]) <= t:
        i += 1
    return i


@helper
def next_mass_time(masses: np.ndarray, i: int) -> float:
    """Trial time of the mass change at cursor ``i``, s (inf if none is left)."""
    return float(masses[i, 0]) if i < masses.shape[0] else math.inf


# -- the physics -----------------------------------------------------------------------------------


@helper
def contact(
    gap: float, width: float, deform: float, k: float, fc: float, hard: float, diameter: float
) -> tuple[float, float, float]:
    """The grip force for finger gap ``gap`` on a can of width ``width`` (mm), with the wall yielding
    beyond its hardening crush force (return mapping): (force mN, deformation mm, width mm)."""
    squeeze = width - gap
    if squeeze > 0.0:
        force = k * squeeze
        yield_mN = fc + hard * deform
        if force > yield_mN:
            dd = (force - yield_mN) / (k + hard)
            deform += dd
            width = diameter - deform
            force = yield_mN + hard * dd
        return force, deform, width
    return 0.0, deform, width


@helper
def grips(force: float, mu_s2: float, weight: float) -> bool:
    """True if a grip force (mN) carries the can's weight (mN) on static friction: the
    experimenter holding the can lets go."""
    return force > 0.0 and mu_s2 * force >= weight


@helper
def _advance(st: np.ndarray, prm: np.ndarray, pulses: np.ndarray, masses: np.ndarray, dt_s: float) -> None:
    """Integrate ``dt_s`` s with the held voltage in equal sub-steps <= the sub-step, in place."""
    n = max(1, math.ceil(dt_s / float(prm[P_SUBSTEP]) - 1e-9))
    h = dt_s / n
    te0 = float(st[S_TE])
    te1 = te0 + dt_s
    u = float(st[S_U])
    pulse_i = pulses_from(pulses, int(st[S_PULSE_I]), te0)
    pulsing = pulse_active(pulses, pulse_i, te0, te1)
    # Usually the pulse at the cursor is the only one that can act during the advance: it is read
    # once (interpreted, an array read costs more than the arithmetic) instead of per sub-step.
    single = False
    p_start = p_end = p_amp = p_w = 0.0
    if pulsing:
        single = pulse_i + 1 >= pulses.shape[0] or float(pulses[pulse_i + 1, 0]) >= te1
        p_start = float(pulses[pulse_i, 0])
        p_end = float(pulses[pulse_i, 1])
        p_amp = float(pulses[pulse_i, 2])
        p_w = float(pulses[pulse_i, 3])
    mass_i = int(st[S_MASS_I])
    next_mass = next_mass_time(masses, mass_i)
    ramp_s = float(prm[P_RAMP_S])
    ramp_from = float(st[S_RAMP_FROM])
    ramp_to = float(st[S_RAMP_TO])
    ramp_t0 = float(st[S_RAMP_T0])
    ramping = float(st[S_RAMPING]) != 0.0
    tau = float(prm[P_TAU])  # the drive's time constant, s
    e = math.exp(-h / tau)
    relax = tau * (1.0 - e)
    kv = float(prm[P_KV])
    stall_inv = float(prm[P_STALL_INV])
    k = float(prm[P_K])
    fc = float(prm[P_FC])
    hard = float(prm[P_HARD])
    locking = float(prm[P_LOCKING]) != 0.0
    gap_max = float(prm[P_GAP_MAX])
    diameter = float(prm[P_DIAMETER])
    mu_s2 = float(prm[P_MU_S2])
    mu_k2 = float(prm[P_MU_K2])
    mu_v2 = float(prm[P_MU_V2])
    mu_pk2 = float(prm[P_MU_PK2])
    v_creep = float(prm[P_V_CREEP])
    v_weak = float(prm[P_V_WEAK])
    creep_slope2 = float(prm[P_CREEP_SLOPE2])
    rubber = float(prm[P_RUBBER]) != 0.0
    g = float(prm[P_G])
    length = float(prm[P_LENGTH])
    reach = float(prm[P_REACH])
    replace_after = float(prm[P_REPLACE_AFTER])
    clearance = float(prm[P_CLEARANCE])
    can_g = float(prm[P_CAN_G])
    v_open = kv * u  # opening (u < 0): the drive runs free, the grip only helps it
    gap = float(st[S_GAP])
    v = float(st[S_V])
    force = float(st[S_FORCE])
    deform = float(st[S_DEFORM])
    width = float(st[S_WIDTH])
    can = float(st[S_CAN])
    z = float(st[S_Z])
    w = float(st[S_W])
    roller = float(st[S_ROLLER])
    extra = float(st[S_EXTRA])
    away_since = float(st[S_AWAY_SINCE])
    mass = can_g + extra
    weight = mass * g  # g * m/s^2 = mN
    acc = 1000.0 / mass  # mm/s^2 per mN

    for i in range(n):
        ts = te0 + i * h
        if ts >= next_mass:
            due = masses_due(masses, mass_i, ts)
            if due > mass_i:  # the last change due now sets the extra mass
                new = float(masses[due - 1, 1])
                if ramp_s > 0.0:  # the experimenter lowers the weight in (or lifts it out)
                    ramp_from, ramp_to, ramp_t0, ramping = extra, new, ts, True
                else:
                    extra = new
                    mass = can_g + extra
                    weight = mass * g
                    acc = 1000.0 / mass
            mass_i = due
            next_mass = next_mass_time(masses, mass_i)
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
            if ts + h - away_since >= replace_after and gap >= width + clearance:
                can, z, w = HELD, 0.0, 0.0  # the experimenter puts the can back
            continue
        # Contact, with the can wall yielding beyond its (hardening) crush force.
        force, deform, width = contact(gap, width, deform, k, fc, hard, diameter)
        if can == HELD:
            if grips(force, mu_s2, weight):
                can = GRIPPED  # the grip carries the can: the experimenter lets go
            continue
        if pulsing:  # the experimenter's pull at the sub-step's midpoint
            t = ts + 0.5 * h
            if not single:  # pulses overlap: the cursor moves on, the acting ones are summed
                pulse_i = pulses_from(pulses, pulse_i, t)
                load = weight + pulse_sum(pulses, pulse_i, t)
            elif t < p_end:  # (pulse_sum's terms, for the one pulse)
                load = weight + (half_sine(p_amp, p_w, p_start, t) if p_start <= t else 0.0)
            else:  # it ended: the cursor moves past it as pulses_from would (the next one starts later)
                pulse_i = pulses_from(pulses, pulse_i, t)
                load = weight
        else:
            load = weight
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
            # weakening is destabilising, never stiff). aw >= v_creep: exp's argument is <= 0.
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
            away_since = ts + h

    st[S_GAP] = gap
    st[S_V] = v
    st[S_FORCE] = force
    st[S_DEFORM] = deform
    st[S_WIDTH] = width
    st[S_CAN] = can
    st[S_Z] = z
    st[S_W] = w
    st[S_ROLLER] = roller
    st[S_EXTRA] = extra
    st[S_AWAY_SINCE] = away_since
    st[S_RAMP_FROM] = ramp_from
    st[S_RAMP_TO] = ramp_to
    st[S_RAMP_T0] = ramp_t0
    st[S_RAMPING] = 1.0 if ramping else 0.0
    st[S_PULSE_I] = pulse_i
    st[S_MASS_I] = mass_i
    st[S_TE] = te1
    st[S_T] = float(st[S_T]) + dt_s


# -- the sensors -----------------------------------------------------------------------------------


@helper
def quantised(x: float, q: float) -> float:
    """``x`` rounded to a whole multiple of ``q`` > 0, half to even: Python's ``round(x / q) * q``
    written out (r - floor(r) is exact for a double, so the tie test is exact)."""
    r = x / q
    if not -_WHOLE < r < _WHOLE:
        return r * q  # whole already (or not finite: no floor to take)
    fl = float(math.floor(r))
    d = r - fl
    if d > 0.5 or (d == 0.5 and fl % 2.0 != 0.0):
        fl += 1.0
    return fl * q


@helper
def _sample(st: np.ndarray, prm: np.ndarray, normals: np.ndarray, values: np.ndarray) -> None:
    """The six sensors from the state, into ``values``; the draw and the sample time move on."""
    draw = int(st[S_DRAW])
    n_slip = float(normals[draw, 0])
    n_force = float(normals[draw, 1])
    n_gap = float(normals[draw, 2])
    st[S_DRAW] = draw + 1
    t = float(st[S_T])
    interval = t - float(st[S_SAMPLE_T])
    if interval > 0.0:
        # The encoder counts the roller's travel since the previous sample.
        roller = float(st[S_ROLLER])
        slip = abs(roller) / interval
        if roller != 0.0:
            slip = abs(slip + float(prm[P_SLIP_SIGMA]) * n_slip)  # count jitter while it turns
        q = float(prm[P_SLIP_QUANTUM])
        if q > 0.0:
            slip = quantised(slip, q)
        slip_max = float(prm[P_SLIP_MAX])
        if slip_max < slip:
            slip = slip_max
        st[S_SLIP_READING] = slip
        st[S_ROLLER] = 0.0
        st[S_SAMPLE_T] = t
    else:
        slip = float(st[S_SLIP_READING])  # no time since the previous sample: the count held
    true_force = float(st[S_FORCE])
    offset = float(prm[P_FORCE_OFFSET]) if float(st[S_TE]) >= float(prm[P_FORCE_OFFSET_FROM]) else 0.0
    force = true_force + float(prm[P_FORCE_SIGMA]) * n_force + offset
    q = float(prm[P_FORCE_QUANTUM])
    if q > 0.0:
        force = quantised(force, q)
    if force < 0.0:
        force = 0.0
    force_max = float(prm[P_FORCE_MAX])
    if force_max < force:
        force = force_max
    gap = float(st[S_GAP]) + float(prm[P_GAP_SIGMA]) * n_gap
    q = float(prm[P_GAP_QUANTUM])
    if q > 0.0:
        gap = quantised(gap, q)
    if gap < 0.0:
        gap = 0.0
    gap_max = float(prm[P_GAP_MAX])
    if gap_max < gap:
        gap = gap_max
    deform = float(st[S_DEFORM])
    # The operator's crush button: a force beyond the crush force, or a wall that yielded since.
    crushing = true_force > float(prm[P_FC]) or deform > float(st[S_DEFORM_SAMPLED])
    st[S_DEFORM_SAMPLED] = deform
    values[0] = slip
    values[1] = force
    values[2] = gap
    values[3] = 1.0 if true_force > 0.0 else 0.0
    values[4] = 1.0 if crushing else 0.0
    values[5] = 1.0 if float(st[S_CAN]) == AWAY else 0.0


@kernel("void(float64[::1], float64[::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1])")
def gripper_step(
    st: np.ndarray,
    prm: np.ndarray,
    pulses: np.ndarray,
    masses: np.ndarray,
    normals: np.ndarray,
    values: np.ndarray,
) -> None:
    """Advance ``st[S_DT]`` s (if positive) with the held voltage ``st[S_U]`` (V), then, if
    ``st[S_SAMPLE]``, sample the sensors into ``values``; in place. The caller refills ``normals``
    before ``st[S_DRAW]`` reaches its end and hands ``values`` to the fault injector."""
    dt_s = float(st[S_DT])
    if dt_s > 0.0:
        _advance(st, prm, pulses, masses, dt_s)
    if float(st[S_SAMPLE]) != 0.0:
        _sample(st, prm, normals, values)
