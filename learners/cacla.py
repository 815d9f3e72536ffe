"""CACLA over a Gaussian RBF network (seed 002, the PIKo snake-robot thesis).

RBF network (thesis section 3.3.1, Fig. 3.1, eqs. 2.1 and 3.1). Hidden node i has centre c_i:

    RBF_i(theta) = exp(-||theta - c_i|| / (2 sigma^2))            (3.1), as printed (default)
    RBF_i(theta) = exp(-||theta - c_i||^2 / (2 sigma^2))          the usual Gaussian (squared_distance=True)
    y_o = sum_i w_oi phi_i,  phi_i = RBF_i  or  RBF_i / N,  N = sum_i RBF_i       (2.1), Fig. 3.1

Eq. (3.1) divides the plain Euclidean distance (not its square) by 2 sigma^2. That makes the node a
Laplacian-like kernel (a cusp at the centre, exponential tails), and its length scale is 2 sigma^2,
not sigma: the overlap of neighbouring nodes then depends on the absolute size of the spacing.
With the thesis' width sigma = 1.42 x spacing, a neighbour one spacing s away responds
exp(-s / (4.03 s^2)) = exp(-0.248 / s): 0.19 for s = 0.15 but 1e-11 for s = 0.01, so small
spacings give practically non-overlapping nodes. The squared form responds exp(-0.248) = 0.78 at
one spacing whatever s is (the scale-free coverage the 1.42 ~ sqrt(2) argument of section 5.1 has
in mind). Both are offered; the printed form is the default.

Normalisation: Fig. 3.1 has a normalisation layer dividing by N, the sum of the hidden outputs,
but the text says it "is ignored in this stage"; the weights connect the normalisation layer to
the outputs and, with it ignored, see the hidden outputs themselves. So ``normalize=False`` is the
thesis (default); ``normalize=True`` divides by N (features all 0 if N underflows to 0).

Training of an output towards a value (section 3.3.1, ``updateWeights``):

    error = rate (expected - y_o);  w_oi += error phi_i

Centres lie on a regular grid of equidistant points over the input bounds (section 4.1.3, Fig. 4.3),
``spacing`` apart, starting at the lower bound; width default 1.42 x spacing (section 5.1, Fig. 5.1).

CACLA (sections 2.3.7 and 4.1.2, eq. 4.2), one output per action dimension plus the value:

    delta_t = r_t + gamma V_t(s_{t+1}) - V_t(s_t)      (4.2), V_t(s_{t+1}) := 0 if s_{t+1} terminal
    V_{t+1}(s_t) <-beta- r_t + gamma V_t(s_{t+1})      critic, always (a step of delta)
    if delta_t > 0:  A_{t+1}(s_t) <-alpha- a_t         actor, towards the action taken

with Gaussian exploration a_t = A(s_t) + sigma_explore N(0, 1) (per dimension), optionally clipped to
an action range; the actor moves towards the clipped a_t, the action actually performed. The thesis
names alpha the actor's and beta the critic's learning rate (section 4.1.2) - kept here. It writes
them alpha_t and beta_t, rates that may change with time, without a schedule; ``alpha_decay``
offers one for the actor, the same geometric decay to a floor as the exploration's sigma (default:
constant).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from learners.base import GaussianStream, Learner

WIDTH_FACTOR = 1.42
"""Thesis section 5.1 (Fig. 5.1): width = 1.42 (~sqrt 2) x the centre spacing covers the state space."""


def _bounds(value: float | Sequence[float] | np.ndarray | None, n: int, fill: float) -> np.ndarray:
    """A length-n array of action bounds: ``fill`` everywhere for None, else value broadcast."""
    if value is None:
        return np.full(n, fill)
    return np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


class RBFNetwork:
    """Gaussian RBF network with centres on a regular grid and linear outputs (eq. 3.1, Fig. 3.1).

    Args:
        low: lower input bound per dimension (shape (d,)); the first centre of each axis lies here.
        high: upper input bound per dimension; the last centre is the last grid point <= high.
        spacing: distance between neighbouring centres (scalar or per dimension), input units.
        n_outputs: number of linear outputs.
        width: sigma of eq. (3.1), input units; default 1.42 x spacing (the smallest spacing if
            spacing differs per dimension).
        squared_distance: False = eq. (3.1) as printed, ||theta - c||; True = ||theta - c||^2.
        normalize: divide the hidden outputs by their sum N (Fig. 3.1; the thesis ignores it).

    Attributes:
        centres: (n_centres, d), in row-major grid order (the last dimension varies fastest).
        weights: (n_outputs, n_centres), zero at start.
    """

    def __init__(
        self,
        low: Sequence[float],
        high: Sequence[float],
        spacing: float | Sequence[float],
        n_outputs: int,
        *,
        width: float | None = None,
        squared_distance: bool = False,
        normalize: bool = False,
    ) -> None:
        self.low = np.asarray(low, dtype=float).reshape(-1)
        self.high = np.asarray(high, dtype=float).reshape(-1)
        if self.low.shape != self.high.shape or np.any(self.high < self.low):
            raise ValueError(f"bad input bounds {self.low.tolist()} .. {self.high.tolist()}")
        self.spacing = np.broadcast_to(np.asarray(spacing, dtype=float), self.low.shape).copy()
        if np.any(self.spacing <= 0.0):
            raise ValueError(f"spacing must be > 0, got {self.spacing.tolist()}")
        if n_outputs < 1:
            raise ValueError(f"n_outputs must be >= 1, got {n_outputs}")
        self.width = float(width) if width is not None else WIDTH_FACTOR * float(np.min(self.spacing))
        if self.width <= 0.0:
            raise ValueError(f"width must be > 0, got {self.width}")
        self.squared_distance = bool(squared_distance)
        self.normalize = bool(normalize)
        axes = []
        for lo, hi, sp in zip(self.low, self.high, self.spacing, strict=True):
            count = math.floor((hi - lo) / sp + 1e-9) + 1
            axes.append(lo + sp * np.arange(count))
        self.centres = np.array(list(itertools.product(*axes)), dtype=float)
        self.weights = np.zeros((int(n_outputs), len(self.centres)))
        self._denominator = 2.0 * self.width**2

    @property
    def n_inputs(self) -> int:
        return int(self.low.size)

    @property
    def n_features(self) -> int:
        return int(self.centres.shape[0])

    @property
    def n_outputs(self) -> int:
        return int(self.weights.shape[0])

    def features(self, theta: np.ndarray) -> np.ndarray:
        """The hidden (or normalisation-layer) outputs phi(theta), shape (n_centres,); eq. (3.1)."""
        diff = self.centres - np.asarray(theta, dtype=float).reshape(1, -1)
        sq = np.einsum("ij,ij->i", diff, diff)
        dist = sq if self.squared_distance else np.sqrt(sq)
        phi = np.exp(-dist / self._denominator)  # eq. (3.1)
        if self.normalize:
            n = float(phi.sum())  # N of Fig. 3.1
            phi = phi / n if n > 0.0 else np.zeros_like(phi)
        return phi

    def output(self, phi: np.ndarray) -> np.ndarray:
        """All outputs for features ``phi``, shape (n_outputs,): y_o = sum_i w_oi phi_i (eq. 2.1)."""
        return self.weights @ phi

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        return self.output(self.features(theta))

    def train(self, phi: np.ndarray, output: int, expected: float, rate: float) -> float:
        """Section 3.3.1 ``updateWeights``: w_oi += rate (expected - y_o) phi_i. Returns the error."""
        error = float(expected) - float(self.weights[output] @ phi)
        self.weights[output] += rate * error * phi
        return error

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "low": tuple(self.low.tolist()),
            "high": tuple(self.high.tolist()),
            "spacing": tuple(self.spacing.tolist()),
            "width": self.width,
            "squared_distance": self.squared_distance,
            "normalize": self.normalize,
        }


class CACLA(Learner):
    """Continuous Actor Critic Learning Automaton on an RBF network (thesis sections 2.3.7, 4.1).

    Args:
        network: the RBF network; output 0 is the critic V, outputs 1..m the actor A (one per
            action dimension), as in the thesis' Fig. 4.2 (one network, "nodes for each policy
            and the value function"). Its weights are the learned arrays.
        rng: source of the Gaussian exploration noise.
        alpha: actor learning rate (thesis' alpha_t), at the start.
        alpha_decay: alpha is multiplied by this after every update (1 = constant).
        alpha_min: floor of the decayed alpha.
        beta: critic learning rate (thesis' beta_t).
        gamma: discount of eq. (4.2), 0 <= gamma <= 1.
        sigma: standard deviation of the Gaussian exploration, action units (0 = greedy).
        sigma_decay: sigma is multiplied by this after every update (1 = constant; the thesis
            used "a decreasing variance over time" without giving the schedule).
        sigma_min: floor of the decayed sigma.
        action_low: lower bound(s) of the action (scalar or length m); None = unbounded.
        action_high: upper bound(s) of the action; None = unbounded.
    """

    kind = "cacla"
    version = 1
    structure = ("low", "high", "spacing", "width", "squared_distance", "normalize")

    def __init__(
        self,
        network: RBFNetwork,
        rng: np.random.Generator,
        *,
        alpha: float = 0.1,
        beta: float = 0.1,
        gamma: float = 0.95,
        sigma: float = 0.1,
        sigma_decay: float = 1.0,
        sigma_min: float = 0.0,
        alpha_decay: float = 1.0,
        alpha_min: float = 0.0,
        action_low: float | Sequence[float] | np.ndarray | None = None,
        action_high: float | Sequence[float] | np.ndarray | None = None,
    ) -> None:
        if network.n_outputs < 2:
            raise ValueError("the network needs output 0 for V and one output per action dimension")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if sigma < 0.0 or sigma_min < 0.0 or not 0.0 < sigma_decay <= 1.0:
            raise ValueError(
                f"bad exploration sigma={sigma}, sigma_decay={sigma_decay}, sigma_min={sigma_min}"
            )
        if alpha_min < 0.0 or not 0.0 < alpha_decay <= 1.0:
            raise ValueError(f"bad actor rate schedule alpha_decay={alpha_decay}, alpha_min={alpha_min}")
        self.network = network
        self.n_actions = network.n_outputs - 1
        self.rng = rng
        self.alpha0 = float(alpha)
        self.alpha = float(alpha)
        self.alpha_decay = float(alpha_decay)
        self.alpha_min = float(alpha_min)
        self.beta = float(beta)
        self.gamma = float(gamma)
        self.sigma0 = float(sigma)
        self.sigma = float(sigma)
        self.sigma_decay = float(sigma_decay)
        self.sigma_min = float(sigma_min)
        m = self.n_actions
        self.action_low = _bounds(action_low, m, -np.inf)
        self.action_high = _bounds(action_high, m, np.inf)
        if np.any(self.action_low > self.action_high):
            raise ValueError("action_low must not exceed action_high")
        self.critic = network.weights[0]  # view: V(s) = critic . phi(s)
        self.actor = network.weights[1:]  # view: A(s) = actor @ phi(s), shape (m, n_centres)
        self._gauss = GaussianStream(rng)
        self.updates = 0
        self.actor_updates = 0
        self._pending: tuple[np.ndarray, float, np.ndarray, np.ndarray] | None = None  # phi, V, A, a
        self._cached: tuple[tuple[float, ...], np.ndarray] | None = None
        self._last_delta = 0.0

    def _features(self, x: np.ndarray) -> np.ndarray:
        # learn(x_next) and the next act(x_next) see the same state: compute its features once.
        key = tuple(np.asarray(x, dtype=float).reshape(-1).tolist())
        if self._cached is None or self._cached[0] != key:
            self._cached = (key, self.network.features(np.asarray(key)))
        return self._cached[1]

    def greedy(self, x: np.ndarray) -> np.ndarray:
        """A(s) clipped to the action range, shape (m,): the policy without exploration."""
        return np.clip(self.actor @ self._features(x), self.action_low, self.action_high)

    def value(self, x: np.ndarray) -> float:
        """V(s), the critic's estimate."""
        return float(self.critic @ self._features(x))

    def act(self, x: np.ndarray) -> np.ndarray:
        phi = self._features(x)
        v = float(self.critic @ phi)
        mean = self.actor @ phi  # A(s_t)
        eps = np.array([self._gauss() for _ in range(self.n_actions)])
        a = np.clip(mean + self.sigma * eps, self.action_low, self.action_high)  # Gaussian exploration
        self._pending = (phi, v, mean, a)
        return a.copy()

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        if self._pending is None:
            return
        phi, v, mean, a = self._pending
        self._pending = None
        v_next = 0.0 if failure else float(self.critic @ self._features(x_next))  # V_t(s_{t+1})
        delta = float(reinforcement) + self.gamma * v_next - v  # eq. (4.2)
        self.critic += self.beta * delta * phi  # V(s_t) <-beta- r_t + gamma V_t(s_{t+1})
        if delta > 0.0 and np.any(a != mean):  # "if delta_t > 0 and the action was exploratory"
            self.actor += self.alpha * np.outer(a - mean, phi)  # A(s_t) <-alpha- a_t
            self.actor_updates += 1
        self._last_delta = delta
        self.updates += 1
        if self.sigma_decay < 1.0:
            self.sigma = max(self.sigma_min, self.sigma * self.sigma_decay)
        if self.alpha_decay < 1.0:
            self.alpha = max(self.alpha_min, self.alpha * self.alpha_decay)
        if failure:
            self.end_episode()

    def end_episode(self) -> None:
        self._pending = None

    def parameters(self) -> dict[str, np.ndarray]:
        return {"critic": self.critic, "actor": self.actor}

    def hyperparameters(self) -> dict[str, Any]:
        return {
            **self.network.hyperparameters(),
            "alpha": self.alpha0,
            "alpha_decay": self.alpha_decay,
            "alpha_min": self.alpha_min,
            "beta": self.beta,
            "gamma": self.gamma,
            "sigma": self.sigma0,
            "sigma_decay": self.sigma_decay,
            "sigma_min": self.sigma_min,
            "action_low": tuple(self.action_low.tolist()),
            "action_high": tuple(self.action_high.tolist()),
        }

    def stats(self) -> dict[str, float]:
        return {
            "delta": self._last_delta,
            "sigma": self.sigma,
            "alpha": self.alpha,
            "updates": float(self.updates),
            "actor_updates": float(self.actor_updates),
        }

    def _extra_state(self) -> dict[str, Any]:
        return {
            "updates": self.updates,
            "actor_updates": self.actor_updates,
            "sigma": self.sigma,
            "alpha": self.alpha,
        }

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self.updates = int(extra.get("updates", 0))
        self.actor_updates = int(extra.get("actor_updates", 0))
        self.sigma = float(extra.get("sigma", self.sigma0))
        self.alpha = float(extra.get("alpha", self.alpha0))
