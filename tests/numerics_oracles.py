"""Test oracles for the beam's kernels: the textbook forms the kernels are checked against.

Each is the formulation that is easiest to read and check by eye (filterpy's Kalman filter, the
simulator's sub-steps as a Python loop over Python floats, the drift watch's windows as deques),
kept here, out of the product, where it cannot become a second implementation. The kernels (one
source, interpreted by the reference core and compiled by the fast one) must agree with them: bit
for bit where the oracle performs the same operations in the same order (the simulator, the drift
watch), to a few ulps (relative 1e-12) where it sums in another order (filterpy's BLAS products).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter

from hil.core.filters import GATE_REJECT, GATE_RESYNC, GATE_USE, beam_model, white_noise_q

BALL_FACTOR = 5.0 / 7.0


def beam_substeps(
    state: tuple[float, float, float, float],
    *,
    n: int,
    h: float,
    u: float,
    walk: list[float],
    tau: float,
    k: float,
    g: float,
    end: float,
    bumper: float,
    damping: float,
    roughness: float,
) -> tuple[float, float, float, float]:
    """The analytic beam's ``n`` sub-steps of ``h`` s (sim_backends/beam.py's model), Python floats."""
    e = math.exp(-h / tau)
    w_ss = k * u
    drift = w_ss * h
    relax = tau * (1.0 - e)
    k_gravity = BALL_FACTOR * g
    kick = roughness * math.sqrt(h)
    x, v, th, w = state
    for rough in walk[:n]:
        w1 = w_ss + (w - w_ss) * e
        th1 = th + drift + (w - w_ss) * relax
        if th1 >= bumper:
            th1, w1 = bumper, 0.0
        elif th1 <= -bumper:
            th1, w1 = -bumper, 0.0
        wm = 0.5 * (w + w1)
        a = BALL_FACTOR * x * wm * wm - k_gravity * math.sin(0.5 * (th + th1)) - damping * v
        dv = a * h + kick * rough
        x += (v + 0.5 * dv) * h
        v += dv
        if x >= end:
            x = end
            if v > 0:
                v = 0.0
        elif x <= -end:
            x = -end
            if v < 0:
                v = 0.0
        th, w = th1, w1
    return x, v, th, w


def beam_sensors(
    x: float,
    th: float,
    draws: tuple[float, float, float, float],
    noise: Any,
    strip: float,
    end: float,
    tol: float,
) -> tuple[float, float, float, float]:
    """The beam's sensor model (sim_backends/beam_sensors.py), with Python's round (ties to even)."""
    n_pos, n_ang, u_out, u_mag = draws
    pos = x + noise.position_sigma_m * n_pos
    if u_out < noise.outlier_probability:
        pos += (2.0 * u_mag - 1.0) * noise.outlier_max_m
    ang = th + noise.angle_sigma_rad * n_ang
    if noise.position_quantum_m > 0:
        pos = round(pos / noise.position_quantum_m) * noise.position_quantum_m
    if noise.angle_quantum_rad > 0:
        ang = round(ang / noise.angle_quantum_rad) * noise.angle_quantum_rad
    pos = min(max(pos, -strip), strip)
    return pos, ang, 1.0 if x <= -end + tol else 0.0, 1.0 if x >= end - tol else 0.0


def _inverse(s: np.ndarray) -> np.ndarray:
    (a, b), (c, d) = s.tolist()
    det = a * d - b * c
    return np.array([[d / det, -b / det], [-c / det, a / det]])


class BeamKalmanOracle:
    """The beam filter as filterpy's KalmanFilter with the gate and the projection written out:
    predict, gate each component, the joint update or filterpy's ``update_sequential``, project."""

    def __init__(self, config: Any, period_s: float) -> None:
        self.c = config
        kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=1)
        kf.F, kf.B = beam_model(
            config.model_motor_gain_rad_s_per_V, config.model_tau_s, config.model_g_m_s2, period_s
        )
        kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        kf.R = np.diag([config.position_sigma_m**2, config.angle_sigma_rad**2])
        q = np.zeros((4, 4))
        q[0:2, 0:2] = white_noise_q(period_s, config.ball_accel_sigma_m_s2**2)
        q[2:4, 2:4] = white_noise_q(period_s, config.beam_accel_sigma_rad_s2**2)
        kf.Q = q
        kf.inv = _inverse
        self.kf = kf
        self.gate2 = config.gate_sigma**2
        self.bumper = math.radians(config.model_bumper_deg)
        self.end = config.model_end_m
        self.initialised = False
        self.consecutive = [0, 0]

    def _gate(self, i: int, z: float, nu: float, s: float) -> int:
        if not math.isfinite(z):
            return GATE_REJECT
        if nu * nu <= self.gate2 * s:
            self.consecutive[i] = 0
            return GATE_USE
        self.consecutive[i] += 1
        if self.consecutive[i] > self.c.gate_max_rejects:
            self.consecutive[i] = 0
            return GATE_RESYNC
        return GATE_REJECT

    def update(self, values: list[float], u: float) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """One tick: (estimate, its variances, the two gates)."""
        kf, c = self.kf, self.c
        z0 = values[0] - c.position_offset_m
        z1 = values[1] - c.angle_offset_rad
        if not self.initialised:
            kf.x = np.array(
                [[z0 if math.isfinite(z0) else 0.0], [0.0], [z1 if math.isfinite(z1) else 0.0], [0.0]]
            )
            kf.P = np.diag([c.position_sigma_m**2 * 4, 0.25, c.angle_sigma_rad**2 * 4, 1.0])
            self.initialised = True
        else:
            kf.predict(u=np.array([[u]]))
        nu0, s0 = z0 - kf.x[0, 0], kf.P[0, 0] + kf.R[0, 0]
        nu1, s1 = z1 - kf.x[2, 0], kf.P[2, 2] + kf.R[1, 1]
        gates = [self._gate(0, z0, nu0, s0), self._gate(1, z1, nu1, s1)]
        ok0, ok1 = gates[0] != GATE_REJECT, gates[1] != GATE_REJECT
        if ok0 and ok1:
            kf.update(np.array([[z0], [z1]]))
        elif ok0:
            kf.update_sequential(0, z0)
        elif ok1:
            kf.update_sequential(1, z1)
        x = kf.x[:, 0]
        if x[2] >= self.bumper:
            x[2], x[3] = self.bumper, min(x[3], 0.0)
        elif x[2] <= -self.bumper:
            x[2], x[3] = -self.bumper, max(x[3], 0.0)
        if len(values) > 3:
            if values[3] > 0.5:
                x[0], x[1] = self.end, min(x[1], 0.0)
            elif values[2] > 0.5:
                x[0], x[1] = -self.end, max(x[1], 0.0)
        return x.copy(), kf.P.diagonal().copy(), gates


