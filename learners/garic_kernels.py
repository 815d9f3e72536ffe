"""Seed 001's kernels: the neurofuzzy network (Fig. 3) and GARIC's act and learn (section 6).

These functions are *the* implementation of both: :class:`learners.fuzzy.NeurofuzzyNetwork`,
:class:`~learners.fuzzy.FuzzyGrid`, the supervised delta rule (:func:`learners.fuzzy.
train_supervised`) and :class:`learners.garic.GARIC` call them, interpreted under the reference
core and compiled (:func:`learners.jit.select`) under the fast one; the two give the same results
bit for bit. The equations and their reading of the paper are in the docstrings of
:mod:`learners.fuzzy` and :mod:`learners.garic`; the comments below cite them.

Summation order (the plain index order everywhere, on any CPU):

* ASN (Fig. 3, centre of sums): of the rule activations mu, only the 2^N rules of the grid cell
  around the input fire (N inputs, one pair of neighbouring terms per input; a shoulder or an input
  exactly on a centre gives some of them strength 0). Each sum over rules runs over those 2^N
  rules, in increasing rule index, into an accumulator that starts at +0.0: g_j = sum_i mu_i w_ij,
  then den = sum_j g_j A_j and num = sum_j g_j A_j c_j over the outputs in order. A silent rule
  would add mu_i w_ij = +-0.0, which leaves such a sum unchanged, so this is the full sum over all
  rules in index order for every finite w; only a silent rule's inf or NaN confidence, which the
  full sum would spread through 0 * inf into the output, stays out (as it stays out of the CoS
  gradient, which is 0 for silent rules, instead of 0 * inf = NaN there).
* AEN (Fig. 7): s_j = sum_i x_i a_ij, b.x and c.y sequentially over i and j; v = b.x + c.y.

Layouts (all float64; the offsets are constants below or header entries):

* ``asn`` (a network's constants, :func:`pack_network`): the header ``A_*`` (counts, the default
  output, offsets), a table of (number of terms, offset of their centres) per input, the centres,
  then the output sets' areas A_j, centroids c_j and A_j c_j.
* a network's workspace (``ws`` at offset ``o``, :func:`workspace_size`): the 2^N firing rules'
  indices (exact integers as floats), their strengths, one value per output (scratch), then one
  flag per rule (0: quiet, see :func:`cos_momentum_step`).
* ``prm`` (GARIC's constants, :func:`pack_garic`): the header ``P_*``, then the state inputs'
  scales.
* ``st`` (GARIC's step memory, :func:`garic_state_size`): the ``S_*`` scalars, then the AEN's
  inputs x(t-1) and x(t), hidden outputs y(t-1) and y(t), then the ASN's workspace for x(t-1)
  (its firing rules are mu(t-1), used by the next learn).
* ``aen``: the AEN's weights a (n_in x n_h, row-major), b (n_in) and c (n_h) in one buffer, of
  which :class:`~learners.garic.GARIC` keeps ``a``, ``b`` and ``c`` as views; rule confidences
  ``w`` and their momentum ``dw`` (n_rules x n_outputs): the network's (GARIC's momentum).

Interpreted and compiled differ where a value is hostile (``math.exp`` raises OverflowError
interpreted, gives inf compiled), so the kernels guard such cases themselves: see :func:`sigmoid`.
A NaN input to the ASN raises ValueError in both forms (numba raises it too), before anything is
written.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from learners.jit import helper, kernel

EXP_MAX = 709.782712893384
"""The largest float whose math.exp is finite (1.798e308): above it math.exp raises OverflowError
interpreted and gives inf compiled."""
EXP_CAP = 700.0
"""The SAM's sigma = exp(-r_hat) is taken at min(-r_hat, EXP_CAP): finite however negative r_hat."""

# asn header: counts, default output, offsets of the output arrays; then (terms, offset) per input
A_N_INPUTS, A_N_OUTPUTS, A_N_RULES, A_N_FIRING, A_DEFAULT, A_AREAS, A_CENTRES, A_AREA_CENTRES = range(8)
A_INPUTS = 8

