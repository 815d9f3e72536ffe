"""The beam Kalman filter's tick as one kernel (the fast core's; :mod:`learners.jit` compiles it).

:class:`hil.core.filters.BeamKalmanFilter` with filterpy (the reference) spends ~50 us per tick on
this project's VM in numpy's per-call overhead for a few hundred floating-point operations. The
kernel does the same tick in one call: the predict (x = F x + B u, P = F P F' + Q), the innovation
gate of each measured component, the joint or the sequential update in Joseph form (filterpy's
``update`` and ``update_sequential``: K = P H' S^-1, x += K (z - H x),
P = (I - K H) P (I - K H)' + K R K'), and the projection onto the rig's geometry.

Bit for bit, not to rounding: the products are ``np.dot`` in filterpy's order, which numba hands
to the same BLAS routine (dgemm) numpy calls (where one is a selection or an elementwise product
in disguise it is taken as that: the same numbers), and the elementwise steps are filterpy's. It has to
be: a difference of 1e-16 in one command grows, through the ball's double integrator and unseen
below the sensors' quantum, into a different reading after some thousand ticks and from there
into a different run (measured: plain loops, which round differently, changed 2 of 3 seeds'
failures within 20,000 ticks). tests/hil/core/test_numerics.py checks the filter, and whole
runs, against the reference.

Everything lives in one float64 buffer and one int64 buffer (the ``B_*`` and ``I_*`` offsets), so
that a call passes two arrays and a few floats.
"""

from __future__ import annotations

import numpy as np

# Float buffer: state and covariance (read and written), the model (read), the tick's outputs.
B_X = 0  # x, 4
B_P = 4  # P, 4x4 row-major
B_F = 20  # F, 4x4
B_B = 36  # B, 4 (the input column)
B_Q = 40  # Q, 4x4
B_H = 56  # H, 2x4 (position and angle measured)
B_R = 64  # R, 2x2 (position m^2, angle rad^2)
B_GATE2 = 68  # the gate in standard deviations, squared
B_BUMPER, B_END = 69, 70  # the filter's geometry: bumper rad, end stop m
B_NU0, B_S0, B_NU1, B_S1 = 71, 72, 73, 74  # this tick's innovations and their variances
B_PRIOR0, B_PRIOR2 = 75, 76  # the predicted position and angle (the "outside the model" test)
B_SIZE = 77
# Int buffer: the gate's consecutive-reject counters (read and written), its limit, the outcome.
I_CONSEC0, I_CONSEC1, I_MAX_REJECTS, I_GATE0, I_GATE1, I_CHANGED = range(6)
I_SIZE = 6

# The out array: what the caller reads after a tick, in one tolist().
O_NU0, O_S0, O_NU1, O_S1, O_PRIOR0, O_PRIOR2, O_GATE0, O_GATE1 = range(8)
O_X, O_VAR = 8, 12
O_SIZE = 16

GATE_USE, GATE_REJECT, GATE_RESYNC = 0, 1, 2  # as hil.core.filters' (kept equal by a test)


