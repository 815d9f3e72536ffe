"""The ball-on-beam's model from a recording: motor, ball, sensor offsets and noise.

The model is the one docs/icd.md gives and the simulator and the Kalman filter assume:

    motor   th'' = (K u(t - d) - th') / tau        (u held from each tick, applied d s later)
    ball    x''  = G (x th'^2 / g - sin th) - c x'  (G = (5/7) g for a rolling ball)
    sensors y = x + o_x + noise (sigma_x, and outliers), a = th + o_th + noise

Each part is fitted where the model holds and by the method its structure allows:

- **Motor** (K, tau, d): output error of the angle over windows of up to 2 s in which the beam is
  clear of its bumpers. The response is linear in each window's initial angle and rate, so those
  are solved in closed form inside the residual (variable projection) and the outer least squares
  (scipy) has three parameters; their covariance comes from its Jacobian.
- **Ball** (G, c): the same over windows of up to 1 s in which the ball is clear of both ends and
  no outlier is near, with the angle and rate reconstructed from the motor fit at 5 ms steps; the
  ball's equation is linear in its initial position and velocity for given G and c.
- **Offsets and noise**: where the true state is known without any model, at the end stops and
  the bumpers. A ball resting against an end is at +-end exactly, so the readings there give the
  position offset (the mean of the two ends' medians), the end stops' half distance, the noise
  (a robust standard deviation) and the outlier rate (readings beyond 5 sigma, scaled by the part
  of the outliers' spread that lies beyond 5 sigma). The bumpers give the angle offset likewise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from hil.experiments.identify.drive import (
    MIN_WINDOW,
    Z95,
    Estimate,
    fit_drive,
    rms,
)
from hil.experiments.identify.drive import covariance as _covariance
from hil.experiments.identify.drive import drive_window as _motor_window
from hil.experiments.identify.drive import project as _project
from hil.experiments.identify.drive import step as _step
from hil.experiments.identify.drive import windows as _windows
from hil.experiments.identify.recording import Recording, RecordingError

MOTOR_WINDOW = 40  # ticks (2 s at 50 ms): long enough to see tau, short enough to stay off the bumpers
BALL_WINDOW = 20  # ticks (1 s): the ball's velocity random walk stays below the sensor noise
BUMPER_MARGIN_RAD = 0.05  # samples this close to a bumper may have touched it between ticks
END_MARGIN_M = 0.01
SUBSTEP_S = 0.005
OUTLIER_SIGMAS = 5.0


@dataclass
class BeamFit:
    """What :func:`identify_beam` found (every estimate with its 95 % half-width) and how well it fits."""

    params: dict[str, Estimate]
    fit: dict[str, Any] = field(default_factory=dict)
    motor_windows: list[tuple[int, int, float, float]] = field(default_factory=list)  # i0, i1, th0, w0


def fit_motor(
    t: np.ndarray,
    u: np.ndarray,
    angle: np.ndarray,
    bumper_rad: float,
    k0: float,
    tau0: float,
    period_s: float,
) -> tuple[dict[str, Estimate], list[tuple[int, int, float, float]], float]:
    """K, tau and d from the angle's response to the commands, over windows clear of the bumpers.

    Returns:
        The estimates, the windows used with their fitted initial angle and rate, and the angle
        residual's standard deviation (rad).

    Raises:
        RecordingError: too few windows clear of the bumpers, or a command that never moved.
    """
    fit = fit_drive(
        t, u, angle, np.abs(angle) < bumper_rad - BUMPER_MARGIN_RAD,
        k0=k0, tau0=tau0, period_s=period_s, window=MOTOR_WINDOW, units=("rad/s/V", "s"),
        what="the beam clear of its bumpers",
    )  # fmt: skip
    estimates = {"motor_gain_rad_s_per_V": fit.k, "tau_s": fit.tau, "delay_s": fit.delay}
    return estimates, fit.windows, fit.sigma


def _angle_track(
    t: np.ndarray, u: np.ndarray, window: tuple[int, int, float, float], k: float, tau: float, d: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fitted angle and rate of one motor window at SUBSTEP_S steps: (times, angle, rate)."""
    a, b, th, w = window
    times, ths, ws = [t[a]], [th], [w]
    for i in range(a + 1, b):
        dt = t[i] - t[i - 1]
        n = max(1, math.ceil(dt / SUBSTEP_S - 1e-9))
        h = dt / n
        prev = u[i - 2] if i - 2 >= 0 else 0.0
        for j in range(n):
            t0 = j * h
            ku = k * (prev if t0 < d else u[i - 1])
            th, w = _step(th, w, ku, tau, h)
            times.append(t[i - 1] + t0 + h)
            ths.append(th)
            ws.append(w)
    return np.array(times), np.array(ths), np.array(ws)


