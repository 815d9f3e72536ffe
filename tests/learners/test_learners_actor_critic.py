"""SRV over boxes in an actor-critic (seed 000 eqs. 17, 19-23), checked on hand-worked sequences.

The learner draws its Gaussian noise in blocks of 4096 (``rng.standard_normal(4096)`` on the first
act; the k-th act uses element k), so a twin Generator with the same seed gives the eps of each act.
Order of operations: act() adds (1 - lambda) eps to actor_trace[j] (only if sigma > 0) and
(1 - lambda_c) to critic_trace[j]; learn() updates the weights with those traces, then decays them
(or zeroes them on failure).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from learners.actor_critic import SRVBoxesActorCritic
from learners.boxes import Boxes

SEED = 777
TIGHT = {"rel": 1e-12, "abs": 1e-12}

X0 = np.array([0.5])  # box 0
X1 = np.array([1.5])  # box 1
X2 = np.array([2.5])  # box 2


def _noise(seed: int = SEED) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(4096)


def _learner(**kwargs: float) -> SRVBoxesActorCritic:
    params = {
        "alpha": 0.5,
        "beta": 0.2,
        "gamma": 0.9,
        "lambda_actor": 0.6,
        "lambda_critic": 0.7,
        "sigma_scale": 2.0,
    }
    params.update(kwargs)
    return SRVBoxesActorCritic(Boxes([(0.0, 3.0)], [3]), np.random.default_rng(SEED), **params)


def test_three_step_hand_worked_sequence() -> None:
    e0, e1, _e2 = _noise()[:3]
    ac = _learner()
    ac.critic[:] = [-0.5, -0.25, 0.4]  # box 2: q > 0, so no search there
    ac.theta[:] = [0.1, -0.2, 0.3]

    # --- step 1: act in box 0 --------------------------------------------------------------
    z = ac.act(X0)
    # q = -0.5 -> sigma = 2 * max(0, 0.5) = 1.0; z = 0.1 + 1.0 * e0
    assert z.shape == (1,)
    assert z[0] == pytest.approx(0.1 + 1.0 * e0, **TIGHT)
    assert ac.stats()["sigma"] == pytest.approx(1.0, **TIGHT)
    assert ac.stats()["box"] == 0.0
    # eq. (23) increment: T[0] = (1 - 0.6) * e0; critic trace x_bar[0] = 1 - 0.7
    assert ac.actor_trace.tolist() == pytest.approx([0.4 * e0, 0.0, 0.0], **TIGHT)
    assert ac.critic_trace.tolist() == pytest.approx([0.3, 0.0, 0.0], **TIGHT)

    # r = 0, next state in box 1 (q = -0.25)
    ac.learn(0.0, X1, False)
    # eq. (21): err = r + gamma q(next) - q(prev) = 0 + 0.9 * -0.25 + 0.5 = 0.275
    # eq. (22): theta[0] += 0.5 * 0.275 * 0.4 e0 = 0.055 e0
    # critic[0] += 0.2 * 0.275 * 0.3 = 0.0165
    assert ac.theta.tolist() == pytest.approx([0.1 + 0.055 * e0, -0.2, 0.3], **TIGHT)
    assert ac.critic.tolist() == pytest.approx([-0.4835, -0.25, 0.4], **TIGHT)
    # decay: T[0] = 0.6 * 0.4 e0 = 0.24 e0; x_bar[0] = 0.7 * 0.3 = 0.21
    assert ac.actor_trace.tolist() == pytest.approx([0.24 * e0, 0.0, 0.0], **TIGHT)
    assert ac.critic_trace.tolist() == pytest.approx([0.21, 0.0, 0.0], **TIGHT)

    # --- step 2: act in box 1, then the ball fails -----------------------------------------
    z = ac.act(X1)
    # q = -0.25 -> sigma = 0.5; z = -0.2 + 0.5 e1
    assert z[0] == pytest.approx(-0.2 + 0.5 * e1, **TIGHT)
    assert ac.actor_trace.tolist() == pytest.approx([0.24 * e0, 0.4 * e1, 0.0], **TIGHT)
    assert ac.critic_trace.tolist() == pytest.approx([0.21, 0.3, 0.0], **TIGHT)
    ac.learn(-1.0, X2, True)
    # q(next) = 0 on failure (not critic[2] = 0.4): err = -1 + 0 + 0.25 = -0.75
    # theta[0] = 0.1 + 0.055 e0 + 0.5 * -0.75 * 0.24 e0 = 0.1 - 0.035 e0
    # theta[1] = -0.2 + 0.5 * -0.75 * 0.4 e1 = -0.2 - 0.15 e1
    # critic[0] = -0.4835 + 0.2 * -0.75 * 0.21 = -0.515; critic[1] = -0.25 + 0.2 * -0.75 * 0.3 = -0.295
    assert ac.theta.tolist() == pytest.approx([0.1 - 0.035 * e0, -0.2 - 0.15 * e1, 0.3], **TIGHT)
    assert ac.critic.tolist() == pytest.approx([-0.515, -0.295, 0.4], **TIGHT)
    # traces are zeroed after a failure
    assert ac.actor_trace.tolist() == [0.0, 0.0, 0.0]
    assert ac.critic_trace.tolist() == [0.0, 0.0, 0.0]

    # --- step 3: act in box 2, where q = 0.4 -> sigma = 2 * max(0, -0.4) = 0 ------------------
    theta_before = ac.theta.copy()
    z = ac.act(X2)
    assert z[0] == 0.3  # z == mu exactly
    assert ac.stats()["sigma"] == 0.0
    assert ac.actor_trace.tolist() == [0.0, 0.0, 0.0]  # no actor-trace increment when sigma == 0
    assert ac.critic_trace.tolist() == pytest.approx([0.0, 0.0, 0.3], **TIGHT)
    ac.learn(0.0, X0, False)
    # err = 0 + 0.9 * -0.515 - 0.4 = -0.8635; theta unchanged (its trace is zero)
    # critic[2] = 0.4 + 0.2 * -0.8635 * 0.3 = 0.4 - 0.05181 = 0.34819
    assert np.array_equal(ac.theta, theta_before)
    assert ac.critic.tolist() == pytest.approx([-0.515, -0.295, 0.34819], **TIGHT)
    assert ac.updates == 3


def test_traces_accumulate_in_a_revisited_box() -> None:
    e0, e1 = _noise()[:2]
    ac = _learner()
    ac.critic[:] = [-0.5, 0.0, 0.0]
    ac.act(X0)
    ac.learn(0.0, X0, False)  # err = 0.9 * -0.5 + 0.5 = 0.05
    # theta[0] = 0.5 * 0.05 * 0.4 e0 = 0.01 e0; critic[0] = -0.5 + 0.2 * 0.05 * 0.3 = -0.497
    assert ac.theta[0] == pytest.approx(0.01 * e0, **TIGHT)
    assert ac.critic[0] == pytest.approx(-0.497, **TIGHT)
    z = ac.act(X0)
    # sigma = 2 * 0.497 = 0.994; z = 0.01 e0 + 0.994 e1
    assert z[0] == pytest.approx(0.01 * e0 + 0.994 * e1, **TIGHT)
    # eq. (23): T = 0.6 * (0.4 e0) + 0.4 e1 ; x_bar = 0.7 * 0.3 + 0.3 = 0.51
    assert ac.actor_trace[0] == pytest.approx(0.24 * e0 + 0.4 * e1, **TIGHT)
    assert ac.critic_trace[0] == pytest.approx(0.51, **TIGHT)


def test_sigma_is_clipped_to_sigma_max() -> None:
    (e0,) = _noise()[:1]
    ac = _learner(sigma_scale=1.0, sigma_max=2.0)
    ac.critic[:] = [-5.0, 0.0, 0.0]
    ac.theta[:] = [0.25, 0.0, 0.0]
    z = ac.act(X0)
    # sigma = min(1 * 5, 2) = 2
    assert z[0] == pytest.approx(0.25 + 2.0 * e0, **TIGHT)
    assert ac.stats()["sigma"] == 2.0
    assert ac.actor_trace[0] == pytest.approx(0.4 * e0, **TIGHT)


def test_sigma_min_floor_gives_search_and_an_actor_trace_where_q_is_zero() -> None:
    (e0,) = _noise()[:1]
    ac = _learner(sigma_min=0.3)
    ac.theta[:] = [0.0, 0.0, -0.5]
    z = ac.act(X2)
    # q = 0 -> sigma = max(2 * 0, 0.3) = 0.3
    assert z[0] == pytest.approx(-0.5 + 0.3 * e0, **TIGHT)
    assert ac.actor_trace[2] == pytest.approx(0.4 * e0, **TIGHT)


def test_positive_critic_value_gives_no_search() -> None:
    ac = _learner()
    ac.critic[:] = [0.0, 0.7, 0.0]
    ac.theta[:] = [0.0, 1.25, 0.0]
    assert ac.act(X1)[0] == 1.25  # sigma = 2 * max(0, -0.7) = 0
    assert ac.actor_trace.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("mean_limit", [1.0, math.inf])
def test_mean_limit_clips_theta(mean_limit: float) -> None:
    (e0,) = _noise()[:1]
    ac = _learner(alpha=10.0, mean_limit=mean_limit)
    ac.critic[:] = [-0.5, 0.0, 0.0]
    ac.theta[:] = [0.95, 0.0, -3.0]
    ac.act(X0)
    # err = r + 0.9 * 0 + 0.5; choose r so that err * e0 > 0
    r = 10.0 if e0 > 0 else -10.0
    ac.learn(r, X1, False)
    unclipped = 0.95 + 10.0 * (r + 0.5) * 0.4 * e0
    assert unclipped > 1.0
    if math.isinf(mean_limit):
        assert ac.theta[0] == pytest.approx(unclipped, **TIGHT)
        assert ac.theta[2] == -3.0
    else:
        assert ac.theta[0] == 1.0
        assert ac.theta[2] == -1.0  # every box is kept within the limit


def test_noise_is_drawn_in_blocks_of_4096() -> None:
    twin = np.random.default_rng(SEED)
    first = twin.standard_normal(4096)
    between = twin.standard_normal(3)
    second = twin.standard_normal(4096)
    rng = np.random.default_rng(SEED)
    ac = SRVBoxesActorCritic(Boxes([(0.0, 3.0)], [3]), rng)
    ac.critic[:] = [-1.0, -1.0, -1.0]  # sigma = 1, theta = 0: z = eps
    zs = [float(ac.act(X0)[0])]
    # the first act took a whole block of 4096 from the shared generator, no more, no less
    assert np.array_equal(rng.standard_normal(3), between)
    # the k-th act uses element k of that block, whatever else drew from the generator meanwhile
    zs += [float(ac.act(X0)[0]) for _ in range(4095)]
    assert zs == first.tolist()
    # act 4096 draws the next block
    assert float(ac.act(X0)[0]) == second[0]
    assert float(ac.act(X0)[0]) == second[1]


def test_learn_without_act_is_a_no_op() -> None:
    ac = _learner()
    ac.critic[:] = [-0.5, -0.25, 0.0]
    ac.learn(-1.0, X1, True)
    assert ac.critic.tolist() == [-0.5, -0.25, 0.0]
    assert ac.updates == 0


def test_second_learn_after_one_act_is_a_no_op() -> None:
    ac = _learner()
    ac.critic[:] = [-0.5, -0.25, 0.0]
    ac.act(X0)
    ac.learn(0.0, X1, False)
    critic, theta = ac.critic.copy(), ac.theta.copy()
    ac.learn(-1.0, X1, True)
    assert np.array_equal(ac.critic, critic)
    assert np.array_equal(ac.theta, theta)
    assert ac.updates == 1


def test_interrupt_clears_traces_and_pending_transition() -> None:
    ac = _learner()
    ac.critic[:] = [-0.5, -0.25, 0.0]
    ac.act(X0)
    ac.interrupt()
    assert ac.actor_trace.tolist() == [0.0, 0.0, 0.0]
    assert ac.critic_trace.tolist() == [0.0, 0.0, 0.0]
    ac.learn(-1.0, X1, True)
    assert ac.critic.tolist() == [-0.5, -0.25, 0.0]
    assert ac.theta.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    "kwargs",
    [{"gamma": 0.0}, {"gamma": 1.0}, {"lambda_actor": 1.0}, {"lambda_actor": -0.1}, {"lambda_critic": 1.0}],
)
def test_bad_hyperparameters_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        _learner(**kwargs)


def test_act_sees_an_observation_array_updated_in_place() -> None:
    ac = _learner()
    ac.theta[:] = [0.0, 0.0, 7.0]  # critic = 0 -> sigma = 0 -> z = theta[box]
    x = np.array([0.5])
    assert ac.act(x)[0] == 0.0
    ac.learn(0.0, x, False)
    x[0] = 2.5  # the same buffer now holds a state in box 2
    assert ac.act(x)[0] == 7.0