# prm header: the AEN's state inputs, whether x_0 = 1 leads, the observation length needed, the
# action's normalisation and limits, the SAM's sigma limits, the learning constants, the offsets
# into st, and the AEN's sizes
P_N_STATE, P_BIAS, P_N_OBSERVED, P_V_OFFSET, P_V_SCALE, P_LO, P_HI = range(7)
P_SIGMA_MIN, P_SIGMA_MAX, P_ETA, P_MOMENTUM, P_BETA1, P_BETA2, P_GAMMA, P_AEN_GRADIENT = range(7, 15)
P_O_Z_NEXT, P_O_Y, P_O_Y_NEXT, P_O_WS, P_N_IN, P_N_H = range(15, 21)
P_SCALES = 21

# st scalars: v(t-1), f(t-1), the CoS denominator at t-1, s(t-1), sigma(t-1), the applied action
S_V, S_F, S_DEN, S_S, S_SIGMA, S_ACTION = range(6)
S_Z = 8  # the AEN inputs x(t-1) start here


# --- packing (plain Python, at build) -------------------------------------------------------------


def pack_network(
    input_centres: Sequence[Sequence[float]],
    areas: Sequence[float] | np.ndarray,
    centres: Sequence[float] | np.ndarray,
    area_centres: Sequence[float] | np.ndarray,
    default_output: float,
) -> np.ndarray:
    """A network's constants as one array (layout in the module docstring).

    Raises:
        ValueError: for no input, an input with fewer than 2 terms, or no output set.
    """
    n = len(input_centres)
    sizes = [len(c) for c in input_centres]
    if n < 1 or min(sizes) < 2 or len(centres) < 1:
        raise ValueError("a network needs an input, at least 2 terms per input and an output set")
    n_out = len(centres)
    table = []
    at = A_INPUTS + 2 * n
    for size in sizes:
        table += [size, at]
        at += size
    header = np.zeros(A_INPUTS)
    header[A_N_INPUTS] = n
    header[A_N_OUTPUTS] = n_out
    header[A_N_RULES] = math.prod(sizes)
    header[A_N_FIRING] = 2**n
    header[A_DEFAULT] = default_output
    header[A_AREAS] = at
    header[A_CENTRES] = at + n_out
    header[A_AREA_CENTRES] = at + 2 * n_out
    flat = [float(v) for c in input_centres for v in c]
    return np.concatenate(
        (
            header,
            np.array(table, dtype=float),
            flat,
            np.asarray(areas, float),
            np.asarray(centres, float),
            np.asarray(area_centres, float),
        )
    )


def workspace_size(asn: np.ndarray) -> int:
    """Length of a network's workspace: 2 x 2^N (firing rules, strengths) + n_outputs (scratch) +
    n_rules (which rules :func:`cos_momentum_step` must visit; all, to start with)."""
    return 2 * int(asn[A_N_FIRING]) + int(asn[A_N_OUTPUTS]) + int(asn[A_N_RULES])


def new_workspace(asn: np.ndarray) -> np.ndarray:
    """A network's workspace, every rule live (:func:`wake_rules`)."""
    ws = np.zeros(workspace_size(asn))
    wake_rules(asn, ws, 0)
    return ws


def pack_garic(
    *,
    input_scales: Sequence[float],
    aen_bias: bool,
    n_asn_inputs: int,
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
) -> np.ndarray:
    """GARIC's constants as one array (layout in the module docstring)."""
    n_state = len(input_scales)
    n_in = n_state + 1 + (1 if aen_bias else 0)
    header = np.zeros(P_SCALES)
    header[P_N_STATE] = n_state
    header[P_BIAS] = 1.0 if aen_bias else 0.0
    header[P_N_OBSERVED] = max(n_state, n_asn_inputs)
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
    header[P_O_Z_NEXT] = S_Z + n_in
    header[P_O_Y] = S_Z + 2 * n_in
    header[P_O_Y_NEXT] = S_Z + 2 * n_in + n_hidden
    header[P_O_WS] = S_Z + 2 * n_in + 2 * n_hidden
    header[P_N_IN] = n_in
    header[P_N_H] = n_hidden
    return np.concatenate((header, np.asarray(input_scales, dtype=float)))


