"""Two-action ASE/ACE of Barto, Sutton & Anderson (1983): the baseline seed 000 improved on.

Associative search element (the actor), over the same boxes as the SRV learner:
    y(t)     = f(sum_i w_i x_i + noise(t)),  f(s) = +1 if s >= 0 else -1,  noise ~ N(0, noise_sigma)
    w_i(t+1) = w_i(t) + alpha r_hat(t) e_i(t)
    e_i(t+1) = delta e_i(t) + (1 - delta) y(t) x_i(t)
Adaptive critic element:
    p(t)        = sum_i v_i x_i(t)
    r_hat(t)    = r(t) + gamma p(t) - p(t-1)          (p(t) = 0 on failure)
    v_i(t+1)    = v_i(t) + beta r_hat(t) x_bar_i(t)
    x_bar_i(t+1) = lambda x_bar_i(t) + (1 - lambda) x_i(t)
Defaults are the 1983 paper's: alpha 1000, beta 0.5, delta 0.9, gamma 0.95, lambda 0.8, sigma 0.01.
The action is +-action_magnitude (the rig multiplies it by its command gain).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from learners.base import GaussianStream, Learner
from learners.base import flush_underflow as _flush_underflow
from learners.boxes import Boxes
from learners.traces import SparseTraces

_FLUSH_EVERY = 128


class ASEACE(Learner):
    """Barto, Sutton & Anderson's two-action actor-critic over a boxes layer.

    Args:
        boxes: the boxes layer (here the SRV learner's; the 1983 cart-pole had 162 boxes).
        rng: source of the ASE's Gaussian noise.
        alpha, beta: ASE and ACE learning rates.
        delta: decay of the ASE's eligibility e; lambda_: decay of the ACE's trace x_bar.
        gamma: discount of r_hat, 0 < gamma < 1.
        noise_sigma: standard deviation of the ASE's noise (action units before f).
        action_magnitude: the action is +-this.
        trace_floor: 0 (the default) updates every weight and decays every trace each tick with
            dense numpy operations (the papers' bookkeeping, O(boxes) a tick). > 0: only the
            boxes whose trace is at or above this (absolute, trace units) are touched
            (:class:`learners.traces.SparseTraces`), O(active boxes) instead of O(boxes), with
            the dense arithmetic per box; traces below the floor are dropped where the dense
            path flushes underflow (every 128 steps).
            ``learners.base.UNDERFLOW`` (1e-150) gives bit-identical results; a larger floor
            drops boxes sooner, losing each dropped trace's tail (< floor / (1 - delta) * alpha
            * |r_hat| per weight).
        fast: the sparse step compiled (numba) instead of interpreted: the same results
            (:mod:`learners.jit`); the rig passes ``hil.core.numerics.fast()``.

    Raises:
        ValueError: if gamma is not in (0, 1) or trace_floor < 0.
    """

    kind = "ase-ace"
    version = 1
    structure = ("ranges", "segments")

    def __init__(
        self,
        boxes: Boxes,
        rng: np.random.Generator,
        *,
        alpha: float = 1000.0,
        beta: float = 0.5,
        delta: float = 0.9,
        gamma: float = 0.95,
        lambda_: float = 0.8,
        noise_sigma: float = 0.01,
        action_magnitude: float = 1.0,
        trace_floor: float = 0.0,
        fast: bool = False,
    ) -> None:
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}")
        if not trace_floor >= 0.0:
            raise ValueError(f"trace_floor must be >= 0, got {trace_floor}")
        self.boxes = boxes
        self.rng = rng
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.delta = float(delta)
        self.gamma = float(gamma)
        self.lambda_ = float(lambda_)
        self.noise_sigma = float(noise_sigma)
        self.action_magnitude = float(action_magnitude)
        n = boxes.size
        # ASE and ACE share one weight array (and one trace array) so each update is one numpy
        # operation for both elements; the names are row views.
        self._weights = np.zeros((2, n))
        self._traces = np.zeros((2, n))
        self._rates = np.array([[self.alpha], [self.beta]])
        self._decays = np.array([[self.delta], [self.lambda_]])
        self.w = self._weights[0]  # ASE weights
        self.v = self._weights[1]  # ACE weights
        self.e = self._traces[0]  # ASE eligibility
        self.x_bar = self._traces[1]  # ACE trace
        self._gauss = GaussianStream(rng)  # the search noise, drawn in blocks
        self._p_prev: float | None = None
        self._indexed: tuple[float, ...] = ()
        self._indexed_box = 0
        self._steps = 0
        self.trace_floor = float(trace_floor)
        self._sparse = SparseTraces(n, self.trace_floor, fast=fast) if self.trace_floor > 0.0 else None

    def _box_of(self, x: np.ndarray) -> int:
        # learn(x_next) and the following act(x_next) see the same state: index it once.
        key = tuple(x.tolist())
        if key != self._indexed:
            self._indexed = key
            self._indexed_box = self.boxes.index(key)
        return self._indexed_box

    def act(self, x: np.ndarray) -> np.ndarray:
        j = self._box_of(x)
        y = 1.0 if self.w[j] + self.noise_sigma * self._gauss() >= 0.0 else -1.0
        self.e[j] += (1.0 - self.delta) * y  # e(t+1) = delta e(t) + (1 - delta) y x (decay after update)
        self.x_bar[j] += 1.0 - self.lambda_
        if self._sparse is not None:
            self._sparse.mark(j)
        self._p_prev = float(self.v[j])
        return np.array([y * self.action_magnitude])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        if self._p_prev is None:
            return
        p = 0.0 if failure else float(self.v[self._box_of(x_next)])
        r_hat = reinforcement + self.gamma * p - self._p_prev
        if self._sparse is not None:
            # The same updates over the active boxes only (same operations per box).
            sweep = not failure and (self._steps + 1) % _FLUSH_EVERY == 0  # where dense flushes
            self._sparse.step(
                self._weights, self._traces, self._rates, self._decays, r_hat,
                update=r_hat != 0.0, decay=not failure, sweep=sweep,
            )  # fmt: skip
            if failure:
                self.end_episode()
            else:
                self._p_prev = None
                self._steps += 1
            return
        if r_hat != 0.0:
            self._weights += r_hat * (self._rates * self._traces)  # w += alpha r_hat e; v += beta r_hat x_bar
        if failure:
            self.end_episode()
        else:
            self._traces *= self._decays  # e *= delta; x_bar *= lambda
            self._p_prev = None
            self._steps += 1
            if self._steps % _FLUSH_EVERY == 0:
                _flush_underflow(self._traces)

    def end_episode(self) -> None:
        if self._sparse is not None:
            self._sparse.clear(self._traces)  # the other traces are zero already
        else:
            self._traces[:] = 0.0
        self._p_prev = None

    def parameters(self) -> dict[str, np.ndarray]:
        return {"w": self.w, "v": self.v}

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "ranges": np.array(self.boxes.ranges),
            "segments": np.array(self.boxes.segments),
            "alpha": self.alpha,
            "beta": self.beta,
            "delta": self.delta,
            "gamma": self.gamma,
            "lambda": self.lambda_,
            "noise_sigma": self.noise_sigma,
            "action_magnitude": self.action_magnitude,
        }
