"""GARIC (seed 001 section 6) on hand-worked steps: AEN, eq. (2), SAM, eq. (1), section 7, state.

The learner's rng first draws the AEN's initial weights (uniform a (3, 5), b (3,), c (5,) in that
order) and then its Gaussian noise in blocks of 4096, so a twin Generator replaying those draws
gives the eps of each act.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

import learners.garic_kernels as kernels
from learners.base import LearnerStateError
from learners.fuzzy import OUTPUT_CENTRES, NeurofuzzyNetwork
from learners.garic import GARIC, overwrite_within

TIGHT = {"rel": 1e-12, "abs": 1e-12}
SEED = 123
LN3 = math.log(3.0)  # sigmoid(ln 3) = 0.75
C = np.array(OUTPUT_CENTRES)
X_MID = np.array([40.0, 1250.0])  # AEN inputs 0.5, 0.5 (and 0.5 with voltage 1.75 V)


def _eps(seed: int = SEED, n: int = 4096) -> np.ndarray:
    twin = np.random.default_rng(seed)
    twin.uniform(-0.1, 0.1, size=(3, 5))
    twin.uniform(-0.1, 0.1, size=3)
    twin.uniform(-0.1, 0.1, size=5)
    return twin.standard_normal(n)[:n]


def _quiet_learner() -> GARIC:
    """No exploration (sigma_max 0) and an ASN with no weights: every action is 1.75 V."""
    net = NeurofuzzyNetwork(weights=np.zeros((20, 8)), default_output=1.75)
    g = GARIC(net, np.random.default_rng(SEED), sigma_max=0.0, initial_voltage=1.75)
    g.a[:] = 0.0
    g.a[0:2, 0] = LN3  # y_0 = sigmoid(0.5 ln3 + 0.5 ln3) = 0.75 at X_MID
    g.a[0:2, 1] = -LN3  # y_1 = 0.25 at X_MID
    g.b[:] = [0.2, -0.4, 0.6]
    g.c[:] = [1.0, -1.0, 0.5, 0.0, 2.0]
    return g


def test_sgn_is_the_papers() -> None:
    """sgn(c_j) = 1 if c_j > 0 else 0 (section 6.3): a hidden unit's a_ij move only where c_j > 0."""
    aen = np.zeros(11)  # one input: a (1 x 5), b (1), c (5)
    aen[6:] = [2.0, 1e-300, 0.0, -0.0, -3.0]
    kernels.aen_update(np.ones(1), 0, np.full(5, 0.5), 0, aen, 1, 5, 0.0, 4.0)
    assert aen[:5].tolist() == [1.0, 1.0, 0.0, 0.0, 0.0]  # 4 * 0.5 * (1 - 0.5) * sgn(c_j)


def test_aen_forward_by_hand() -> None:
    g = _quiet_learner()
    z = g.aen_inputs(40.0, 1250.0, 1.75)
    assert z.tolist() == pytest.approx([0.5, 0.5, 0.5], **TIGHT)  # 40/80, 1250/2500, (1.75+1.5)/6.5
    assert g.aen_inputs(80.0, 0.0, -1.5).tolist() == pytest.approx([1.0, 0.0, 0.0], **TIGHT)
    y, v = g.aen(z)
    assert y.tolist() == pytest.approx([0.75, 0.25, 0.5, 0.5, 0.5], **TIGHT)
    # v = b.x + c.y = (0.1 - 0.2 + 0.3) + (0.75 - 0.25 + 0.25 + 0 + 1.0) = 0.2 + 1.75
    assert v == pytest.approx(1.95, **TIGHT)


