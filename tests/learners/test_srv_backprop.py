"""SRV output units on sigmoid hidden layers (seed 000 eqs. 1-3, 8-10, 14, 16), checked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learners.base import NOISE_BLOCK, LearnerStateError
from learners.srv_backprop import SRVBackpropNetwork

SEED = 20240602


def _normals(seed: int, n: int) -> list[float]:
    """The first n draws of the network's noise stream when no initial weights are drawn."""
    return np.random.default_rng(seed).standard_normal(NOISE_BLOCK)[:n].tolist()


def _f(y: float) -> float:
    return 1.0 / (1.0 + math.exp(-y))  # eq. (9)


def _tiny(**kwargs: float) -> SRVBackpropNetwork:
    """2 inputs -> 2 sigmoid units -> 1 SRV output, no bias, fixed weights."""
    net = SRVBackpropNetwork(
        2, np.random.default_rng(SEED), hidden=(2,), n_outputs=1, bias=False, init_scale=0.0, **kwargs
    )
    net.hidden_weights[0][:] = [[0.5, -1.0], [0.25, 0.75]]
    net.theta[:] = [[0.4, -0.6]]
    net.phi[:] = [[0.3, 0.2]]
    return net


def test_forward_pass_and_action_of_eqs_1_8_9_10() -> None:
    (eps,) = _normals(SEED, 1)
    net = _tiny()
    x = np.array([1.0, 2.0])
    f1, f2 = _f(0.5 * 1 - 1.0 * 2), _f(0.25 * 1 + 0.75 * 2)  # eqs. (8)-(9): y = -1.5, 1.75
    mu = 0.4 * f1 - 0.6 * f2  # eq. (10)
    r_hat = 0.3 * f1 + 0.2 * f2
    sigma = 1.0 - r_hat  # s(r_hat) = max(0, 1 - r_hat)
    _, outputs, mu_net, r_hat_net = net.forward(x)
    assert outputs[0] == pytest.approx([f1, f2], rel=1e-12)
    assert mu_net[0] == pytest.approx(mu, rel=1e-12)
    assert r_hat_net[0] == pytest.approx(r_hat, rel=1e-12)
    z = net.act(x)
    assert z.shape == (1,)
    assert z[0] == pytest.approx(mu + sigma * eps, rel=1e-12)


def test_one_learning_step_backpropagates_e_srv_by_eqs_2_3_14_16() -> None:
    (eps,) = _normals(SEED, 1)
    net = _tiny(alpha_hidden=0.7, alpha_output=0.3, beta=0.2)
    x = np.array([1.0, 2.0])
    f = [_f(-1.5), _f(1.75)]
    theta = [0.4, -0.6]
    r_hat = 0.3 * f[0] + 0.2 * f[1]
    net.act(x)
    net.learn(0.8, x, False)
    err = 0.8 - r_hat
    e_srv = err * eps  # (r - r_hat)(z - mu)/sigma with z - mu = sigma eps
    w0 = [[0.5, -1.0], [0.25, 0.75]]
    for i in range(2):
        for j in range(2):
            # eq. (14): w_ij += alpha v_i f'(y_i) e_SRV x_j, v_i the old output weight
            expected = w0[i][j] + 0.7 * theta[i] * f[i] * (1.0 - f[i]) * e_srv * x[j]
            assert net.hidden_weights[0][i, j] == pytest.approx(expected, rel=1e-12)
        # eq. (16) = (2): v_i += beta e_SRV f(y_i); eq. (3): phi_i += beta (r - r_hat) f(y_i)
        assert net.theta[0, i] == pytest.approx(theta[i] + 0.3 * e_srv * f[i], rel=1e-12)
        assert net.phi[0, i] == pytest.approx([0.3, 0.2][i] + 0.2 * err * f[i], rel=1e-12)