def beam_kalman_tick(
    b: np.ndarray, ib: np.ndarray, out: np.ndarray, u: float, z0: float, z1: float, contact: int
) -> int:
    """One predicted tick of the beam's gated Kalman filter, in place on the buffers.

    Products with H (a selection: position and angle are measured directly), with the 1x1 input
    and with the diagonal R are taken as the selections and elementwise products they are: each
    sum there has one non-zero term, which BLAS computes exactly as the product itself, so they
    are bit for bit filterpy's (the tests compare). The other eight products go to BLAS.

    Args:
        b: the float buffer (``B_*``): x and P are updated; the innovations are written.
        ib: the int buffer (``I_*``): the reject counters are updated; the gates are written.
        out: 16 floats written for the caller (``O_*``): innovations, variances, prior position
            and angle, the two gates, the estimate, its variances (one ``tolist()`` reads them all).
        u: the voltage held since the last tick, V.
        z0, z1: the position (m) and angle (rad) readings, offsets removed (NaN when missing).
        contact: 1 for the right end switch closed, -1 for the left, 0 for neither (or no switches).

    Returns:
        0, or -1 for a singular innovation covariance (the caller raises).
    """
    x = b[B_X : B_X + 4].reshape(4, 1)
    p = b[B_P : B_P + 16].reshape(4, 4)
    f = b[B_F : B_F + 16].reshape(4, 4)
    q = b[B_Q : B_Q + 16].reshape(4, 4)
    r = b[B_R : B_R + 4].reshape(2, 2)
    # Predict (filterpy's predict): x = F x + B u, P = F P F' + Q.
    fx = np.dot(f, x)
    for i in range(4):
        x[i, 0] = fx[i, 0] + b[B_B + i] * u
    p[:, :] = np.dot(np.dot(f, p), f.T) + q
    r0, r1 = r[0, 0], r[1, 1]
    x0, x2 = x[0, 0], x[2, 0]
    nu0, s0 = z0 - x0, p[0, 0] + r0
    nu1, s1 = z1 - x2, p[2, 2] + r1
    b[B_NU0], b[B_S0], b[B_NU1], b[B_S1] = nu0, s0, nu1, s1
    b[B_PRIOR0], b[B_PRIOR2] = x0, x2
    # The innovation gate of each component (_GatedKalman._gate): use within the gate, reject
    # beyond it (and a missing value), take it anyway after too many rejections in a row.
    gate2 = b[B_GATE2]
    for c in range(2):
        z, nu, s = (z0, nu0, s0) if c == 0 else (z1, nu1, s1)
        if not np.isfinite(z):
            g = GATE_REJECT
        elif nu * nu <= gate2 * s:
            ib[I_CONSEC0 + c] = 0
            g = GATE_USE
        else:
            ib[I_CONSEC0 + c] += 1
            g = GATE_REJECT
            if ib[I_CONSEC0 + c] > ib[I_MAX_REJECTS]:
                ib[I_CONSEC0 + c] = 0
                g = GATE_RESYNC
        ib[I_GATE0 + c] = g
    ok0, ok1 = ib[I_GATE0] != GATE_REJECT, ib[I_GATE1] != GATE_REJECT
    if ok0 and ok1:
        # LeanKalmanFilter.update: K = P H' S^-1 (the 2x2 inverse in closed form, as
        # hil.core.filters._inverse_2x2), x += K (z - H x), P = (I-KH) P (I-KH)' + K R K'.
        pht = np.empty((4, 2))  # P H'
        for i in range(4):
            pht[i, 0], pht[i, 1] = p[i, 0], p[i, 2]
        sa, sb = pht[0, 0] + r[0, 0], pht[0, 1] + r[0, 1]  # S = H P H' + R
        sc, sd = pht[2, 0] + r[1, 0], pht[2, 1] + r[1, 1]
        det = sa * sd - sb * sc
        if det == 0.0:
            return -1
        si = np.empty((2, 2))
        si[0, 0], si[0, 1], si[1, 0], si[1, 1] = sd / det, -sb / det, -sc / det, sa / det
        k = np.dot(pht, si)
        y = np.empty((2, 1))
        y[0, 0], y[1, 0] = z0 - x0, z1 - x2
        x[:, :] = x + np.dot(k, y)
        i_kh = np.eye(4)
        kr = np.empty((4, 2))  # K R, R diagonal
        for i in range(4):
            i_kh[i, 0] -= k[i, 0]
            i_kh[i, 2] -= k[i, 1]
            kr[i, 0], kr[i, 1] = k[i, 0] * r[0, 0], k[i, 1] * r[1, 1]
        p[:, :] = np.dot(np.dot(i_kh, p), i_kh.T) + np.dot(kr, k.T)
    elif ok0 or ok1:
        # filterpy's update_sequential of the one component h taken: K = P h' / (h P h' + r).
        h, yi, ri = (0, z0 - x0, r[0, 0]) if ok0 else (2, z1 - x2, r[1, 1])
        inv = 1.0 / (p[h, h] + ri)
        ki = np.empty(4)
        for i in range(4):
            ki[i] = p[i, h] * inv
        i_kh = np.eye(4)
        for i in range(4):
            i_kh[i, h] -= ki[i]
            x[i, 0] = x[i, 0] + ki[i] * yi
        kk = np.empty((4, 4))  # K r K', an outer product: each entry one rounding, as in BLAS
        for i in range(4):
            for j in range(4):
                kk[i, j] = (ki[i] * ri) * ki[j]
        p[:, :] = np.dot(np.dot(i_kh, p), i_kh.T) + kk
    # What the rig's geometry makes certain (BeamKalmanFilter._project).
    changed = 0
    bumper, end = b[B_BUMPER], b[B_END]
    if x[2, 0] >= bumper:
        x[2, 0], x[3, 0], changed = bumper, min(x[3, 0], 0.0), 1
    elif x[2, 0] <= -bumper:
        x[2, 0], x[3, 0], changed = -bumper, max(x[3, 0], 0.0), 1
    if contact == 1:
        x[0, 0], x[1, 0], changed = end, min(x[1, 0], 0.0), 1
    elif contact == -1:
        x[0, 0], x[1, 0], changed = -end, max(x[1, 0], 0.0), 1
    ib[I_CHANGED] = changed
    out[O_NU0], out[O_S0], out[O_NU1], out[O_S1], out[O_PRIOR0], out[O_PRIOR2] = nu0, s0, nu1, s1, x0, x2
    out[O_GATE0], out[O_GATE1] = ib[I_GATE0], ib[I_GATE1]
    for i in range(4):
        out[O_X + i] = x[i, 0]
        out[O_VAR + i] = p[i, i]
    return 0
