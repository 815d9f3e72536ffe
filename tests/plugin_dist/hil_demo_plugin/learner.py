"""A linear Gaussian actor-critic: a = w.x + sigma * e, critic V(x) = v.x, TD(0) error d;
critic v += beta d x, actor w += alpha d e x / sigma (the policy-gradient step of a Gaussian policy)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from hil.config.tomlconf import field_range
from learners.base import Learner


@dataclass(frozen=True)
class LinearGaussConfig:
    """``[learner]`` of the linear Gaussian actor-critic."""

    kind: Literal["linear-gauss"] = "linear-gauss"
    inputs: int = field(default=4, metadata=field_range(1, 64))
    alpha: float = field(default=0.05, metadata=field_range(0.0, 10.0))
    beta: float = field(default=0.1, metadata=field_range(0.0, 10.0))
    gamma: float = field(default=0.95, metadata=field_range(0.0, 1.0))
    sigma: float = field(default=0.3, metadata=field_range(0.0, 10.0, lo_open=True))


class LinearGauss(Learner):
    kind = "linear-gauss"
    structure = ("inputs",)

    def __init__(self, config: LinearGaussConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.w = np.zeros(config.inputs)
        self.v = np.zeros(config.inputs)
        self._x: np.ndarray | None = None
        self._e = 0.0

    def act(self, x: np.ndarray) -> np.ndarray:
        self._x = np.asarray(x, dtype=float)
        self._e = float(self.rng.normal())
        return np.array([float(np.clip(self.w @ self._x + self.config.sigma * self._e, -1.0, 1.0))])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        if self._x is None:
            return
        c = self.config
        future = 0.0 if failure else c.gamma * float(self.v @ x_next)
        delta = reinforcement + future - float(self.v @ self._x)
        self.v += c.beta * delta * self._x
        self.w += c.alpha * delta * self._e * self._x / c.sigma
        if failure:
            self._x = None

    def end_episode(self) -> None:
        self._x = None

    def parameters(self) -> dict[str, np.ndarray]:
        return {"w": self.w, "v": self.v}

    def hyperparameters(self) -> dict[str, Any]:
        c = self.config
        return {"inputs": c.inputs, "alpha": c.alpha, "beta": c.beta, "gamma": c.gamma, "sigma": c.sigma}


def make_learner(config: LinearGaussConfig, rng: np.random.Generator) -> LinearGauss:
    return LinearGauss(config, rng)