def test_two_hidden_layers_and_two_outputs_follow_the_chain_rule() -> None:
    """Delta W = alpha sum_k e_k d mu_k / d W (eq. 14 extended), checked by finite differences."""
    weights = np.random.default_rng(7)
    net = SRVBackpropNetwork(
        3, np.random.default_rng(SEED), hidden=(4, 3), n_outputs=2, init_scale=0.0, alpha_hidden=0.5
    )
    for w in net.hidden_weights:
        w[:] = weights.uniform(-1.0, 1.0, w.shape)
    net.theta[:] = weights.uniform(-1.0, 1.0, net.theta.shape)
    net.phi[:] = [[0.1, 0.2, 0.1, 0.05], [0.3, -0.1, 0.2, 0.1]]
    x = np.array([0.3, -0.8, 0.5])
    eps = np.array(_normals(SEED, 2))
    _, _, _, r_hat = net.forward(x)
    e_srv = (0.6 - r_hat) * eps
    before = [w.copy() for w in net.hidden_weights]
    gradients = []
    h = 1e-6
    for w in net.hidden_weights:
        g = np.zeros_like(w)
        for idx in np.ndindex(w.shape):
            keep = w[idx]
            w[idx] = keep + h
            up = e_srv @ net.forward(x)[2]
            w[idx] = keep - h
            down = e_srv @ net.forward(x)[2]
            w[idx] = keep
            g[idx] = (up - down) / (2 * h)
        gradients.append(g)
    net.act(x)
    net.learn(0.6, x, False)
    for w, w0, g in zip(net.hidden_weights, before, gradients, strict=True):
        np.testing.assert_allclose(w - w0, 0.5 * g, rtol=1e-6, atol=1e-10)


def test_no_search_means_no_mean_update_but_prediction_still_learns() -> None:
    net = _tiny()
    net.phi[:] = [[2.0, 2.0]]  # r_hat > 1: sigma = s(r_hat) = 0
    x = np.array([1.0, 2.0])
    _, _, mu, _ = net.forward(x)
    assert net.act(x)[0] == pytest.approx(mu[0])
    theta, w = net.theta.copy(), net.hidden_weights[0].copy()
    net.learn(0.5, x, False)
    np.testing.assert_array_equal(net.theta, theta)
    np.testing.assert_array_equal(net.hidden_weights[0], w)
    assert net.phi[0, 0] < 2.0  # eq. (3) lowered the over-estimate


def test_action_is_clipped_but_learning_uses_the_drawn_z() -> None:
    (eps,) = _normals(SEED, 1)
    net = _tiny(alpha_output=1.0, action_low=-0.001, action_high=0.001)
    x = np.array([1.0, 2.0])
    _, outputs, _, r_hat = net.forward(x)
    a = net.act(x)
    assert abs(a[0]) == pytest.approx(0.001)
    net.learn(0.9, x, False)
    e_srv = (0.9 - r_hat[0]) * eps  # from z = mu + sigma eps, not from the clipped command
    np.testing.assert_allclose(net.theta[0], np.array([0.4, -0.6]) + e_srv * outputs[0], rtol=1e-12)


def test_shapes_of_the_peg_network_and_default_sizes() -> None:
    net = SRVBackpropNetwork(11, np.random.default_rng(0))
    shapes = {k: v.shape for k, v in net.parameters().items()}
    assert shapes == {"hidden_0": (30, 12), "hidden_1": (30, 31), "theta": (5, 31), "phi": (5, 31)}
    a = net.act(np.zeros(11))
    assert a.shape == (5,)
    net.learn(0.5, np.zeros(11), True)


def _run(net: SRVBackpropNetwork, steps: int, seed: int) -> list[float]:
    env = np.random.default_rng(seed)
    actions = []
    for _ in range(steps):
        x = env.uniform(-1.0, 1.0, 3)
        a = net.act(x)
        actions.extend(a.tolist())
        net.learn(float(max(0.0, 1.0 - abs(a[0] - x[0]))), x, False)
    return actions


def test_same_seed_same_run() -> None:
    one = SRVBackpropNetwork(3, np.random.default_rng(5), hidden=(4, 4), n_outputs=2)
    two = SRVBackpropNetwork(3, np.random.default_rng(5), hidden=(4, 4), n_outputs=2)
    assert _run(one, 50, 1) == _run(two, 50, 1)
    for k, v in one.parameters().items():
        np.testing.assert_array_equal(v, two.parameters()[k])