def test_start_state_then_each_aen_update_by_hand() -> None:
    g = _quiet_learner()
    a0, b0, c0 = g.a.copy(), g.b.copy(), g.c.copy()
    assert g.act(X_MID).tolist() == [1.75]
    g.learn(5.0, X_MID, False)  # start state: r_hat = 0, nothing learns
    assert g.stats()["r_hat"] == 0.0
    assert (g.a == a0).all() and (g.b == b0).all() and (g.c == c0).all()

    assert g.act(X_MID).tolist() == [1.75]
    g.learn(0.5, np.array([0.0, 0.0]), False)
    # v(t-1) = 1.95; next inputs (0, 0, 0.5): y = 0.5 each, v(t) = 0.6*0.5 + 0.5*(1-1+0.5+0+2) = 1.55
    r_hat = 0.5 + 0.47 * 1.55 - 1.95  # eq. (2), ordinary state: -0.7215
    assert g.stats()["r_hat"] == pytest.approx(r_hat, **TIGHT)
    # b_i += beta1 r_hat x_i(t-1)
    assert g.b.tolist() == pytest.approx((b0 + 0.68 * r_hat * 0.5).tolist(), **TIGHT)
    # c_j += beta1 r_hat y_j(t-1)
    y = np.array([0.75, 0.25, 0.5, 0.5, 0.5])
    assert g.c.tolist() == pytest.approx((c0 + 0.68 * r_hat * y).tolist(), **TIGHT)
    # a_ij += beta2 r_hat y_j (1 - y_j) sgn(c_j) x_i: sgn(c) = (1, 0, 1, 0, 1) for c = (1, -1, .5, 0, 2)
    step = 0.45 * r_hat * 0.5 * np.array([0.75 * 0.25, 0.0, 0.25, 0.0, 0.25])
    for i in range(3):
        assert g.a[i].tolist() == pytest.approx((a0[i] + step).tolist(), **TIGHT)
    assert (g.a[:, 1] == a0[:, 1]).all()  # c_1 < 0: no update
    assert (g.a[:, 3] == a0[:, 3]).all()  # c_3 = 0: no update
    assert step[0] == pytest.approx(-0.0304383, rel=1e-5)


def test_failure_state_and_return_to_start_state() -> None:
    g = _quiet_learner()
    g.act(X_MID)
    g.learn(0.0, X_MID, False)  # start state
    b0 = g.b.copy()
    g.act(X_MID)
    g.learn(-2.0, np.array([0.0, 0.0]), True)
    r_hat = -2.0 - 1.95  # eq. (2), failure state: r(t) - v(t-1); v(t) is not used
    assert g.stats()["r_hat"] == pytest.approx(r_hat, **TIGHT)
    assert g.b.tolist() == pytest.approx((b0 + 0.68 * r_hat * 0.5).tolist(), **TIGHT)
    # after a failure the next transition is a start state again
    a1, b1, c1 = g.a.copy(), g.b.copy(), g.c.copy()
    g.act(X_MID)
    g.learn(7.0, X_MID, False)
    assert g.stats()["r_hat"] == 0.0
    assert (g.a == a1).all() and (g.b == b1).all() and (g.c == c1).all()
    # and so is the first after end_episode / interrupt
    g.act(X_MID)
    g.learn(1.0, X_MID, False)
    assert g.stats()["r_hat"] != 0.0
    g.act(X_MID)
    g.interrupt()
    g.learn(1.0, X_MID, False)  # nothing pending: ignored
    g.act(X_MID)
    g.learn(1.0, X_MID, False)
    assert g.stats()["r_hat"] == 0.0


def test_internal_reinforcement_eq2() -> None:
    g = _quiet_learner()
    assert g.internal_reinforcement(1.0, 0.5, 2.0, failure=False) == pytest.approx(1.0 + 0.47 * 2.0 - 0.5)
    assert g.internal_reinforcement(1.0, 0.5, 2.0, failure=True) == pytest.approx(0.5)


def _uniform_learner(seed: int = SEED, **kwargs: float) -> GARIC:
    """ASN weights all 0.5: f = mean of the output centres = 16.8 / 8 = 2.1 V everywhere."""
    net = NeurofuzzyNetwork(initial_weight=0.5)
    g = GARIC(net, np.random.default_rng(seed), **kwargs)
    g.a[:] = 0.0
    g.b[:] = 0.0
    g.c[:] = 0.0
    return g


