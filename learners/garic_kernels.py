"""GARIC's fast core (seed 001 section 6): one kernel for the SAM's action, one for the learning step.

The same equations as :class:`learners.garic.GARIC`'s reference path (whose docstring gives them
and their reading of the paper), specialised to the gripper's structure: a :class:`~learners.fuzzy.
NeurofuzzyNetwork` ASN over two inputs (Fig. 3: at most four of its rules fire) and an AEN with no
bias input (Fig. 7, n_in = 3 inputs, n_h hidden units). They are plain functions over float64
arrays, compiled by :func:`learners.jit.compiled` when the fast core is selected; the functions
themselves are the interpreted form (the tests run both).

Bit for bit, not merely close: every sum is taken in the order numpy's (OpenBLAS) kernels take it,
so that the fast and the reference runs stay on the same trajectory (the learner feeds back into a
rig whose sensors are quantised: a last-bit difference could, rarely, flip a reading). Measured on
this project's VM (tests/hil/core/test_numerics_gripper.py checks it): dot products of up to 8
terms and the 3 x 5 ``z @ a`` are sequential sums; the 20 x 8 ``mu @ w`` sums each column in blocks
of 4 rows (sequential within a block), the block sums added in order.

Layouts (all float64; offsets below):

* ``prm`` (constants, packed once by :func:`pack_parameters`): the header ``P_*``, then the slip
  centres, the force centres, the output areas A_j, centroids c_j and A_j c_j.
* ``st`` (the step's memory, written by the kernels): ``S_*`` scalars, then the AEN inputs
  z(t-1) (n_in), hidden outputs y(t-1) (n_h) and the rule activations mu(t-1) (n_rules).
* ``aen``: the AEN's weights a (n_in x n_h, row-major), b (n_in), c (n_h) in one buffer, of which
  :class:`~learners.garic.GARIC` keeps ``a``, ``b`` and ``c`` as views.
"""

from __future__ import annotations

import math

import numpy as np

# prm header
P_NX, P_NH, P_V_OFFSET, P_V_SCALE, P_LO, P_HI, P_SIGMA_MIN, P_SIGMA_MAX = range(8)
P_ETA, P_MOMENTUM, P_BETA1, P_BETA2, P_GAMMA, P_AEN_GRADIENT, P_DEFAULT = range(8, 15)
P_NS, P_NF, P_NO, P_SCALE0, P_SCALE1 = range(15, 20)
P_ARRAYS = 20
# st scalars: v(t-1), f(t-1), the CoS denominator, s(t-1), sigma(t-1), the applied action, and
# 1 if the last act was refused for a NaN input
S_V, S_F, S_DEN, S_S, S_SIGMA, S_ACTION, S_NAN_INPUT = range(7)
S_ARRAYS = 8
_EXP_CAP = 700.0  # as learners.garic: math.exp overflows above ~709.78


def pack_parameters(
    *,
    input_scales: tuple[float, float],
    n_hidden: int,
    voltage_offset: float,
    voltage_scale: float,
    action_limits: tuple[float, float],
    sigma_limits: tuple[float, float],
    eta: float,
    momentum: float,
    beta1: float,
    beta2: float,
    gamma: float,
    aen_gradient: bool,
    default_output: float,
    slip_centres: tuple[float, ...],
    force_centres: tuple[float, ...],
    areas: np.ndarray,
    centres: np.ndarray,
    area_centres: np.ndarray,
) -> np.ndarray:
    """The constants of both kernels in one float64 array (layout in the module docstring)."""
    header = np.zeros(P_ARRAYS)
    header[P_NX] = 2.0
    header[P_NH] = n_hidden
    header[P_V_OFFSET] = voltage_offset
    header[P_V_SCALE] = voltage_scale
    header[P_LO], header[P_HI] = action_limits
    header[P_SIGMA_MIN], header[P_SIGMA_MAX] = sigma_limits
    header[P_ETA] = eta
    header[P_MOMENTUM] = momentum
    header[P_BETA1] = beta1
    header[P_BETA2] = beta2
    header[P_GAMMA] = gamma
    header[P_AEN_GRADIENT] = 1.0 if aen_gradient else 0.0
    header[P_DEFAULT] = default_output
    header[P_NS] = len(slip_centres)
    header[P_NF] = len(force_centres)
    header[P_NO] = len(centres)
    header[P_SCALE0], header[P_SCALE1] = input_scales
    return np.concatenate((header, slip_centres, force_centres, areas, centres, area_centres))


def state_size(n_hidden: int, n_rules: int) -> int:
    """Length of the ``st`` array for an AEN of ``n_hidden`` units and an ASN of ``n_rules``."""
    return S_ARRAYS + 3 + n_hidden + n_rules


