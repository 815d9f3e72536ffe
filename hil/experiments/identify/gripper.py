"""The two-finger gripper's model from a recording: drive, contact, pad friction and sensor noise.

The model is the analytic gripper's (:mod:`sim_backends.gripper`, back-drivable drive), which the
recording is assumed to come from a rig of:

    drive    gap' = -v,  v' = (K_v (u(t - d) - F / S) - v) / tau    (v the closing speed)
    contact  F = k (W - gap) while the fingers squeeze the can (W its width), else 0
    can      sticks while m g <= 2 mu_s F; slides at w with m w' = m g - 2 F (mu_k + mu_v w)
    sensors  gap + noise, F + noise (clipped at 0), |mean w| over the sample + noise (the roller)

Each part is fitted where the model holds, by the method its structure allows:

- **Free drive** (K_v, tau, d): output error of the gap over windows of up to 2 s in which the
  fingers touch nothing (the contact bit clear at the window's ticks and their neighbours) and
  stay off the end stops: F = 0 there and the drive is the beam's first-order motor
  (:func:`hil.experiments.identify.drive.fit_drive`).
- **Contact** (S, k, W): in contact the squeeze e = W - gap obeys tau e'' + e' + a e = K_v u(t - d)
  with a = K_v k / S, a linear system solved exactly per tick; output error of the gap and the force
  together (each over its own noise) over windows of up to 2 s in contact, with each window's
  initial squeeze and speed solved in closed form (variable projection) and (a, k, W) by scipy's
  least squares; S = K_v k / a.
- **Sliding friction** (mu_k, mu_v): the can's equation while it slides is linear in them given
  the force, the slip and its rate (:func:`fit_friction`): least squares over the slipping ticks.
  The can's mass m is given (weighed), not fitted: the data fix only the friction relative to it.
- **Static friction** (mu_s): each slip that starts from a stuck can brackets the force F* at which
  it broke loose (:func:`_static_friction`); mu_s = m g / (2 F*).
- **Noise**: the contact fit's residual standard deviations of the gap and the force where the
  fingers are still (elsewhere the residual also holds the sample times' jitter over a wire), less
  the sensors' quantisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares, minimize_scalar
from scipy.stats import norm

from hil.experiments.identify.drive import (
    MIN_WINDOW,
    Z95,
    Estimate,
    covariance,
    drive_window,
    fit_drive,
    project,
    rms,
    windows,
)
from hil.experiments.identify.recording import Recording, RecordingError

WINDOW = 118  # ticks (2 s at 17 ms): several drive time constants, short enough to stay in one phase
END_MARGIN_MM = 0.5  # samples this close to an end stop may have touched it between ticks
FORCE_FLOOR_MN = 40.0  # in contact above this: the reading is clear of its clipping at 0
FORCE_CEILING_MARGIN_MN = 100.0  # and this far below full scale
STILL_SQUEEZE_MM = 0.005  # the squeeze moving less than this over two ticks: the fingers are still
MIN_SLIP_SPREAD_MM_S = 5.0  # the slip speeds' 10-90 % range that separates mu_kinetic from mu_per_mm_s
STUCK_BEFORE = 3  # ticks of no slip before an onset (a can that was stuck, not one still sliding)
HEAD_SAMPLES = 6  # an open-loop window's initial state is fitted to its first samples only


@dataclass
class GripperFit:
    """What :func:`identify_gripper` found (each estimate with its 95 % half-width) and how it fits."""

    params: dict[str, Estimate]
    fit: dict[str, Any] = field(default_factory=dict)


def _need(rec: Recording) -> None:
    for name in ("finger_gap_mm", "force_mN", "slip_mm_s", "contact"):
        if name not in rec.sensors:
            raise RecordingError(
                f"not a gripper recording: it has no {name} (sensors: {', '.join(rec.sensors)})"
            )


def _neighbours_too(mask: np.ndarray) -> np.ndarray:
    """``mask`` and its neighbours both ways: a state that held at a tick and at the ticks around it
    (so it did not change within the intervals the tick's response depends on)."""
    out = mask.copy()
    out[1:] &= mask[:-1]
    out[:-1] &= mask[1:]
    return out


def _active(rec: Recording) -> np.ndarray:
    """Ticks whose command reached the rig as recorded: the control mode active. In a fault (a
    link down, a stale frame) the recorded 0 V may not be what the rig's drive had."""
    if not rec.mode:
        return np.ones(len(rec.t), dtype=bool)
    return np.array([m == "active" for m in rec.mode], dtype=bool)


def free_mask(rec: Recording, gap_max_mm: float) -> np.ndarray:
    """Ticks where the fingers touch nothing and are clear of both end stops."""
    gap = rec.sensors["finger_gap_mm"]
    free = (rec.sensors["contact"] < 0.5) & (gap > END_MARGIN_MM) & (gap < gap_max_mm - END_MARGIN_MM)
    return _neighbours_too(free & _active(rec))


def contact_mask(rec: Recording, force_max_mN: float) -> np.ndarray:
    """Ticks in contact with the force reading clear of its clipping at 0 and at full scale."""
    force = rec.sensors["force_mN"]
    inside = (
        (rec.sensors["contact"] > 0.5)
        & (force > FORCE_FLOOR_MN)
        & (force < force_max_mN - FORCE_CEILING_MARGIN_MN)
        & np.isfinite(rec.sensors["finger_gap_mm"])
    )
    return _neighbours_too(inside & _active(rec))


def _phi(a: float, tau: float, h: float) -> tuple[float, float, float, float]:
    """exp(A h) for A = [[0, 1], [-a / tau, -1 / tau]], in closed form (2x2: Cayley-Hamilton)."""
    if h <= 0.0:
        return 1.0, 0.0, 0.0, 1.0
    s = -0.5 / tau  # half the trace
    det = a / tau
    q2 = s * s - det
    if q2 > 1e-12:
        q = math.sqrt(q2)
        c, sn = math.cosh(q * h), math.sinh(q * h) / q
    elif q2 < -1e-12:
        q = math.sqrt(-q2)
        c, sn = math.cos(q * h), math.sin(q * h) / q
    else:
        c, sn = 1.0, h
    e = math.exp(s * h)
    p0 = e * (c - s * sn)
    p1 = e * sn
    # exp(A h) = p0 I + p1 A
    return p0, p1, -p1 * det, p0 - p1 / tau


def _contact_step(e: float, v: float, ku: float, a: float, tau: float, h: float) -> tuple[float, float]:
    """Squeeze e and speed v after h s of tau e'' + e' + a e = ku (ku = K_v u constant), exactly."""
    if h <= 0.0:
        return e, v
    eq = ku / a  # the steady squeeze for this voltage
    m00, m01, m10, m11 = _phi(a, tau, h)
    de = e - eq
    return eq + m00 * de + m01 * v, m10 * de + m11 * v


def contact_response(
    t: np.ndarray, u: np.ndarray, u_before: float, kv: float, tau: float, d: float, a: float,
    state: tuple[float, float],
) -> np.ndarray:  # fmt: skip
    """The squeeze at the samples of one contact window from ``state`` (e0 mm, v0 mm/s) at t[0]."""
    out = np.empty(len(t))
    e, v = state
    out[0] = e
    for i in range(1, len(t)):
        dt = t[i] - t[i - 1]
        prev = u[i - 2] if i >= 2 else u_before
        first = min(d, dt)
        e, v = _contact_step(e, v, kv * prev, a, tau, first)
        e, v = _contact_step(e, v, kv * u[i - 1], a, tau, dt - first)
        out[i] = e
    return out


def _contact_window(
    t: np.ndarray, u: np.ndarray, win: tuple[int, int], kv: float, tau: float, d: float, a: float
) -> tuple[np.ndarray, np.ndarray]:
    """The squeeze of window ``win`` forced from rest, and the columns its initial squeeze and speed
    add (the system is linear in them)."""
    i0, i1 = win
    tw, uw = t[i0:i1], u[i0:i1]
    before = u[i0 - 1] if i0 > 0 else 0.0
    forced = contact_response(tw, uw, before, kv, tau, d, a, (0.0, 0.0))
    zero = np.zeros(i1 - i0)
    from_e = contact_response(tw, zero, 0.0, kv, tau, d, a, (1.0, 0.0))
    from_v = contact_response(tw, zero, 0.0, kv, tau, d, a, (0.0, 1.0))
    return forced, np.column_stack([from_e, from_v])


def _contact_residual(
    gap: np.ndarray, force: np.ndarray, forced: np.ndarray, basis: np.ndarray, k: float, w_mm: float,
    sigma_gap: float, sigma_force: float, head: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Weighted residuals of gap (W - e) and force (k e) for the best initial state (fitted to the
    first ``head`` samples when given, else to all), and the squeeze it gives."""
    n = len(gap) if head is None else head
    rhs = np.concatenate(
        [(w_mm - forced[:n] - gap[:n]) / sigma_gap, (force[:n] - k * forced[:n]) / sigma_force]
    )
    mat = np.vstack([basis[:n] / sigma_gap, k * basis[:n] / sigma_force])
    coef, *_ = np.linalg.lstsq(mat, rhs, rcond=None)
    e = forced + basis @ coef
    r = np.concatenate([(gap - (w_mm - e)) / sigma_gap, (force - k * e) / sigma_force])
    return r, e


def fit_contact(
    rec: Recording, mask: np.ndarray, kv: float, tau: float, d: float, sigma_gap: float,
    start: tuple[float, float, float],
) -> tuple[dict[str, Estimate], float, list[tuple[int, int]], dict[str, tuple[float, int]]]:  # fmt: skip
    """S, k and W from the gap and force in contact (see the module docstring).

    Args:
        start: the nominal stall force per volt (mN/V), stiffness (mN/mm) and can width (mm).

    Returns:
        The estimates, the force residual's standard deviation (mN), the windows, and the gap's
        and the force's residual standard deviation and sample count where the fingers are still.

    Raises:
        RecordingError: too few contact windows, or a command that never moved in contact.
    """
    t, u = rec.t, rec.command
    gap, force = rec.sensors["finger_gap_mm"], rec.sensors["force_mN"]
    wins = windows(mask & np.isfinite(u), WINDOW)
    used = np.concatenate([u[a:b] for a, b in wins]) if wins else np.array([])
    if len(wins) < 5 or np.ptp(used) < 0.2:
        raise RecordingError(
            "not identifiable: the fingers never squeezed the can under a changing command "
            f"({len(wins)} contact windows of >= {MIN_WINDOW} ticks): excite it with steps above "
            "0 V while it holds the can (hil experiment excite --signal steps --offset)"
        )
    s0, k0, w0 = start
    # The force's noise weights its residual; a first pass with a level from the data's own
    # tick-to-tick spread, then the fit's residual.
    sigma_force = max(float(np.nanmedian(np.abs(np.diff(force[mask])))) / (0.954 * math.sqrt(2)), 1.0)

    def residuals(p: np.ndarray, sf: float) -> np.ndarray:
        a, k, w_mm = p
        parts = []
        for win in wins:
            forced, basis = _contact_window(t, u, win, kv, tau, d, a)
            i0, i1 = win
            r, _ = _contact_residual(gap[i0:i1], force[i0:i1], forced, basis, k, w_mm, sigma_gap, sf)
            parts.append(r)
        return np.concatenate(parts)

    x0 = np.array([kv * k0 / s0, k0, w0])
    result = None
    for _ in range(2):
        result = least_squares(
            residuals, x0=x0, args=(sigma_force,), bounds=([1e-3, 1.0, 1.0], [1e4, 1e6, 1e3]),
            x_scale=np.abs(x0),
        )  # fmt: skip
        x0 = result.x
        # Each window's residual is its gap part then its force part (equal lengths).
        force_r, at = [], 0
        for i0, i1 in wins:
            n = i1 - i0
            force_r.append(result.fun[at + n : at + 2 * n])
            at += 2 * n
        sigma_force = float(np.std(np.concatenate(force_r)) * sigma_force)
    assert result is not None
    dof = len(result.fun) - 3 - 2 * len(wins)
    # Residuals are in units of their sigma: the covariance's scale is the weighted residual's.
    cov = covariance(result, dof)
    a, k, w_mm = (float(v) for v in result.x)
    stall = kv * k / a
    # S = K_v k / a: the delta method over (a, k) with their covariance, and K_v's own interval.
    grad = np.array([-stall / a, stall / k])
    var_s = float(grad @ cov[:2, :2] @ grad)
    ci = Z95 * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    params = {
        "stall_force_mN_per_V": Estimate(stall, Z95 * math.sqrt(max(var_s, 0.0)), "mN/V"),
        "contact_stiffness_mN_per_mm": Estimate(k, float(ci[1]), "mN/mm"),
        "can_diameter_mm": Estimate(w_mm, float(ci[2]), "mm"),
    }
    # The sensors' noise from where the model says nothing moves (the squeeze changing by less than
    # STILL_SQUEEZE_MM over two ticks): a moving gap or force also carries the sample times' jitter
    # (over a wire the values are some ms older than the tick they are recorded with).
    gap_r: list[np.ndarray] = []
    force_r = []
    for i0, i1 in wins:
        forced, basis = _contact_window(t, u, (i0, i1), kv, tau, d, a)
        _, e = _contact_residual(gap[i0:i1], force[i0:i1], forced, basis, k, w_mm, sigma_gap, sigma_force)
        still = np.zeros(i1 - i0, dtype=bool)
        still[1:-1] = np.abs(e[2:] - e[:-2]) < STILL_SQUEEZE_MM
        gap_r.append((gap[i0:i1] - (w_mm - e))[still])
        force_r.append((force[i0:i1] - k * e)[still])
    still_gap, still_force = np.concatenate(gap_r), np.concatenate(force_r)
    noise = {
        "gap_sigma_mm": (float(np.std(still_gap)), len(still_gap)),
        "force_sigma_mN": (float(np.std(still_force)), len(still_force)),
    }
    return params, sigma_force, wins, noise


def fit_friction(
    rec: Recording, mass_g: float, g_m_s2: float, sigma_force_mN: float, sample_s: float, slip_max_mm_s: float
) -> tuple[dict[str, Estimate], dict[str, Any]]:
    """mu_k and mu_v from the sliding can, mu_s from the onsets (see the module docstring).

    The can's equation, m w' = m g - 2 F (mu_k + mu_v w) (w mm/s, m g, F mN: w' = 1000 / m (...)),
    is linear in (mu_k, mu_v): m g / (2 F) - m w' / (2000 F) = mu_k + mu_v w. Each tick of a slip
    (its neighbours slipping too, the reading below the sensor's range) gives one equation, with w'
    the central difference of the slip readings and w the reading moved on by half its sample
    interval (a reading is the mean over the ``sample_s`` s before its sample; the force is the
    value at the sample).

    Raises:
        RecordingError: the can never slid at a range of speeds, or never broke loose from a stuck grip.
    """
    t = rec.t
    force, slip = rec.sensors["force_mN"], rec.sensors["slip_mm_s"]
    contact = rec.sensors["contact"] > 0.5
    valid = np.isfinite(force) & np.isfinite(slip)
    weight_mN = mass_g * g_m_s2
    ok = valid & contact & (slip > 0.0) & (slip < slip_max_mm_s - 1.0) & (force > FORCE_FLOOR_MN)
    inner = _neighbours_too(ok)
    inner[0] = inner[-1] = False
    i = np.nonzero(inner)[0]
    speeds = slip[i]
    spread = float(np.subtract(*np.percentile(speeds, [90, 10]))) if len(i) else 0.0
    if len(i) < 20 or spread < MIN_SLIP_SPREAD_MM_S:
        raise RecordingError(
            f"not identifiable: the can slid in the grip on {len(i)} ticks over {spread:.1f} mm/s of speeds "
            f"(the friction needs >= 20 ticks over >= {MIN_SLIP_SPREAD_MM_S:g} mm/s): ramp the grip slowly "
            "down through the can's weight (hil experiment excite --signal ramps)"
        )
    accel = (slip[i + 1] - slip[i - 1]) / (t[i + 1] - t[i - 1])
    f = force[i]
    q = weight_mN / (2.0 * f) - mass_g * accel / (2000.0 * f)
    w = speeds + 0.5 * sample_s * accel
    design = np.column_stack([np.ones(len(i)), w])
    coef, *_ = np.linalg.lstsq(design, q, rcond=None)
    mu_k, mu_v = float(coef[0]), float(coef[1])
    resid = q - design @ coef
    s2 = float(resid @ resid) / max(len(i) - 2, 1)
    cov = np.linalg.inv(design.T @ design) * s2
    mu_s, mu_s_ci, n_onsets = _static_friction(force, slip, contact & valid, weight_mN, sigma_force_mN)
    params = {
        "mu_static": Estimate(mu_s, mu_s_ci, "1"),
        "mu_kinetic": Estimate(mu_k, Z95 * math.sqrt(cov[0, 0]), "1"),
        "mu_per_mm_s": Estimate(mu_v, Z95 * math.sqrt(cov[1, 1]), "1/(mm/s)"),
    }
    slip_resid = resid / mu_v if mu_v > 0 else resid
    stats = {
        "sliding_ticks": len(i),
        "slip_speeds_mm_s": [float(np.percentile(speeds, 10)), float(np.percentile(speeds, 90))],
        "onsets": n_onsets,
        "slip_residual_sigma_mm_s": float(np.std(slip_resid)),
    }
    return params, stats


def _static_friction(
    force: np.ndarray, slip: np.ndarray, ok: np.ndarray, weight_mN: float, sigma_mN: float
) -> tuple[float, float, int]:
    """mu_s from the slips that start from a stuck can: (mu_s, its 95 % half-width, onsets).

    A slip seen at tick i (after STUCK_BEFORE still ticks) broke loose before t_i, so the force
    there is below the threshold F* = m g / (2 mu_s); the force two ticks before is above it (not
    one: a can that broke loose just before a sample has barely moved, and the roller's reading
    rounds to 0). F* is the maximum-likelihood value of these brackets with the force readings'
    normal noise (censored on both sides), its interval from the likelihood's curvature.

    Raises:
        RecordingError: fewer than 3 onsets.
    """
    upper, lower = [], []
    for i in range(max(STUCK_BEFORE, 2), len(slip)):
        if (
            ok[i]
            and slip[i] > 0.0
            and np.all(slip[i - STUCK_BEFORE : i] == 0.0)
            and np.all(ok[i - STUCK_BEFORE : i])
        ):
            upper.append(force[i - 2])
            lower.append(force[i])
    if len(upper) < 3:
        raise RecordingError(
            f"not identifiable: the can broke loose from a stuck grip only {len(upper)} times "
            "(static friction needs at least 3): lower the grip slowly below the can's weight"
        )
    hi, lo = np.array(upper), np.array(lower)
    sigma = max(sigma_mN, 0.5)

    def nll(f: float) -> float:
        return -float(norm.logcdf((hi - f) / sigma).sum() + norm.logcdf((f - lo) / sigma).sum())

    best = minimize_scalar(nll, bounds=(float(lo.min()), float(hi.max())), method="bounded")
    f_star = float(best.x)
    step = 0.5 * sigma
    curvature = (nll(f_star + step) - 2.0 * nll(f_star) + nll(f_star - step)) / (step * step)
    f_se = 1.0 / math.sqrt(curvature) if curvature > 0 else math.inf
    mu_s = weight_mN / (2.0 * f_star)
    return mu_s, Z95 * mu_s * f_se / f_star, len(upper)


def _denoised(sigma: float, quantum: float) -> float:
    """A residual's standard deviation less the uniform quantisation's q^2 / 12 part."""
    return math.sqrt(max(sigma * sigma - quantum * quantum / 12.0, 0.0))


def _sigma_estimate(sigma: float, quantum: float, n: int, unit: str) -> Estimate:
    """A noise level from a residual's standard deviation over ``n`` samples (its 95 % half-width
    that of a normal sample's standard deviation, sigma / sqrt(2 n))."""
    value = _denoised(sigma, quantum)
    return Estimate(value, Z95 * value / math.sqrt(2 * max(n, 1)), unit)


def identify_gripper(
    rec: Recording,
    *,
    nominal: Any,
    gap_max_mm: float,
    force_max_mN: float,
    period_s: float,
    mass_g: float,
    g_m_s2: float = 9.81,
    sample_s: float | None = None,
    slip_max_mm_s: float = 80.0,
    quanta: tuple[float, float] = (0.01, 2.0),
    hold_out_s: float = 0.0,
) -> GripperFit:
    """Every parameter of the gripper's model from ``rec`` (the last ``hold_out_s`` seconds left out
    of the fit and used to measure the open-loop error).

    Args:
        mass_g, g_m_s2: the can's weighed mass (g) and gravity (m/s^2).
        sample_s: the slip sensor's sample interval, s (the serial ICD's 5 ms; a simulator samples
            at each tick: None).
        slip_max_mm_s: the slip sensor's full scale (readings there are clipped).
        nominal: the nominal :class:`~hil.config.gripper.GripperPhysics` (start values and the
            reference model of the open-loop comparison).
        gap_max_mm, force_max_mN: the gap's end stop and the force sensor's full scale.
        quanta: the gap's and the force's resolution (mm, mN), taken out of the noise estimates.

    Raises:
        RecordingError: if the recording does not excite what a parameter needs (one line).
    """
    _need(rec)
    n_fit = len(rec.t)
    if hold_out_s > 0:
        n_fit = int(np.searchsorted(rec.t, rec.t[-1] - hold_out_s))
    part = rec.slice(0, n_fit)
    gap = part.sensors["finger_gap_mm"]
    drive = fit_drive(
        part.t, part.command, -gap, free_mask(part, gap_max_mm),
        k0=nominal.speed_per_V_mm_s, tau0=nominal.tau_s, period_s=period_s, window=WINDOW,
        units=("mm/s/V", "s"), what="the fingers through free space (no contact, off the end stops)",
    )  # fmt: skip
    kv, tau, d = drive.k.value, drive.tau.value, drive.delay.value
    params: dict[str, Estimate] = {
        "speed_per_V_mm_s": drive.k,
        "tau_s": drive.tau,
        "delay_s": drive.delay,
    }
    contact, sigma_force, wins, still = fit_contact(
        part, contact_mask(part, force_max_mN), kv, tau, d, max(drive.sigma, 1e-4),
        (nominal.stall_force_mN_per_V, nominal.contact_stiffness_mN_per_mm, nominal.can_diameter_mm),
    )  # fmt: skip
    params.update(contact)
    for (name, (sigma, n)), quantum, unit in zip(still.items(), quanta, ("mm", "mN"), strict=True):
        params[name] = _sigma_estimate(sigma, quantum, n, unit)
    friction, counts = fit_friction(
        part, mass_g, g_m_s2, sigma_force, period_s if sample_s is None else sample_s, slip_max_mm_s
    )
    params.update(friction)
    fit = GripperFit(params)
    fit.fit = {
        "ticks": len(rec.t),
        "ticks_fitted": n_fit,
        "free_windows": len(drive.windows),
        "contact_windows": len(wins),
        "gap_residual_sigma_mm": drive.sigma,
        "force_residual_sigma_mN": sigma_force,
        "weight_mN": mass_g * g_m_s2,
        **counts,
    }
    if n_fit < len(rec.t):
        held = rec.slice(n_fit, len(rec.t))
        limits = (gap_max_mm, force_max_mN)
        weight_mN = mass_g * g_m_s2
        fit.fit["held_out"] = open_loop_error(held, params, weight_mN, limits, slip_max_mm_s)
        nominal_params = dict(params)
        for name in (
            "speed_per_V_mm_s", "tau_s", "stall_force_mN_per_V", "contact_stiffness_mN_per_mm",
            "can_diameter_mm", "mu_kinetic", "mu_per_mm_s",
        ):  # fmt: skip
            nominal_params[name] = Estimate(float(getattr(nominal, name)), 0.0, params[name].unit)
        nominal_params["delay_s"] = Estimate(0.0, 0.0, "s")
        fit.fit["held_out_nominal_model"] = open_loop_error(
            held, nominal_params, weight_mN, limits, slip_max_mm_s
        )
    return fit


def open_loop_error(
    rec: Recording, params: dict[str, Estimate], weight_mN: float, limits: tuple[float, float],
    slip_max_mm_s: float,
) -> dict[str, Any]:  # fmt: skip
    """How far the model of ``params``, run open loop on the recorded commands, strays from data it
    was not fitted on: the gap over free windows and the force (and gap) over contact windows of up
    to 2 s, each window's initial state fitted to its first HEAD_SAMPLES samples and the error taken
    over the rest; and the slip predicted from the measured force on steady sliding ticks."""
    p = {name: e.value for name, e in params.items()}
    kv, tau, d = p["speed_per_V_mm_s"], p["tau_s"], p["delay_s"]
    t, u = rec.t, rec.command
    gap, force = rec.sensors["finger_gap_mm"], rec.sensors["force_mN"]
    h = HEAD_SAMPLES
    gap_err: list[np.ndarray] = []
    for a, b in windows(free_mask(rec, limits[0]) & np.isfinite(u), WINDOW):
        if b - a <= h + 2:
            continue
        forced, basis = drive_window(t, u, a, b, kv, tau, d)
        _, coef = project(-gap[a : a + h], forced[:h], basis[:h])
        gap_err.append((-gap[a:b] - forced - basis @ coef)[h:])
    force_err: list[np.ndarray] = []
    contact_gap_err: list[np.ndarray] = []
    k, w_mm = p["contact_stiffness_mN_per_mm"], p["can_diameter_mm"]
    a_coef = kv * k / p["stall_force_mN_per_V"]
    sg, sf = max(p["gap_sigma_mm"], 1e-4), max(p["force_sigma_mN"], 0.1)
    for a, b in windows(contact_mask(rec, limits[1]) & np.isfinite(u), WINDOW):
        if b - a <= h + 2:
            continue
        forced, basis = _contact_window(t, u, (a, b), kv, tau, d, a_coef)
        _, e = _contact_residual(gap[a:b], force[a:b], forced, basis, k, w_mm, sg, sf, head=h)
        force_err.append((force[a:b] - k * e)[h:])
        contact_gap_err.append((gap[a:b] - (w_mm - e))[h:])
    slip = rec.sensors["slip_mm_s"]
    # The slip the friction model gives for the measured force (quasi-steady: a sliding can settles
    # within ~m / (2000 mu_v F) s, ~10 ms), on the ticks in the middle of a slip.
    steady = _neighbours_too(
        (rec.sensors["contact"] > 0.5)
        & (slip > 0.0)
        & (slip < slip_max_mm_s - 1.0)
        & (force > FORCE_FLOOR_MN)
    )
    predicted = (weight_mN / (2.0 * force[steady]) - p["mu_kinetic"]) / p["mu_per_mm_s"]
    slip_err = [slip[steady] - np.maximum(predicted, 0.0)]

    return {
        "seconds": float(t[-1] - t[0]) if len(t) else 0.0,
        "gap_free_rms_mm": rms(gap_err),
        "force_contact_rms_mN": rms(force_err),
        "gap_contact_rms_mm": rms(contact_gap_err),
        "slip_sliding_rms_mm_s": rms(slip_err),
        "free_windows": len(gap_err),
        "contact_windows": len(force_err),
        "sliding_ticks": int(steady.sum()),
    }