class DriftOracle:
    """The drift watch's windows as deques of (kind, z, innovation), the running sums beside them
    (hil/core/drift.py's statistics): the events of one tick, as (channel, "model_drift" or
    "model_fits")."""

    def __init__(self, monitor: Any) -> None:
        self.m = monitor
        n = len(monitor._names)
        self.windows: list[deque[tuple[int, float, float]]] = [deque() for _ in range(n)]
        self.counts = [[0] * 5 for _ in range(n)]
        self.sums = [[0.0, 0.0, 0.0] for _ in range(n)]
        self.drifting = [False] * n
        self.pushes = 0

    def update(self, innovation: Any, stale: bool, kind_of_gate: dict[int, int]) -> list[tuple[int, str]]:
        m = self.m
        events = []
        for c, (value, variance, status) in enumerate(innovation):
            kind = 4 if stale or not variance > 0.0 else kind_of_gate[status]
            window, counts, sums = self.windows[c], self.counts[c], self.sums[c]
            counts[kind] += 1
            if kind <= 1:
                sd = math.sqrt(variance)
                z = min(max(value / sd, -m.gate_sigma), m.gate_sigma)
                window.append((kind, z, z * sd))
                sums[0] += z * z
                sums[1] += z
                sums[2] += z * sd
            else:
                window.append((kind, 0.0, 0.0))
            if len(window) > m.window_ticks:
                old_kind, old_z, old_nu = window.popleft()
                counts[old_kind] -= 1
                if old_kind <= 1:
                    sums[0] -= old_z * old_z
                    sums[1] -= old_z
                    sums[2] -= old_nu
            n = counts[0] + counts[1]
            if n < 20:
                continue
            nis, bias = sums[0] / n, abs(sums[1]) / n
            if not self.drifting[c]:
                if nis > m.nis_drift[n] or bias > m.bias_drift[n]:
                    self.drifting[c] = True
                    events.append((c, "model_drift"))
            elif nis <= m.nis_fits[n] and bias <= m.bias_fits[n]:
                self.drifting[c] = False
                events.append((c, "model_fits"))
        self.pushes += 1
        if self.pushes >= 4096:
            self.pushes = 0
            for c, window in enumerate(self.windows):
                taken = [e for e in window if e[0] <= 1]
                self.sums[c] = [
                    math.fsum(e[1] * e[1] for e in taken),
                    math.fsum(e[1] for e in taken),
                    math.fsum(e[2] for e in taken),
                ]
        return events