def _ball_sim(
    t_fine: np.ndarray, th: np.ndarray, w: np.ndarray, g_eff: float, c: float, g: float, x0: float, v0: float,
    forcing: bool,
) -> np.ndarray:  # fmt: skip
    """x at the fine steps of x'' = G (x w^2 / g - sin th) - c x' (without the sin th term when
    ``forcing`` is False: the homogeneous solution for a basis), semi-implicit steps."""
    x, v = x0, v0
    out = np.empty(len(t_fine))
    out[0] = x
    for i in range(1, len(t_fine)):
        h = t_fine[i] - t_fine[i - 1]
        thm, wm = 0.5 * (th[i] + th[i - 1]), 0.5 * (w[i] + w[i - 1])
        acc = g_eff * x * wm * wm / g - c * v - (g_eff * math.sin(thm) if forcing else 0.0)
        x += (v + 0.5 * acc * h) * h  # exact for the step's constant acceleration, as the simulator
        v += acc * h
        out[i] = x
    return out


def _ball_window(
    tf: np.ndarray, thf: np.ndarray, wf: np.ndarray, at: np.ndarray, g_eff: float, c: float, g: float
) -> tuple[np.ndarray, np.ndarray]:
    """The ball at the fine-grid positions ``at`` forced from rest, and the columns its initial
    position and velocity add (the ball's equation is linear in them for given G and c)."""
    forced = _ball_sim(tf, thf, wf, g_eff, c, g, 0.0, 0.0, True)[at]
    from_x = _ball_sim(tf, thf, wf, g_eff, c, g, 1.0, 0.0, False)[at]
    from_v = _ball_sim(tf, thf, wf, g_eff, c, g, 0.0, 1.0, False)[at]
    return forced, np.column_stack([from_x, from_v])


def _outliers(y: np.ndarray, sigma: float) -> np.ndarray:
    """Samples more than OUTLIER_SIGMAS sigma from the median of their five neighbours."""
    pad = np.pad(y, 2, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 5)
    local = np.nanmedian(windows, axis=1)
    return np.abs(y - local) > OUTLIER_SIGMAS * sigma


