"""Gullapalli's stochastic real-valued (SRV) unit, seed 000 eqs. (1)-(3).

mu_n = theta_n^T x_n,  r_hat_n = phi_n^T x_n,  sigma_n = s(r_hat_n),  z_n ~ N(mu_n, sigma_n)   (1)
theta_{n+1} = theta_n + alpha (r - r_hat_n) ((z_n - mu_n) / sigma_n) x_n                     (2)
phi_{n+1}   = phi_n + beta (r - r_hat_n) x_n                                                  (3)

with the paper's example s(r_hat) = max(0, 1 - r_hat) for evaluations whose maximum is 1.0. The
unit learns from immediate evaluations r in [0, 1] (the peg-in-hole task); for delayed
reinforcement it is used inside an actor-critic (``learners.actor_critic``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from learners.base import Learner


def s_of_r(r_hat: float, r_max: float = 1.0) -> float:
    """Seed 000's s(r_hat) = max(0, r_max - r_hat): no search once the best evaluation is predicted."""
    return max(0.0, r_max - r_hat)


def normalized_perturbation(z: float, mu: float, sigma: float) -> float:
    """(z - mu) / sigma of eq. (2); 0 when sigma == 0 (z == mu: nothing was tried, nothing to credit)."""
    return (z - mu) / sigma if sigma > 0.0 else 0.0


class SRVUnit(Learner):
    """One SRV unit with linear mean and linear evaluation predictor (eqs. 1-3).

    Args:
        n_inputs: length of the input vector x (include a constant 1 for a bias).
        rng: source of the Gaussian search noise.
        alpha: learning rate of the mean weights theta (eq. 2).
        beta: learning rate of the evaluation weights phi (eq. 3).
        r_max: the best possible evaluation, where s() reaches 0 (1.0 in the paper).
    """

    kind = "srv"
    version = 1

    def __init__(
        self,
        n_inputs: int,
        rng: np.random.Generator,
        *,
        alpha: float = 0.5,
        beta: float = 0.5,
        r_max: float = 1.0,
    ) -> None:
        self.rng = rng
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.r_max = float(r_max)
        self.theta = np.zeros(n_inputs)
        self.phi = np.zeros(n_inputs)
        self._pending: tuple[np.ndarray, float, float, float, float] | None = None

    def act(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        mu = float(self.theta @ x)  # eq. (1): mean
        r_hat = float(self.phi @ x)  # predicted evaluation
        sigma = s_of_r(r_hat, self.r_max)  # eq. (1): sigma = s(r_hat)
        z = mu + sigma * float(self.rng.standard_normal())  # z ~ N(mu, sigma)
        self._pending = (x, mu, sigma, r_hat, z)
        return np.array([z])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        if self._pending is None:
            return
        x, mu, sigma, r_hat, z = self._pending
        self._pending = None
        err = float(reinforcement) - r_hat
        self.theta += self.alpha * err * normalized_perturbation(z, mu, sigma) * x  # eq. (2)
        self.phi += self.beta * err * x  # eq. (3)

    def end_episode(self) -> None:
        self._pending = None

    def parameters(self) -> dict[str, np.ndarray]:
        return {"theta": self.theta, "phi": self.phi}

    def hyperparameters(self) -> dict[str, Any]:
        return {"alpha": self.alpha, "beta": self.beta, "r_max": self.r_max}
