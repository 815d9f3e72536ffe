"""The analytic beam's physics and the beam's sensor model: the one implementation of both.

:func:`advance_beam` integrates the sub-steps of :class:`sim_backends.beam.BeamSim` (whose module
docstring gives the model and its reasons: the motor's exact solution over each sub-step, the
inelastic bumpers, the ball's midpoint acceleration with the roughness kick, the inelastic end
stops) and, for a read, samples the sensors in the same call. :func:`beam_sample` is the sensors
alone (noise, outliers, the ADC's quantum, the strip's range, the end switches), shared by the
analytic and the pybullet beam (:class:`sim_backends.beam_sensors.BeamSensorModel`).

The functions are plain Python over floats and float64 arrays; the reference core runs them as
they are, the fast core compiled by :mod:`learners.jit` (scalar IEEE operations in source order and
libm's ``exp``, ``sin`` and ``sqrt``: the same numbers either way, on any CPU). A tick's ten 5 ms
sub-steps cost ~25 us interpreted on this project's VM and well under a microsecond compiled,
plus the call.
"""

from __future__ import annotations

import math

import numpy as np

from learners.jit import helper, kernel

BALL_FACTOR = 5.0 / 7.0  # solid sphere rolling without slipping: m / (m + I/r^2)
_EXACT = 4503599627370496.0  # 2^52: every double at least this large is an integer already

# Indices into the parameter array the kernels read (the backend keeps one, filled once): the
# physics, then the sensors' noise, quantum, strip and switches.
P_TAU, P_K, P_G, P_END, P_BUMPER, P_DAMPING, P_ROUGHNESS = range(7)
P_POS_SIGMA, P_OUTLIER_P, P_OUTLIER_MAX, P_POS_QUANTUM, P_ANG_SIGMA, P_ANG_QUANTUM = range(7, 13)
P_STRIP, P_CONTACT_TOL = 13, 14
N_PARAMS = 15


def pack_sensor_parameters(p: np.ndarray, noise: object, strip_m: float, end_m: float, tol_m: float) -> None:
    """Write the sensors' parameters into ``p`` (``P_POS_SIGMA`` ..): a ``[backend.noise]`` section,
    the strip's half length (m), the end stop (m) and how close to it an end switch closes (m)."""
    p[P_POS_SIGMA] = noise.position_sigma_m  # type: ignore[attr-defined]
    p[P_OUTLIER_P] = noise.outlier_probability  # type: ignore[attr-defined]
    p[P_OUTLIER_MAX] = noise.outlier_max_m  # type: ignore[attr-defined]
    p[P_POS_QUANTUM] = noise.position_quantum_m  # type: ignore[attr-defined]
    p[P_ANG_SIGMA] = noise.angle_sigma_rad  # type: ignore[attr-defined]
    p[P_ANG_QUANTUM] = noise.angle_quantum_rad  # type: ignore[attr-defined]
    p[P_STRIP] = strip_m
    p[P_END] = end_m
    p[P_CONTACT_TOL] = tol_m


@helper
def round_half_even(v: float) -> float:
    """``v`` rounded to the nearest integer, ties to even (Python's ``round``, numpy's ``rint``):
    x - floor(x) is exact for a double, so the tie test is exact. NaN, infinities and doubles of
    2^52 or more (integers already) come back as they are."""
    if not abs(v) < _EXACT:
        return v
    fl = float(math.floor(v))
    d = v - fl
    if d > 0.5 or (d == 0.5 and fl % 2.0 != 0.0):
        fl += 1.0
    return fl


