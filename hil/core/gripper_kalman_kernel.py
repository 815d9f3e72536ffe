"""The gripper Kalman filter's tick: the one implementation, run by both cores.

:func:`gripper_kalman_step` is :meth:`hil.core.filters.GripperKalmanFilter.update`: on the first
reading the estimate is centred on it; after that the prediction (x = F x, P = F P F' + Q), the
innovation gate of each component, the Joseph-form update (K = P H' S^-1, x += K (z - H x),
P = (I - K H) P (I - K H)' + K R K') for both components, or the sequential update of one (K = P
e_m / S), the re-centring after a run of rejections, and the projection onto the physical bounds.
The reference core calls the function itself (interpreted), the fast core its machine code
(:func:`learners.jit.select`): the same scalar operations in source order, bit for bit the same
results. Written out over the three states (force mN, force rate mN/s, slip mm/s), with the model's
structure used where it makes a product trivial: F = [[1, dt, 0], [0, 1, 0], [0, 0, 1]] (a
constant-rate force, a random-walk slip), Q = [[q00, q01, 0], [q01, q11, 0], [0, 0, q22]], and
H = [e_2; e_0] (z = [slip, force]), so I - K H keeps its middle column e_1. filterpy's
``KalmanFilter`` computing the same matrices is the test oracle (to 1e-12 relative:
tests/hil/core/test_numerics_gripper.py); BLAS sums in another order.

``st`` (the filter's whole state; :class:`~hil.core.filters.GripperKalmanFilter` keeps it there):
``S_*`` below: x (3), P (3 x 3, row-major), the consecutive rejections of slip and force, whether
initialised. ``prm`` (:func:`pack_parameters`): ``P_*``. ``io``: in ``IO_SLIP``, ``IO_FORCE`` (the
readings); out: whether the tick predicted (0 on the initialising one), the gates, innovations and
their variances, the predicted force, the number of rejected components, the estimate [slip, force]
and its variances, and whether the innovation covariance was singular (then nothing else is
written and the state is left as it was).
"""

from __future__ import annotations

import math

import numpy as np

from learners.jit import kernel

GATE_USE, GATE_REJECT, GATE_RESYNC = 0, 1, 2  # as hil.core.filters

S_X = 0  # x: force mN, force rate mN/s, slip mm/s
S_P = 3  # P, row-major
S_C0, S_C1, S_INIT = 12, 13, 14
S_SIZE = 15

P_DT, P_R_SLIP, P_R_FORCE, P_Q00, P_Q01, P_Q11, P_Q22, P_GATE2, P_MAX_REJECTS, P_FORCE_MAX, P_P_RATE = range(
    11
)
P_SIZE = 11

(
    IO_SLIP,
    IO_FORCE,
    IO_PREDICTED,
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
    IO_SINGULAR,
) = range(16)
IO_SIZE = 16


def white_noise_2(dt: float, var: float) -> tuple[float, float, float]:
    """(q00, q01, q11) of the discrete white-noise acceleration model over ``dt`` s with variance
    ``var``: [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] var (Bar-Shalom p. 274; filterpy's
    ``Q_discrete_white_noise(2, dt, var)``, the same expressions)."""
    return 0.25 * dt**4 * var, 0.5 * dt**3 * var, dt**2 * var


def pack_parameters(
    *,
    dt: float,
    r_slip: float,
    r_force: float,
    force_accel_var: float,
    slip_step_var: float,
    gate2: float,
    max_rejects: int,
    force_max: float,
    p_rate: float,
) -> np.ndarray:
    """The kernel's constants: the period (s), R's diagonal (mm^2/s^2, mN^2), the process noise
    (the force's acceleration variance mN^2/s^4, the slip's step variance mm^2/s^2), the gate
    (sigmas^2), the rejections before a resync, the force range (mN), the rate variance after a
    re-centring (mN^2/s^2)."""
    prm = np.zeros(P_SIZE)
    prm[P_DT] = dt
    prm[P_R_SLIP] = r_slip
    prm[P_R_FORCE] = r_force
    prm[P_Q00], prm[P_Q01], prm[P_Q11] = white_noise_2(dt, force_accel_var)
    prm[P_Q22] = slip_step_var
    prm[P_GATE2] = gate2
    prm[P_MAX_REJECTS] = max_rejects
    prm[P_FORCE_MAX] = force_max
    prm[P_P_RATE] = p_rate
    return prm


