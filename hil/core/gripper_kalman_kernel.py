"""The gripper Kalman filter's tick as one kernel (GripperKalmanFilter's fast core).

:func:`gripper_kalman_step` is ``GripperKalmanFilter.update`` after initialisation: filterpy's
predict (x = F x, P = F P F' + Q), the innovation gate of each component, the Joseph-form update
(K = P H' S^-1, x += K (z - H x), P = (I - K H) P (I - K H)' + K R K') for both components or
filterpy's ``update_sequential`` for one, the re-centring after a run of rejections, and the
projection onto the physical bounds. Written out over the three states (force mN, force rate mN/s,
slip mm/s; H picks slip = x_2 and force = x_0), so no 3 x 3 numpy call is made; the sums are
taken in index order, which is not necessarily OpenBLAS's (a dgemm may fuse multiply-adds): the
results agree with the reference to ~1e-15 relative (tested to 1e-12), not bit for bit.

A plain function over float64 arrays, compiled by :func:`learners.jit.compiled` when the fast
core is selected (the function itself runs interpreted in the tests).

``prm`` (from :func:`pack_parameters`): ``P_*`` below, then F (9, row-major) and Q (9).
``io``: in ``IO_SLIP``, ``IO_FORCE`` (the readings), ``IO_C0``, ``IO_C1`` (the consecutive
rejections of slip and force, carried over); out: the gates, innovations and their variances, the
predicted force, the number of rejected components, the estimate [slip, force] and its variances.
"""

from __future__ import annotations

import math

import numpy as np

GATE_USE, GATE_REJECT, GATE_RESYNC = 0, 1, 2  # as hil.core.filters

P_R_SLIP, P_R_FORCE, P_GATE2, P_MAX_REJECTS, P_FORCE_MAX, P_P_RATE = range(6)
P_F = 6
P_Q = 15
P_SIZE = 24

(
    IO_SLIP,
    IO_FORCE,
    IO_C0,
    IO_C1,
    IO_GATE_SLIP,
    IO_GATE_FORCE,
    IO_NU_SLIP,
    IO_S_SLIP,
    IO_NU_FORCE,
    IO_S_FORCE,
    IO_X_FORCE,
    IO_REJECTED,
    IO_EST_SLIP,
    IO_EST_FORCE,
    IO_VAR_SLIP,
    IO_VAR_FORCE,
) = range(16)
IO_SIZE = 16


def pack_parameters(
    f: np.ndarray,
    q: np.ndarray,
    *,
    r_slip: float,
    r_force: float,
    gate2: float,
    max_rejects: int,
    force_max: float,
    p_rate: float,
) -> np.ndarray:
    """The kernel's constants: R's diagonal (mm^2/s^2, mN^2), the gate (sigmas^2), the rejections
    before a resync, the force range (mN), the rate variance after a re-centring (mN^2/s^2), F and Q."""
    prm = np.zeros(P_SIZE)
    prm[P_R_SLIP] = r_slip
    prm[P_R_FORCE] = r_force
    prm[P_GATE2] = gate2
    prm[P_MAX_REJECTS] = max_rejects
    prm[P_FORCE_MAX] = force_max
    prm[P_P_RATE] = p_rate
    prm[P_F : P_F + 9] = np.asarray(f, dtype=float).ravel()
    prm[P_Q : P_Q + 9] = np.asarray(q, dtype=float).ravel()
    return prm


