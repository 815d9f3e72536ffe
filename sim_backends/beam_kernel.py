"""The analytic beam's sub-steps and sensor sample as one kernel (the fast core's; compiled by
:mod:`learners.jit`).

The same operations in the same order as :meth:`sim_backends.beam.BeamSim.advance` and
:meth:`sim_backends.beam_sensors.BeamSensorModel._sample` (the reference, interpreted): the
motor's exact solution over each sub-step, the inelastic bumpers, the ball's midpoint
acceleration with the roughness kick, the inelastic end stops; the sensors' noise, outliers,
quantum, range and end switches. A tick's ten 5 ms
sub-steps interpreted cost ~25 us on this project's VM (mostly Python's per-operation overhead);
compiled they cost well under a microsecond, plus the call.
"""

from __future__ import annotations

import math

import numpy as np

BALL_FACTOR = 5.0 / 7.0  # solid sphere rolling without slipping: m / (m + I/r^2)

# Indices into the parameter array the kernel reads (BeamSim keeps one, filled once): the physics,
# then the sensors (beam_sensors.BeamSensorModel._sample's noise, quantum, strip and switches).
P_TAU, P_K, P_G, P_END, P_BUMPER, P_DAMPING, P_ROUGHNESS = range(7)
P_POS_SIGMA, P_OUTLIER_P, P_OUTLIER_MAX, P_POS_QUANTUM, P_ANG_SIGMA, P_ANG_QUANTUM = range(7, 13)
P_STRIP, P_CONTACT_TOL = 13, 14
N_PARAMS = 15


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
    for ``draw >= 0``, sample the sensors into ``out`` (a read: one call for both).

    Args:
        s: [x m, v m/s, th rad, w rad/s], the state, overwritten with the state after n * h.
        p: parameters by the ``P_*`` indices (tau s, K rad/s/V (the active gain), g m/s^2,
            end m, bumper rad, c 1/s, roughness m/s/sqrt(s); the sensors' noise and geometry).
        walk: standard normal draws of the roughness random walk; ``walk[i0:i0 + n]`` are used.
        noise: the sensors' block of draws, rows [position normal, angle normal, outlier uniform,
            outlier size uniform]; row ``draw`` is used.
        out: [position m, angle rad, left switch, right switch], written when ``draw >= 0``.
    """
    tau = p[P_TAU]
    e = math.exp(-h / tau)
    w_ss = p[P_K] * u  # steady-state beam rate for this voltage, rad/s
    drift = w_ss * h
    relax = tau * (1.0 - e)
    k_gravity = BALL_FACTOR * p[P_G]
    end = p[P_END]
    bumper = p[P_BUMPER]
    c = p[P_DAMPING]
    kick = p[P_ROUGHNESS] * math.sqrt(h)
    x, v, th, w = s[0], s[1], s[2], s[3]
    for i in range(n):
        rough = walk[i0 + i]
        # Exact solution of th'' = (K u - th')/tau over h with u constant.
        w1 = w_ss + (w - w_ss) * e
        th1 = th + drift + (w - w_ss) * relax
        if th1 >= bumper:
            th1, w1 = bumper, 0.0  # inelastic bumper: the beam stops dead
        elif th1 <= -bumper:
            th1, w1 = -bumper, 0.0
        wm = 0.5 * (w + w1)
        a = BALL_FACTOR * x * wm * wm - k_gravity * math.sin(0.5 * (th + th1)) - c * v
        dv = a * h + kick * rough
        x += (v + 0.5 * dv) * h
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
    if draw < 0:
        return
    # BeamSensorModel._sample: noise, outliers (the ball jumps on the strip), the ADC's quantum
    # (np.rint is Python's round: half to even), the strip's range, the end switches.
    n_pos, n_ang, u_out, u_mag = noise[draw, 0], noise[draw, 1], noise[draw, 2], noise[draw, 3]
    pos = x + p[P_POS_SIGMA] * n_pos
    if u_out < p[P_OUTLIER_P]:
        pos += (2.0 * u_mag - 1.0) * p[P_OUTLIER_MAX]
    ang = th + p[P_ANG_SIGMA] * n_ang
    q = p[P_POS_QUANTUM]
    if q > 0:
        pos = np.rint(pos / q) * q
    q = p[P_ANG_QUANTUM]
    if q > 0:
        ang = np.rint(ang / q) * q
    lim = p[P_STRIP]
    pos = min(max(pos, -lim), lim)
    tol = p[P_CONTACT_TOL]
    out[0] = pos
    out[1] = ang
    out[2] = 1.0 if x <= -end + tol else 0.0
    out[3] = 1.0 if x >= end - tol else 0.0