def garic_state_size(prm: np.ndarray, asn: np.ndarray) -> int:
    """Length of GARIC's ``st`` array."""
    return int(prm[P_O_WS]) + workspace_size(asn)


def new_garic_state(prm: np.ndarray, asn: np.ndarray, initial_voltage: float) -> np.ndarray:
    """GARIC's ``st`` before the first act: sigma 1, the action ``initial_voltage``, every rule live."""
    st = np.zeros(garic_state_size(prm, asn))
    st[S_SIGMA] = 1.0
    st[S_ACTION] = initial_voltage
    wake_rules(asn, st, int(prm[P_O_WS]))
    return st


# --- the ASN: rule activations, centre of sums, its gradient (Fig. 3) ------------------------------


@helper
def interval(x: float, centres: np.ndarray, o: int, n: int) -> tuple[int, float]:
    """(k, t) for ``x`` among the ``n`` strictly increasing term centres ``centres[o:o+n]``: the
    triangular memberships are 1 - t in term k, t in term k + 1 and 0 in every other; the first and
    last terms are shoulders (1 beyond their centre). The memberships sum to 1.

    Raises:
        ValueError: if ``x`` is NaN (no membership is defined).
    """
    if x != x:
        raise ValueError("input is NaN")
    k = -1  # the last centre <= x (bisect_right - 1)
    for i in range(n):
        if centres[o + i] <= x:
            k = i
        else:
            break
    if k < 0:
        return 0, 0.0  # left shoulder: term 0 is 1 below its centre
    if k >= n - 1:
        return n - 2, 1.0  # right shoulder: the last term is 1 beyond its centre
    lo = float(centres[o + k])
    return k, (x - lo) / (float(centres[o + k + 1]) - lo)


@helper
def rule_activations(x: np.ndarray, asn: np.ndarray, ws: np.ndarray, o: int) -> None:
    """The firing rules for observation ``x`` (its first N entries are the inputs) into ``ws``:
    rule indices at ws[o + p], strengths at ws[o + F + p], p = 0..F-1, F = 2^N, in increasing rule
    index. Rules are row-major over the inputs (first input slowest, as the boxes; the gripper's
    rule = 4 slip term + force term); a rule's strength is the product of its terms' memberships,
    taken input by input from 1.0 (as numpy's successive outer products would).

    Raises:
        ValueError: if ``x`` has fewer than N entries or one of them is NaN (checked before
            anything is written).
    """
    n_in = int(asn[A_N_INPUTS])
    nf = int(asn[A_N_FIRING])
    if x.shape[0] < n_in:
        raise ValueError("the observation has fewer entries than the network has inputs")
    for d in range(n_in):
        if x[d] != x[d]:
            raise ValueError("input is NaN")
    ws[o] = 0.0
    ws[o + nf] = 1.0
    count = 1
    for d in range(n_in):
        n = int(asn[A_INPUTS + 2 * d])
        k, t = interval(float(x[d]), asn, int(asn[A_INPUTS + 2 * d + 1]), n)
        u = 1.0 - t
        # Each firing rule so far splits into (term k, term k + 1) of input d; backwards, so that
        # no entry is overwritten before it is read (2q >= q).
        for q in range(count - 1, -1, -1):
            r = float(ws[o + q]) * n + k
            s = float(ws[o + nf + q])
            ws[o + 2 * q + 1] = r + 1.0
            ws[o + nf + 2 * q + 1] = s * t
            ws[o + 2 * q] = r
            ws[o + nf + 2 * q] = s * u
        count *= 2


