"""The beam Kalman filter's tick: the one implementation, run interpreted or compiled.

:class:`hil.core.filters.BeamKalmanFilter` hands every tick to :func:`beam_kalman_tick`: the
predict (x = F x + B u, P = F P F' + Q), the innovation gate of each measured component, the joint
or the sequential update in Joseph form (K = P H' S^-1, x += K (z - H x),
P = (I - K H) P (I - K H)' + K R K'), and the projection onto the rig's geometry. The reference
core runs the function as it is, the fast core compiled by :mod:`learners.jit`; the tick that
initialises the filter runs it too, without the predict.

Every product is a plain sum over the shared index in index order (no numpy or BLAS call: those
pick their summation order and their fused multiply-adds by CPU), so the numbers are the same on
every machine and under both cores. Products with H (a selection: position and angle are measured
directly) and with the diagonal R are taken as the selections and elementwise products they are.
filterpy's KalmanFilter, the textbook form, is the oracle the tests hold this to (relative 1e-12):
a difference of one rounding in one command grows, through the ball's double integrator and unseen
below the sensors' quantum, into a different reading after some thousand ticks, so the two cores
must run the same arithmetic, and they do: this function.

Everything lives in one float64 buffer and one int64 buffer (the ``B_*`` and ``I_*`` offsets), so
that a call passes two arrays and a few floats.
"""

from __future__ import annotations

import math

import numpy as np

from learners.jit import helper, kernel

# Float buffer: state and covariance (read and written), the model (read), the tick's outputs.
B_X = 0  # x, 4
B_P = 4  # P, 4x4 row-major
B_F = 20  # F, 4x4
B_B = 36  # B, 4 (the input column)
B_Q = 40  # Q, 4x4
B_H = 56  # H, 2x4 (position and angle measured: the selection, checked by the filter)
B_R = 64  # R, 2x2 (position m^2, angle rad^2; diagonal)
B_GATE2 = 68  # the gate in standard deviations, squared
B_BUMPER, B_END = 69, 70  # the filter's geometry: bumper rad, end stop m
B_NU0, B_S0, B_NU1, B_S1 = 71, 72, 73, 74  # this tick's innovations and their variances
B_PRIOR0, B_PRIOR2 = 75, 76  # the predicted position and angle (the "outside the model" test)
B_T1, B_T2 = 77, 93  # two 4x4 scratch matrices
B_K = 109  # the gain K, 4x2
B_SIZE = 117
# Int buffer: the gate's consecutive-reject counters (read and written), its limit, the outcome.
I_CONSEC0, I_CONSEC1, I_MAX_REJECTS, I_GATE0, I_GATE1, I_CHANGED = range(6)
I_SIZE = 6

# The out array: what the caller reads after a tick, in one tolist().
O_NU0, O_S0, O_NU1, O_S1, O_PRIOR0, O_PRIOR2, O_GATE0, O_GATE1 = range(8)
O_X, O_VAR = 8, 12
O_SIZE = 16

GATE_USE, GATE_REJECT, GATE_RESYNC = 0, 1, 2  # as hil.core.filters' (kept equal by a test)


@helper
def _product(b: np.ndarray, a: int, c: int, out: int, transpose_c: bool) -> None:
    """4x4 product of the buffer's matrices at offsets ``a`` and ``c`` (or ``c``'s transpose) into
    ``out``: out_ij = sum_k a_ik c_kj, the sum in index order."""
    for i in range(4):
        for j in range(4):
            acc = 0.0
            for k in range(4):
                ck = c + 4 * j + k if transpose_c else c + 4 * k + j
                acc += b[a + 4 * i + k] * b[ck]
            b[out + 4 * i + j] = acc


@helper
def _joseph(b: np.ndarray, nk: int, r0: float, r1: float, cols0: int, cols1: int) -> None:
    """P = (I - K H) P (I - K H)' + K R K' for the gain's ``nk`` columns (1 or 2) of K at ``B_K``,
    H selecting state components ``cols0`` (and ``cols1``), R = diag(r0, r1)."""
    t1, t2, p = B_T1, B_T2, B_P
    for i in range(4):  # T1 = I - K H
        for j in range(4):
            v = 1.0 if i == j else 0.0
            if j == cols0:
                v -= b[B_K + 2 * i]
            elif nk == 2 and j == cols1:
                v -= b[B_K + 2 * i + 1]
            b[t1 + 4 * i + j] = v
    _product(b, t1, p, t2, False)  # T2 = (I - K H) P
    _product(b, t2, t1, p, True)  # P = T2 (I - K H)'
    for i in range(4):  # + K R K'
        for j in range(4):
            krk = (b[B_K + 2 * i] * r0) * b[B_K + 2 * j]
            if nk == 2:
                krk += (b[B_K + 2 * i + 1] * r1) * b[B_K + 2 * j + 1]
            b[p + 4 * i + j] += krk


