"""Barto, Sutton & Anderson's (1983) two-action ASE/ACE, checked on a hand-worked sequence.

Same noise convention as the SRV actor-critic: blocks of ``rng.standard_normal(4096)``.
"""

from __future__ import annotations

import numpy as np
import pytest

from learners.ase_ace import ASEACE
from learners.boxes import Boxes

SEED = 4242
TIGHT = {"rel": 1e-12, "abs": 1e-12}

X0 = np.array([0.5])  # box 0
X1 = np.array([1.5])  # box 1
X2 = np.array([2.5])  # box 2


def _noise(seed: int = SEED) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(4096)


def _learner(**kwargs: float) -> ASEACE:
    params = {
        "alpha": 10.0,
        "beta": 0.5,
        "delta": 0.9,
        "gamma": 0.95,
        "lambda_": 0.8,
        "noise_sigma": 0.01,
        "action_magnitude": 2.5,
    }
    params.update(kwargs)
    return ASEACE(Boxes([(0.0, 3.0)], [3]), np.random.default_rng(SEED), **params)


def test_three_step_hand_worked_sequence() -> None:
    noise = _noise()
    assert np.all(np.abs(noise[:2]) < 30.0)  # so that |0.01 eps| < 0.3 cannot flip y below
    ase = _learner()
    ase.w[:] = [0.3, -0.3, 0.0]
    ase.v[:] = [-0.2, -0.4, -0.3]

    # step 1: box 0, w + 0.01 eps > 0 -> y = +1, action = +2.5
    a = ase.act(X0)
    assert a.shape == (1,)
    assert a[0] == 2.5
    # e[0] = (1 - 0.9) * 1 = 0.1; x_bar[0] = 1 - 0.8 = 0.2
    assert ase.e.tolist() == pytest.approx([0.1, 0.0, 0.0], **TIGHT)
    assert ase.x_bar.tolist() == pytest.approx([0.2, 0.0, 0.0], **TIGHT)
    ase.learn(0.0, X1, False)
    # r_hat = r + gamma p(next) - p(prev) = 0 + 0.95 * -0.4 + 0.2 = -0.18
    # w[0] += 10 * -0.18 * 0.1 = -0.18 -> 0.12; v[0] += 0.5 * -0.18 * 0.2 = -0.018 -> -0.218
    assert ase.w.tolist() == pytest.approx([0.12, -0.3, 0.0], **TIGHT)
    assert ase.v.tolist() == pytest.approx([-0.218, -0.4, -0.3], **TIGHT)
    # decay: e[0] = 0.9 * 0.1 = 0.09; x_bar[0] = 0.8 * 0.2 = 0.16
    assert ase.e.tolist() == pytest.approx([0.09, 0.0, 0.0], **TIGHT)
    assert ase.x_bar.tolist() == pytest.approx([0.16, 0.0, 0.0], **TIGHT)

    # step 2: box 1, w = -0.3 -> y = -1, action = -2.5; then failure
    a = ase.act(X1)
    assert a[0] == -2.5
    assert ase.e.tolist() == pytest.approx([0.09, -0.1, 0.0], **TIGHT)
    assert ase.x_bar.tolist() == pytest.approx([0.16, 0.2, 0.0], **TIGHT)
    ase.learn(-1.0, X2, True)
    # p(next) = 0 on failure (not v[2] = -0.3): r_hat = -1 + 0 + 0.4 = -0.6
    # w[0] = 0.12 + 10 * -0.6 * 0.09 = -0.42; w[1] = -0.3 + 10 * -0.6 * -0.1 = 0.3
    # v[0] = -0.218 + 0.5 * -0.6 * 0.16 = -0.266; v[1] = -0.4 + 0.5 * -0.6 * 0.2 = -0.46
    assert ase.w.tolist() == pytest.approx([-0.42, 0.3, 0.0], **TIGHT)
    assert ase.v.tolist() == pytest.approx([-0.266, -0.46, -0.3], **TIGHT)
    assert ase.e.tolist() == [0.0, 0.0, 0.0]
    assert ase.x_bar.tolist() == [0.0, 0.0, 0.0]

    # step 3: box 2, w = 0 -> y = +1 iff 0.01 * eps2 >= 0
    y2 = 1.0 if noise[2] >= 0.0 else -1.0
    a = ase.act(X2)
    assert a[0] == 2.5 * y2
    ase.learn(0.0, X0, False)
    # r_hat = 0 + 0.95 * -0.266 - (-0.3) = -0.2527 + 0.3 = 0.0473
    # w[2] = 0 + 10 * 0.0473 * 0.1 y2 = 0.0473 y2; v[2] = -0.3 + 0.5 * 0.0473 * 0.2 = -0.29527
    assert ase.w.tolist() == pytest.approx([-0.42, 0.3, 0.0473 * y2], **TIGHT)
    assert ase.v.tolist() == pytest.approx([-0.266, -0.46, -0.29527], **TIGHT)


