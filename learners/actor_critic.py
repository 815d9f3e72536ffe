"""SRV over a boxes hidden layer in Barto's actor-critic (seed 000, ball balancer, eqs. 17-23).

Actor (eq. 17): mu_n = sum_i v_i b_i = v_j for the one box j holding the state.
SRV output (eq. 1): z_n ~ N(mu_n, sigma_n), sigma_n = s(q_n).
Critic: q(n) = sum_i c_i b_i, a linear prediction of discounted future reinforcement [33].
Eq. (21): r_hat_n = q(n-1) - gamma q(n), so the error both networks use is
          r_n - r_hat_n = r_n + gamma q(n) - q(n-1)  (q(n) = 0 once the ball has failed).
Eq. (22): theta_{n+1} = theta_n + alpha (r - r_hat) T_theta(n+1)
Eq. (23): T_theta(n+1) = lambda T_theta(n) + (1 - lambda) ((z_n - mu_n) / sigma_n) x_n,
          with x_n = b_n (the boxes are the SRV's inputs).
The critic's own trace is Barto, Sutton & Anderson's (1983)
x_bar(n+1) = lambda_c x_bar(n) + (1 - lambda_c) b_n.

Reading of sigma (the seed leaves it open once a critic is used): eq. (1) sets sigma = s(r_hat)
with r_hat the predicted evaluation of the current input and s(r_max) = 0. Under eq. (19) the best
evaluation is 0, and the critic's q(n) is the predicted (discounted) evaluation of the current box,
so sigma_n = sigma_scale * max(0, 0 - q(n)): no search where the critic predicts no failure, wide
search (up to the full command) where it predicts failure. This is the reading under which the
paper's Fig. 13 (the state never settles) and its remark that sigma shrinks as the prediction
reaches the maximum both hold. sigma_scale = 1 and sigma_min = 0 are the faithful settings.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from learners.base import GaussianStream, Learner
from learners.base import flush_underflow as _flush_underflow
from learners.boxes import Boxes
from learners.traces import SparseTraces

_FLUSH_EVERY = 128


class SRVBoxesActorCritic(Learner):
    """The seed-000 ball-balancer learner.

    Args:
        boxes: the boxes hidden layer (seed 000: 5 x 6 x 3 x 2 = 180 boxes).
        rng: source of the SRV's Gaussian search noise.
        alpha: actor learning rate (eq. 22).
        beta: critic learning rate.
        gamma: discount of eq. (21), 0 < gamma < 1.
        lambda_actor: decay of the actor's eligibility trace (eq. 23), 0 < lambda < 1.
        lambda_critic: decay of the critic's trace.
        sigma_scale: sigma = sigma_scale * s(q) (1 is the paper).
        sigma_min: floor on sigma (0 is the paper).
        sigma_max: cap on sigma, in action units.
        mean_limit: |mu| is kept within this (the command saturates there anyway); inf = no limit.
        trace_floor: 0 (the default) updates every weight and decays every trace each tick with
            dense numpy operations (the papers' bookkeeping, O(boxes) a tick). > 0: only the
            boxes whose trace is at or above this (absolute, trace units) are touched
            (:class:`learners.traces.SparseTraces`), O(active boxes) instead of O(boxes), with
            the dense arithmetic per box; traces below the floor are dropped where the dense
            path flushes underflow (every 128 updates).
            ``learners.base.UNDERFLOW`` (1e-150) gives bit-identical results; a larger floor
            drops boxes sooner but changes the runs (docs/BENCHMARKS.md).
        fast: the sparse step compiled (numba) instead of interpreted: the same results
            (:mod:`learners.jit`); the rig passes ``hil.core.numerics.fast()``.

    Raises:
        ValueError: if gamma is not in (0, 1), a lambda not in [0, 1), or trace_floor < 0.
    """

    kind = "srv-boxes"
    version = 1
    structure = ("ranges", "segments")

    def __init__(
        self,
        boxes: Boxes,
        rng: np.random.Generator,
        *,
        alpha: float = 0.5,
        beta: float = 0.5,
        gamma: float = 0.95,
        lambda_actor: float = 0.9,
        lambda_critic: float = 0.8,
        sigma_scale: float = 1.0,
        sigma_min: float = 0.0,
        sigma_max: float = math.inf,
        mean_limit: float = math.inf,
        trace_floor: float = 0.0,
        fast: bool = False,
    ) -> None:
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}")
        for name, lam in (("lambda_actor", lambda_actor), ("lambda_critic", lambda_critic)):
            if not 0.0 <= lam < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {lam}")
        if not trace_floor >= 0.0:
            raise ValueError(f"trace_floor must be >= 0, got {trace_floor}")
        self.boxes = boxes
        self.rng = rng
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.gamma = float(gamma)
        self.lambda_actor = float(lambda_actor)
        self.lambda_critic = float(lambda_critic)
        self.sigma_scale = float(sigma_scale)
        self.sigma_min = float(sigma_min)
        self.sigma_max = float(sigma_max)
        self.mean_limit = float(mean_limit)
        n = boxes.size
        # Actor and critic share one array (and their traces another) so that each update of
        # eqs. (22)-(23) is one numpy operation for both networks; the names are row views.
        self._weights = np.zeros((2, n))
        self._traces = np.zeros((2, n))
        self._rates = np.array([[self.alpha], [self.beta]])
        self._decays = np.array([[self.lambda_actor], [self.lambda_critic]])
        self.theta = self._weights[0]  # actor weights v_i of eq. (17): the mean action of each box
        self.critic = self._weights[1]  # critic weights: q of each box
        self.actor_trace = self._traces[0]  # T_theta of eq. (23)
        self.critic_trace = self._traces[1]  # x_bar of Barto et al. (1983)
        self.updates = 0
        self._gauss = GaussianStream(rng)  # the search noise, drawn in blocks
        self._q_prev: float | None = None
        self._sigma = 0.0
        self._box = 0
        self._indexed: tuple[float, ...] = ()
        self._indexed_box = 0
        self.trace_floor = float(trace_floor)
        self._sparse = SparseTraces(n, self.trace_floor, fast=fast) if self.trace_floor > 0.0 else None
        # A loaded theta may lie outside mean_limit; the dense update clips all of theta at its
        # first non-zero error, the sparse one only the boxes it touches, so it does that first
        # clip of everything once, at the same moment.
        self._clip_all = False

    def _box_of(self, x: np.ndarray) -> int:
        # learn(x_next) and the following act(x_next) see the same state: index it once.
        key = tuple(x.tolist())
        if key != self._indexed:
            self._indexed = key
            self._indexed_box = self.boxes.index(key)
        return self._indexed_box

    def act(self, x: np.ndarray) -> np.ndarray:
        j = self._box_of(x)  # eq. (17): b is one-hot at box j
        q = float(self.critic[j])
        mu = float(self.theta[j])
        sigma = self.sigma_scale * max(0.0, -q)  # s(q) with r_max = 0 under eq. (19)
        sigma = min(max(sigma, self.sigma_min), self.sigma_max)
        eps = self._gauss()
        z = mu + sigma * eps  # eq. (1)
        # eq. (23): (z - mu)/sigma = eps when sigma > 0; with sigma == 0 nothing was tried.
        if sigma > 0.0:
            self.actor_trace[j] += (1.0 - self.lambda_actor) * eps
        self.critic_trace[j] += 1.0 - self.lambda_critic
        if self._sparse is not None:
            self._sparse.mark(j)
        self._q_prev = q
        self._sigma = sigma
        self._box = j
        return np.array([z])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        if self._q_prev is None:
            return
        q_next = 0.0 if failure else float(self.critic[self._box_of(x_next)])
        err = reinforcement + self.gamma * q_next - self._q_prev  # r - r_hat, eq. (21)
        if self._sparse is not None:
            self._learn_sparse(err, failure)
            return
        if err != 0.0:
            # eq. (22): theta += alpha err T_theta, and critic += beta err x_bar, in one operation.
            self._weights += err * (self._rates * self._traces)
            if self.mean_limit < math.inf:
                np.clip(self.theta, -self.mean_limit, self.mean_limit, out=self.theta)
        self.updates += 1
        if failure:
            self.end_episode()
        else:
            self._traces *= self._decays  # eq. (23): decay both traces
            self._q_prev = None
            if self.updates % _FLUSH_EVERY == 0:
                _flush_underflow(self._traces)

    def _learn_sparse(self, err: float, failure: bool) -> None:
        # eqs. (22)-(23) over the active boxes only (same operations per box as learn's dense path).
        assert self._sparse is not None
        update = err != 0.0
        if update and self._clip_all:
            if self.mean_limit < math.inf:
                np.clip(self.theta, -self.mean_limit, self.mean_limit, out=self.theta)
            self._clip_all = False
        self.updates += 1
        # The dense path flushes underflowing traces every _FLUSH_EVERY updates: sweep there.
        sweep = self.updates % _FLUSH_EVERY == 0
        self._sparse.step(
            self._weights, self._traces, self._rates, self._decays, err,
            update=update, decay=not failure, sweep=sweep, limit=self.mean_limit,
        )  # fmt: skip
        if failure:
            self.end_episode()
        else:
            self._q_prev = None

    def end_episode(self) -> None:
        if self._sparse is not None:
            self._sparse.clear(self._traces)  # the other traces are zero already
        else:
            self._traces[:] = 0.0
        self._q_prev = None

    def parameters(self) -> dict[str, np.ndarray]:
        return {"theta": self.theta, "critic": self.critic}

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "ranges": np.array(self.boxes.ranges),
            "segments": np.array(self.boxes.segments),
            "alpha": self.alpha,
            "beta": self.beta,
            "gamma": self.gamma,
            "lambda_actor": self.lambda_actor,
            "lambda_critic": self.lambda_critic,
            "sigma_scale": self.sigma_scale,
            "sigma_min": self.sigma_min,
            "sigma_max": self.sigma_max,
            "mean_limit": self.mean_limit,
        }

    def stats(self) -> dict[str, float]:
        return {"sigma": self._sigma, "box": float(self._box), "updates": float(self.updates)}

    def _extra_state(self) -> dict[str, Any]:
        return {"updates": self.updates}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self.updates = int(extra.get("updates", 0))
        self._clip_all = self._sparse is not None