@kernel("void(float64[::1], float64[::1], float64[::1])")
def gripper_kalman_step(st: np.ndarray, prm: np.ndarray, io: np.ndarray) -> None:
    """One filter tick on the state ``st``, in place; see the module docstring for the layouts."""
    slip = float(io[IO_SLIP])
    force = float(io[IO_FORCE])
    r_slip = float(prm[P_R_SLIP])
    r_force = float(prm[P_R_FORCE])
    slip_ok = math.isfinite(slip)
    force_ok = math.isfinite(force)
    c0 = float(st[S_C0])
    c1 = float(st[S_C1])
    gate_slip = GATE_USE
    gate_force = GATE_USE
    nu_slip = s_slip = nu_force = s_force = x_force = math.nan
    if float(st[S_INIT]) == 0.0:
        # The first reading: the estimate on it (0 for a missing value), the rate unknown.
        x0 = force if force_ok else 0.0
        x1 = 0.0
        x2 = slip if slip_ok else 0.0
        p00, p01, p02 = r_force, 0.0, 0.0
        p10, p11, p12 = 0.0, float(prm[P_P_RATE]), 0.0
        p20, p21, p22 = 0.0, 0.0, r_slip
        rejected = (0 if slip_ok else 1) + (0 if force_ok else 1)
        predicted = False
    else:
        predicted = True
        dt = float(prm[P_DT])
        x0 = float(st[S_X])
        x1 = float(st[S_X + 1])
        x2 = float(st[S_X + 2])
        a00 = float(st[S_P])
        a01 = float(st[S_P + 1])
        a02 = float(st[S_P + 2])
        a10 = float(st[S_P + 3])
        a11 = float(st[S_P + 4])
        a12 = float(st[S_P + 5])
        a20 = float(st[S_P + 6])
        a21 = float(st[S_P + 7])
        a22 = float(st[S_P + 8])
        # Predict: x = F x; P = (F P) F' + Q, F P's first row P_0 + dt P_1, the others P's.
        x0 = x0 + dt * x1
        f00 = a00 + dt * a10
        f01 = a01 + dt * a11
        f02 = a02 + dt * a12
        p00 = (f00 + dt * f01) + float(prm[P_Q00])
        p01 = f01 + float(prm[P_Q01])
        p02 = f02
        p10 = (a10 + dt * a11) + float(prm[P_Q01])
        p11 = a11 + float(prm[P_Q11])
        p12 = a12
        p20 = a20 + dt * a21
        p21 = a21
        p22 = a22 + float(prm[P_Q22])
        # The gate of each component on its normalised innovation: taken within gate_sigma,
        # rejected beyond it (or missing), taken after gate_max_rejects rejections in a row (a
        # re-synchronisation: a real step, or a filter that lost track).
        gate2 = float(prm[P_GATE2])
        max_rejects = float(prm[P_MAX_REJECTS])
        x_force = x0
        nu_slip = slip - x2
        s_slip = p22 + r_slip
        nu_force = force - x0
        s_force = p00 + r_force
        if not slip_ok:
            gate_slip = GATE_REJECT
        elif nu_slip * nu_slip <= gate2 * s_slip:
            c0 = 0.0
        else:
            c0 += 1.0
            if c0 > max_rejects:
                c0 = 0.0
                gate_slip = GATE_RESYNC
            else:
                gate_slip = GATE_REJECT
        if not force_ok:
            gate_force = GATE_REJECT
        elif nu_force * nu_force <= gate2 * s_force:
            c1 = 0.0
        else:
            c1 += 1.0
            if c1 > max_rejects:
                c1 = 0.0
                gate_force = GATE_RESYNC
            else:
                gate_force = GATE_REJECT
        use_slip = gate_slip == GATE_USE
        use_force = gate_force == GATE_USE
        if use_slip or use_force:
            # K's two columns (k_i0 for slip, k_i1 for force; one of them 0 for a single
            # component), the innovations nu0, nu1 and their noise r0, r1.
            if use_slip and use_force:
                # S = H P H' + R, its inverse in closed form, K = P H' S^-1 (P H' = [P_i2, P_i0]).
                s00 = s_slip
                s01 = p20
                s10 = p02
                s11 = s_force
                det = s00 * s11 - s01 * s10
                if det == 0.0:
                    io[IO_SINGULAR] = 1.0
                    return
                i00 = s11 / det
                i01 = -s01 / det
                i10 = -s10 / det
                i11 = s00 / det
                k00 = p02 * i00 + p00 * i10
                k01 = p02 * i01 + p00 * i11
                k10 = p12 * i00 + p10 * i10
                k11 = p12 * i01 + p10 * i11
                k20 = p22 * i00 + p20 * i10
                k21 = p22 * i01 + p20 * i11
                nu0, nu1, r0, r1 = nu_slip, nu_force, r_slip, r_force
            elif use_slip:
                if s_slip == 0.0:
                    io[IO_SINGULAR] = 1.0
                    return
                inv_s = 1.0 / s_slip
                k00, k10, k20 = p02 * inv_s, p12 * inv_s, p22 * inv_s
                k01 = k11 = k21 = 0.0
                nu0, nu1, r0, r1 = nu_slip, 0.0, r_slip, 0.0
            else:
                if s_force == 0.0:
                    io[IO_SINGULAR] = 1.0
                    return
                inv_s = 1.0 / s_force
                k01, k11, k21 = p00 * inv_s, p10 * inv_s, p20 * inv_s
                k00 = k10 = k20 = 0.0
                nu0, nu1, r0, r1 = 0.0, nu_force, 0.0, r_force
            x0 = x0 + (k00 * nu0 + k01 * nu1)
            x1 = x1 + (k10 * nu0 + k11 * nu1)
            x2 = x2 + (k20 * nu0 + k21 * nu1)
            # A = I - K H: column 0 is e_0 - K_1 (force), column 2 is e_2 - K_0 (slip).
            b00 = 1.0 - k01
            b02 = -k00
            b10 = -k11
            b12 = -k10
            b20 = -k21
            b22 = 1.0 - k20
            # A P (A's middle column is e_1)
            c00 = b00 * p00 + b02 * p20
            c01 = b00 * p01 + b02 * p21
            c02 = b00 * p02 + b02 * p22
            c10 = b10 * p00 + p10 + b12 * p20
            c11 = b10 * p01 + p11 + b12 * p21
            c12 = b10 * p02 + p12 + b12 * p22
            c20 = b20 * p00 + b22 * p20
            c21 = b20 * p01 + b22 * p21
            c22 = b20 * p02 + b22 * p22
            # P = (A P) A' + K R K'
            p00 = (c00 * b00 + c02 * b02) + (k00 * r0 * k00 + k01 * r1 * k01)
            p01 = (c00 * b10 + c01 + c02 * b12) + (k00 * r0 * k10 + k01 * r1 * k11)
            p02 = (c00 * b20 + c02 * b22) + (k00 * r0 * k20 + k01 * r1 * k21)
            p10 = (c10 * b00 + c12 * b02) + (k10 * r0 * k00 + k11 * r1 * k01)
            p11 = (c10 * b10 + c11 + c12 * b12) + (k10 * r0 * k10 + k11 * r1 * k11)
            p12 = (c10 * b20 + c12 * b22) + (k10 * r0 * k20 + k11 * r1 * k21)
            p20 = (c20 * b00 + c22 * b02) + (k20 * r0 * k00 + k21 * r1 * k01)
            p21 = (c20 * b10 + c21 + c22 * b12) + (k20 * r0 * k10 + k21 * r1 * k11)
            p22 = (c20 * b20 + c22 * b22) + (k20 * r0 * k20 + k21 * r1 * k21)
        # Re-centre a component after too many rejections: on the reading, its rate unknown.
        if gate_force == GATE_RESYNC:
            x0 = force
            x1 = 0.0
            p00, p01, p02 = r_force, 0.0, 0.0
            p10, p11, p12 = 0.0, float(prm[P_P_RATE]), 0.0
            p20 = p21 = 0.0
        if gate_slip == GATE_RESYNC:
            x2 = slip
            p02 = p12 = p20 = p21 = 0.0
            p22 = r_slip
        rejected = (1 if gate_slip == GATE_REJECT else 0) + (1 if gate_force == GATE_REJECT else 0)
    # The physical bounds: force in 0..force_max, slip >= 0.
    force_max = float(prm[P_FORCE_MAX])
    if x0 < 0.0:
        x0 = 0.0
    elif x0 > force_max:
        x0 = force_max
    if x2 < 0.0:
        x2 = 0.0
    st[S_X] = x0
    st[S_X + 1] = x1
    st[S_X + 2] = x2
    st[S_P] = p00
    st[S_P + 1] = p01
    st[S_P + 2] = p02
    st[S_P + 3] = p10
    st[S_P + 4] = p11
    st[S_P + 5] = p12
    st[S_P + 6] = p20
    st[S_P + 7] = p21
    st[S_P + 8] = p22
    st[S_C0] = c0
    st[S_C1] = c1
    st[S_INIT] = 1.0
    io[IO_PREDICTED] = 1.0 if predicted else 0.0
    io[IO_GATE_SLIP] = gate_slip
    io[IO_GATE_FORCE] = gate_force
    io[IO_NU_SLIP] = nu_slip
    io[IO_S_SLIP] = s_slip
    io[IO_NU_FORCE] = nu_force
    io[IO_S_FORCE] = s_force
    io[IO_X_FORCE] = x_force
    io[IO_REJECTED] = rejected
    io[IO_EST_SLIP] = x2
    io[IO_EST_FORCE] = x0
    io[IO_VAR_SLIP] = p22
    io[IO_VAR_FORCE] = p00
    io[IO_SINGULAR] = 0.0