def fit_ball(
    rec: Recording, motor: dict[str, Estimate], windows: list[tuple[int, int, float, float]], end_m: float,
    offset_m: float, sigma_m: float, g: float,
) -> tuple[dict[str, Estimate], float]:  # fmt: skip
    """G and c from the ball's motion clear of the ends (see the module docstring).

    Returns:
        The estimates and the position residual's standard deviation (m).

    Raises:
        RecordingError: too few windows in which the ball rolls freely.
    """
    t, u = rec.t, rec.command
    y = rec.sensors["ball_position_m"] - offset_m
    left = rec.sensors.get("left_contact", np.zeros(len(t)))
    right = rec.sensors.get("right_contact", np.zeros(len(t)))
    k, tau, d = (motor[n].value for n in ("motor_gain_rad_s_per_V", "tau_s", "delay_s"))
    near = _outliers(y, sigma_m)
    near = near | np.roll(near, 1) | np.roll(near, -1)
    free = np.isfinite(y) & (left < 0.5) & (right < 0.5) & (np.abs(y) < end_m - END_MARGIN_M)
    segments = []  # (sample indices, fine times, angle, rate, sample positions in the fine grid)
    for window in windows:
        a, b = window[0], window[1]
        tf, thf, wf = _angle_track(t, u, window, k, tau, d)
        sample_at = np.searchsorted(tf, t[a:b] - 1e-9)
        for c0, c1 in _windows(free[a:b], BALL_WINDOW):
            idx = np.arange(a + c0, a + c1)
            keep = ~near[idx]
            if keep.sum() < MIN_WINDOW:
                continue
            f0, f1 = sample_at[c0], sample_at[c1 - 1] + 1
            segments.append((idx[keep], tf[f0:f1], thf[f0:f1], wf[f0:f1], sample_at[c0:c1][keep] - f0))
    if len(segments) < 5:
        raise RecordingError(
            f"not identifiable: the ball rolled freely in only {len(segments)} windows of >= {MIN_WINDOW} "
            "ticks (it needs the beam to move while the ball is between the ends)"
        )

    def residuals(p: np.ndarray) -> np.ndarray:
        g_eff, c = p
        parts = []
        for idx, tf, thf, wf, at in segments:
            forced, basis = _ball_window(tf, thf, wf, at, g_eff, c, g)
            r, _ = _project(y[idx], forced, basis)
            parts.append(r)
        return np.concatenate(parts)

    result = least_squares(
        residuals, x0=[5.0 / 7.0 * g, 0.05], bounds=([0.0, 0.0], [100.0, 50.0]), x_scale=[7.0, 0.1]
    )
    dof = len(result.fun) - 2 - 2 * len(segments)
    cov = _covariance(result, dof)
    ci = Z95 * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sigma = float(np.sqrt(np.sum(result.fun**2) / max(dof, 1)))
    return {
        "ball_gain_m_s2": Estimate(float(result.x[0]), float(ci[0]), "m/s^2"),
        "ball_damping_per_s": Estimate(float(result.x[1]), float(ci[1]), "1/s"),
    }, sigma


def _robust_sigma(r: np.ndarray) -> float:
    """Standard deviation of the Gaussian core of ``r`` (median absolute deviation / 0.6745)."""
    return float(np.median(np.abs(r - np.median(r))) / 0.6745)


def fit_ends(rec: Recording) -> dict[str, Estimate]:
    """Position offset, end stops, noise and outlier rate from the ball resting against an end."""
    y = rec.sensors["ball_position_m"]
    left = rec.sensors.get("left_contact")
    right = rec.sensors.get("right_contact")
    if left is None or right is None:
        raise RecordingError(
            "not identifiable: the recording has no end-contact readings (left/right_contact)"
        )
    at_l = np.isfinite(y) & (left > 0.5)
    at_r = np.isfinite(y) & (right > 0.5)
    if at_l.sum() < 20 or at_r.sum() < 20:
        raise RecordingError(
            f"not identifiable: the ball rested against the ends for {int(at_l.sum())} and {int(at_r.sum())} "
            "ticks, at least 20 each are needed for the position offset and the noise"
        )
    med_l, med_r = float(np.median(y[at_l])), float(np.median(y[at_r]))
    resid = np.concatenate([y[at_l] - med_l, y[at_r] - med_r])
    # The Gaussian core: start from the median absolute deviation (robust, but noisy), then twice the
    # standard deviation of the samples within 3 sigma, scaled by what a 3-sigma cut keeps of a
    # Gaussian's (0.98658): nearly all of the samples count, and outliers landing inside the core
    # inflate it by about 1 %, not the 4 % a 5-sigma cut lets through.
    sigma = _robust_sigma(resid)
    for _ in range(2):
        sigma = float(np.std(resid[np.abs(resid) <= 3.0 * sigma]) / _STD_WITHIN_3_SIGMA)
    core = np.abs(resid) <= OUTLIER_SIGMAS * sigma
    flagged = ~core
    n = len(resid)
    spread = float(np.max(np.abs(resid[flagged]))) if flagged.any() else 0.0
    beyond = max(1e-3, 1.0 - OUTLIER_SIGMAS * sigma / spread) if spread > 0 else 1.0
    rate = float(flagged.sum()) / n / beyond
    se_mean = 1.2533 * sigma / math.sqrt(min(at_l.sum(), at_r.sum()))  # a median's standard error
    return {
        "position_offset_m": Estimate(0.5 * (med_l + med_r), Z95 * se_mean / math.sqrt(2), "m"),
        "end_m": Estimate(0.5 * (med_r - med_l), Z95 * se_mean / math.sqrt(2), "m"),
        "position_sigma_m": Estimate(sigma, Z95 * sigma / math.sqrt(2 * max(core.sum() - 1, 1)), "m"),
        "outlier_probability": Estimate(
            rate, Z95 * math.sqrt(max(rate * (1 - rate), 1e-12) / n) / beyond, "1"
        ),
        "outlier_max_m": Estimate(spread, 0.0, "m"),
    }


