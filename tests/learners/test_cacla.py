"""The RBF network of seed 002 (eq. 3.1, Fig. 3.1) and CACLA (sections 2.3.7, 4.1.2, eq. 4.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learners.base import NOISE_BLOCK, LearnerStateError
from learners.cacla import CACLA, RBFNetwork

SEED = 20240603


def _normals(seed: int, n: int) -> list[float]:
    return np.random.default_rng(seed).standard_normal(NOISE_BLOCK)[:n].tolist()


def test_centres_lie_on_a_regular_grid_from_the_lower_bound() -> None:
    net = RBFNetwork([0.0, 0.0], [1.0, 0.5], 0.5, 1)
    expected = [[0.0, 0.0], [0.0, 0.5], [0.5, 0.0], [0.5, 0.5], [1.0, 0.0], [1.0, 0.5]]
    np.testing.assert_allclose(net.centres, expected)
    assert net.width == pytest.approx(1.42 * 0.5)  # thesis: 1.42 x spacing
    uneven = RBFNetwork([0.0], [1.0], 0.3, 1)
    np.testing.assert_allclose(uneven.centres[:, 0], [0.0, 0.3, 0.6, 0.9])


def test_features_follow_eq_3_1_as_printed_and_squared() -> None:
    theta = np.array([0.2, 0.1])
    centres = [(0.0, 0.0), (0.0, 0.5), (0.5, 0.0), (0.5, 0.5), (1.0, 0.0), (1.0, 0.5)]
    two_sigma_sq = 2.0 * 0.3**2
    dist = [math.hypot(0.2 - cx, 0.1 - cy) for cx, cy in centres]
    printed = [math.exp(-d / two_sigma_sq) for d in dist]  # exp(-||theta - c|| / (2 sigma^2))
    squared = [math.exp(-(d**2) / two_sigma_sq) for d in dist]
    plain = RBFNetwork([0.0, 0.0], [1.0, 0.5], 0.5, 1, width=0.3)
    np.testing.assert_allclose(plain.features(theta), printed, rtol=1e-12)
    sq = RBFNetwork([0.0, 0.0], [1.0, 0.5], 0.5, 1, width=0.3, squared_distance=True)
    np.testing.assert_allclose(sq.features(theta), squared, rtol=1e-12)
    norm = RBFNetwork([0.0, 0.0], [1.0, 0.5], 0.5, 1, width=0.3, normalize=True)
    np.testing.assert_allclose(norm.features(theta), np.array(printed) / sum(printed), rtol=1e-12)
    # printed form at a centre's neighbour: exp(-s / (2 (1.42 s)^2)), not scale-free
    fine = RBFNetwork([0.0], [0.02], 0.01, 1)
    assert fine.features(np.array([0.0]))[1] == pytest.approx(math.exp(-0.01 / (2 * 0.0142**2)))


def test_update_weights_of_section_3_3_1() -> None:
    net = RBFNetwork([0.0], [1.0], 0.5, 2, width=0.5)
    net.weights[1] = [0.1, 0.2, 0.3]
    phi = net.features(np.array([0.4]))
    y = 0.1 * phi[0] + 0.2 * phi[1] + 0.3 * phi[2]
    assert net(np.array([0.4]))[1] == pytest.approx(y)
    net.train(phi, 1, 1.0, 0.5)
    np.testing.assert_allclose(net.weights[1], [0.1, 0.2, 0.3] + 0.5 * (1.0 - y) * phi, rtol=1e-12)
    np.testing.assert_array_equal(net.weights[0], 0.0)


def _agent(**kwargs: float) -> CACLA:
    net = RBFNetwork([0.0], [1.0], 0.5, 2, width=0.5)
    agent = CACLA(net, np.random.default_rng(SEED), **kwargs)
    agent.critic[:] = [0.2, 0.4, 0.1]
    agent.actor[:] = [[0.3, -0.2, 0.5]]
    return agent


def _phi(s: float) -> np.ndarray:
    return np.array([math.exp(-abs(s - c) / 0.5) for c in (0.0, 0.5, 1.0)])  # eq. (3.1), sigma=0.5


def test_positive_td_error_updates_critic_and_moves_actor_towards_the_action() -> None:
    (eps,) = _normals(SEED, 1)
    agent = _agent(alpha=0.3, beta=0.2, gamma=0.9, sigma=0.1)
    s, s2 = 0.4, 0.9
    p, p2 = _phi(s), _phi(s2)
    v = 0.2 * p[0] + 0.4 * p[1] + 0.1 * p[2]
    v2 = 0.2 * p2[0] + 0.4 * p2[1] + 0.1 * p2[2]
    mean = 0.3 * p[0] - 0.2 * p[1] + 0.5 * p[2]
    a = agent.act(np.array([s]))
    assert a[0] == pytest.approx(mean + 0.1 * eps, rel=1e-12)
    delta = 1.0 + 0.9 * v2 - v  # eq. (4.2)
    assert delta > 0
    agent.learn(1.0, np.array([s2]), False)
    np.testing.assert_allclose(agent.critic, np.array([0.2, 0.4, 0.1]) + 0.2 * delta * p, rtol=1e-12)
    np.testing.assert_allclose(agent.actor[0], np.array([0.3, -0.2, 0.5]) + 0.3 * 0.1 * eps * p, rtol=1e-12)
    assert agent.stats()["delta"] == pytest.approx(delta)


def test_non_positive_td_error_leaves_the_actor_alone() -> None:
    agent = _agent(alpha=0.3, beta=0.2, gamma=0.9, sigma=0.1)
    p = _phi(0.4)
    v = 0.2 * p[0] + 0.4 * p[1] + 0.1 * p[2]
    agent.act(np.array([0.4]))
    agent.learn(0.0, np.array([0.9]), True)  # terminal: V(s') = 0, delta = 0 - v < 0
    np.testing.assert_allclose(agent.critic, np.array([0.2, 0.4, 0.1]) - 0.2 * v * p, rtol=1e-12)
    np.testing.assert_array_equal(agent.actor, [[0.3, -0.2, 0.5]])
    agent.critic[:] = 0.0  # delta = 0 exactly: still no actor update
    agent.act(np.array([0.4]))
    agent.learn(0.0, np.array([0.9]), True)
    np.testing.assert_array_equal(agent.actor, [[0.3, -0.2, 0.5]])
    assert agent.actor_updates == 0


def test_terminal_next_state_has_no_value_and_greedy_actions_are_not_learned_from() -> None:
    agent = _agent(alpha=0.3, beta=1.0, gamma=0.9, sigma=0.0)
    p = _phi(0.4)
    v = 0.2 * p[0] + 0.4 * p[1] + 0.1 * p[2]
    agent.act(np.array([0.4]))
    agent.learn(2.0, np.array([0.5]), True)
    assert agent.stats()["delta"] == pytest.approx(2.0 - v)  # gamma V(s') dropped
    np.testing.assert_array_equal(agent.actor, [[0.3, -0.2, 0.5]])  # a_t == A(s_t): not exploratory


def test_actions_are_clipped_and_the_actor_follows_the_clipped_action() -> None:
    (eps,) = _normals(SEED, 1)
    agent = _agent(alpha=1.0, beta=0.0, sigma=0.1, action_low=-0.01, action_high=0.01)
    p = _phi(0.4)
    mean = 0.3 * p[0] - 0.2 * p[1] + 0.5 * p[2]
    a = agent.act(np.array([0.4]))
    assert a[0] == pytest.approx(float(np.clip(mean + 0.1 * eps, -0.01, 0.01)))
    agent.learn(5.0, np.array([0.4]), True)
    np.testing.assert_allclose(agent.actor[0], np.array([0.3, -0.2, 0.5]) + (a[0] - mean) * p, rtol=1e-12)


def _run(agent: CACLA, steps: int, seed: int) -> list[float]:
    env = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        s = env.uniform(0.0, 1.0, 2)
        a = agent.act(s)
        out.extend(a.tolist())
        agent.learn(float(-abs(a[0] - s[0])), env.uniform(0.0, 1.0, 2), bool(env.uniform() < 0.1))
    return out


def _agent2(seed: int, **kwargs: float) -> CACLA:
    net = RBFNetwork([0.0, 0.0], [1.0, 1.0], 0.25, 3, **kwargs)
    return CACLA(net, np.random.default_rng(seed), sigma=0.3, sigma_decay=0.999, sigma_min=0.05)


def test_same_seed_same_run() -> None:
    one, two = _agent2(4), _agent2(4)
    assert _run(one, 60, 1) == _run(two, 60, 1)
    np.testing.assert_array_equal(one.actor, two.actor)
    np.testing.assert_array_equal(one.critic, two.critic)
    assert one.sigma == pytest.approx(0.3 * 0.999**60)


def test_state_dict_round_trip_and_structure_refusal() -> None:
    agent = _agent2(4)
    _run(agent, 40, 2)
    state = agent.state_dict()
    other = _agent2(8)
    other.load_state_dict(state)
    s = np.array([0.3, 0.7])
    np.testing.assert_array_equal(other.greedy(s), agent.greedy(s))
    assert other.value(s) == agent.value(s)
    assert other.sigma == agent.sigma and other.updates == 40
    with pytest.raises(LearnerStateError):
        _agent2(8, squared_distance=True).load_state_dict(state)  # same shapes, other features


def test_learns_a_continuous_bandit() -> None:
    """Each step is its own episode, r = 1 - |a - target(s)|: A(s) must approach the target."""

    def target(s: float) -> float:
        return 0.2 + 0.6 * s

    net = RBFNetwork([0.0], [1.0], 0.1, 2, normalize=True)
    agent = CACLA(
        net, np.random.default_rng(1), alpha=0.3, beta=0.3, sigma=0.2, action_low=-1.0, action_high=1.5
    )
    env = np.random.default_rng(51)
    grid = np.linspace(0.0, 1.0, 21)

    def error() -> float:
        return float(np.mean([abs(agent.greedy(np.array([g]))[0] - target(g)) for g in grid]))

    assert error() == pytest.approx(0.5)
    for _ in range(3000):
        s = np.array([env.uniform()])
        a = agent.act(s)[0]
        agent.learn(1.0 - abs(a - target(s[0])), s, True)
    assert error() < 0.08


def test_actor_rate_decays_to_its_floor_and_is_checkpointed() -> None:
    net = RBFNetwork([0.0, 0.0], [1.0, 1.0], 0.25, 3)
    agent = CACLA(net, np.random.default_rng(4), alpha=0.5, alpha_decay=0.9, alpha_min=0.2, sigma=0.3)
    _run(agent, 5, 1)
    assert agent.alpha == pytest.approx(0.5 * 0.9**5)
    assert agent.stats()["alpha"] == agent.alpha
    _run(agent, 20, 2)
    assert agent.alpha == 0.2  # the floor
    assert agent.hyperparameters()["alpha"] == 0.5  # the schedule's start, not the current rate
    other = CACLA(RBFNetwork([0.0, 0.0], [1.0, 1.0], 0.25, 3), np.random.default_rng(8), alpha=0.5)
    other.load_state_dict(agent.state_dict())
    assert other.alpha == 0.2
    assert _agent2(4).alpha_decay == 1.0  # constant by default
    for bad in ({"alpha_decay": 0.0}, {"alpha_decay": 1.5}, {"alpha_min": -0.1}):
        with pytest.raises(ValueError, match="actor rate"):
            CACLA(RBFNetwork([0.0], [1.0], 0.5, 2), np.random.default_rng(0), **bad)