def garic_act(
    x: np.ndarray,
    st: np.ndarray,
    prm: np.ndarray,
    aen: np.ndarray,
    w: np.ndarray,
    voltage: float,
    r_hat: float,
    noise: float,
) -> float:
    """GARIC.act for observation ``x`` [slip mm/s, force mN, ...]: the applied voltage f'(t), V.

    ``voltage`` is the action applied before ``x`` (the AEN's third input), ``r_hat`` is
    r_hat(t-1) (it sets sigma), ``noise`` the SAM's standard normal draw. Writes z, y, v, mu, f,
    the denominator, sigma, s and the action into ``st``. If slip or force is NaN it returns NaN
    with ``st[S_NAN_INPUT]`` = 1, having written nothing else: the caller raises, as the reference
    does (a NaN action from NaN weights is returned as the reference returns it).
    """
    slip = x[0]
    force = x[1]
    if slip != slip or force != force:
        st[S_NAN_INPUT] = 1.0
        return math.nan
    st[S_NAN_INPUT] = 0.0
    nh = int(prm[P_NH])
    ns = int(prm[P_NS])
    nf = int(prm[P_NF])
    no = int(prm[P_NO])
    o_fc = P_ARRAYS + ns
    o_area = o_fc + nf
    o_cen = o_area + no
    o_ac = o_cen + no
    o_y = S_ARRAYS + 3
    o_mu = o_y + nh
    o_b = 3 * nh
    o_c = o_b + 3
    # AEN inputs (Fig. 7): slip / 80, force / 2500, (v + 1.5) / 6.5
    z0 = slip / prm[P_SCALE0]
    z1 = force / prm[P_SCALE1]
    z2 = (voltage + prm[P_V_OFFSET]) / prm[P_V_SCALE]
    st[S_ARRAYS] = z0
    st[S_ARRAYS + 1] = z1
    st[S_ARRAYS + 2] = z2
    # y_j = sigmoid(sum_i a_ij x_i); v = sum_i b_i x_i + sum_j c_j y_j (section 6.3)
    bz = 0.0
    bz += aen[o_b] * z0
    bz += aen[o_b + 1] * z1
    bz += aen[o_b + 2] * z2
    cy = 0.0
    for j in range(nh):
        s = 0.0
        s += z0 * aen[j]
        s += z1 * aen[nh + j]
        s += z2 * aen[2 * nh + j]
        y = 1.0 / (1.0 + math.exp(-s))
        st[o_y + j] = y
        cy += aen[o_c + j] * y
    st[S_V] = bz + cy
    # ASN (Fig. 3): the interval of each input among its term centres (fuzzy._interval) ...
    ks = -1
    for i in range(ns):
        if prm[P_ARRAYS + i] <= slip:
            ks = i
        else:
            break
    if ks < 0:
        ks, ts = 0, 0.0
    elif ks >= ns - 1:
        ks, ts = ns - 2, 1.0
    else:
        lo = prm[P_ARRAYS + ks]
        ts = (slip - lo) / (prm[P_ARRAYS + ks + 1] - lo)
    kf = -1
    for i in range(nf):
        if prm[o_fc + i] <= force:
            kf = i
        else:
            break
    if kf < 0:
        kf, tf = 0, 0.0
    elif kf >= nf - 1:
        kf, tf = nf - 2, 1.0
    else:
        lo = prm[o_fc + kf]
        tf = (force - lo) / (prm[o_fc + kf + 1] - lo)
    # ... and the product firing strengths of the (at most) four rules that fire
    n_rules = ns * nf
    for r in range(n_rules):
        st[o_mu + r] = 0.0
    i0 = nf * ks + kf
    st[o_mu + i0] = (1.0 - ts) * (1.0 - tf)
    st[o_mu + i0 + 1] = (1.0 - ts) * tf
    st[o_mu + i0 + nf] = ts * (1.0 - tf)
    st[o_mu + i0 + nf + 1] = ts * tf
    # Centre of sums: g_j = sum_i mu_i w_ij (in blocks of 4 rules, as OpenBLAS's gemv sums),
    # y = sum_j g_j A_j c_j / sum_j g_j A_j
    den = 0.0
    num = 0.0
    for j in range(no):
        g = 0.0
        for r0 in range(0, n_rules, 4):
            t = 0.0
            for r in range(r0, min(r0 + 4, n_rules)):
                t += st[o_mu + r] * w[r, j]
            g += t
        den += g * prm[o_area + j]
        num += g * prm[o_ac + j]
    if den <= 0.0:
        f = prm[P_DEFAULT]
        den = 0.0
    else:
        f = num / den
    # SAM (section 6.2): f' ~ N(f, sigma), sigma = exp(-r_hat(t-1)), clipped to the action range
    e = -r_hat
    if e > _EXP_CAP:
        e = _EXP_CAP
    sigma = math.exp(e)
    if prm[P_SIGMA_MIN] > sigma:
        sigma = prm[P_SIGMA_MIN]
    if prm[P_SIGMA_MAX] < sigma:
        sigma = prm[P_SIGMA_MAX]
    applied = f + sigma * noise
    if prm[P_LO] > applied:
        applied = prm[P_LO]
    if prm[P_HI] < applied:
        applied = prm[P_HI]
    st[S_S] = (applied - f) / sigma if sigma > 0.0 else 0.0
    st[S_F] = f
    st[S_DEN] = den
    st[S_SIGMA] = sigma
    st[S_ACTION] = applied
    return applied


