"""The seed-001 neurofuzzy network (Fig. 3): memberships, rules, CoS, gradient, supervised training.

Default centres: slip (0, 5, 15, 35, 80) mm/s, force (0, 500, 1200, 2500) mN, output
(-1.5, 0, 0.7, 1.5, 2.7, 3.9, 4.5, 5.0) V. Rule index = 4 * slip_term + force_term.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from learners.fuzzy import (
    OUTPUT_CENTRES,
    NeurofuzzyNetwork,
    delta_rule_step,
    memberships,
    rule_grid,
    rule_table,
    train_supervised,
)

TIGHT = {"rel": 1e-12, "abs": 1e-12}
SLIP = (0.0, 5.0, 15.0, 35.0, 80.0)
FORCE = (0.0, 500.0, 1200.0, 2500.0)
Z, NVS, VS, S, M, L, VL, VVL = 1, 0, 2, 3, 4, 5, 6, 7  # output term columns
C = np.array(OUTPUT_CENTRES)


@pytest.mark.parametrize(
    ("x", "expected"),
    [
        (0.0, [1, 0, 0, 0, 0]),  # at the first centre
        (-3.0, [1, 0, 0, 0, 0]),  # left shoulder stays 1
        (5.0, [0, 1, 0, 0, 0]),  # VS peaks at its centre ...
        (15.0, [0, 0, 1, 0, 0]),  # ... and reaches 0 at the neighbouring centres
        (10.0, [0, 0.5, 0.5, 0, 0]),  # midpoint of 5..15
        (25.0, [0, 0, 0.5, 0.5, 0]),  # midpoint of 15..35
        (45.0, [0, 0, 0, 35 / 45, 10 / 45]),  # 10 mm/s into the 45 mm/s wide M-L interval
        (80.0, [0, 0, 0, 0, 1]),
        (120.0, [0, 0, 0, 0, 1]),  # right shoulder stays 1
    ],
)
def test_slip_memberships_by_hand(x: float, expected: list[float]) -> None:
    assert memberships(x, SLIP).tolist() == pytest.approx(expected, **TIGHT)
    assert NeurofuzzyNetwork().slip_memberships(x).tolist() == pytest.approx(expected, **TIGHT)


@pytest.mark.parametrize(
    ("x", "expected"),
    [
        (-10.0, [1, 0, 0, 0]),
        (250.0, [0.5, 0.5, 0, 0]),
        (850.0, [0, 0.5, 0.5, 0]),
        (1200.0, [0, 0, 1, 0]),
        (1850.0, [0, 0, 0.5, 0.5]),
        (1525.0, [0, 0, 0.75, 0.25]),
        (3000.0, [0, 0, 0, 1]),
    ],
)
def test_force_memberships_by_hand(x: float, expected: list[float]) -> None:
    assert NeurofuzzyNetwork().force_memberships(x).tolist() == pytest.approx(expected, **TIGHT)


def test_bad_centres_and_nan_are_refused() -> None:
    with pytest.raises(ValueError, match="strictly increasing"):
        NeurofuzzyNetwork(slip_centres=(0.0, 10.0, 10.0, 20.0, 30.0))
    with pytest.raises(ValueError, match="strictly increasing"):
        memberships(1.0, (3.0, 2.0))
    with pytest.raises(ValueError, match="NaN"):
        NeurofuzzyNetwork().rule_activations(math.nan, 100.0)
    with pytest.raises(ValueError, match="shape"):
        NeurofuzzyNetwork(weights=np.zeros((20, 7)))


def test_rule_activations_by_hand() -> None:
    net = NeurofuzzyNetwork()
    # slip 10: VS 0.5, S 0.5; force 850: S 0.5, M 0.5 -> rules 4*1+1, 4*1+2, 4*2+1, 4*2+2
    mu = net.rule_activations(10.0, 850.0)
    expected = np.zeros(20)
    expected[[5, 6, 9, 10]] = 0.25
    assert mu.tolist() == pytest.approx(expected.tolist(), **TIGHT)
    # slip 45: M 7/9, L 2/9; force 250: Z 0.5, S 0.5 -> rules 12, 13, 16, 17
    mu = net.rule_activations(45.0, 250.0)
    expected = np.zeros(20)
    expected[[12, 13]] = 7 / 18
    expected[[16, 17]] = 1 / 9
    assert mu.tolist() == pytest.approx(expected.tolist(), **TIGHT)
    # beyond both ends: only rule 19 (slip L, force L)
    mu = net.rule_activations(500.0, 9999.0)
    assert mu.tolist() == [0.0] * 19 + [1.0]
    # product of a partition of unity with a partition of unity: they sum to 1
    rng = np.random.default_rng(3)
    for slip, force in zip(rng.uniform(-5, 90, 50), rng.uniform(-50, 2600, 50), strict=True):
        assert net.rule_activations(slip, force).sum() == pytest.approx(1.0, **TIGHT)


def _two_rule_net(**kwargs: float) -> NeurofuzzyNetwork:
    """At slip 7.5, force 0 only rules 4 (VS, Z; mu 0.75) and 8 (S, Z; mu 0.25) fire."""
    w = np.zeros((20, 8))
    w[4, M] = 0.6
    w[4, Z] = 0.2
    w[8, VVL] = 1.0
    return NeurofuzzyNetwork(weights=w, **kwargs)


def test_centre_of_sums_two_rules_by_hand() -> None:
    net = _two_rule_net()
    mu = net.rule_activations(7.5, 0.0)
    assert mu[4] == pytest.approx(0.75, **TIGHT)
    assert mu[8] == pytest.approx(0.25, **TIGHT)
    # g_Z = 0.75*0.2 = 0.15, g_M = 0.75*0.6 = 0.45, g_VVL = 0.25*1.0 = 0.25
    # y = (0.15*0 + 0.45*2.7 + 0.25*5) / (0.15 + 0.45 + 0.25) = 2.465 / 0.85 = 2.9
    assert net.forward(7.5, 0.0) == pytest.approx(2.9, **TIGHT)
    # Equal areas cancel: another width gives the same output.
    assert _two_rule_net(output_width=0.3).forward(7.5, 0.0) == pytest.approx(2.9, **TIGHT)
    # The explicit CoS formula with areas A_j = width / 2.
    _, y, den = net.evaluate(7.5, 0.0)
    assert den == pytest.approx(0.85 * 0.6, **TIGHT)
    assert y == pytest.approx(2.9, **TIGHT)


def test_denominator_zero_gives_default() -> None:
    assert NeurofuzzyNetwork(weights=np.zeros((20, 8))).forward(30.0, 700.0) == 0.0
    net = NeurofuzzyNetwork(weights=np.zeros((20, 8)), default_output=1.25)
    assert net.forward(30.0, 700.0) == 1.25
    assert not net.gradient(30.0, 700.0).any()
    # Weights only on rules that do not fire here: still the default.
    net.w[0, VVL] = 1.0  # rule 0 (slip Z, force Z) is silent at slip 30, force 700
    assert net.forward(30.0, 700.0) == 1.25
    assert net.forward(0.0, 0.0) == pytest.approx(5.0, **TIGHT)


def test_gradient_by_hand_and_by_finite_differences() -> None:
    net = _two_rule_net()
    grad = net.gradient(7.5, 0.0)
    # dy/dw_ij = mu_i A_j (c_j - y) / den, den = A * 0.85
    assert grad[4, M] == pytest.approx(0.75 * (2.7 - 2.9) / 0.85, **TIGHT)
    assert grad[8, NVS] == pytest.approx(0.25 * (-1.5 - 2.9) / 0.85, **TIGHT)
    assert not np.delete(grad, [4, 8], axis=0).any()

    rng = np.random.default_rng(11)
    net = NeurofuzzyNetwork(weights=rng.uniform(0.1, 0.9, (20, 8)))
    for slip, force in [(7.5, 0.0), (22.0, 900.0), (50.0, 1700.0), (3.0, 2400.0)]:
        grad = net.gradient(slip, force)
        fd = np.zeros_like(grad)
        h = 1e-6
        for i in range(20):
            for j in range(8):
                keep = net.w[i, j]
                net.w[i, j] = keep + h
                up = net.forward(slip, force)
                net.w[i, j] = keep - h
                down = net.forward(slip, force)
                net.w[i, j] = keep
                fd[i, j] = (up - down) / (2 * h)
        assert np.abs(grad - fd).max() < 1e-8
        assert np.abs(grad).max() > 0.01


def test_weights_property_is_a_clipping_view() -> None:
    net = NeurofuzzyNetwork(initial_weight=0.5)
    assert net.weights is net.w
    net.weights = np.full((20, 8), 1.7)
    assert (net.w == 1.0).all()
    assert (NeurofuzzyNetwork(weights=np.full((20, 8), -0.2)).w == 0.0).all()


def test_delta_rule_with_momentum_by_hand() -> None:
    net = _two_rule_net()
    w0 = net.w.copy()
    mu = np.zeros(20)
    mu[4], mu[8] = 0.75, 0.25
    dw = np.zeros((20, 8))
    # step 1: y = 2.9, d = 3.9, err = 1; dw1 = 0.5 * 1 * mu_i (c_j - 2.9) / 0.85
    err = delta_rule_step(net, 7.5, 0.0, 3.9, dw, lr=0.5, momentum=0.5)
    assert err == pytest.approx(1.0, **TIGHT)
    dw1 = 0.5 * 1.0 * np.outer(mu, (C - 2.9) / 0.85)
    np.testing.assert_allclose(dw, dw1, rtol=1e-12, atol=1e-12)  # the increment, unclipped
    w1 = np.clip(w0 + dw1, 0.0, 1.0)
    np.testing.assert_allclose(net.w, w1, rtol=1e-12, atol=1e-12)
    # e.g. w[4, M] = 0.6 + 0.5 * 0.75 * (2.7 - 2.9) / 0.85; w[4, Z] clips at 0
    assert net.w[4, M] == pytest.approx(0.6 - 0.075 / 0.85, **TIGHT)
    assert net.w[4, Z] == 0.0
    # step 2: dw2 = 0.5 * (d - y1) * grad(w1) + 0.5 * dw1
    g1 = mu @ w1
    y1 = float(g1 @ C / g1.sum())
    dw2 = 0.5 * (3.9 - y1) * np.outer(mu, (C - y1) / g1.sum()) + 0.5 * dw1
    err = delta_rule_step(net, 7.5, 0.0, 3.9, dw, lr=0.5, momentum=0.5)
    assert err == pytest.approx(3.9 - y1, **TIGHT)
    np.testing.assert_allclose(net.w, np.clip(w1 + dw2, 0.0, 1.0), rtol=1e-12, atol=1e-12)


def test_one_epoch_on_one_sample_is_one_step_and_criterion_is_normalised() -> None:
    net = _two_rule_net()
    twin = _two_rule_net()
    result = train_supervised(net, np.array([[7.5, 0.0]]), np.array([3.9]), max_epochs=1, shuffle=False)
    delta_rule_step(twin, 7.5, 0.0, 3.9, np.zeros((20, 8)), 0.5, 0.5)
    assert net.w.tolist() == twin.w.tolist()
    assert result.epochs == 1
    assert not result.converged
    # mean((d - y)^2) / 6.5^2 with the one error of 1 V
    assert result.mse_history == pytest.approx([1.0 / 6.5**2], **TIGHT)


def _hidden_mapping(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    hidden_w = np.zeros((20, 8))
    for i in range(20):  # each rule strongly for one output term, weakly for the next
        hidden_w[i, (3 * i) % 8] = 1.0
        hidden_w[i, (3 * i + 1) % 8] = 0.3
    hidden = NeurofuzzyNetwork(weights=hidden_w)
    rng = np.random.default_rng(seed)
    inputs = np.column_stack([rng.uniform(0.0, 80.0, n), rng.uniform(0.0, 2500.0, n)])
    return inputs, np.array([hidden.forward(s, f) for s, f in inputs])


def _criterion(net: NeurofuzzyNetwork, inputs: np.ndarray, targets: np.ndarray) -> float:
    y = np.array([net.forward(s, f) for s, f in inputs])
    return float(np.mean((targets - y) ** 2) / 6.5**2)


def test_supervised_training_learns_a_hidden_mapping() -> None:
    inputs, targets = _hidden_mapping(600, seed=5)
    net = NeurofuzzyNetwork(rng=np.random.default_rng(9))
    before = _criterion(net, inputs, targets)
    assert before > 0.01  # five times the stopping criterion
    result = train_supervised(net, inputs, targets, rng=np.random.default_rng(1), max_epochs=200)
    assert result.converged
    assert not result.stopped
    assert result.epochs == len(result.mse_history)
    assert result.mse_history[-1] < 0.002
    assert all(h >= 0.002 for h in result.mse_history[:-1])
    assert _criterion(net, inputs, targets) < 0.002
    assert ((net.w >= 0.0) & (net.w <= 1.0)).all()


def test_training_stops_on_request_and_at_max_epochs() -> None:
    inputs, targets = _hidden_mapping(50, seed=6)
    calls = []

    def should_stop() -> bool:
        calls.append(1)
        return len(calls) > 2

    net = NeurofuzzyNetwork(rng=np.random.default_rng(2))
    result = train_supervised(
        net, inputs, targets, stop_mse=0.0, rng=np.random.default_rng(0), should_stop=should_stop
    )
    assert result.stopped
    assert result.epochs == 2
    assert not result.converged
    result = train_supervised(net, inputs, targets, stop_mse=0.0, max_epochs=3, shuffle=False)
    assert (result.epochs, result.converged, result.stopped) == (3, False, False)
    with pytest.raises(ValueError, match="shape"):
        train_supervised(net, inputs[:, :1], targets)


def test_rule_table_and_grid() -> None:
    w = np.zeros((20, 8))
    w[17, VL] = 0.8
    w[17, L] = 0.2
    w[17, M] = 0.04  # below the 0.05 threshold
    w[0, NVS] = 0.05  # exactly at the threshold: shown
    net = NeurofuzzyNetwork(weights=w)
    lines = rule_table(net)
    assert len(lines) == 20
    assert lines[17] == "R18: if slip is L and force is S then voltage is VL (0.80), L (0.20)"
    assert lines[0] == "R1: if slip is Z and force is Z then voltage is NVS (0.05)"
    assert lines[1] == "R2: if slip is Z and force is S then voltage is nothing"
    assert rule_table(net, threshold=0.5)[17].endswith("then voltage is VL (0.80)")

    grid = rule_grid(net).splitlines()
    assert [c.strip() for c in grid[0].split("|")] == ["slip\\force", "Z", "S", "M", "L"]
    rows = {line.split("|")[0].strip(): [c.strip() for c in line.split("|")[1:]] for line in grid[2:]}
    assert list(rows) == ["Z", "VS", "S", "M", "L"]
    assert rows["L"] == ["-", "VL 0.80 L 0.20", "-", "-"]
    assert rows["Z"][0] == "NVS 0.05"


def test_fuzzy_grid_rules_are_the_product_grid_row_major() -> None:
    from learners.fuzzy import FuzzyGrid

    grid = FuzzyGrid([(0.0, 1.0, 2.0), (0.0, 10.0)], (-1.0, 1.0), output_width=0.5, initial_weight=0.0)
    assert grid.n_rules == 6
    mu = grid.rule_activations([0.5, 7.5])  # input 0: 0.5/0.5 on terms 0/1; input 1: 0.25/0.75
    np.testing.assert_allclose(mu, [0.125, 0.375, 0.125, 0.375, 0.0, 0.0])
    assert mu.sum() == pytest.approx(1.0)
    grid.w[:, 1] = 1.0  # every rule says +1
    grid.w[1, 0] = 1.0  # rule 1 (term 0, term 1) also says -1
    _, y, den = grid.evaluate_vector(np.array([0.5, 7.5]))
    # g = mu @ w: output -1 gets 0.375, output +1 gets 1.0; equal areas: weighted mean of centres
    assert y == pytest.approx((0.375 * -1.0 + 1.0 * 1.0) / 1.375)
    assert den > 0