def test_state_dict_round_trip_and_structure_refusal() -> None:
    net = SRVBackpropNetwork(3, np.random.default_rng(5), hidden=(4, 4), n_outputs=2)
    _run(net, 30, 2)
    state = net.state_dict()
    other = SRVBackpropNetwork(3, np.random.default_rng(9), hidden=(4, 4), n_outputs=2)
    other.load_state_dict(state)
    x = np.array([0.1, 0.2, -0.3])
    np.testing.assert_array_equal(other.mean(x), net.mean(x))
    assert other.updates == 30
    state["arrays"]["theta"][0, 0] += 1.0  # a copy: the learner is untouched
    assert net.theta[0, 0] != state["arrays"]["theta"][0, 0]
    with pytest.raises(LearnerStateError):
        SRVBackpropNetwork(
            3, np.random.default_rng(9), hidden=(4, 4), n_outputs=2, bias=False
        ).load_state_dict(net.state_dict())


def test_learns_a_one_dimensional_mapping_from_evaluations() -> None:
    """r = max(0, 1 - |a - target(x)|): the mean must approach the target (it starts at 0).

    With alpha_hidden = 0 this fails (error ~0.3): the fit needs e_SRV back-propagated."""

    def target(x: float) -> float:
        return 0.6 * x - 0.2

    net = SRVBackpropNetwork(
        1,
        np.random.default_rng(3),
        hidden=(4,),
        n_outputs=1,
        alpha_hidden=0.5,
        alpha_output=0.2,
        beta=0.2,
        action_low=-1.0,
        action_high=1.0,
        init_scale=0.05,  # near-flat hidden units: without eq. (14) the output alone cannot fit
    )
    env = np.random.default_rng(103)
    grid = np.linspace(-1.0, 1.0, 21)

    def error() -> float:
        return float(np.mean([abs(net.mean(np.array([g]))[0] - target(g)) for g in grid]))

    assert error() > 0.25
    for _ in range(4000):
        x = np.array([env.uniform(-1.0, 1.0)])
        a = net.act(x)[0]
        net.learn(max(0.0, 1.0 - abs(a - target(x[0]))), x, True)
    assert error() < 0.06
    assert net.stats()["sigma_mean"] < 0.2  # the search narrowed as r_hat rose (eq. 1)


def test_bounded_means_follow_tanh_and_its_chain_rule() -> None:
    """mean_bound b: mu = b tanh(p / b); one step moves theta by alpha e_SRV (1 - (mu/b)^2) h and the
    hidden weights by the finite-difference gradient of e_SRV . mu (the option's documented rule)."""
    weights = np.random.default_rng(11)
    net = SRVBackpropNetwork(
        3,
        np.random.default_rng(SEED),
        hidden=(4,),
        n_outputs=2,
        init_scale=0.0,
        alpha_hidden=0.5,
        alpha_output=0.3,
        mean_bound=0.5,
    )
    net.hidden_weights[0][:] = weights.uniform(-1.0, 1.0, net.hidden_weights[0].shape)
    net.theta[:] = weights.uniform(-3.0, 3.0, net.theta.shape)  # |p| well beyond the bound
    net.phi[:] = 0.1
    x = np.array([0.3, -0.8, 0.5])
    inputs, _, mu, r_hat = net.forward(x)
    p = net.theta @ inputs[-1]
    np.testing.assert_allclose(mu, 0.5 * np.tanh(p / 0.5), rtol=1e-12)
    assert np.all(np.abs(mu) < 0.5)
    # the linear (paper) mean of the same weights is not bounded
    assert np.max(np.abs(p)) > 0.5
    eps = np.array(_normals(SEED, 2))
    e = (0.6 - r_hat) * eps * (1.0 - (mu / 0.5) ** 2)
    h = 1e-6
    w = net.hidden_weights[0]
    g = np.zeros_like(w)
    for idx in np.ndindex(w.shape):
        keep = w[idx]
        w[idx] = keep + h
        up = ((0.6 - r_hat) * eps) @ net.forward(x)[2]
        w[idx] = keep - h
        down = ((0.6 - r_hat) * eps) @ net.forward(x)[2]
        w[idx] = keep
        g[idx] = (up - down) / (2 * h)
    theta0, w0 = net.theta.copy(), w.copy()
    net.act(x)
    net.learn(0.6, x, False)
    np.testing.assert_allclose(net.theta - theta0, 0.3 * np.outer(e, inputs[-1]), rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(net.hidden_weights[0] - w0, 0.5 * g, rtol=1e-5, atol=1e-10)
    with pytest.raises(ValueError):
        SRVBackpropNetwork(3, np.random.default_rng(0), mean_bound=0.0)