@helper
@kernel("void(float64, float64, float64[::1], float64[:, ::1], int64, float64[::1])")
def beam_sample(x: float, th: float, p: np.ndarray, noise: np.ndarray, draw: int, out: np.ndarray) -> None:
    """The sensors' reading of true ball position ``x`` (m) and beam angle ``th`` (rad) into ``out``.

    Args:
        p: parameters by the ``P_*`` indices (the sensors' and ``P_END``).
        noise: the block of draws, rows [position normal, angle normal, outlier uniform, outlier
            size uniform]; row ``draw`` is used.
        out: [position m, angle rad, left switch, right switch].
    """
    n_pos = float(noise[draw, 0])
    n_ang = float(noise[draw, 1])
    u_out = float(noise[draw, 2])
    u_mag = float(noise[draw, 3])
    pos = x + p[P_POS_SIGMA] * n_pos
    if u_out < p[P_OUTLIER_P]:
        pos += (2.0 * u_mag - 1.0) * p[P_OUTLIER_MAX]  # the ball jumps on the pressure strip
    ang = th + p[P_ANG_SIGMA] * n_ang
    q = float(p[P_POS_QUANTUM])
    if q > 0.0:
        pos = round_half_even(pos / q) * q  # the ADC's step
    q = float(p[P_ANG_QUANTUM])
    if q > 0.0:
        ang = round_half_even(ang / q) * q
    lim = float(p[P_STRIP])
    if pos < -lim:
        pos = -lim
    elif pos > lim:
        pos = lim
    end = float(p[P_END])
    tol = float(p[P_CONTACT_TOL])
    out[0] = pos
    out[1] = ang
    out[2] = 1.0 if x <= -end + tol else 0.0
    out[3] = 1.0 if x >= end - tol else 0.0


@kernel(
    "void(float64[::1], float64[::1], float64[::1], int64, int64, float64, float64, float64[:, ::1], int64,"
    " float64[::1])"
)
def advance_beam(
    s: np.ndarray,
    p: np.ndarray,
    walk: np.ndarray,
    i0: int,
    n: int,
    h: float,
    u: float,
    noise: np.ndarray,
    draw: int,
    out: np.ndarray,
) -> None:
    """Integrate ``n`` sub-steps of ``h`` s with voltage ``u`` held, updating ``s`` in place; then,
    for ``draw >= 0``, sample the sensors into ``out`` (:func:`beam_sample`: a read is one call).

    Args:
        s: [x m, v m/s, th rad, w rad/s], the state, overwritten with the state after n * h.
        p: parameters by the ``P_*`` indices (tau s, K rad/s/V (the active gain), g m/s^2,
            end m, bumper rad, c 1/s, roughness m/s/sqrt(s); the sensors' noise and geometry).
        walk: standard normal draws of the roughness random walk; ``walk[i0:i0 + n]`` are used.
        noise: the sensors' block of draws (see :func:`beam_sample`); row ``draw`` is used.
        out: the reading, written when ``draw >= 0``.
    """
    x = float(s[0])
    v = float(s[1])
    th = float(s[2])
    w = float(s[3])
    if n > 0:
        tau = float(p[P_TAU])
        e = math.exp(-h / tau)
        w_ss = p[P_K] * u  # steady-state beam rate for this voltage, rad/s
        drift = w_ss * h
        relax = tau * (1.0 - e)
        k_gravity = BALL_FACTOR * p[P_G]
        end = float(p[P_END])
        bumper = float(p[P_BUMPER])
        c = float(p[P_DAMPING])
        kick = p[P_ROUGHNESS] * math.sqrt(h)
        for i in range(n):
            rough = walk[i0 + i]
            # Exact solution of th'' = (K u - th')/tau over h with u constant (zero-order hold).
            w1 = w_ss + (w - w_ss) * e
            th1 = th + drift + (w - w_ss) * relax
            if th1 >= bumper:
                th1, w1 = bumper, 0.0  # inelastic bumper: the beam stops dead
            elif th1 <= -bumper:
                th1, w1 = -bumper, 0.0
            # Rolling without slipping (5/7), the midpoint acceleration held over the sub-step.
            wm = 0.5 * (w + w1)
            a = BALL_FACTOR * x * wm * wm - k_gravity * math.sin(0.5 * (th + th1)) - c * v
            dv = a * h + kick * rough
            x += (v + 0.5 * dv) * h  # exact for the sub-step's constant acceleration (2nd order overall)
            v += dv
            if x >= end:
                x = end
                if v > 0:
                    v = 0.0  # inelastic end bumper
            elif x <= -end:
                x = -end
                if v < 0:
                    v = 0.0
            th, w = th1, w1
        s[0] = x
        s[1] = v
        s[2] = th
        s[3] = w
    if draw >= 0:
        beam_sample(x, th, p, noise, draw, out)