@kernel("int64(float64[::1], int64[::1], float64[::1], float64, float64, float64, int64, boolean)")
def beam_kalman_tick(
    b: np.ndarray,
    ib: np.ndarray,
    out: np.ndarray,
    u: float,
    z0: float,
    z1: float,
    contact: int,
    predict: bool,
) -> int:
    """One tick of the beam's gated Kalman filter, in place on the buffers.

    Args:
        b: the float buffer (``B_*``): x and P are updated; the innovations are written.
        ib: the int buffer (``I_*``): the reject counters are updated; the gates are written.
        out: 16 floats written for the caller (``O_*``): innovations, variances, prior position
            and angle, the two gates, the estimate, its variances (one ``tolist()`` reads them all).
        u: the voltage held since the last tick, V.
        z0, z1: the position (m) and angle (rad) readings, offsets removed (NaN when missing).
        contact: 1 for the right end switch closed, -1 for the left, 0 for neither (or no switches).
        predict: False on the tick that initialises the filter (x and P were just set from the
            reading: nothing to predict).

    Returns:
        0, or -1 for a singular innovation covariance (the caller raises).
    """
    if predict:
        # x = F x + B u
        for i in range(4):
            acc = 0.0
            for k in range(4):
                acc += b[B_F + 4 * i + k] * b[B_X + k]
            b[B_T1 + i] = acc + b[B_B + i] * u
        for i in range(4):
            b[B_X + i] = b[B_T1 + i]
        # P = F P F' + Q
        _product(b, B_F, B_P, B_T2, False)
        _product(b, B_T2, B_F, B_P, True)
        for i in range(16):
            b[B_P + i] += b[B_Q + i]
    r0 = float(b[B_R])
    r1 = float(b[B_R + 3])
    x0 = float(b[B_X])
    x2 = float(b[B_X + 2])
    nu0 = z0 - x0
    s0 = b[B_P] + r0
    nu1 = z1 - x2
    s1 = b[B_P + 10] + r1
    b[B_NU0], b[B_S0], b[B_NU1], b[B_S1] = nu0, s0, nu1, s1
    b[B_PRIOR0], b[B_PRIOR2] = x0, x2
    # The innovation gate of each component (_GatedKalman._gate): use within the gate, reject
    # beyond it (and a missing value), take it anyway after too many rejections in a row.
    gate2 = b[B_GATE2]
    for c in range(2):
        z, nu, s = (z0, nu0, s0) if c == 0 else (z1, nu1, s1)
        if not math.isfinite(z):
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
        # S = H P H' + R with H selecting components 0 and 2; its inverse in closed form.
        sa = b[B_P] + r0
        sb = float(b[B_P + 2])
        sc = float(b[B_P + 8])
        sd = b[B_P + 10] + r1
        det = sa * sd - sb * sc
        if det == 0.0:
            return -1
        i00, i01, i10, i11 = sd / det, -sb / det, -sc / det, sa / det
        for i in range(4):  # K = P H' S^-1
            ph0 = b[B_P + 4 * i]
            ph1 = b[B_P + 4 * i + 2]
            b[B_K + 2 * i] = ph0 * i00 + ph1 * i10
            b[B_K + 2 * i + 1] = ph0 * i01 + ph1 * i11
        for i in range(4):  # x += K (z - H x)
            b[B_X + i] = b[B_X + i] + (b[B_K + 2 * i] * nu0 + b[B_K + 2 * i + 1] * nu1)
        _joseph(b, 2, r0, r1, 0, 2)
    elif ok0 or ok1:
        # The one component h taken (filterpy's update_sequential): K = P h' / (h P h' + r).
        h = 0 if ok0 else 2
        yi = nu0 if ok0 else nu1
        ri = r0 if ok0 else r1
        s = b[B_P + 5 * h] + ri
        if s == 0.0:
            return -1
        inv = 1.0 / s
        for i in range(4):
            k = b[B_P + 4 * i + h] * inv
            b[B_K + 2 * i] = k
            b[B_K + 2 * i + 1] = 0.0
            b[B_X + i] = b[B_X + i] + k * yi
        _joseph(b, 1, ri, 0.0, h, h)
    # What the rig's geometry makes certain (BeamKalmanFilter: bumpers and end stops).
    changed = 0
    bumper, end = b[B_BUMPER], b[B_END]
    if b[B_X + 2] >= bumper:
        b[B_X + 2] = bumper
        if b[B_X + 3] > 0.0:
            b[B_X + 3] = 0.0
        changed = 1
    elif b[B_X + 2] <= -bumper:
        b[B_X + 2] = -bumper
        if b[B_X + 3] < 0.0:
            b[B_X + 3] = 0.0
        changed = 1
    if contact == 1:
        b[B_X] = end
        if b[B_X + 1] > 0.0:
            b[B_X + 1] = 0.0
        changed = 1
    elif contact == -1:
        b[B_X] = -end
        if b[B_X + 1] < 0.0:
            b[B_X + 1] = 0.0
        changed = 1
    ib[I_CHANGED] = changed
    out[O_NU0], out[O_S0], out[O_NU1], out[O_S1], out[O_PRIOR0], out[O_PRIOR2] = nu0, s0, nu1, s1, x0, x2
    out[O_GATE0], out[O_GATE1] = ib[I_GATE0], ib[I_GATE1]
    for i in range(4):
        out[O_X + i] = b[B_X + i]
        out[O_VAR + i] = b[B_P + 5 * i]
    return 0
