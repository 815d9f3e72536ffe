"""What every rig's identification shares: estimates, windows, and the first-order drive's fit.

Both rigs are driven by a DC motor whose speed follows the voltage with a time constant:

    y' = w,  w' = (K u(t - d) - w) / tau

(the beam's angle and its rate; the gripper's closing travel and speed while the fingers touch
nothing). The response over a window is linear in the window's initial y and w, so those are solved
in closed form inside the residual (variable projection) and the outer least squares (scipy) has the
three parameters K, tau, d; their covariance comes from its Jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from hil.experiments.identify.recording import RecordingError

MIN_WINDOW = 8  # ticks: a window shorter than this cannot separate the initial state from the model
Z95 = 1.96  # two-sided 95 % quantile of the normal distribution


@dataclass(frozen=True)
class Estimate:
    """One identified parameter: value, 95 % confidence half-width, unit."""

    value: float
    ci95: float
    unit: str

    def to_dict(self) -> dict[str, float | str]:
        return {"value": self.value, "ci95": self.ci95, "unit": self.unit}


def rms(parts: list[np.ndarray]) -> float | None:
    """The root mean square over all of ``parts`` (None when they hold no sample)."""
    joined = np.concatenate(parts) if parts else np.array([])
    return float(np.sqrt(np.mean(joined**2))) if len(joined) else None


def step(th: float, w: float, ku: float, tau: float, dt: float) -> tuple[float, float]:
    """Exact solution of th' = w, w' = (ku - w) / tau over dt with ku (= K u) constant."""
    if dt <= 0.0:
        return th, w
    e = math.exp(-dt / tau)
    return th + ku * dt + (w - ku) * tau * (1.0 - e), ku + (w - ku) * e


def drive_response(
    t: np.ndarray, u: np.ndarray, u_before: float, k: float, tau: float, d: float
) -> np.ndarray:
    """y at the samples of one window from zero initial y and w (the forced part).

    The command of tick i is held from t[i] (zero-order hold) and takes effect d s later."""
    out = np.empty(len(t))
    th = w = 0.0
    out[0] = 0.0
    for i in range(1, len(t)):
        dt = t[i] - t[i - 1]
        prev = u[i - 2] if i >= 2 else u_before
        first = min(d, dt)
        th, w = step(th, w, k * prev, tau, first)
        th, w = step(th, w, k * u[i - 1], tau, dt - first)
        out[i] = th
    return out


def windows(valid: np.ndarray, length: int) -> list[tuple[int, int]]:
    """Runs of ``valid`` samples cut into windows of at most ``length`` and at least MIN_WINDOW."""
    out: list[tuple[int, int]] = []
    i, n = 0, len(valid)
    while i < n:
        if not valid[i]:
            i += 1
            continue
        j = i
        while j < n and valid[j]:
            j += 1
        for a in range(i, j, length):
            b = min(a + length, j)
            if b - a >= MIN_WINDOW:
                out.append((a, b))
        i = j
    return out


def project(y: np.ndarray, forced: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residual of ``y - forced`` after the least-squares combination of ``basis`` columns, and it."""
    coef, *_ = np.linalg.lstsq(basis, y - forced, rcond=None)
    return y - forced - basis @ coef, coef


def covariance(result: Any, dof: int) -> np.ndarray:
    """The parameters' covariance from a scipy least-squares result (Gauss-Newton, residual variance
    over ``dof`` degrees of freedom); infinite where the Jacobian is singular."""
    jac = result.jac
    s2 = float(np.sum(result.fun**2)) / max(dof, 1)
    try:
        return np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return np.full((jac.shape[1], jac.shape[1]), np.inf)


def drive_window(
    t: np.ndarray, u: np.ndarray, a: int, b: int, k: float, tau: float, d: float
) -> tuple[np.ndarray, np.ndarray]:
    """y of window [a, b) forced from rest, and the columns its initial y and w add (the free
    response: 1 and tau (1 - exp(-t / tau)))."""
    tw = t[a:b]
    forced = drive_response(tw, u[a:b], u[a - 1] if a > 0 else 0.0, k, tau, d)
    return forced, np.column_stack([np.ones(b - a), tau * (1.0 - np.exp(-(tw - tw[0]) / tau))])


@dataclass(frozen=True)
class DriveFit:
    """K, tau, d with their 95 % half-widths, the windows used with their fitted initial (y, w),
    and the residual's standard deviation (in y's unit)."""

    k: Estimate
    tau: Estimate
    delay: Estimate
    windows: list[tuple[int, int, float, float]]
    sigma: float


def fit_drive(
    t: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    valid: np.ndarray,
    *,
    k0: float,
    tau0: float,
    period_s: float,
    window: int,
    units: tuple[str, str],
    what: str,
) -> DriveFit:
    """K, tau and d of y' = w, w' = (K u(t - d) - w) / tau from the samples where ``valid`` holds.

    Args:
        t, u, y: tick times (s), commands (V) and the measured output.
        valid: the samples where the drive model holds (the rig clear of stops and contacts).
        k0, tau0: starting values (the nominal model), in K's unit and s.
        period_s: the tick period, s (the delay is searched within one period).
        window: longest window, ticks.
        units: K's and d's unit strings (for the estimates).
        what: what moves, for the error message ("the beam clear of its bumpers").

    Raises:
        RecordingError: too few windows, or a command that never moved.
    """
    valid = valid & np.isfinite(y) & np.isfinite(u)
    wins = windows(valid, window)
    used_u = np.concatenate([u[a:b] for a, b in wins]) if wins else np.array([])
    if len(wins) < 5 or np.ptp(used_u) < 0.2:
        raise RecordingError(
            f"not identifiable: the command never moved {what} "
            f"({len(wins)} windows of >= {MIN_WINDOW} ticks; the command spans "
            f"{float(np.ptp(used_u)) if len(used_u) else 0.0:.2f} V): excite it (hil experiment excite)"
        )

    def residuals(p: np.ndarray) -> np.ndarray:
        k, tau, d = p
        parts = []
        for a, b in wins:
            forced, basis = drive_window(t, u, a, b, k, tau, d)
            r, _ = project(y[a:b], forced, basis)
            parts.append(r)
        return np.concatenate(parts)

    result = least_squares(
        residuals,
        x0=[k0, tau0, 0.1 * period_s],
        bounds=([1e-4, 1e-3, 0.0], [100.0, 10.0, 0.999 * period_s]),  # K in 1e-4..100 of its unit
        x_scale=[k0, tau0, period_s],
    )
    n = len(result.fun)
    dof = n - 3 - 2 * len(wins)
    cov = covariance(result, dof)
    k, tau, d = (float(v) for v in result.x)
    ci = Z95 * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    states = []
    for a, b in wins:
        forced, basis = drive_window(t, u, a, b, k, tau, d)
        _, coef = project(y[a:b], forced, basis)
        states.append((a, b, float(coef[0]), float(coef[1])))
    sigma = float(np.sqrt(np.sum(result.fun**2) / max(dof, 1)))
    return DriveFit(
        k=Estimate(k, float(ci[0]), units[0]),
        tau=Estimate(tau, float(ci[1]), "s"),
        delay=Estimate(d, float(ci[2]), units[1]),
        windows=states,
        sigma=sigma,
    )