def garic_learn(
    x: np.ndarray,
    st: np.ndarray,
    prm: np.ndarray,
    aen: np.ndarray,
    w: np.ndarray,
    dw: np.ndarray,
    voltage: float,
    reinforcement: float,
    code: int,
) -> float:
    """GARIC.learn's arithmetic for the state ``x`` that followed the last action; returns r_hat.

    ``voltage`` is that action (the AEN's voltage input at ``x``); ``code`` is 0 for an ordinary
    transition, 1 for a failure, 2 for the first transition from the start state. Updates the AEN
    weights ``aen``, the momentum ``dw`` and the rule confidences ``w`` in place (the caller keeps
    the episode's bookkeeping: start flag, counters, the underflow flush).
    """
    nh = int(prm[P_NH])
    ns = int(prm[P_NS])
    nf = int(prm[P_NF])
    no = int(prm[P_NO])
    n_rules = ns * nf
    o_area = P_ARRAYS + ns + nf
    o_cen = o_area + no
    o_y = S_ARRAYS + 3
    o_mu = o_y + nh
    o_b = 3 * nh
    o_c = o_b + 3
    v_prev = st[S_V]
    z0 = x[0] / prm[P_SCALE0]
    z1 = x[1] / prm[P_SCALE1]
    z2 = (voltage + prm[P_V_OFFSET]) / prm[P_V_SCALE]
    # Eq. (2): r_hat = 0 (start), r - v(t-1) (failure), r + gamma v(t) - v(t-1) (otherwise)
    if code == 2:
        r_hat = 0.0
    elif code == 1:
        r_hat = reinforcement - v_prev
    else:
        bz = 0.0
        bz += aen[o_b] * z0
        bz += aen[o_b + 1] * z1
        bz += aen[o_b + 2] * z2
        cy = 0.0
        for j in range(nh):
            s = 0.0
            s += z0 * aen[j]
            s += z1 * aen[nh + j]
            s += z2 * aen[2 * nh + j]
            cy += aen[o_c + j] * (1.0 / (1.0 + math.exp(-s)))
        r_hat = reinforcement + prm[P_GAMMA] * (bz + cy) - v_prev
    step = prm[P_ETA] * r_hat * st[S_S]
    if step != 0.0 and prm[P_AEN_GRADIENT] != 0.0:
        # Eq. (1) through the AEN: dv/df = (b_3 + sum_j c_j y_j (1 - y_j) a_3j) / 6.5 at x, with the
        # weights before this step's update (y recomputed: the same operations as above)
        d = 0.0
        for j in range(nh):
            s = 0.0
            s += z0 * aen[j]
            s += z1 * aen[nh + j]
            s += z2 * aen[2 * nh + j]
            y = 1.0 / (1.0 + math.exp(-s))
            d += aen[o_c + j] * y * (1.0 - y) * aen[2 * nh + j]
        step *= (aen[o_b + 2] + d) / prm[P_V_SCALE]
    if r_hat != 0.0:
        # AEN (section 6.3), every increment from the t-1 values (c before its own update):
        # a_ij += beta2 r_hat y_j (1 - y_j) sgn(c_j) x_i; b_i += beta1 r_hat x_i; c_j += beta1 r_hat y_j
        k2 = prm[P_BETA2] * r_hat
        k1 = prm[P_BETA1] * r_hat
        for j in range(nh):
            y = st[o_y + j]
            g = y * (1.0 - y) * (1.0 if aen[o_c + j] > 0.0 else 0.0)
            for i in range(3):
                aen[i * nh + j] += k2 * (st[S_ARRAYS + i] * g)
        for i in range(3):
            aen[o_b + i] += k1 * st[S_ARRAYS + i]
        for j in range(nh):
            aen[o_c + j] += k1 * st[o_y + j]
    # ASN, eq. (1) in momentum form: dw = eta r_hat s dv/dw + m dw, dy/dw_ij = mu_i A_j (c_j - y) / den
    m = prm[P_MOMENTUM]
    den = st[S_DEN]
    grad = step != 0.0 and den > 0.0
    f = st[S_F]
    for i in range(n_rules):
        mu = st[o_mu + i]
        for j in range(no):
            d = dw[i, j] * m
            if grad:  # (where no rule fires into any output set the gradient is 0: dw only decays)
                d += step * (mu * (prm[o_area + j] * (prm[o_cen + j] - f) / den))
            dw[i, j] = d
            v = w[i, j] + d
            if v < 0.0:
                v = 0.0
            elif v > 1.0:
                v = 1.0
            w[i, j] = v
    return r_hat
