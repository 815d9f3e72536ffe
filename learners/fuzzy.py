"""The neurofuzzy gripper controller of seed 001 (Fig. 3, section 3.2) and its supervised training.

Structure (seed 001 section 3.2, Fig. 3):
    inputs   slip rate (mm/s, sensor range 0..80) and applied force (mN, sensor range 0..2500);
    fuzzification: 5 slip terms Z, VS, S, M, L and 4 force terms Z, S, M, L, triangular;
    rule layer: 20 fuzzy neurons, one per (slip term, force term) pair, fixed unit input weights;
    rule index = 4 * slip_term + force_term (row-major like Table 1: slip rows, force columns),
    so the paper's R18 (slip L, force S, "the 18th cell counting left-to-right from top-to-bottom")
    is index 17;
    defuzzification: 8 output terms NVS, Z, VS, S, M, L, VL, VVL (motor voltage), centre of sums;
    the trainable weights are the rule confidences w[i, j] (rule i -> output term j), in [0, 1].

Numbers the paper does not give ("appropriate ranges for slip and applied force were determined
experimentally"): the membership centres below are our choice, spread over the sensor ranges with
finer resolution near zero, where the controller works most of the time. Output centres: the
teacher's coarse keys were 0, 1.5, 2.7, 3.9 and 5 V (section 4; the OCR lists five of the "six"
keys), which we take as Z, S, M, L and VVL; NVS = -1.5 V is the gripper's most negative (opening)
drive, and VS = 0.7 V and VL = 4.5 V sit between their neighbours. The gripper's range is
-1.5..+5 V.

Rule firing strength: the product of the slip and force memberships (min is the other common
t-norm; the product is smooth, so the output is differentiable in the inputs too, and it keeps the
rule activations a partition of unity: they sum to 1 everywhere).

Centre of sums (CoS): each rule scales output set j by mu_i w_ij; the sets are summed (not
max-combined), so the output is
    y = sum_ij mu_i w_ij A_j c_j / sum_ij mu_i w_ij A_j
with A_j the area and c_j the centroid of output set j. The output sets are symmetric triangles of
equal width, so A_j cancels and y is the weighted mean of the output centres with weights
g_j = sum_i mu_i w_ij. If no rule fires into any output set (denominator 0) y is ``default_output``.

The activations, the centre of sums, its gradient and the delta rule are computed by the kernels
of :mod:`learners.garic_kernels` (which GARIC's act and learn share), interpreted, or compiled for
a network built with ``fast=True`` (the rig's fast core): the same numbers either way, on any CPU
(every sum in plain index order over the 2^N rules that fire; see that module).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import learners.garic_kernels as _kernels
from learners import jit
from learners.base import Learner

SLIP_TERMS = ("Z", "VS", "S", "M", "L")
FORCE_TERMS = ("Z", "S", "M", "L")
OUTPUT_TERMS = ("NVS", "Z", "VS", "S", "M", "L", "VL", "VVL")

SLIP_CENTRES = (0.0, 5.0, 15.0, 35.0, 80.0)  # mm/s; our choice, the paper gives no numbers
FORCE_CENTRES = (0.0, 500.0, 1200.0, 2500.0)  # mN; our choice, the paper gives no numbers
OUTPUT_CENTRES = (-1.5, 0.0, 0.7, 1.5, 2.7, 3.9, 4.5, 5.0)  # V; see the module docstring
OUTPUT_WIDTH = 1.2  # V, the base of each symmetric output triangle
VOLTAGE_MIN = -1.5
VOLTAGE_MAX = 5.0
OUTPUT_SPAN = VOLTAGE_MAX - VOLTAGE_MIN  # 6.5 V, normalises the supervised stopping criterion


def _centres(values: Sequence[float], name: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) < 2:
        raise ValueError(f"{name} needs at least 2 centres, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be finite, got {out}")
    if any(b <= a for a, b in itertools.pairwise(out)):
        raise ValueError(f"{name} must be strictly increasing, got {out}")
    return out


def _names(names: Sequence[str] | None, default: tuple[str, ...], n: int, prefix: str) -> tuple[str, ...]:
    if names is None:
        return default if len(default) == n else tuple(f"{prefix}{k}" for k in range(n))
    out = tuple(str(s) for s in names)
    if len(out) != n:
        raise ValueError(f"{len(out)} {prefix} term names for {n} centres")
    return out


def memberships(x: float, centres: Sequence[float]) -> np.ndarray:
    """Triangular memberships of ``x`` in the terms centred at ``centres`` (sorted, strictly increasing).

    Term k peaks (1) at centres[k] and falls linearly to 0 at centres[k - 1] and centres[k + 1];
    the first and last terms are shoulders, 1 beyond their centre. The memberships sum to 1.

    Raises:
        ValueError: if ``x`` is NaN or the centres are not strictly increasing.
    """
    c = _centres(centres, "centres")
    k, t = _kernels.interval(float(x), np.array(c), 0, len(c))
    mu = np.zeros(len(c))
    mu[k] = 1.0 - t
    mu[k + 1] += t
    return mu


def _initial_weights(
    shape: tuple[int, int], weights: np.ndarray | None, rng: np.random.Generator | None, initial_weight: float
) -> np.ndarray:
    """Rule confidences to start from: given, uniform random in [0, 1), or all ``initial_weight``;
    clipped to [0, 1].

    Raises:
        ValueError: if ``weights`` has another shape.
    """
    if weights is not None:
        w = np.array(weights, dtype=float)
        if w.shape != shape:
            raise ValueError(f"weights have shape {w.shape}, expected {shape}")
    elif rng is not None:
        w = rng.uniform(0.0, 1.0, size=shape)
    else:
        w = np.full(shape, float(initial_weight))
    return np.clip(w, 0.0, 1.0)


def _observation(x: Sequence[float] | np.ndarray) -> np.ndarray:
    """``x`` as the kernels take it: a float64 array of its own (C order, writable)."""
    v = np.asarray(x, dtype=float)
    if v.ndim != 1 or not (v.flags.c_contiguous and v.flags.writeable):
        v = np.array(v, dtype=float, ndmin=1).ravel()
    return v


class _CentreOfSums:
    """What :class:`NeurofuzzyNetwork` and :class:`FuzzyGrid` share: the grid of rules over the
    inputs' triangular terms, its centre-of-sums output and the gradient, all computed by the
    kernels of :mod:`learners.garic_kernels` (interpreted, or compiled if ``fast``)."""

    w: np.ndarray
    areas: np.ndarray
    centres: np.ndarray
    _area_centres: np.ndarray
    default_output: float
    n_rules: int
    n_outputs: int
    fast: bool

    def _build_kernels(self, input_centres: Sequence[Sequence[float]], fast: bool) -> None:
        """Pack the constants the kernels read and select (compile, or load from numba's cache)
        the kernels: the network is ready for the loop once built."""
        self.fast = bool(fast)
        self.kernel_constants = _kernels.pack_network(
            input_centres, self.areas, self.centres, self._area_centres, self.default_output
        )
        self._ws = _kernels.new_workspace(self.kernel_constants)
        self._evaluate = jit.select(_kernels.network_evaluate, self.fast)
        self._gradient = jit.select(_kernels.network_gradient, self.fast)
        self._delta_rule = jit.select(_kernels.network_delta_rule, self.fast)
        self._delta_rule_epoch = jit.select(_kernels.network_delta_rule_epoch, self.fast)

    def _activations(self) -> np.ndarray:
        """The full rule activations mu (n_rules,) from the firing rules the last kernel left."""
        nf = int(self.kernel_constants[_kernels.A_N_FIRING])
        mu = np.zeros(self.n_rules)
        mu[self._ws[:nf].astype(np.int64)] = self._ws[nf : 2 * nf]
        return mu

    def evaluate_vector(self, x: Sequence[float] | np.ndarray) -> tuple[np.ndarray, float, float]:
        """(rule activations mu, output y, CoS denominator) for observation ``x`` (its first
        entries are the inputs).

        Raises:
            ValueError: if an input is NaN or ``x`` is too short.
        """
        y, den = self._evaluate(_observation(x), self.kernel_constants, self._ws, self.w)
        return self._activations(), y, den

    def output(self, x: Sequence[float] | np.ndarray) -> float:
        """The centre-of-sums output for observation ``x`` (``default_output`` where no rule fires
        into any output set).

        Raises:
            ValueError: if an input is NaN or ``x`` is too short.
        """
        return self._evaluate(_observation(x), self.kernel_constants, self._ws, self.w)[0]

    def gradient_vector(self, x: Sequence[float] | np.ndarray) -> np.ndarray:
        """dy/dw at observation ``x``, shape (n_rules, n_outputs): mu_i A_j (c_j - y) / den.

        Where the denominator is 0 the output is the constant default and jumps to c_j as soon as
        any w_ij of a firing rule becomes positive: there is no derivative, and zeros are returned.

        Raises:
            ValueError: if an input is NaN or ``x`` is too short.
        """
        grad = np.empty_like(self.w)
        self._gradient(_observation(x), self.kernel_constants, self._ws, self.w, grad)
        return grad


class NeurofuzzyNetwork(_CentreOfSums):
    """The Fig. 3 network: slip and force in, motor voltage out, rule confidences ``w`` trainable.

    Args:
        slip_centres: centres of the slip terms (mm/s), strictly increasing.
        force_centres: centres of the force terms (mN), strictly increasing.
        output_centres: centroids of the output terms (V).
        output_width: base width (V) of every output triangle (equal widths: CoS is a weighted mean).
        default_output: the output (V) when no rule fires into any output set.
        weights: initial rule confidences, shape (n_slip * n_force, n_output); clipped to [0, 1].
        rng: if given (and ``weights`` is not), confidences start uniform in [0, 1) (seed 001
            section 8: "different initial, random weight settings").
        initial_weight: otherwise every confidence starts at this value.
        slip_terms, force_terms, output_terms: term names (default: the paper's).
        fast: run the network's kernels compiled (the fast core; :mod:`hil.core.numerics` decides
            for the rig), else interpreted: the same results either way.
    """

    def __init__(
        self,
        slip_centres: Sequence[float] = SLIP_CENTRES,
        force_centres: Sequence[float] = FORCE_CENTRES,
        output_centres: Sequence[float] = OUTPUT_CENTRES,
        *,
        output_width: float = OUTPUT_WIDTH,
        default_output: float = 0.0,
        weights: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
        initial_weight: float = 0.5,
        slip_terms: Sequence[str] | None = None,
        force_terms: Sequence[str] | None = None,
        output_terms: Sequence[str] | None = None,
        fast: bool = False,
    ) -> None:
        self.slip_centres = _centres(slip_centres, "slip_centres")
        self.force_centres = _centres(force_centres, "force_centres")
        out = tuple(float(v) for v in output_centres)
        if not out or not all(math.isfinite(v) for v in out):
            raise ValueError(f"output_centres must be finite and non-empty, got {out}")
        self.output_centres = out
        if not (math.isfinite(output_width) and output_width > 0.0):
            raise ValueError(f"output_width must be positive, got {output_width}")
        self.output_width = float(output_width)
        self.default_output = float(default_output)
        self.slip_terms = _names(slip_terms, SLIP_TERMS, len(self.slip_centres), "slip")
        self.force_terms = _names(force_terms, FORCE_TERMS, len(self.force_centres), "force")
        self.output_terms = _names(output_terms, OUTPUT_TERMS, len(out), "out")
        self.n_slip = len(self.slip_centres)
        self.n_force = len(self.force_centres)
        self.n_rules = self.n_slip * self.n_force
        self.n_outputs = len(out)
        self.centres = np.array(out)
        # Area of each output set: a triangle of height 1 and base output_width. All equal, so they
        # cancel in the CoS ratio; kept so the formula reads as the paper's method.
        self.areas = np.full(self.n_outputs, 0.5 * self.output_width)
        self._area_centres = self.areas * self.centres
        self.w = _initial_weights((self.n_rules, self.n_outputs), weights, rng, initial_weight)
        self._build_kernels((self.slip_centres, self.force_centres), fast)

    # --- weights --------------------------------------------------------------------------------

    @property
    def weights(self) -> np.ndarray:
        """The rule confidence matrix ``w`` (a view: changes write through)."""
        return self.w

    @weights.setter
    def weights(self, value: np.ndarray) -> None:
        value = np.asarray(value, dtype=float)
        if value.shape != self.w.shape:
            raise ValueError(f"weights have shape {value.shape}, expected {self.w.shape}")
        np.clip(value, 0.0, 1.0, out=self.w)

    def copy(self) -> NeurofuzzyNetwork:
        """An independent network with the same structure and a copy of the weights."""
        return NeurofuzzyNetwork(
            self.slip_centres,
            self.force_centres,
            self.output_centres,
            output_width=self.output_width,
            default_output=self.default_output,
            weights=self.w,
            slip_terms=self.slip_terms,
            force_terms=self.force_terms,
            output_terms=self.output_terms,
            fast=self.fast,
        )

    # --- evaluation -----------------------------------------------------------------------------

    def slip_memberships(self, slip: float) -> np.ndarray:
        return memberships(slip, self.slip_centres)

    def force_memberships(self, force: float) -> np.ndarray:
        return memberships(force, self.force_centres)

    def rule_activations(self, slip: float, force: float) -> np.ndarray:
        """Firing strength of each rule, shape (n_rules,): the product of its slip and force
        memberships; at most four rules fire, (ks | ks+1) x (kf | kf+1)."""
        return self.evaluate(slip, force)[0]

    def evaluate(self, slip: float, force: float) -> tuple[np.ndarray, float, float]:
        """(rule activations mu, output y, CoS denominator) for ``slip`` (mm/s) and ``force`` (mN).

        Raises:
            ValueError: if slip or force is NaN.
        """
        return self.evaluate_vector(np.array((float(slip), float(force))))

    def forward(self, slip: float, force: float) -> float:
        """The motor voltage (V) for ``slip`` (mm/s) and ``force`` (mN): centre of sums.

        Raises:
            ValueError: if slip or force is NaN.
        """
        return self.output(np.array((float(slip), float(force))))

    def describe(self) -> dict[str, Any]:
        """The structure that gives the weights their meaning (for state_dicts)."""
        return {
            "slip_centres": self.slip_centres,
            "force_centres": self.force_centres,
            "output_centres": self.output_centres,
            "output_width": self.output_width,
            "default_output": self.default_output,
        }

    def gradient(self, slip: float, force: float) -> np.ndarray:
        """dy/dw, shape (n_rules, n_outputs) (analytic; see :meth:`gradient_vector`)."""
        return self.gradient_vector(np.array((float(slip), float(force))))

    def rule_label(self, i: int) -> str:
        s, f = divmod(i, self.n_force)
        return f"R{i + 1}: if slip is {self.slip_terms[s]} and force is {self.force_terms[f]}"


# --- supervised training (seed 001 section 4) -------------------------------------------------------


@dataclass
class TrainResult:
    """Outcome of :func:`train_supervised`.

    ``mse_history[e]`` is epoch e's criterion value: the mean of (d - y)^2 over the epoch's samples
    (each taken just before that sample's update, as in on-line back-propagation) divided by
    ``output_span ** 2``.
    """

    epochs: int
    mse_history: list[float] = field(default_factory=list)
    converged: bool = False
    stopped: bool = False  # should_stop() asked for it


def delta_rule_step(
    net: NeurofuzzyNetwork,
    slip: float,
    force: float,
    target: float,
    dw: np.ndarray,
    lr: float = 0.5,
    momentum: float = 0.5,
) -> float:
    """One on-line delta-rule-with-momentum update (seed 001 section 4); returns the error d - y.

    dw_ij(n) = lr delta_j(n) x_i(n) + m dw_ij(n-1), where x_i = mu_i is the rule unit's output and
    the local gradient delta_j = (d - y) dy/dg_j = (d - y) A_j (c_j - y) / den, so
    delta_j x_i = (d - y) dy/dw_ij: gradient descent on (d - y)^2 / 2. ``dw`` (the previous
    increment) is updated in place; the weights are clipped to [0, 1] afterwards, while dw keeps
    the computed increment. (The kernel :func:`learners.garic_kernels.delta_rule_step`, compiled
    if the network is ``fast``.)

    Raises:
        ValueError: if slip or force is NaN.
    """
    return net._delta_rule(
        np.array((float(slip), float(force))),
        float(target),
        net.kernel_constants,
        net._ws,
        net.w,
        dw,
        float(lr),
        float(momentum),
    )


def train_supervised(
    net: NeurofuzzyNetwork,
    inputs: np.ndarray,
    targets: np.ndarray,
    lr: float = 0.5,
    momentum: float = 0.5,
    stop_mse: float = 0.002,
    max_epochs: int = 1000,
    rng: np.random.Generator | None = None,
    shuffle: bool = True,
    *,
    output_span: float = OUTPUT_SPAN,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Train ``net.w`` in place by the on-line delta rule with momentum (seed 001 section 4).

    An epoch is one pass over the samples (in a fresh random order if ``shuffle``), one update per
    sample. lr = momentum = 0.5 are the paper's.

    Stopping criterion. The OCR reads "the average squared error per epoch reduced to less than
    0.2%", with a garbled sum over |d_i - y_i|^2, N = 8200. A raw mean squared error in V^2 has no
    natural "percent", so we read it as relative to the output range: stop when
    mean((d - y)^2) / output_span^2 < stop_mse, with output_span = 5 - (-1.5) = 6.5 V and
    stop_mse = 0.002 (an RMS error below ~4.5 % of the range, ~0.29 V).

    Args:
        inputs: shape (N, 2): slip (mm/s), force (mN).
        targets: shape (N,): desired voltage (V).
        rng: source of the shuffling (a fresh unseeded Generator if None and ``shuffle``).
        should_stop: checked before every epoch; training returns (``stopped=True``) when it
            answers True, so a background thread can be told to finish.

    An epoch is one call of the kernel :func:`learners.garic_kernels.network_delta_rule_epoch`
    (compiled if the network is ``fast``).

    Raises:
        ValueError: for inputs or targets of the wrong shape, a non-positive ``output_span``, or
            a NaN input.
    """
    x = np.asarray(inputs, dtype=float)
    d = np.asarray(targets, dtype=float)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"inputs must have shape (N, 2), got {x.shape}")
    if d.shape != (x.shape[0],):
        raise ValueError(f"targets must have shape ({x.shape[0]},), got {d.shape}")
    if not output_span > 0.0:
        raise ValueError(f"output_span must be positive, got {output_span}")
    n = x.shape[0]
    result = TrainResult(epochs=0)
    if n == 0:
        return result
    if shuffle and rng is None:
        rng = np.random.default_rng()
    x = np.ascontiguousarray(x)
    d = np.ascontiguousarray(d)
    norm = 1.0 / (n * output_span * output_span)
    dw = np.zeros_like(net.w)
    in_order = np.arange(n, dtype=np.int64)
    for _ in range(max_epochs):
        if should_stop is not None and should_stop():
            result.stopped = True
            break
        order = rng.permutation(n).astype(np.int64, copy=False) if shuffle and rng is not None else in_order
        sse = net._delta_rule_epoch(
            x, d, order, net.kernel_constants, net._ws, net.w, dw, float(lr), float(momentum)
        )
        result.epochs += 1
        result.mse_history.append(sse * norm)
        if sse * norm < stop_mse:
            result.converged = True
            break
    return result


# --- Table 1 rendering ----------------------------------------------------------------------------


def _consequents(net: NeurofuzzyNetwork, i: int, threshold: float) -> list[tuple[str, float]]:
    row = net.w[i]
    order = sorted((j for j in range(net.n_outputs) if row[j] >= threshold), key=lambda j: -row[j])
    return [(net.output_terms[j], float(row[j])) for j in order]


def rule_table(net: NeurofuzzyNetwork, threshold: float = 0.05) -> list[str]:
    """One line per rule, Table 1's content: the output terms with confidence >= ``threshold``.

    e.g. ``R18: if slip is L and force is S then voltage is VL (0.80), L (0.20)``; rules are
    numbered from 1 left-to-right, top-to-bottom (slip rows, force columns) as in the paper.
    """
    lines = []
    for i in range(net.n_rules):
        cons = _consequents(net, i, threshold)
        then = ", ".join(f"{name} ({c:.2f})" for name, c in cons) if cons else "nothing"
        lines.append(f"{net.rule_label(i)} then voltage is {then}")
    return lines


def rule_grid(net: NeurofuzzyNetwork, threshold: float = 0.05) -> str:
    """Table 1's layout: slip terms down, force terms across, each cell its consequents."""
    cells = [
        [
            " ".join(f"{name} {c:.2f}" for name, c in _consequents(net, s * net.n_force + f, threshold))
            or "-"
            for f in range(net.n_force)
        ]
        for s in range(net.n_slip)
    ]
    head = max(len("slip\\force"), *(len(t) for t in net.slip_terms))
    widths = [max(len(net.force_terms[f]), *(len(row[f]) for row in cells)) for f in range(net.n_force)]
    lines = [
        " | ".join(
            ["slip\\force".ljust(head)] + [t.ljust(w) for t, w in zip(net.force_terms, widths, strict=True)]
        )
    ]
    lines.append("-+-".join(["-" * head] + ["-" * w for w in widths]))
    for term, row in zip(net.slip_terms, cells, strict=True):
        lines.append(" | ".join([term.ljust(head)] + [c.ljust(w) for c, w in zip(row, widths, strict=True)]))
    return "\n".join(line.rstrip() for line in lines)


class FuzzyGrid(_CentreOfSums):
    """The Fig. 3 network generalised to any number of inputs: one rule per cell of the grid of
    input terms (product firing strength), the same output terms, rule confidences and centre of
    sums. With the beam's four state variables in 5, 6, 3 and 2 terms it has the 180 rules of seed
    000's boxes, so GARIC can run the beam over the same partition the SRV learner uses.

    Args:
        input_centres: for each input, the centres of its triangular terms (strictly increasing).
        output_centres: centroids of the output terms, in action units.
        output_width: base width of every output triangle.
        weights, rng, initial_weight: initial rule confidences, as :class:`NeurofuzzyNetwork`.
        fast: run the kernels compiled, as :class:`NeurofuzzyNetwork`.
    """

    def __init__(
        self,
        input_centres: Sequence[Sequence[float]],
        output_centres: Sequence[float],
        *,
        output_width: float = OUTPUT_WIDTH,
        default_output: float = 0.0,
        weights: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
        initial_weight: float = 0.5,
        fast: bool = False,
    ) -> None:
        self.input_centres = tuple(_centres(c, f"input_centres[{i}]") for i, c in enumerate(input_centres))
        if not self.input_centres:
            raise ValueError("a fuzzy grid needs at least one input")
        self.output_centres = tuple(float(v) for v in output_centres)
        self.output_width = float(output_width)
        self.default_output = float(default_output)
        self.centres = np.array(self.output_centres)
        self.n_outputs = len(self.output_centres)
        self.areas = np.full(self.n_outputs, 0.5 * self.output_width)
        self._area_centres = self.areas * self.centres
        self.n_rules = int(np.prod([len(c) for c in self.input_centres]))
        self.w = _initial_weights((self.n_rules, self.n_outputs), weights, rng, initial_weight)
        self._build_kernels(self.input_centres, fast)

    def rule_activations(self, x: Sequence[float] | np.ndarray) -> np.ndarray:
        """Firing strengths, row-major over the inputs (first input slowest, like the boxes); at
        most 2^N rules fire.

        Raises:
            ValueError: if an input is NaN or ``x`` is too short.
        """
        return self.evaluate_vector(x)[0]

    def describe(self) -> dict[str, Any]:
        return {
            **{f"input{i}_centres": c for i, c in enumerate(self.input_centres)},
            "output_centres": self.output_centres,
            "output_width": self.output_width,
            "default_output": self.default_output,
        }


class NeurofuzzyController(Learner):
    """The neurofuzzy network as a fixed controller: the supervised baseline of seed 001 (section
    4, Fig. 9), which acts on what it was trained on and learns nothing on-line."""

    kind = "neurofuzzy"
    structure = ("slip_centres", "force_centres", "output_centres")

    def __init__(self, net: NeurofuzzyNetwork) -> None:
        self.asn = net

    def act(self, x: np.ndarray) -> np.ndarray:
        return np.array([self.asn.forward(float(x[0]), float(x[1]))])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        return None

    def end_episode(self) -> None:
        return None

    def parameters(self) -> dict[str, np.ndarray]:
        return {"w": self.asn.w}

    def hyperparameters(self) -> dict[str, Any]:
        net = self.asn
        return {
            "slip_centres": net.slip_centres,
            "force_centres": net.force_centres,
            "output_centres": net.output_centres,
            "output_width": net.output_width,
        }