@helper
def centre_of_sums(asn: np.ndarray, ws: np.ndarray, o: int, w: np.ndarray) -> tuple[float, float]:
    """(output y, denominator) of the centre of sums for the firing rules in ``ws`` (Fig. 3):
    g_j = sum_i mu_i w_ij, y = sum_j g_j A_j c_j / sum_j g_j A_j, with ``w`` the rule confidences
    flat (row-major: w_ij at i n_outputs + j). If no rule fires into any output set (denominator
    <= 0) the output is the default and the denominator 0."""
    n_out = int(asn[A_N_OUTPUTS])
    nf = int(asn[A_N_FIRING])
    oa = int(asn[A_AREAS])
    oac = int(asn[A_AREA_CENTRES])
    den = 0.0
    num = 0.0
    for j in range(n_out):
        g = 0.0  # the total scaling of output set j
        for p in range(nf):
            g += float(ws[o + nf + p]) * float(w[int(ws[o + p]) * n_out + j])
        den += g * float(asn[oa + j])
        num += g * float(asn[oac + j])
    if den <= 0.0:
        return float(asn[A_DEFAULT]), 0.0
    return num / den, den


@helper
def cos_gradient_row(asn: np.ndarray, ws: np.ndarray, o: int, y: float, den: float) -> None:
    """The output-dependent part of the CoS gradient into the workspace's scratch:
    dy/dw_ij = mu_i q_j with q_j = A_j (c_j - y) / den (den > 0)."""
    n_out = int(asn[A_N_OUTPUTS])
    oq = o + 2 * int(asn[A_N_FIRING])
    oa = int(asn[A_AREAS])
    oc = int(asn[A_CENTRES])
    for j in range(n_out):
        ws[oq + j] = float(asn[oa + j]) * (float(asn[oc + j]) - y) / den


@helper
def wake_rules(asn: np.ndarray, ws: np.ndarray, o: int) -> None:
    """Mark every rule live for :func:`cos_momentum_step` (its next step visits all of them)."""
    ol = o + 2 * int(asn[A_N_FIRING]) + int(asn[A_N_OUTPUTS])
    for i in range(int(asn[A_N_RULES])):
        ws[ol + i] = 1.0


@helper
def cos_momentum_step(
    asn: np.ndarray,
    ws: np.ndarray,
    o: int,
    w: np.ndarray,
    dw: np.ndarray,
    y: float,
    den: float,
    k: float,
    m: float,
) -> None:
    """The rule confidences' step with momentum along the CoS gradient, for every rule:
    dw <- m dw + k dy/dw, w <- clip(w + dw, 0, 1), dy/dw_ij = mu_i A_j (c_j - y) / den for the
    firing rules of ``ws`` and 0 for the others (eq. (1) with k = eta r_hat s (dv/df); seed 001
    section 4's delta rule with k = lr (d - y)); ``w`` and ``dw`` flat, row-major. Where the
    denominator is 0 the output is the constant default and jumps as soon as a firing rule's w_ij
    becomes positive: there is no derivative, and dw only decays (so too if k = 0).

    A rule this step leaves with every increment 0 (and so every confidence within [0, 1], or NaN)
    is marked quiet in the workspace, and later steps skip it until it fires again: the step would leave it
    unchanged (most of the beam's 180 rules are quiet at any time). Whoever writes ``dw``, or a
    confidence outside [0, 1], between steps calls :func:`wake_rules` first.
    """
    n_rules = int(asn[A_N_RULES])
    n_out = int(asn[A_N_OUTPUTS])
    nf = int(asn[A_N_FIRING])
    oq = o + 2 * nf
    ol = oq + n_out
    grad = k != 0.0 and den > 0.0
    nxt = -1  # the next firing rule (they are in increasing index order)
    p = 0
    if grad:
        cos_gradient_row(asn, ws, o, y, den)
        nxt = int(ws[o])
    for i in range(n_rules):
        base = i * n_out  # w_ij, dw_ij at base + j, q_j at base + j + shift
        shift = oq - base
        live = False
        if i == nxt:
            mu = float(ws[o + nf + p])
            p += 1
            nxt = int(ws[o + p]) if p < nf else -1
            for q in range(base, base + n_out):
                d = float(dw[q]) * m + k * (mu * float(ws[q + shift]))
                dw[q] = d
                v = float(w[q]) + d
                if v < 0.0:
                    v = 0.0
                elif v > 1.0:
                    v = 1.0
                w[q] = v
                if d != 0.0:
                    live = True
        elif ws[ol + i] != 0.0:
            for q in range(base, base + n_out):
                d = float(dw[q]) * m
                dw[q] = d
                v = float(w[q]) + d
                if v < 0.0:
                    v = 0.0
                elif v > 1.0:
                    v = 1.0
                w[q] = v
                if d != 0.0:
                    live = True
        else:
            # quiet: dw = 0 and w within [0, 1] (or NaN), which the step would leave as they are
            continue
        ws[ol + i] = 1.0 if live else 0.0