def test_sam_sigma_is_exp_of_minus_previous_r_hat() -> None:
    eps = _eps()
    g = _uniform_learner()
    x = np.array([10.0, 300.0])
    assert g.asn.forward(*x) == pytest.approx(2.1, **TIGHT)
    a = g.act(x)[0]  # r_hat(t-1) = 0 at the start: sigma = 1
    assert g.stats()["sigma"] == 1.0
    assert a == pytest.approx(2.1 + eps[0], **TIGHT)
    g.learn(0.3, x, False)  # start state: r_hat = 0
    a = g.act(x)[0]
    assert a == pytest.approx(2.1 + eps[1], **TIGHT)
    g.learn(1.0, x, False)  # AEN all zero: v = 0, so r_hat = r = 1
    assert g.stats()["r_hat"] == pytest.approx(1.0, **TIGHT)
    f = g.asn.forward(*x)
    a = g.act(x)[0]
    assert g.stats()["sigma"] == pytest.approx(math.exp(-1.0), **TIGHT)
    assert a == pytest.approx(f + math.exp(-1.0) * eps[2], **TIGHT)
    g.learn(-0.5, x, False)
    r_hat = g.stats()["r_hat"]
    assert r_hat < 0.0
    f = g.asn.forward(*x)
    a = g.act(x)[0]
    assert g.stats()["sigma"] == pytest.approx(math.exp(-r_hat), **TIGHT)
    assert a == pytest.approx(min(max(f + math.exp(-r_hat) * eps[3], -1.5), 5.0), **TIGHT)


def test_sam_clips_to_action_limits_and_s_uses_the_applied_action() -> None:
    eps = _eps()
    g = _uniform_learner()
    x = np.array([10.0, 300.0])
    g.act(x)
    g.learn(0.0, x, False)
    g.act(x)
    g.learn(-30.0, x, False)  # r_hat = -30: sigma = e^30, every action saturates
    f = g.asn.forward(*x)
    a = g.act(x)[0]
    assert a == (5.0 if eps[2] > 0 else -1.5)
    assert g.stats()["sigma"] == math.exp(30.0) and g.stats()["f"] == f
    assert g._st[kernels.S_S] == pytest.approx((a - f) / math.exp(30.0), rel=1e-12)  # s(t)
    g.learn(-1000.0, x, False)  # exp(1000) would overflow: capped, still finite
    assert math.isfinite(g.act(x)[0])