def gripper_kalman_step(x: np.ndarray, p: np.ndarray, prm: np.ndarray, io: np.ndarray) -> None:
    """One filter tick on state ``x`` (3 x 1) and covariance ``p`` (3 x 3), in place; see the
    module docstring for ``prm`` and ``io``."""
    r_slip = prm[P_R_SLIP]
    r_force = prm[P_R_FORCE]
    slip = io[IO_SLIP]
    force = io[IO_FORCE]
    # Predict: x = F x, P = F P F' + Q
    x0, x1, x2 = x[0, 0], x[1, 0], x[2, 0]
    for i in range(3):
        o = P_F + 3 * i
        x[i, 0] = prm[o] * x0 + prm[o + 1] * x1 + prm[o + 2] * x2
    fp = np.empty((3, 3))
    for i in range(3):
        o = P_F + 3 * i
        for j in range(3):
            fp[i, j] = prm[o] * p[0, j] + prm[o + 1] * p[1, j] + prm[o + 2] * p[2, j]
    for i in range(3):
        for j in range(3):
            o = P_F + 3 * j
            p[i, j] = (fp[i, 0] * prm[o] + fp[i, 1] * prm[o + 1] + fp[i, 2] * prm[o + 2]) + prm[
                P_Q + 3 * i + j
            ]
    # The gate of each component on its normalised innovation (_GatedKalman._gate)
    x_force = x[0, 0]
    nu_slip = slip - x[2, 0]
    s_slip = p[2, 2] + r_slip
    nu_force = force - x_force
    s_force = p[0, 0] + r_force
    gates = np.empty(2, dtype=np.int64)
    for c in range(2):
        z = slip if c == 0 else force
        nu = nu_slip if c == 0 else nu_force
        s = s_slip if c == 0 else s_force
        if not math.isfinite(z):
            gates[c] = GATE_REJECT
        elif nu * nu <= prm[P_GATE2] * s:
            io[IO_C0 + c] = 0.0
            gates[c] = GATE_USE
        else:
            io[IO_C0 + c] += 1.0
            if io[IO_C0 + c] > prm[P_MAX_REJECTS]:
                io[IO_C0 + c] = 0.0
                gates[c] = GATE_RESYNC
            else:
                gates[c] = GATE_REJECT
    ok_slip = gates[0] == GATE_USE
    ok_force = gates[1] == GATE_USE
    k = np.zeros((3, 2))
    a = np.zeros((3, 3))
    nu0 = nu1 = r0 = r1 = 0.0
    if ok_slip and ok_force:
        # S = H P H' + R (H = [e_2; e_0]), its inverse as filters._inverse_2x2, K = P H' S^-1
        s00, s01, s10, s11 = p[2, 2] + r_slip, p[2, 0], p[0, 2], p[0, 0] + r_force
        det = s00 * s11 - s01 * s10
        i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
        for i in range(3):
            k[i, 0] = p[i, 2] * i00 + p[i, 0] * i10
            k[i, 1] = p[i, 2] * i01 + p[i, 0] * i11
        for i in range(3):
            a[i, i] = 1.0
            a[i, 0] -= k[i, 1]
            a[i, 2] -= k[i, 0]
        nu0, nu1, r0, r1 = slip - x[2, 0], force - x[0, 0], r_slip, r_force
    elif ok_slip or ok_force:
        # filterpy's update_sequential for one component m of the state: K = P e_m / S
        m = 2 if ok_slip else 0
        r = r_slip if ok_slip else r_force
        z = slip if ok_slip else force
        inv_s = 1.0 / (p[m, m] + r)
        for i in range(3):
            k[i, 0] = p[i, m] * inv_s
            a[i, i] = 1.0
            a[i, m] -= k[i, 0]
        nu0, r0 = z - x[m, 0], r
    if ok_slip or ok_force:
        # x += K nu, P = A P A' + K R K' (Joseph form) with A = I - K H, R = diag(r0, r1)
        for i in range(3):
            x[i, 0] = x[i, 0] + (k[i, 0] * nu0 + k[i, 1] * nu1)
        ap = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                ap[i, j] = a[i, 0] * p[0, j] + a[i, 1] * p[1, j] + a[i, 2] * p[2, j]
        for i in range(3):
            for j in range(3):
                apa = ap[i, 0] * a[j, 0] + ap[i, 1] * a[j, 1] + ap[i, 2] * a[j, 2]
                p[i, j] = apa + (k[i, 0] * r0 * k[j, 0] + k[i, 1] * r1 * k[j, 1])
    # Re-centre a component after too many rejections (GripperKalmanFilter._centre)
    if gates[1] == GATE_RESYNC:
        x[0, 0] = force
        x[1, 0] = 0.0
        for i in range(3):
            p[0, i] = 0.0
            p[1, i] = 0.0
            p[i, 0] = 0.0
            p[i, 1] = 0.0
        p[0, 0] = r_force
        p[1, 1] = prm[P_P_RATE]
    if gates[0] == GATE_RESYNC:
        x[2, 0] = slip
        for i in range(3):
            p[2, i] = 0.0
            p[i, 2] = 0.0
        p[2, 2] = r_slip
    rejected = 0
    for c in range(2):
        if gates[c] == GATE_REJECT:
            rejected += 1
    # The physical bounds: force in 0..force_max, slip >= 0
    force_max = prm[P_FORCE_MAX]
    if x[0, 0] < 0.0 or x[0, 0] > force_max:
        x[0, 0] = min(max(x[0, 0], 0.0), force_max)
    if x[2, 0] < 0.0:
        x[2, 0] = 0.0
    io[IO_GATE_SLIP] = gates[0]
    io[IO_GATE_FORCE] = gates[1]
    io[IO_NU_SLIP] = nu_slip
    io[IO_S_SLIP] = s_slip
    io[IO_NU_FORCE] = nu_force
    io[IO_S_FORCE] = s_force
    io[IO_X_FORCE] = x_force
    io[IO_REJECTED] = rejected
    io[IO_EST_SLIP] = x[2, 0]
    io[IO_EST_FORCE] = x[0, 0]
    io[IO_VAR_SLIP] = p[2, 2]
    io[IO_VAR_FORCE] = p[0, 0]