# The standard deviation of a unit Gaussian cut at +-3: what fit_ends's core keeps of sigma.
_STD_WITHIN_3_SIGMA = 0.98658


def fit_bumpers(rec: Recording, bumper_rad: float) -> Estimate | None:
    """The angle offset from the beam resting on its bumpers (None if it never rested on both)."""
    a = rec.sensors["beam_angle_rad"]
    near_hi = np.isfinite(a) & (a > bumper_rad - 0.02)
    near_lo = np.isfinite(a) & (a < -bumper_rad + 0.02)
    if near_hi.sum() < 5 or near_lo.sum() < 5:
        return None
    hi, lo = float(np.median(a[near_hi])), float(np.median(a[near_lo]))
    sigma = _robust_sigma(np.concatenate([a[near_hi] - hi, a[near_lo] - lo]))
    se = 1.2533 * sigma / math.sqrt(min(near_hi.sum(), near_lo.sum()))
    return Estimate(0.5 * (hi + lo), Z95 * se / math.sqrt(2), "rad")


def identify_beam(
    rec: Recording,
    *,
    bumper_rad: float,
    k0: float,
    tau0: float,
    g: float,
    period_s: float,
    hold_out_s: float = 0.0,
) -> BeamFit:
    """Every parameter of the beam's model from ``rec`` (the last ``hold_out_s`` seconds left out
    of the fit and used to measure the open-loop error).

    Raises:
        RecordingError: if the recording does not excite what a parameter needs (one line).
    """
    for name in ("ball_position_m", "beam_angle_rad"):
        if name not in rec.sensors:
            raise RecordingError(
                f"not a beam recording: it has no {name} (sensors: {', '.join(rec.sensors)})"
            )
    n_fit = len(rec.t)
    if hold_out_s > 0:
        n_fit = int(np.searchsorted(rec.t, rec.t[-1] - hold_out_s))
    fit_part = rec.slice(0, n_fit)
    params = fit_ends(fit_part)
    angle_offset = fit_bumpers(fit_part, bumper_rad)
    if angle_offset is not None:
        params["angle_offset_rad"] = angle_offset
    a_off = angle_offset.value if angle_offset is not None else 0.0
    angle = fit_part.sensors["beam_angle_rad"] - a_off
    motor, windows, angle_sigma = fit_motor(
        fit_part.t, fit_part.command, angle, bumper_rad, k0, tau0, period_s
    )
    params.update(motor)
    ball, ball_sigma = fit_ball(
        fit_part, motor, windows, params["end_m"].value, params["position_offset_m"].value,
        params["position_sigma_m"].value, g,
    )  # fmt: skip
    params.update(ball)
    fit = BeamFit(params, motor_windows=windows)
    fit.fit = {
        "ticks": len(rec.t),
        "ticks_fitted": n_fit,
        "motor_windows": len(windows),
        "angle_residual_sigma_rad": angle_sigma,
        "ball_residual_sigma_m": ball_sigma,
    }
    if n_fit < len(rec.t):
        held = rec.slice(n_fit, len(rec.t))
        fit.fit["held_out"] = open_loop_error(held, params, bumper_rad, g, a_off)
        # The same test of the model one would assume without identifying (the nominal start values).
        nominal = dict(params)
        nominal.update(
            motor_gain_rad_s_per_V=Estimate(k0, 0.0, "rad/s/V"),
            tau_s=Estimate(tau0, 0.0, "s"),
            delay_s=Estimate(0.0, 0.0, "s"),
            ball_gain_m_s2=Estimate(5.0 / 7.0 * g, 0.0, "m/s^2"),
            ball_damping_per_s=Estimate(0.05, 0.0, "1/s"),
        )
        fit.fit["held_out_nominal_model"] = open_loop_error(held, nominal, bumper_rad, g, a_off)
    return fit


