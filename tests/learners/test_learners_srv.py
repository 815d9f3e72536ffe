"""Gullapalli's SRV unit, seed 000 eqs. (1)-(3), checked on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from learners.srv import SRVUnit

SEED = 20240601


def _first_normals(seed: int, n: int) -> list[float]:
    """The first n standard normals that SRVUnit (one draw per act) will see from default_rng(seed)."""
    twin = np.random.default_rng(seed)
    return [float(twin.standard_normal()) for _ in range(n)]


def _unit(**kwargs: float) -> SRVUnit:
    return SRVUnit(2, np.random.default_rng(SEED), **kwargs)


def test_act_computes_mu_sigma_and_z_of_eq_1() -> None:
    (eps,) = _first_normals(SEED, 1)
    unit = _unit(alpha=0.3, beta=0.4)
    unit.theta[:] = [0.5, 0.25]
    unit.phi[:] = [0.2, 0.1]
    z = unit.act(np.array([1.0, 2.0]))
    # mu = 0.5*1 + 0.25*2 = 1.0; r_hat = 0.2*1 + 0.1*2 = 0.4; sigma = max(0, 1 - 0.4) = 0.6
    assert z.shape == (1,)
    assert z[0] == pytest.approx(1.0 + 0.6 * eps, rel=1e-12, abs=1e-12)


def test_learn_applies_eqs_2_and_3() -> None:
    (eps,) = _first_normals(SEED, 1)
    unit = _unit(alpha=0.3, beta=0.4)
    unit.theta[:] = [0.5, 0.25]
    unit.phi[:] = [0.2, 0.1]
    x = np.array([1.0, 2.0])
    unit.act(x)
    unit.learn(0.9, x, False)
    # r - r_hat = 0.9 - 0.4 = 0.5; (z - mu)/sigma = eps
    # eq. (2): theta += 0.3 * 0.5 * eps * [1, 2] = [0.15 eps, 0.3 eps]
    assert unit.theta[0] == pytest.approx(0.5 + 0.15 * eps, rel=1e-12, abs=1e-12)
    assert unit.theta[1] == pytest.approx(0.25 + 0.3 * eps, rel=1e-12, abs=1e-12)
    # eq. (3): phi += 0.4 * 0.5 * [1, 2] = [0.2, 0.4]
    assert unit.phi[0] == pytest.approx(0.4, rel=1e-12)
    assert unit.phi[1] == pytest.approx(0.5, rel=1e-12)


def test_learn_with_evaluation_below_prediction_moves_mean_against_perturbation() -> None:
    (eps,) = _first_normals(SEED, 1)
    unit = SRVUnit(1, np.random.default_rng(SEED), alpha=0.5, beta=0.25)
    unit.theta[:] = [-0.4]
    unit.phi[:] = [0.2]
    x = np.array([2.0])
    z = unit.act(x)[0]
    # mu = -0.4*2 = -0.8; r_hat = 0.2*2 = 0.4; sigma = 0.6; z = -0.8 + 0.6 eps
    assert z == pytest.approx(-0.8 + 0.6 * eps, rel=1e-12, abs=1e-12)
    unit.learn(0.1, x, False)
    # r - r_hat = 0.1 - 0.4 = -0.3; eq. (2): theta += 0.5 * -0.3 * eps * 2 = -0.3 eps
    # eq. (3): phi += 0.25 * -0.3 * 2 = -0.15
    assert unit.theta[0] == pytest.approx(-0.4 - 0.3 * eps, rel=1e-12, abs=1e-12)
    assert unit.phi[0] == pytest.approx(0.05, rel=1e-12)


def test_r_max_sets_where_sigma_reaches_zero() -> None:
    (eps,) = _first_normals(SEED, 1)
    unit = _unit(alpha=0.3, beta=0.4, r_max=2.0)
    unit.theta[:] = [0.5, 0.25]
    unit.phi[:] = [0.2, 0.1]
    z = unit.act(np.array([1.0, 2.0]))[0]
    # sigma = max(0, 2 - 0.4) = 1.6
    assert z == pytest.approx(1.0 + 1.6 * eps, rel=1e-12, abs=1e-12)


def test_successive_acts_use_successive_draws() -> None:
    e0, e1 = _first_normals(SEED, 2)
    unit = SRVUnit(1, np.random.default_rng(SEED))
    x = np.array([1.0])
    # theta = phi = 0: mu = 0, sigma = 1, z = eps
    assert unit.act(x)[0] == pytest.approx(e0, rel=1e-15)
    unit.end_episode()
    assert unit.act(x)[0] == pytest.approx(e1, rel=1e-15)


@pytest.mark.parametrize("phi", [[0.5, 0.25], [0.7, 0.2]])  # phi.x = 1.0 exactly, and 1.1
def test_no_search_when_predicted_evaluation_reaches_one(phi: list[float]) -> None:
    unit = _unit(alpha=0.3, beta=0.4)
    unit.theta[:] = [0.5, 0.25]
    unit.phi[:] = phi
    x = np.array([1.0, 2.0])
    z = unit.act(x)[0]
    assert z == 1.0  # sigma = 0: z == mu = 1.0 exactly
    r_hat = phi[0] * 1.0 + phi[1] * 2.0
    unit.learn(0.3, x, False)
    assert unit.theta.tolist() == [0.5, 0.25]  # nothing was tried, nothing to credit
    # eq. (3) still applies: phi += 0.4 * (0.3 - r_hat) * [1, 2]
    assert unit.phi[0] == pytest.approx(phi[0] + 0.4 * (0.3 - r_hat), rel=1e-12)
    assert unit.phi[1] == pytest.approx(phi[1] + 0.8 * (0.3 - r_hat), rel=1e-12)
    assert np.all(np.isfinite(unit.theta))


def test_learn_without_act_is_a_no_op() -> None:
    unit = _unit()
    unit.theta[:] = [0.5, 0.25]
    unit.phi[:] = [0.2, 0.1]
    unit.learn(1.0, np.array([1.0, 1.0]), False)
    assert unit.theta.tolist() == [0.5, 0.25]
    assert unit.phi.tolist() == [0.2, 0.1]


def test_learn_uses_each_pending_action_once() -> None:
    unit = _unit(alpha=0.3, beta=0.4)
    x = np.array([1.0, 0.0])
    unit.act(x)
    unit.learn(0.5, x, False)
    theta, phi = unit.theta.copy(), unit.phi.copy()
    unit.learn(0.5, x, False)  # no act in between
    assert np.array_equal(unit.theta, theta)
    assert np.array_equal(unit.phi, phi)


def test_interrupt_drops_the_pending_action() -> None:
    unit = _unit(alpha=0.3, beta=0.4)
    x = np.array([1.0, 2.0])
    unit.act(x)
    unit.interrupt()
    unit.learn(1.0, x, False)
    assert unit.theta.tolist() == [0.0, 0.0]
    assert unit.phi.tolist() == [0.0, 0.0]


def test_bandit_learns_the_best_output() -> None:
    # r = max(0, 1 - |z - 0.3|) for the constant input x = [1]: the best mean output is 0.3.
    unit = SRVUnit(1, np.random.default_rng(12345), alpha=0.1, beta=0.1)
    x = np.array([1.0])
    for _ in range(3000):
        z = float(unit.act(x)[0])
        unit.learn(max(0.0, 1.0 - abs(z - 0.3)), x, False)
    assert unit.theta[0] == pytest.approx(0.3, abs=0.1)
    # and the predicted evaluation approaches the best one, so the search has narrowed
    assert unit.phi[0] > 0.8
