"""The analytic gripper's tick as one kernel (the fast core: :class:`~sim_backends.gripper.FastGripperSim`).

:func:`gripper_step` is :meth:`GripperSim.advance`'s loop over its sub-steps followed by the
sensors' :meth:`~sim_backends.gripper_sensors.GripperSensorModel._sample`, operation for operation
(the physics and its reasons are in :mod:`sim_backends.gripper`'s docstring: the drive solved
exactly per sub-step, the elastic-plastic contact with its return mapping, Coulomb and rubber
friction with the implicit rate-strengthening part, the drop and the experimenter putting the can
back; the sensors' in :mod:`sim_backends.gripper_sensors`), with the experimenter's script passed as
two arrays instead of queried per sub-step. A plain function over float64 arrays, compiled by
:func:`learners.jit.compiled` when the fast core is selected: a read's 17 sub-steps and its sample,
interpreted Python, become one call. The results are the reference's bit for bit (the same
operations in the same order, libm's exp and sin; tests/hil/core/test_numerics_gripper.py).

Layouts:

* ``prm`` (constants, :func:`pack_parameters`): ``P_*`` below.
* ``st`` (the simulator's whole state, :class:`FastGripperSim` keeps it there): ``S_*`` below; the
  can's state (HELD, GRIPPED, AWAY) and the flags as floats.
* ``pulses``: one row (start s, end s, amplitude mN, pi / duration 1/s) per pulse, in the order of
  :attr:`Experimenter.pulses`; ``masses``: one row (time s, extra mass g) per mass change.
* ``normals``: the sensors' block of standard normal draws, (BLOCK, 3): slip, force, gap.
* ``values``: the sample's six channels (sim_backends.gripper.SENSOR_NAMES), written by a sample.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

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
# advance (dt, s) and whether to sample; whether a pulse acts in the interval (the kernel's
# Experimenter.pulse_active); and the script's two cursors
# (Experimenter._pulse_i, _mass_i), which the kernel moves as the reference's queries do.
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
    S_PULSING,
    S_SAMPLE,
    S_PULSE_I,
    S_MASS_I,
) = range(27)
S_SIZE = 27


def pack_parameters(config: Any, *, kv: float, stall_inv: float) -> np.ndarray:
    """The kernel's constants from the sim's config (a :class:`~hil.config.gripper.GripperSimConfig`;
    the same expressions as :meth:`GripperSim.advance` computes per call)."""
    p = config.physics
    disturbance = config.disturbance
    noise = config.noise
    prm = np.zeros(P_SIZE)
    prm[P_KV] = kv
    prm[P_STALL_INV] = stall_inv
    prm[P_K] = p.contact_stiffness_mN_per_mm
    prm[P_FC] = p.crush_force_mN
    prm[P_HARD] = p.crush_hardening_mN_per_mm
    prm[P_LOCKING] = 1.0 if p.self_locking else 0.0
    prm[P_GAP_MAX] = p.gap_max_mm
    prm[P_DIAMETER] = p.can_diameter_mm
    mu_s2 = 2.0 * p.mu_static
    mu_pk2 = 2.0 * p.mu_creep_peak
    prm[P_MU_S2] = mu_s2
    prm[P_MU_K2] = 2.0 * p.mu_kinetic
    prm[P_MU_V2] = 2.0 * p.mu_per_mm_s
    prm[P_MU_PK2] = mu_pk2
    prm[P_V_CREEP] = p.creep_speed_mm_s
    prm[P_V_WEAK] = p.weakening_speed_mm_s
    prm[P_CREEP_SLOPE2] = (mu_pk2 - mu_s2) / p.creep_speed_mm_s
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
    prm[P_SLIP_SIGMA] = noise.slip_sigma_mm_s
    prm[P_SLIP_QUANTUM] = noise.slip_quantum_mm_s
    prm[P_SLIP_MAX] = noise.slip_max_mm_s
    prm[P_FORCE_SIGMA] = noise.force_sigma_mN
    prm[P_FORCE_QUANTUM] = noise.force_quantum_mN
    prm[P_FORCE_MAX] = noise.force_max_mN
    prm[P_GAP_SIGMA] = noise.gap_sigma_mm
    prm[P_GAP_QUANTUM] = noise.gap_quantum_mm
    prm[P_FORCE_OFFSET] = config.force_offset_mN
    prm[P_FORCE_OFFSET_FROM] = config.force_offset_from_s
    return prm


def gripper_step(
    st: np.ndarray,
    prm: np.ndarray,
    pulses: np.ndarray,
    masses: np.ndarray,
    normals: np.ndarray,
    values: np.ndarray,
) -> None:
    """Advance ``st[S_DT]`` s (if positive) with the held voltage ``st[S_U]`` (V), then, if
    ``st[S_SAMPLE]``, sample the sensors into ``values``; in place. One function (numba compiles
    no calls to plain functions): the advance is GripperSim.advance, the sample
    GripperSensorModel._sample, whose ``round(x / q) * q`` (ties to even) is written out: x -
    floor(x) is exact for a double, so the tie test is exact. The caller refills ``normals`` when
    ``st[S_DRAW]`` reaches its end and hands ``values`` to the fault injector."""
    if st[S_DT] > 0.0:
        dt_s = st[S_DT]
        n = max(1, math.ceil(dt_s / prm[P_SUBSTEP] - 1e-9))
        h = dt_s / n
        te0 = st[S_TE]
        te1 = te0 + dt_s
        u = st[S_U]
        pulse_i = int(st[S_PULSE_I])
        mass_i = int(st[S_MASS_I])
        n_pulses = pulses.shape[0]
        # Experimenter.pulse_active(te0, te1): skip the pulses ended by te0, then any acting in (te0, te1)
        while pulse_i < n_pulses and pulses[pulse_i, 1] <= te0:
            pulse_i += 1
        pulsing = False
        j = pulse_i
        while j < n_pulses and pulses[j, 0] < te1:
            if pulses[j, 1] > te0:
                pulsing = True
                break
            j += 1
        st[S_PULSING] = 1.0 if pulsing else 0.0
        n_masses = masses.shape[0]
        next_mass = masses[mass_i, 0] if mass_i < n_masses else math.inf
        ramp_s = prm[P_RAMP_S]
        ramp_from = st[S_RAMP_FROM]
        ramp_to = st[S_RAMP_TO]
        ramp_t0 = st[S_RAMP_T0]
        ramping = st[S_RAMPING] != 0.0
        tau = prm[P_TAU]
        e = math.exp(-h / tau)  # (tau: the drive's time constant, s)
        relax = tau * (1.0 - e)
        kv = prm[P_KV]
        stall_inv = prm[P_STALL_INV]
        k = prm[P_K]
        fc = prm[P_FC]
        hard = prm[P_HARD]
        locking = prm[P_LOCKING] != 0.0
        gap_max = prm[P_GAP_MAX]
        diameter = prm[P_DIAMETER]
        mu_s2 = prm[P_MU_S2]
        mu_k2 = prm[P_MU_K2]
        mu_v2 = prm[P_MU_V2]
        mu_pk2 = prm[P_MU_PK2]
        v_creep = prm[P_V_CREEP]
        v_weak = prm[P_V_WEAK]
        creep_slope2 = prm[P_CREEP_SLOPE2]
        rubber = prm[P_RUBBER] != 0.0
        g = prm[P_G]
        length = prm[P_LENGTH]
        reach = prm[P_REACH]
        replace_after = prm[P_REPLACE_AFTER]
        clearance = prm[P_CLEARANCE]
        can_g = prm[P_CAN_G]
        v_open = kv * u  # opening (u < 0): the drive runs free, the grip only helps it
        gap = st[S_GAP]
        v = st[S_V]
        force = st[S_FORCE]
        deform = st[S_DEFORM]
        width = st[S_WIDTH]
        can = st[S_CAN]
        z = st[S_Z]
        w = st[S_W]
        roller = st[S_ROLLER]
        extra = st[S_EXTRA]
        away_since = st[S_AWAY_SINCE]
        mass = can_g + extra
        weight = mass * g  # g * m/s^2 = mN
        acc = 1000.0 / mass  # mm/s^2 per mN

        for i in range(n):
            ts = te0 + i * h
            if ts >= next_mass:
                # Experimenter.take_mass: the last change due at or before ts
                found = False
                new = 0.0
                while mass_i < n_masses and masses[mass_i, 0] <= ts:
                    new = masses[mass_i, 1]
                    found = True
                    mass_i += 1
                if found:
                    if ramp_s > 0.0:  # the experimenter lowers the weight in (or lifts it out)
                        ramp_from, ramp_to, ramp_t0, ramping = extra, new, ts, True
                    else:
                        extra = new
                        mass = can_g + extra
                        weight = mass * g
                        acc = 1000.0 / mass
                next_mass = masses[mass_i, 0] if mass_i < n_masses else math.inf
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
            if pulsing:
                # Experimenter.pulse_mN at the sub-step's midpoint: skip the ended pulses, sum the rest
                t = ts + 0.5 * h
                while pulse_i < n_pulses and pulses[pulse_i, 1] <= t:
                    pulse_i += 1
                total = 0.0
                j = pulse_i
                while j < n_pulses and pulses[j, 0] <= t:
                    if t < pulses[j, 1]:
                        total += pulses[j, 2] * math.sin(pulses[j, 3] * (t - pulses[j, 0]))
                    j += 1
                load = weight + total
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
                # Creep band: mu rises from mu_static to mu_creep_peak, implicit.
                w1 = (w + h * acc * (load - sign * mu_s2 * force)) / (
                    1.0 + h * acc * (creep_slope2 + mu_v2) * force
                )
                if w1 * sign > v_creep:  # left the band within the sub-step: continue explicitly
                    w1 = w + h * acc * (load - sign * (mu_pk2 + mu_v2 * aw) * force)
            else:
                # Past the peak the rubber's friction weakens towards mu_kinetic (explicit).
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
        st[S_T] += dt_s
    if st[S_SAMPLE] != 0.0:
        draw = int(st[S_DRAW])
        n_slip = normals[draw, 0]
        n_force = normals[draw, 1]
        n_gap = normals[draw, 2]
        st[S_DRAW] = draw + 1
        t = st[S_T]
        interval = t - st[S_SAMPLE_T]
        if interval > 0.0:
            # The encoder counts the roller's travel since the previous sample.
            roller = st[S_ROLLER]
            slip = abs(roller) / interval
            if roller != 0.0:
                slip = abs(slip + prm[P_SLIP_SIGMA] * n_slip)
            q = prm[P_SLIP_QUANTUM]
            if q > 0:
                r = slip / q
                fl = np.floor(r)
                if r - fl > 0.5 or (r - fl == 0.5 and fl % 2.0 != 0.0):
                    fl += 1.0
                slip = fl * q
            if prm[P_SLIP_MAX] < slip:
                slip = prm[P_SLIP_MAX]
            st[S_SLIP_READING] = slip
            st[S_ROLLER] = 0.0
            st[S_SAMPLE_T] = t
        else:
            slip = st[S_SLIP_READING]
        true_force = st[S_FORCE]
        offset = prm[P_FORCE_OFFSET] if st[S_TE] >= prm[P_FORCE_OFFSET_FROM] else 0.0
        force = true_force + prm[P_FORCE_SIGMA] * n_force + offset
        q = prm[P_FORCE_QUANTUM]
        if q > 0:
            r = force / q
            fl = np.floor(r)
            if r - fl > 0.5 or (r - fl == 0.5 and fl % 2.0 != 0.0):
                fl += 1.0
            force = fl * q
        if force < 0.0:
            force = 0.0
        if prm[P_FORCE_MAX] < force:
            force = prm[P_FORCE_MAX]
        gap = st[S_GAP] + prm[P_GAP_SIGMA] * n_gap
        q = prm[P_GAP_QUANTUM]
        if q > 0:
            r = gap / q
            fl = np.floor(r)
            if r - fl > 0.5 or (r - fl == 0.5 and fl % 2.0 != 0.0):
                fl += 1.0
            gap = fl * q
        if gap < 0.0:
            gap = 0.0
        if prm[P_GAP_MAX] < gap:
            gap = prm[P_GAP_MAX]
        crushing = true_force > prm[P_FC] or st[S_DEFORM] > st[S_DEFORM_SAMPLED]
        st[S_DEFORM_SAMPLED] = st[S_DEFORM]
        values[0] = slip
        values[1] = force
        values[2] = gap
        values[3] = 1.0 if true_force > 0.0 else 0.0
        values[4] = 1.0 if crushing else 0.0
        values[5] = 1.0 if st[S_CAN] == AWAY else 0.0
