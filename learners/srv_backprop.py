"""A multilayer network of sigmoid hidden units with SRV output units (seed 000, peg-in-hole).

Seed 000, "Use of SRV in a Nonlinear Artificial Neural Network" and "Learning Peg-in-Hole Insertion".
For one hidden layer and one output the paper writes

    y_i = sum_j w_ij x_j                                          (8)   hidden unit's weighted sum
    f(y_i) = 1 / (1 + exp(-y_i))                                  (9)   sigmoid
    p = sum_i v_i f(y_i)                                          (10)  output's weighted sum
    w_ij(n+1) = w_ij(n) + alpha v_i f'(y_i) delta x_j             (14)  hidden weights
    v_i(n+1)  = v_i(n) + beta delta f(y_i)                        (16)  output weights

and, for an SRV output unit (eqs. 1-3, implemented in :mod:`learners.srv`), the estimated error

    e_SRV = (r - r_hat) (z - mu) / sigma

"is used in place of the unknown actual error delta to update the weights of the hidden layer
according to (16)". The peg controller has 11 inputs, two hidden layers of 30 sigmoid units and
five SRV outputs; "the extension of backpropagation from two to three layers, and from one to
five output units, is a straightforward application of the chain rule". Here, with h^0 = x,

    y^l = W^l h^{l-1},  h^l = f(y^l)                              (8), (9) for every hidden layer l
    mu_k = theta_k . h^L                                          (10) = (1): the SRV mean
    r_hat_k = phi_k . h^L,  sigma_k = s(r_hat_k)                  (1): own evaluation predictor
    z_k ~ N(mu_k, sigma_k)                                        (1)
    e_k = (r - r_hat_k) (z_k - mu_k) / sigma_k                    (2): e_SRV in place of delta
    d^L_i = f'(y^L_i) sum_k theta_ki e_k                          (14), chain rule over k outputs
    d^l_i = f'(y^l_i) sum_m W^{l+1}_mi d^{l+1}_m                  (14), chain rule over layers
    W^l    += alpha_hidden d^l (h^{l-1})^T                        (14)
    theta_k += alpha_output e_k h^L                               (16) = (2)
    phi_k   += beta (r - r_hat_k) h^L                             (3)

with f'(y) = f(y) (1 - f(y)) and s(r_hat) = max(0, r_max - r_hat) (the paper's s, r_max = 1). All
back-propagated terms use the weights before this step's update, as in (14) (v_i(n)). The
evaluation error r - r_hat_k only trains phi_k (eq. 3); it is not back-propagated (the paper
back-propagates e_SRV only). The single reinforcement r in [0, 1] (the peg evaluation) is shared
by all outputs; each output has its own r_hat_k, hence its own sigma_k.

Choices the paper leaves open (documented deviations):

* bias: eqs. (8) and (10) have no bias term. ``bias=True`` (default) appends a constant 1 to the
  input of every layer (a weight column per layer), i.e. x_{n+1} = 1 in (8); ``bias=False`` is
  (8)-(10) literally.
* initial weights: not given in the paper. Hidden weights are drawn uniformly from
  [-init_scale, init_scale] (symmetry breaking); theta and phi start at zero (mu = 0, sigma = r_max).
* action range: the paper says nothing about limiting its position commands (the PD servo just
  follows them). With ``action_low``/``action_high`` the emitted command is clip(z, low, high);
  the learning rule still uses the drawn z, i.e. the clip is treated as part of the plant, which
  keeps e_SRV an unbiased REINFORCE estimate. Without bounds (default) z is emitted as drawn.
* ``sigma_scale``/``sigma_min``: sigma_k = max(sigma_min, sigma_scale s(r_hat_k)); 1 and 0 are the
  paper.
* ``mean_bound`` (option, default None = the paper's linear mean mu_k = theta_k . h^L of eq. 1):
  mu_k = b tanh(theta_k . h^L / b). The paper's outputs are position commands of a bounded
  workspace but eq. (1) leaves mu unbounded; with an action clip a linear mean can leave the clip
  range, where the emitted command saturates, exploration no longer reaches the plant and the mean
  random-walks (measured on an earlier peg world). With the bound, e_SRV_k is multiplied by
  d mu_k / d p_k = 1 - (mu_k / b)^2 before eqs. (14) and (16), i.e. the chain rule through the
  tanh (the same REINFORCE estimate for the tanh-parameterised mean).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

from learners.base import GaussianStream, Learner
from learners.srv import normalized_perturbation, s_of_r


def sigmoid(y: np.ndarray) -> np.ndarray:
    """Eq. (9), f(y) = 1 / (1 + exp(-y)), written as (1 + tanh(y/2)) / 2 so it never overflows."""
    return 0.5 * (1.0 + np.tanh(0.5 * y))


def _bounds(value: float | Sequence[float] | None, n: int, fill: float) -> np.ndarray:
    """A length-n array of action bounds: ``fill`` everywhere for None, else value broadcast."""
    if value is None:
        return np.full(n, fill)
    return np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


class SRVBackpropNetwork(Learner):
    """Sigmoid hidden layers (eqs. 8-9, 14) feeding k SRV output units (eqs. 1-3, 10, 16).

    Args:
        n_inputs: length n of the observation x (11 for the peg: X, Y, Z, theta1, theta2, Fx..Mz).
        rng: source of the initial hidden weights and of the Gaussian search noise.
        hidden: units per hidden layer, input side first (paper: (30, 30)); may be empty.
        n_outputs: number k of SRV output units = action length (paper: 5 position commands).
        alpha_hidden: learning rate alpha of the hidden weights, eq. (14).
        alpha_output: learning rate of the SRV mean weights theta, beta of eq. (16) = alpha of (2).
        beta: learning rate of the evaluation weights phi, eq. (3).
        r_max: best possible evaluation, where s() reaches 0 (1.0 in the paper).
        sigma_scale: sigma = sigma_scale * s(r_hat) (1 is the paper).
        sigma_min: floor on sigma, in action units (0 is the paper).
        action_low: lower bound(s) of the emitted command (scalar or length k); None = unbounded.
        action_high: upper bound(s) of the emitted command; None = unbounded.
        bias: append a constant-1 input to every layer (see module docstring).
        init_scale: hidden weights start uniform in [-init_scale, init_scale]; 0 draws nothing.
        mean_bound: None (paper) or b > 0: SRV means mu = b tanh(theta . h / b) (module docstring).

    Raises:
        ValueError: for layer sizes < 1, action_low > action_high, or mean_bound <= 0.

    Arrays (``parameters()``): ``hidden_<l>`` of shape (hidden[l], n_in_l + bias) where n_in_l is
    n_inputs or hidden[l-1]; ``theta`` and ``phi`` of shape (k, n_last + bias), n_last =
    hidden[-1] (or n_inputs with no hidden layer). The bias weight is the last column.
    """

    kind = "srv-backprop"
    version = 1
    structure = ("n_inputs", "hidden", "n_outputs", "bias")

    def __init__(
        self,
        n_inputs: int,
        rng: np.random.Generator,
        *,
        hidden: Sequence[int] = (30, 30),
        n_outputs: int = 5,
        alpha_hidden: float = 0.05,
        alpha_output: float = 0.05,
        beta: float = 0.05,
        r_max: float = 1.0,
        sigma_scale: float = 1.0,
        sigma_min: float = 0.0,
        action_low: float | Sequence[float] | None = None,
        action_high: float | Sequence[float] | None = None,
        bias: bool = True,
        init_scale: float = 0.5,
        mean_bound: float | None = None,
    ) -> None:
        if n_inputs < 1 or n_outputs < 1 or any(int(h) < 1 for h in hidden):
            raise ValueError(f"layer sizes must be >= 1, got {n_inputs}, {tuple(hidden)}, {n_outputs}")
        self.n_inputs = int(n_inputs)
        self.hidden = tuple(int(h) for h in hidden)
        self.n_outputs = int(n_outputs)
        self.rng = rng
        self.alpha_hidden = float(alpha_hidden)
        self.alpha_output = float(alpha_output)
        self.beta = float(beta)
        self.r_max = float(r_max)
        self.sigma_scale = float(sigma_scale)
        self.sigma_min = float(sigma_min)
        self.bias = bool(bias)
        self.init_scale = float(init_scale)
        if mean_bound is not None and not mean_bound > 0.0:
            raise ValueError(f"mean_bound must be > 0, got {mean_bound}")
        self.mean_bound = None if mean_bound is None else float(mean_bound)
        self.action_low = _bounds(action_low, self.n_outputs, -np.inf)
        self.action_high = _bounds(action_high, self.n_outputs, np.inf)
        if np.any(self.action_low > self.action_high):
            raise ValueError("action_low must not exceed action_high")
        extra = 1 if self.bias else 0
        sizes = (self.n_inputs, *self.hidden)
        self.hidden_weights: list[np.ndarray] = []
        for n_in, n_out in itertools.pairwise(sizes):
            shape = (n_out, n_in + extra)
            if self.init_scale > 0.0:
                w = rng.uniform(-self.init_scale, self.init_scale, size=shape)
            else:
                w = np.zeros(shape)
            self.hidden_weights.append(w)
        # One gradient buffer per hidden layer, reused every learn: a fresh (h, h + 1) temporary per
        # tick is, from ~128 KiB (h ~ 128), an mmap of its own that glibc maps and unmaps each time,
        # so every page of it faulted in again (225 minor faults per tick at 11-256-256-5, which
        # tripled the tick's cost there; docs/BENCHMARKS.md, "Learner cost curves").
        self._grads = [np.empty_like(w) for w in self.hidden_weights]
        n_last = sizes[-1] + extra
        self.theta = np.zeros((self.n_outputs, n_last))  # SRV mean weights (v_i of eq. 10)
        self.phi = np.zeros((self.n_outputs, n_last))  # SRV evaluation weights (eq. 3)
        self._gauss = GaussianStream(rng)  # after the weight draws: a twin rng reproduces both
        self.updates = 0
        # (layer inputs h^{l-1} with bias, hidden outputs h^l, mu, sigma, r_hat, z) of the last act
        self._pending: (
            tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None
        ) = None
        self._last_sigma = np.full(self.n_outputs, np.nan)
        self._last_r_hat = np.full(self.n_outputs, np.nan)

    def _with_bias(self, h: np.ndarray) -> np.ndarray:
        return np.append(h, 1.0) if self.bias else h

    def forward(self, x: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray]:
        """Eqs. (8)-(10) and the evaluation predictor for observation ``x`` (shape (n_inputs,)).

        Returns:
            (inputs, outputs, mu, r_hat): ``inputs[l]`` is the input of hidden layer l with the
            bias entry (``inputs[L]`` the SRV units' input), ``outputs[l]`` = f(y^l) of shape
            (hidden[l],), ``mu`` and ``r_hat`` of shape (k,).
        """
        h = np.asarray(x, dtype=float).reshape(self.n_inputs)
        inputs: list[np.ndarray] = []
        outputs: list[np.ndarray] = []
        for w in self.hidden_weights:
            inp = self._with_bias(h)
            inputs.append(inp)
            h = sigmoid(w @ inp)  # eqs. (8)-(9)
            outputs.append(h)
        top = self._with_bias(h)
        inputs.append(top)
        mu = self.theta @ top  # eq. (10) / (1): the SRV units' means
        if self.mean_bound is not None:
            mu = self.mean_bound * np.tanh(mu / self.mean_bound)  # bounded-mean option
        r_hat = self.phi @ top  # eq. (1): each unit's predicted evaluation
        return inputs, outputs, mu, r_hat

    def mean(self, x: np.ndarray) -> np.ndarray:
        """The deterministic command mu(x) (shape (k,)), clipped to the action range."""
        mu = self.forward(x)[2]
        return np.clip(mu, self.action_low, self.action_high)

    def act(self, x: np.ndarray) -> np.ndarray:
        inputs, outputs, mu, r_hat = self.forward(x)
        sigma = np.array([s_of_r(float(rh), self.r_max) for rh in r_hat])  # eq. (1): s(r_hat)
        sigma = np.maximum(self.sigma_scale * sigma, self.sigma_min)
        eps = np.array([self._gauss() for _ in range(self.n_outputs)])
        z = mu + sigma * eps  # eq. (1): z_k ~ N(mu_k, sigma_k)
        self._pending = (inputs, outputs, mu, sigma, r_hat, z)
        self._last_sigma = sigma
        self._last_r_hat = r_hat
        return np.clip(z, self.action_low, self.action_high)

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        if self._pending is None:
            return
        inputs, outputs, mu, sigma, r_hat, z = self._pending
        self._pending = None
        err = float(reinforcement) - r_hat  # r - r_hat_k, shape (k,)
        perturbation = np.array(
            [
                normalized_perturbation(float(zk), float(mk), float(sk))
                for zk, mk, sk in zip(z, mu, sigma, strict=True)
            ]
        )
        e_srv = err * perturbation  # e_SRV_k, used in place of delta (eq. 2 / text after it)
        if self.mean_bound is not None:
            # mu = b tanh(p / b): d mu / d p = 1 - (mu / b)^2 scales the error at the linear sum p.
            e_srv = e_srv * (1.0 - (mu / self.mean_bound) ** 2)
        # Back-propagate e_SRV with the weights of step n (eq. 14), last hidden layer first.
        grads = self._grads
        d = e_srv
        w_above = self.theta
        for layer in range(len(self.hidden_weights) - 1, -1, -1):
            f = outputs[layer]
            d = f * (1.0 - f) * (w_above[:, : f.size].T @ d)  # v_i f'(y_i) delta, summed over units above
            np.outer(d, inputs[layer], out=grads[layer])  # ... times x_j (eq. 14)
            w_above = self.hidden_weights[layer]
        top = inputs[-1]
        self.theta += self.alpha_output * np.outer(e_srv, top)  # eq. (16) = eq. (2)
        self.phi += self.beta * np.outer(err, top)  # eq. (3)
        for w, g in zip(self.hidden_weights, grads, strict=True):
            # eq. (14): w += alpha_hidden * g, in place (the same products and sums, no temporaries)
            np.multiply(g, self.alpha_hidden, out=g)
            w += g
        self.updates += 1
        if failure:
            self.end_episode()

    def end_episode(self) -> None:
        self._pending = None

    def parameters(self) -> dict[str, np.ndarray]:
        arrays = {f"hidden_{i}": w for i, w in enumerate(self.hidden_weights)}
        arrays["theta"] = self.theta
        arrays["phi"] = self.phi
        return arrays

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "n_inputs": self.n_inputs,
            "hidden": self.hidden,
            "n_outputs": self.n_outputs,
            "bias": self.bias,
            "alpha_hidden": self.alpha_hidden,
            "alpha_output": self.alpha_output,
            "beta": self.beta,
            "r_max": self.r_max,
            "sigma_scale": self.sigma_scale,
            "sigma_min": self.sigma_min,
            "action_low": tuple(self.action_low.tolist()),
            "action_high": tuple(self.action_high.tolist()),
            "init_scale": self.init_scale,
            "mean_bound": self.mean_bound,
        }

    def stats(self) -> dict[str, float]:
        return {
            "sigma_mean": float(np.mean(self._last_sigma)),
            "r_hat_mean": float(np.mean(self._last_r_hat)),
            "updates": float(self.updates),
        }

    def _extra_state(self) -> dict[str, Any]:
        return {"updates": self.updates}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self.updates = int(extra.get("updates", 0))