@helper
def delta_rule_step(
    x: np.ndarray,
    target: float,
    asn: np.ndarray,
    ws: np.ndarray,
    w: np.ndarray,
    dw: np.ndarray,
    lr: float,
    m: float,
) -> float:
    """One on-line delta-rule step with momentum (seed 001 section 4) at ``x``; returns d - y
    (``w`` and ``dw`` flat, row-major)."""
    rule_activations(x, asn, ws, 0)
    y, den = centre_of_sums(asn, ws, 0, w)
    err = target - y
    cos_momentum_step(asn, ws, 0, w, dw, y, den, lr * err, m)
    return err


@kernel("UniTuple(float64, 2)(float64[::1], float64[::1], float64[::1], float64[:, ::1])")
def network_evaluate(x: np.ndarray, asn: np.ndarray, ws: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """The network's (output, CoS denominator) at ``x``; the firing rules are left in ``ws``.

    Raises:
        ValueError: for a NaN input or too short an ``x``.
    """
    rule_activations(x, asn, ws, 0)
    return centre_of_sums(asn, ws, 0, w.reshape(w.size))


@kernel("void(float64[::1], float64[::1], float64[::1], float64[:, ::1], float64[:, ::1])")
def network_gradient(x: np.ndarray, asn: np.ndarray, ws: np.ndarray, w: np.ndarray, grad: np.ndarray) -> None:
    """dy/dw at ``x`` into ``grad`` (n_rules x n_outputs): mu_i A_j (c_j - y) / den for the firing
    rules, 0 elsewhere, and 0 everywhere if the denominator is 0 (see :func:`cos_momentum_step`).

    Raises:
        ValueError: for a NaN input or too short an ``x``.
    """
    rule_activations(x, asn, ws, 0)
    y, den = centre_of_sums(asn, ws, 0, w.reshape(w.size))
    n_rules, n_out = grad.shape
    for i in range(n_rules):
        for j in range(n_out):
            grad[i, j] = 0.0
    if den > 0.0:
        nf = int(asn[A_N_FIRING])
        oq = 2 * nf
        cos_gradient_row(asn, ws, 0, y, den)
        for p in range(nf):
            i = int(ws[p])
            mu = float(ws[nf + p])
            for j in range(n_out):
                grad[i, j] = mu * float(ws[oq + j])


@kernel(
    "float64(float64[::1], float64, float64[::1], float64[::1], float64[:, ::1], float64[:, ::1],"
    " float64, float64)"
)
def network_delta_rule(
    x: np.ndarray,
    target: float,
    asn: np.ndarray,
    ws: np.ndarray,
    w: np.ndarray,
    dw: np.ndarray,
    lr: float,
    m: float,
) -> float:
    """:func:`delta_rule_step` as a kernel: one supervised step at ``x``; returns d - y. Every rule
    is visited (``dw`` is the caller's).

    Raises:
        ValueError: for a NaN input or too short an ``x``.
    """
    wake_rules(asn, ws, 0)
    return delta_rule_step(x, target, asn, ws, w.reshape(w.size), dw.reshape(dw.size), lr, m)


@kernel(
    "float64(float64[:, ::1], float64[::1], int64[::1], float64[::1], float64[::1], float64[:, ::1],"
    " float64[:, ::1], float64, float64)"
)
def network_delta_rule_epoch(
    inputs: np.ndarray,
    targets: np.ndarray,
    order: np.ndarray,
    asn: np.ndarray,
    ws: np.ndarray,
    w: np.ndarray,
    dw: np.ndarray,
    lr: float,
    m: float,
) -> float:
    """One epoch of on-line training (seed 001 section 4): a :func:`delta_rule_step` on sample
    ``order[n]`` for n = 0, 1, ...; returns the sum of the squared errors, each taken before its
    sample's update. Every rule is visited at the first step (``dw`` is the caller's).

    Raises:
        ValueError: for a NaN input (the samples before it have been learned).
    """
    wake_rules(asn, ws, 0)
    w_flat = w.reshape(w.size)
    dw_flat = dw.reshape(dw.size)
    sse = 0.0
    for n in range(order.shape[0]):
        k = order[n]
        err = delta_rule_step(inputs[k], float(targets[k]), asn, ws, w_flat, dw_flat, lr, m)
        sse += err * err
    return sse


# --- the AEN (Fig. 7) and the SAM (section 6.2) ----------------------------------------------------


@helper
def sigmoid(s: float) -> float:
    """1 / (1 + e^-s). Beyond :data:`EXP_MAX` e^-s is inf and y its limit 0 (interpreted math.exp
    would raise there, compiled it gives inf: both take this branch); NaN stays NaN."""
    e = -s
    if e > EXP_MAX:
        return 0.0
    return 1.0 / (1.0 + math.exp(e))


@helper
def aen_inputs(x: np.ndarray, voltage: float, prm: np.ndarray, z: np.ndarray, oz: int) -> None:
    """The AEN's inputs into z[oz:]: x_0 = 1 if the bias is on, each state variable over its scale,
    then the last applied action normalised to [0, 1] over the action range (the gripper: slip /
    80, force / 2500, (v + 1.5) / 6.5, Fig. 7)."""
    i = oz
    if prm[P_BIAS] != 0.0:
        z[i] = 1.0
        i += 1
    for d in range(int(prm[P_N_STATE])):
        z[i] = float(x[d]) / float(prm[P_SCALES + d])
        i += 1
    z[i] = (voltage + float(prm[P_V_OFFSET])) / float(prm[P_V_SCALE])


@helper
def aen_forward(
    z: np.ndarray, oz: int, aen: np.ndarray, n_in: int, n_h: int, y: np.ndarray, oy: int
) -> float:
    """The AEN at inputs z[oz:oz+n_in] (section 6.3, Fig. 7): the hidden outputs
    y_j = sigmoid(sum_i a_ij x_i) into y[oy:oy+n_h]; returns v = sum_i b_i x_i + sum_j c_j y_j.
    ``aen`` holds a (n_in x n_h, row-major), b (n_in) and c (n_h)."""
    ob = n_in * n_h
    oc = ob + n_in
    for j in range(n_h):
        s = 0.0
        for i in range(n_in):
            s += float(z[oz + i]) * float(aen[i * n_h + j])
        y[oy + j] = sigmoid(s)
    bz = 0.0
    for i in range(n_in):
        bz += float(aen[ob + i]) * float(z[oz + i])
    cy = 0.0
    for j in range(n_h):
        cy += float(aen[oc + j]) * float(y[oy + j])
    return bz + cy


@helper
def aen_dv_dvoltage(y: np.ndarray, oy: int, aen: np.ndarray, n_in: int, n_h: int, v_scale: float) -> float:
    """dv/df at the inputs whose hidden outputs are y[oy:oy+n_h]: the voltage is the AEN's last
    input x_v = (f - lo) / v_scale, so dv/df = (b_v + sum_j c_j y_j (1 - y_j) a_vj) / v_scale."""
    ov = (n_in - 1) * n_h  # a_vj, the voltage input's row
    oc = n_in * n_h + n_in
    d = 0.0
    for j in range(n_h):
        yj = float(y[oy + j])
        d += float(aen[oc + j]) * yj * (1.0 - yj) * float(aen[ov + j])
    return (float(aen[n_in * n_h + n_in - 1]) + d) / v_scale


@helper
def aen_update(
    z: np.ndarray, oz: int, y: np.ndarray, oy: int, aen: np.ndarray, n_in: int, n_h: int, k1: float, k2: float
) -> None:
    """Section 6.3's updates from the inputs z and hidden outputs y at t-1, every increment with
    the weights before the update (c before its own): a_ij += k2 y_j (1 - y_j) sgn(c_j) x_i,
    b_i += k1 x_i, c_j += k1 y_j, with k1 = beta1 r_hat, k2 = beta2 r_hat and the paper's
    sgn(z) = 1 if z > 0 else 0."""
    ob = n_in * n_h
    oc = ob + n_in
    for j in range(n_h):
        yj = float(y[oy + j])
        g = yj * (1.0 - yj) * (1.0 if aen[oc + j] > 0.0 else 0.0)
        for i in range(n_in):
            q = i * n_h + j
            aen[q] = float(aen[q]) + k2 * (float(z[oz + i]) * g)
    for i in range(n_in):
        aen[ob + i] = float(aen[ob + i]) + k1 * float(z[oz + i])
    for j in range(n_h):
        aen[oc + j] = float(aen[oc + j]) + k1 * float(y[oy + j])


@helper
def sam_sigma(r_hat: float, sigma_min: float, sigma_max: float) -> float:
    """The SAM's standard deviation exp(-r_hat(t-1)) (section 6.2), the exponent capped at
    :data:`EXP_CAP`, within [sigma_min, sigma_max]."""
    e = -r_hat
    if e > EXP_CAP:
        e = EXP_CAP
    sigma = math.exp(e)
    if sigma_min > sigma:
        sigma = sigma_min
    if sigma_max < sigma:
        sigma = sigma_max
    return sigma


@helper
def internal_reinforcement(r: float, v_prev: float, v_next: float, failure: bool, gamma: float) -> float:
    """Eq. (2) for a transition not from the start state: r - v(t-1) into a failure state, else
    r + gamma v(t) - v(t-1)."""
    if failure:
        return r - v_prev
    return r + gamma * v_next - v_prev


# --- GARIC's act and learn (section 6) -------------------------------------------------------------


@kernel(
    "float64(float64[::1], float64[::1], float64[::1], float64[::1], float64[::1], float64[:, ::1],"
    " float64, float64, float64)"
)
def garic_act(
    x: np.ndarray,
    prm: np.ndarray,
    asn: np.ndarray,
    st: np.ndarray,
    aen: np.ndarray,
    w: np.ndarray,
    voltage: float,
    r_hat: float,
    noise: float,
) -> float:
    """GARIC.act for observation ``x``: the applied action f'(t).

    ``voltage`` is the action applied before ``x`` (the AEN's voltage input), ``r_hat`` is
    r_hat(t-1) (it sets sigma), ``noise`` the SAM's standard normal draw. Writes the ASN's firing
    rules, f, the denominator, the AEN's inputs, y and v, sigma, s and the action into ``st``.

    Raises:
        ValueError: for a NaN ASN input or too short an ``x`` (nothing written).
    """
    if x.shape[0] < int(prm[P_N_OBSERVED]):
        raise ValueError("the observation has fewer entries than GARIC's inputs")
    o_ws = int(prm[P_O_WS])
    # ASN (Fig. 3): the rules that fire and the centre of sums, f(t)
    rule_activations(x, asn, st, o_ws)
    f, den = centre_of_sums(asn, st, o_ws, w.reshape(w.size))
    # AEN (Fig. 7): its inputs x(t) (the voltage applied before x), hidden outputs and v(t)
    aen_inputs(x, voltage, prm, st, S_Z)
    st[S_V] = aen_forward(st, S_Z, aen, int(prm[P_N_IN]), int(prm[P_N_H]), st, int(prm[P_O_Y]))
    # SAM (section 6.2): f' ~ N(f, sigma), sigma = exp(-r_hat(t-1)), clipped to the action range;
    # s = (f' - f) / sigma with the clipped f', the action the rig receives
    sigma = sam_sigma(r_hat, float(prm[P_SIGMA_MIN]), float(prm[P_SIGMA_MAX]))
    applied = f + sigma * noise
    lo = float(prm[P_LO])
    hi = float(prm[P_HI])
    if lo > applied:
        applied = lo
    if hi < applied:
        applied = hi
    st[S_S] = (applied - f) / sigma if sigma > 0.0 else 0.0
    st[S_F] = f
    st[S_DEN] = den
    st[S_SIGMA] = sigma
    st[S_ACTION] = applied
    return applied


@kernel(
    "float64(float64[::1], float64[::1], float64[::1], float64[::1], float64[::1], float64[:, ::1],"
    " float64[:, ::1], float64, float64, int64)"
)
def garic_learn(
    x: np.ndarray,
    prm: np.ndarray,
    asn: np.ndarray,
    st: np.ndarray,
    aen: np.ndarray,
    w: np.ndarray,
    dw: np.ndarray,
    voltage: float,
    reinforcement: float,
    code: int,
) -> float:
    """GARIC.learn's arithmetic for the state ``x`` that followed the last action; returns r_hat.

    ``voltage`` is that action (the AEN's voltage input at ``x``); ``code`` is 0 for an ordinary
    transition, 1 for one into a failure state, 2 for the first from the start state. Updates the
    AEN's weights ``aen``, the momentum ``dw`` and the rule confidences ``w`` in place (the
    caller keeps the episode's bookkeeping: the start flag, counters, the underflow flush).

    Raises:
        ValueError: for too short an ``x``.
    """
    if x.shape[0] < int(prm[P_N_OBSERVED]):
        raise ValueError("the observation has fewer entries than GARIC's inputs")
    o_z_next = int(prm[P_O_Z_NEXT])
    o_y_next = int(prm[P_O_Y_NEXT])
    n_in = int(prm[P_N_IN])
    n_h = int(prm[P_N_H])
    aen_inputs(x, voltage, prm, st, o_z_next)
    v_prev = float(st[S_V])
    gamma = float(prm[P_GAMMA])
    # Eq. (2), v(t-1) and v(t) both with the current weights; v(t) (and y(t)) once, for r_hat and
    # for dv/df below
    have_next = False
    if code == 2:
        r_hat = 0.0
    elif code == 1:
        r_hat = internal_reinforcement(reinforcement, v_prev, 0.0, True, gamma)
    else:
        v_next = aen_forward(st, o_z_next, aen, n_in, n_h, st, o_y_next)
        have_next = True
        r_hat = internal_reinforcement(reinforcement, v_prev, v_next, False, gamma)
    step = float(prm[P_ETA]) * r_hat * float(st[S_S])
    if step != 0.0 and prm[P_AEN_GRADIENT] != 0.0:
        # Eq. (1) as printed: dv/dw = (dv/df)(df/dw), dv/df at x(t), whose voltage input is the
        # action, with the AEN weights before this step's update
        if not have_next:
            aen_forward(st, o_z_next, aen, n_in, n_h, st, o_y_next)
        step *= aen_dv_dvoltage(st, o_y_next, aen, n_in, n_h, float(prm[P_V_SCALE]))
    if r_hat != 0.0:
        # AEN (section 6.3) from the t-1 inputs and hidden outputs
        k1 = float(prm[P_BETA1]) * r_hat
        k2 = float(prm[P_BETA2]) * r_hat
        aen_update(st, S_Z, st, int(prm[P_O_Y]), aen, n_in, n_h, k1, k2)
    # ASN, eq. (1) in momentum form: dw = eta r_hat s dv/dw + m dw, along the CoS gradient at t-1
    o_ws = int(prm[P_O_WS])
    w_flat = w.reshape(w.size)
    dw_flat = dw.reshape(dw.size)
    f = float(st[S_F])
    den = float(st[S_DEN])
    cos_momentum_step(asn, st, o_ws, w_flat, dw_flat, f, den, step, float(prm[P_MOMENTUM]))
    return r_hat