def test_asn_momentum_update_by_hand() -> None:
    """The ``reinforce`` reading of eq. (1): dv/dw ~ df/dw, the sign from r_hat s."""
    eps = _eps()
    w0 = np.zeros((20, 8))
    w0[4, M := 4] = 0.6
    w0[4, 1] = 0.2
    w0[8, 7] = 1.0
    net = NeurofuzzyNetwork(weights=w0)
    g = GARIC(net, np.random.default_rng(SEED), aen_init=0.1, asn_update="reinforce")
    g.a[:] = 0.0
    g.b[:] = 0.0
    g.c[:] = 0.0
    x = np.array([7.5, 0.0])  # rules 4 (mu 0.75) and 8 (mu 0.25); f = 2.9 (see test_fuzzy)
    mu = np.zeros(20)
    mu[4], mu[8] = 0.75, 0.25

    g.act(x)
    g.learn(0.0, x, False)  # start state: r_hat 0, dw stays 0
    assert not g.dw.any()
    assert (net.w == w0).all()

    a1 = g.act(x)[0]
    assert -1.5 < a1 < 5.0
    s1 = a1 - 2.9  # sigma = 1
    assert s1 == pytest.approx(eps[1], **TIGHT)
    g.learn(0.4, x, False)  # AEN zero: r_hat = 0.4
    grad1 = np.outer(mu, (C - 2.9) / 0.85)  # mu_i A (c_j - y) / (A * 0.85)
    dw1 = 0.75 * 0.4 * s1 * grad1  # eq. (1): eta r_hat s df/dw, no momentum yet
    np.testing.assert_allclose(g.dw, dw1, rtol=1e-12, atol=1e-15)
    w1 = np.clip(w0 + dw1, 0.0, 1.0)
    np.testing.assert_allclose(net.w, w1, rtol=1e-12, atol=1e-15)
    assert net.w[4, M] == pytest.approx(0.6 + 0.3 * s1 * 0.75 * (2.7 - 2.9) / 0.85, **TIGHT)

    g1 = mu @ w1
    f2 = float(g1 @ C / g1.sum())
    a2 = g.act(x)[0]
    sigma2 = math.exp(-0.4)
    s2 = (a2 - f2) / sigma2
    assert s2 == pytest.approx(eps[2], rel=1e-9) or a2 in (-1.5, 5.0)
    g.learn(0.1, x, False)
    r_hat2 = g.stats()["r_hat"]
    dw2 = 0.75 * r_hat2 * s2 * np.outer(mu, (C - f2) / g1.sum()) + 0.75 * dw1
    np.testing.assert_allclose(g.dw, dw2, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(net.w, np.clip(w1 + dw2, 0.0, 1.0), rtol=1e-9, atol=1e-15)

    g.end_episode()
    assert not g.dw.any()


def test_dv_dvoltage_is_the_aens_derivative_in_its_voltage_input() -> None:
    g = GARIC(NeurofuzzyNetwork(), np.random.default_rng(5), aen_init=1.0)
    x = np.array([12.0, 900.0])
    for volts in (-1.0, 0.5, 3.3):
        h = 1e-6
        up = g.aen(g.aen_inputs_vector(x, volts + h))[1]
        down = g.aen(g.aen_inputs_vector(x, volts - h))[1]
        z = g.aen_inputs_vector(x, volts)
        assert g.dv_dvoltage(z) == pytest.approx((up - down) / (2 * h), rel=1e-6)


def test_asn_update_as_printed_goes_through_the_aen() -> None:
    """Eq. (1) as printed: dw = eta r_hat s (dv/df)(df/dw), dv/df at the state after the action,
    whose voltage input is that action, with the AEN weights before this step's update."""
    w0 = np.zeros((20, 8))
    w0[4, 4] = 0.6
    w0[4, 1] = 0.2
    w0[8, 7] = 1.0
    x = np.array([7.5, 0.0])  # rules 4 (mu 0.75) and 8 (mu 0.25); f = 2.9
    mu = np.zeros(20)
    mu[4], mu[8] = 0.75, 0.25
    g = GARIC(NeurofuzzyNetwork(weights=w0.copy()), np.random.default_rng(SEED), aen_init=0.5)
    assert g.asn_update == "aen-gradient"
    a0 = g.act(x)[0]
    g.learn(0.0, x, False)  # start state: r_hat 0, neither the AEN nor the ASN moves
    a1 = g.act(x)[0]
    s1 = a1 - 2.9  # sigma = exp(-0) = 1
    v_prev = g.aen(g.aen_inputs_vector(x, a0))[1]  # v(t-1): its voltage input is the action before
    z_next = g.aen_inputs_vector(x, a1)
    v_next = g.aen(z_next)[1]
    dvdf = g.dv_dvoltage(z_next)
    assert dvdf != 0.0
    g.learn(0.4, x, False)
    r_hat = 0.4 + 0.47 * v_next - v_prev
    assert g.stats()["r_hat"] == pytest.approx(r_hat, rel=1e-12)
    grad = np.outer(mu, (C - 2.9) / 0.85)
    np.testing.assert_allclose(g.dw, 0.75 * r_hat * s1 * dvdf * grad, rtol=1e-10, atol=1e-15)
    # The same step with the reinforce reading differs by exactly the factor dv/df.
    r = GARIC(
        NeurofuzzyNetwork(weights=w0.copy()),
        np.random.default_rng(SEED),
        aen_init=0.5,
        asn_update="reinforce",
    )
    r.act(x)
    r.learn(0.0, x, False)
    r.act(x)
    r.learn(0.4, x, False)
    np.testing.assert_allclose(r.dw * dvdf, g.dw, rtol=1e-10, atol=1e-15)
    with pytest.raises(ValueError, match="asn_update"):
        GARIC(NeurofuzzyNetwork(), np.random.default_rng(0), asn_update="finite-difference")  # type: ignore[arg-type]


def test_no_exploration_no_asn_learning() -> None:
    g = _uniform_learner(sigma_max=0.0)
    w0 = g.asn.w.copy()
    x = np.array([20.0, 600.0])
    for r in (0.0, 1.0, -1.0, 2.0):
        assert g.act(x).tolist() == pytest.approx([2.1], **TIGHT)
        g.learn(r, x, False)
    assert (g.asn.w == w0).all()
    assert g.b.any()  # the critic still learned


def test_overwrite_within_five_percent() -> None:
    asn = np.array([1.0, 1.0, 0.5, 0.5, 0.0, 0.0, -1.0, 0.8])
    sln = np.array([1.049, 1.051, 0.5 * 0.951, 0.5 * 0.949, 0.0, 0.01, -1.0, 0.8])
    # 4.9 % above: yes; 5.1 % above: no; 4.9 % below: yes; 5.1 % below: no;
    # asn 0: nothing is within 5 % of 0; negative asn: the band (0.95 w, 1.05 w) is empty; equal: yes
    assert overwrite_within(asn, sln) == 3
    assert asn.tolist() == pytest.approx([1.049, 1.0, 0.4755, 0.5, 0.0, 0.0, -1.0, 0.8], **TIGHT)
    asn = np.array([1.0, 2.0])  # exactly on the band's edges: the paper's inequalities are strict
    assert overwrite_within(asn, np.array([(1.0 + 0.05) * 1.0, (1.0 - 0.05) * 2.0])) == 0
    asn = np.array([1.0, 1.0])
    assert overwrite_within(asn, np.array([1.051, 1.11]), tolerance=0.10) == 1
    assert asn.tolist() == [1.051, 1.0]
    with pytest.raises(ValueError, match="shape"):
        overwrite_within(np.zeros(3), np.zeros(4))

    g = _uniform_learner()
    sln_w = np.full((20, 8), 0.52)
    sln_w[0, 0] = 0.9
    assert g.overwrite_from(sln_w) == 159
    assert g.asn.w[0, 0] == 0.5 and g.asn.w[1, 0] == 0.52


def _trained(seed: int) -> GARIC:
    g = GARIC(NeurofuzzyNetwork(rng=np.random.default_rng(seed)), np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 100)
    for k in range(60):
        g.act(np.array([rng.uniform(0, 80), rng.uniform(0, 2500)]))
        g.learn(rng.uniform(-1, 1), np.array([rng.uniform(0, 80), rng.uniform(0, 2500)]), k % 20 == 19)
    return g


def test_state_dict_round_trip() -> None:
    g = _trained(1)
    state = g.state_dict()
    assert state["kind"] == "garic"
    assert set(state["arrays"]) == {"w", "a", "b", "c"}
    assert state["arrays"]["w"].shape == (20, 8)
    assert state["arrays"]["a"].shape == (3, 5)
    assert state["hyper"]["gamma"] == 0.47 and state["hyper"]["eta"] == 0.75
    assert state["extra"] == {"updates": 60}
    state["arrays"]["w"][0, 0] = -7.0  # a copy: the learner is untouched
    assert g.asn.w[0, 0] >= 0.0
    state = g.state_dict()

    other = _trained(2)
    other.load_state_dict(state)
    for name, value in g.parameters().items():
        assert (other.parameters()[name] == value).all()
    assert other.updates == 60
    x = np.array([12.0, 700.0])
    assert other.asn.forward(*x) == g.asn.forward(*x)


def test_state_dict_refusals() -> None:
    state = _trained(1).state_dict()
    moved = GARIC(NeurofuzzyNetwork(slip_centres=(0.0, 4.0, 15.0, 35.0, 80.0)), np.random.default_rng(0))
    with pytest.raises(LearnerStateError, match="slip_centres"):
        moved.load_state_dict(state)
    volts = GARIC(
        NeurofuzzyNetwork(output_centres=(-1.5, 0.0, 0.5, 1.5, 2.7, 3.9, 4.5, 5.0)), np.random.default_rng(0)
    )
    with pytest.raises(LearnerStateError, match="output_centres"):
        volts.load_state_dict(state)
    with pytest.raises(LearnerStateError, match="shape"):
        GARIC(NeurofuzzyNetwork(), np.random.default_rng(0), n_hidden=4).load_state_dict(state)
    with pytest.raises(LearnerStateError, match="shape"):
        GARIC(NeurofuzzyNetwork(), np.random.default_rng(0), aen_bias=True).load_state_dict(state)
    with pytest.raises(LearnerStateError, match="learner"):
        GARIC(NeurofuzzyNetwork(), np.random.default_rng(0)).load_state_dict({**state, "kind": "srv"})


def test_aen_bias_input() -> None:
    g = GARIC(NeurofuzzyNetwork(), np.random.default_rng(0), aen_bias=True)
    assert g.aen_inputs(40.0, 1250.0, 1.75).tolist() == pytest.approx([1.0, 0.5, 0.5, 0.5], **TIGHT)
    assert g.a.shape == (4, 5) and g.b.shape == (4,)


def test_per_step_cost_is_low() -> None:
    g = GARIC(NeurofuzzyNetwork(rng=np.random.default_rng(0)), np.random.default_rng(0))
    x = np.array([10.0, 800.0])
    # CPU time of this process, not wall time: other work on a shared machine must not fail it.
    start = time.process_time()
    for k in range(3000):
        g.act(x)
        g.learn(0.1, x, k % 500 == 499)
    assert time.process_time() - start < 1.0  # ~0.1 s on a laptop: well above 3000 ticks/s