HEAD_SAMPLES = 6  # an open-loop window's initial state is fitted to its first samples only


def open_loop_error(
    rec: Recording, params: dict[str, Estimate], bumper_rad: float, g: float, angle_offset: float
) -> dict[str, Any]:
    """How far the model of ``params``, run open loop on the recorded commands, strays from data it
    was not fitted on: the angle over 2 s windows clear of the bumpers and the ball over 1 s windows
    clear of the ends. Each window's initial state is fitted (with the model) to its first
    HEAD_SAMPLES samples; the error is taken over the rest, where the model runs on its own."""
    k, tau, d = (params[n].value for n in ("motor_gain_rad_s_per_V", "tau_s", "delay_s"))
    g_eff, c = params["ball_gain_m_s2"].value, params["ball_damping_per_s"].value
    t, u = rec.t, rec.command
    angle = rec.sensors["beam_angle_rad"] - angle_offset
    y = rec.sensors["ball_position_m"] - params["position_offset_m"].value
    valid = np.isfinite(angle) & (np.abs(angle) < bumper_rad - BUMPER_MARGIN_RAD)
    angle_err: list[np.ndarray] = []
    ball_err: list[np.ndarray] = []
    end = params["end_m"].value
    left = rec.sensors.get("left_contact", np.zeros(len(t)))
    right = rec.sensors.get("right_contact", np.zeros(len(t)))
    outlier = _outliers(y, params["position_sigma_m"].value)
    h = HEAD_SAMPLES
    for a, b in _windows(valid, MOTOR_WINDOW):
        if b - a <= h + 2:
            continue
        tw = t[a:b]
        forced, basis = _motor_window(t, u, a, b, k, tau, d)
        _, coef = _project(angle[a : a + h], forced[:h], basis[:h])
        sim = forced + basis @ coef
        angle_err.append(angle[a + h : b] - sim[h:])
        tf, thf, wf = _angle_track(t, u, (a, b, float(coef[0]), float(coef[1])), k, tau, d)
        at = np.searchsorted(tf, tw - 1e-9)
        free = (
            np.isfinite(y[a:b])
            & (left[a:b] < 0.5)
            & (right[a:b] < 0.5)
            & (np.abs(y[a:b]) < end - END_MARGIN_M)
        )
        for c0, c1 in _windows(free, BALL_WINDOW):
            if c1 - c0 <= h + 2:
                continue
            idx = np.arange(a + c0, a + c1)
            f0 = at[c0]
            pos = at[c0:c1] - f0
            head = ~outlier[idx[:h]]
            if head.sum() < 3:
                continue
            forced2, basis2 = _ball_window(tf[f0:], thf[f0:], wf[f0:], pos, g_eff, c, g)
            _, coef2 = _project(y[idx[:h]][head], forced2[:h][head], basis2[:h][head])
            err = (y[idx] - forced2 - basis2 @ coef2)[h:]
            ball_err.append(err[~outlier[idx][h:]])

    return {
        "seconds": float(t[-1] - t[0]) if len(t) else 0.0,
        "angle_rms_rad": rms(angle_err),
        "ball_rms_m": rms(ball_err),
        "angle_windows": len(angle_err),
        "ball_windows": len(ball_err),
    }