def test_noise_decides_when_weight_is_zero() -> None:
    noise = _noise()
    ase = _learner(noise_sigma=1.0, action_magnitude=1.0)
    ys = [float(ase.act(X0)[0]) for _ in range(50)]
    assert ys == [1.0 if g >= 0.0 else -1.0 for g in noise[:50]]
    assert 0 < ys.count(1.0) < 50  # the case really exercises both signs


def test_threshold_is_inclusive_at_zero() -> None:
    e0, e1 = _noise()[:2]
    ase = _learner(action_magnitude=1.0)
    ase.w[0] = -(0.01 * e0)  # w + 0.01 eps == 0 exactly -> y = +1
    assert ase.act(X0)[0] == 1.0
    ase.end_episode()
    ase.w[0] = -(0.01 * e1) - 1e-9  # just below zero -> y = -1
    assert ase.act(X0)[0] == -1.0


def test_noise_is_drawn_in_blocks_of_4096() -> None:
    twin = np.random.default_rng(SEED)
    first = twin.standard_normal(4096)
    between = twin.standard_normal(3)
    second = twin.standard_normal(4096)
    rng = np.random.default_rng(SEED)
    ase = ASEACE(Boxes([(0.0, 3.0)], [3]), rng, noise_sigma=1.0)
    ys = [float(ase.act(X0)[0])]
    # the first act took a whole block of 4096 from the shared generator, no more, no less
    assert np.array_equal(rng.standard_normal(3), between)
    ys += [float(ase.act(X0)[0]) for _ in range(4095 + 4)]
    expected = [1.0 if g >= 0.0 else -1.0 for g in np.concatenate([first, second[:4]])]
    assert ys == expected


def test_learn_without_act_is_a_no_op() -> None:
    ase = _learner()
    ase.v[:] = [-0.2, -0.4, 0.0]
    ase.learn(-1.0, X1, True)
    assert ase.v.tolist() == [-0.2, -0.4, 0.0]
    assert ase.w.tolist() == [0.0, 0.0, 0.0]


def test_interrupt_clears_traces_and_pending_transition() -> None:
    ase = _learner()
    ase.v[:] = [-0.2, -0.4, 0.0]
    ase.act(X0)
    ase.interrupt()
    assert ase.e.tolist() == [0.0, 0.0, 0.0]
    assert ase.x_bar.tolist() == [0.0, 0.0, 0.0]
    ase.learn(-1.0, X1, True)
    assert ase.v.tolist() == [-0.2, -0.4, 0.0]
    assert ase.w.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("gamma", [0.0, 1.0, 1.5])
def test_bad_gamma_raises(gamma: float) -> None:
    with pytest.raises(ValueError):
        _learner(gamma=gamma)


def test_act_sees_an_observation_array_updated_in_place() -> None:
    ase = _learner(action_magnitude=1.0)
    ase.w[:] = [-1.0, 0.0, 1.0]  # |0.01 eps| < 1: box 0 -> -1, box 2 -> +1
    x = np.array([0.5])
    assert ase.act(x)[0] == -1.0
    ase.learn(0.0, x, False)
    x[0] = 2.5  # the same buffer now holds a state in box 2
    assert ase.act(x)[0] == 1.0
