"""Seed 001's kernels (learners/garic_kernels.py): compiled == interpreted bit for bit, and both
against the numpy formulations they replaced (the oracles below) to 1e-12 relative, on hostile
inputs: inputs beyond the term centres on both sides and exactly on them, all-zero rule
confidences (the default output), saturated action limits, large r_hat (the sigma cap), diverging
AEN weights (exp overflow), NaN inputs (ValueError), confidences loaded outside [0, 1].

The oracles are the project's former numpy code: ``mu @ w`` and ``g @ areas`` for the centre of
sums, ``np.outer`` for its gradient, ``np.exp`` over arrays for the AEN, numpy's successive outer
products for a grid's rule activations, bisect for the intervals.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

import learners.garic_kernels as kernels
from learners import jit
from learners.fuzzy import FuzzyGrid, NeurofuzzyNetwork, train_supervised
from learners.garic import GARIC

needs_numba = pytest.mark.skipif(not jit.available(), reason="numba cannot compile here")
RTOL = 1e-12
BEAM_CENTRES = [
    [-0.19, -0.095, 0.0, 0.095, 0.19],
    [-0.3, -0.18, -0.06, 0.06, 0.18, 0.3],
    [-0.105, 0.0, 0.105],
    [-1.0, 1.0],
]
BEAM_OUTPUTS = [-1.0, -0.5, -0.2, 0.0, 0.2, 0.5, 1.0]
BEAM_SCALES = (0.19, 0.3, 0.105, 1.0)


# --- the oracles: the numpy formulations -----------------------------------------------------------


def oracle_interval(x: float, centres: tuple[float, ...]) -> tuple[int, float]:
    if x != x:
        raise ValueError("input is NaN")
    k = bisect.bisect_right(centres, x) - 1
    if k < 0:
        return 0, 0.0
    if k >= len(centres) - 1:
        return len(centres) - 2, 1.0
    return k, (x - centres[k]) / (centres[k + 1] - centres[k])


def oracle_activations(x: np.ndarray, input_centres: list[tuple[float, ...]]) -> np.ndarray:
    mu = np.ones(1)
    for value, centres in zip(x, input_centres, strict=False):
        k, t = oracle_interval(float(value), centres)
        m = np.zeros(len(centres))
        m[k] = 1.0 - t
        m[k + 1] += t
        mu = np.outer(mu, m).ravel()
    return mu


def oracle_cos(net: Any, mu: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    g = mu @ w
    den = float(g @ net.areas)
    if den <= 0.0:
        return net.default_output, 0.0
    return float(g @ net._area_centres) / den, den


def oracle_gradient(net: Any, mu: np.ndarray, y: float, den: float) -> np.ndarray:
    if den <= 0.0:
        return np.zeros((mu.size, net.n_outputs))
    return np.outer(mu, net.areas * (net.centres - y) / den)


def centres_of(net: Any) -> list[tuple[float, ...]]:
    return list(net.input_centres) if isinstance(net, FuzzyGrid) else [net.slip_centres, net.force_centres]


class OracleGARIC:
    """GARIC's former numpy act and learn, on a copy of a kernel learner's state (:meth:`sync`)."""

    def __init__(self, g: GARIC) -> None:
        self.g = g
        self.centres = centres_of(g.asn)
        self.sync()

    def sync(self) -> None:
        g = self.g
        self.a, self.b, self.c = g.a.copy(), g.b.copy(), g.c.copy()
        self.w, self.dw = g.asn.w.copy(), g.dw.copy()
        self.voltage, self.r_hat_prev, self.start = g._last_voltage, g._r_hat, g._start

    def z(self, x: np.ndarray, voltage: float) -> np.ndarray:
        g = self.g
        z = [float(v) / s for v, s in zip(x, g.input_scales, strict=False)]
        z.append((voltage + g.voltage_offset) / g.voltage_scale)
        return np.array([1.0, *z] if g.aen_bias else z)

    def aen(self, z: np.ndarray) -> tuple[np.ndarray, float]:
        with np.errstate(over="ignore"):
            y = 1.0 / (1.0 + np.exp(-(z @ self.a)))
        return y, float(self.b @ z + self.c @ y)

    def aen_size(self, z: np.ndarray, y: np.ndarray) -> float:
        """The size of v's terms, sum |b_i z_i| + sum |c_j y_j|, each y_j's relative error scaled by
        its input's size (exp turns an ulp of s into |s| ulps of e^s): what v's rounding is
        relative to, however much of it cancels."""
        s_size = np.abs(z) @ np.abs(self.a)
        return float(np.abs(self.b) @ np.abs(z) + (np.abs(self.c) * np.abs(y)) @ (1.0 + s_size))

    def act(self, x: np.ndarray, noise: float) -> float:
        g = self.g
        self._z = self.z(x, self.voltage)
        self._y, self._v = self.aen(self._z)
        self._mu = oracle_activations(x, self.centres)
        self._f, self._den = oracle_cos(g.asn, self._mu, self.w)
        # The size of f's rounding: its numerator's terms (output centres of both signs cancel).
        terms = np.abs(self._mu @ self.w) @ np.abs(g.asn._area_centres)
        self._f_size = abs(self._f) + (float(terms) / self._den if self._den > 0.0 else 0.0)
        sigma = math.exp(min(-self.r_hat_prev, 700.0))
        sigma = min(max(sigma, g.sigma_min), g.sigma_max)
        lo, hi = g.action_limits
        applied = min(max(self._f + sigma * noise, lo), hi)
        self._perturbation = abs(sigma * noise)
        self._s = (applied - self._f) / sigma if sigma > 0.0 else 0.0
        self.voltage = applied
        return applied

    def learn(self, r: float, x_next: np.ndarray, failure: bool) -> float:
        """One learn step; also sets ``cond``, the relative condition of the step's factors (how
        many ulps of error in the inputs each part turns into, to first order): r_hat's, s's and
        dv/df's, where a sum cancels most of its terms."""
        g = self.g
        z_next = self.z(x_next, self.voltage)
        y_next = None
        size = abs(r) + self.aen_size(self._z, self._y)
        if self.start:
            r_hat = 0.0
        elif failure:
            r_hat = r - self._v
        else:
            y_next, v_next = self.aen(z_next)
            r_hat = r + g.gamma * v_next - self._v
            size += g.gamma * self.aen_size(z_next, y_next)
        cond = 1.0 + (size / abs(r_hat) if r_hat != 0.0 else 0.0)
        # s = (f' - f) / sigma: where sigma is ulps of f (r_hat(t-1) >> 1), f' - f is all rounding.
        delta = abs(self.voltage - self._f) or self._perturbation  # f' = f: all of it rounded away
        if delta > 0.0:
            cond += (abs(self.voltage) + self._f_size) / delta
        step = g.eta * r_hat * self._s
        if step != 0.0 and g.asn_update == "aen-gradient":
            y = self.aen(z_next)[0] if y_next is None else y_next
            terms = self.c * y * (1.0 - y) * self.a[-1]
            dv_df = float(self.b[-1] + terms.sum())
            step *= float(self.b[-1] + (self.c * y * (1.0 - y)) @ self.a[-1]) / g.voltage_scale
            if dv_df != 0.0:
                # Each term's relative error in ulps: y's (1 + |s|, through exp), and 1 - y's,
                # which loses y's leading digits where y is near 1.
                s_size = 1.0 + np.abs(z_next) @ np.abs(self.a)
                with np.errstate(divide="ignore", invalid="ignore"):
                    per = s_size * (1.0 + y / (1.0 - y)) + 1.0 / (1.0 - y)
                per = np.where(terms != 0.0, per, 0.0)
                cond += (abs(self.b[-1]) + float(np.abs(terms) @ per)) / abs(dv_df)
        self.cond = cond
        if r_hat != 0.0:
            y, z = self._y, self._z
            self.a += (g.beta2 * r_hat) * np.outer(z, y * (1.0 - y) * (self.c > 0.0))
            self.b += (g.beta1 * r_hat) * z
            self.c += (g.beta1 * r_hat) * y
        self.dw *= g.momentum
        if step != 0.0:
            self.dw += step * oracle_gradient(g.asn, self._mu, self._f, self._den)
        self.w += self.dw
        self.dw_added = self.dw.copy()  # what the confidences got, before the clip
        np.clip(self.w, 0.0, 1.0, out=self.w)
        self.start, self.r_hat_prev = False, r_hat
        if failure:  # end_episode
            self.dw[...] = 0.0
            self.start, self.r_hat_prev, self.voltage = True, 0.0, g.initial_voltage
        return r_hat


def close(
    actual: Any, expected: Any, what: str, before: Any = None, cond: float = 1.0, increment: Any = None
) -> None:
    """Within RTOL of the expected value. For an update from ``before`` whose increment has the
    relative condition ``cond``: within RTOL of the old value's size plus ``cond`` times the
    increment's. numpy's exp and BLAS sums differ from libm's and the kernels' by an ulp, and
    differently under each CPU setting; an increment computed from sums that cancel (r_hat near 0
    from v's of 1e3, a perturbation f' - f far below f) carries those ulps magnified, and an
    increment that cancels most of a weight leaves its last bits in a small result. ``increment``:
    the step's own increment where the result hides it (a clipped confidence: the dw added)."""
    if before is None:
        np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=1e-14, err_msg=what)
        return
    if not math.isfinite(cond):
        return  # the step's increment is rounding noise in both: nothing to compare it with
    a, e, b = (np.asarray(v, dtype=float) for v in (actual, expected, before))
    # Either side's increment: the two computations are held to each other, neither is exact.
    step = np.maximum(np.abs(e - b), np.abs(a - b))
    if increment is not None:
        step = np.maximum(step, np.abs(np.asarray(increment, dtype=float)))
    with np.errstate(over="ignore", invalid="ignore"):
        scale = np.abs(b) + cond * step
    bad = ~(np.abs(a - e) <= RTOL * scale + 1e-14) & ~(np.isnan(a) & np.isnan(e))
    assert not bad.any(), f"{what}: {a[bad][:3]} against {e[bad][:3]} (scale {scale[bad][:3]})"


# --- hostile streams ----------------------------------------------------------------------------------


def hostile_x(rng: np.random.Generator, centres: list[tuple[float, ...]]) -> np.ndarray:
    """Each input uniform over its range and a quarter beyond on both sides, or exactly on a centre."""
    x = []
    for c in centres:
        span = c[-1] - c[0]
        if rng.random() < 0.3:
            x.append(float(rng.choice(c)))
        else:
            x.append(float(rng.uniform(c[0] - 0.25 * span, c[-1] + 0.25 * span)))
    return np.array(x)


def hostile_stream(
    seed: int, centres: list[tuple[float, ...]], n: int
) -> Iterator[tuple[np.ndarray, float, np.ndarray, bool, float, str]]:
    """(x, noise, x_next, failure, reinforcement, event): failures every ~40 steps, large
    reinforcements now and then (r_hat far from 0: sigma at its cap or 0, saturated actions),
    and events for the test to apply (``diverge``: huge AEN weights; ``zero``: w = 0)."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        r = float(rng.uniform(-0.3, 0.2))
        if k % 23 == 11:
            r = float(rng.choice((-2000.0, 1500.0, -40.0, 30.0)))
        event = "diverge" if k % 211 == 100 else "zero" if k % 307 == 200 else ""
        failure = bool(rng.random() < 1 / 40)
        noise = float(rng.standard_normal() * (1.0 if k % 17 else 50.0))
        yield hostile_x(rng, centres), noise, hostile_x(rng, centres), failure, -1.0 if failure else r, event


def apply_event(g: GARIC, event: str, rng: np.random.Generator) -> None:
    if event == "diverge":  # s_j = sum x_i a_ij far beyond exp's range: sigmoid saturates, no overflow
        g.a[...] = rng.choice((-1e3, 1e3), size=g.a.shape)
        g.b[...] = rng.uniform(-1e2, 1e2, size=g.b.shape)
    elif event == "zero":  # no rule fires into any output set: the default output, no gradient
        g.asn.w[...] = 0.0


ASN_KINDS = ["gripper", "gripper-bias", "grid"]


def make_garic(kind: str, fast: bool, asn_update: str = "aen-gradient", seed: int = 11) -> GARIC:
    rng = np.random.default_rng(seed)
    common: dict[str, Any] = {"asn_update": asn_update, "fast": fast}
    if kind == "grid":
        grid = FuzzyGrid(BEAM_CENTRES, BEAM_OUTPUTS, output_width=0.3, rng=rng, fast=fast)
        return GARIC(
            grid, rng, input_scales=BEAM_SCALES, action_limits=(-1.0, 1.0), beta1=0.05, beta2=0.05, **common
        )
    net = NeurofuzzyNetwork(rng=rng, fast=fast)
    return GARIC(net, rng, aen_bias=kind == "gripper-bias", sigma_max=50.0, **common)


def feed(g: GARIC, noise: float) -> None:
    g._gauss = lambda: noise  # type: ignore[method-assign]  # the SAM's draw, as the test gives it


def full_state(g: GARIC) -> dict[str, Any]:
    return {
        "aen": g._aen.copy(),
        "w": g.asn.w.copy(),
        "dw": g.dw.copy(),
        "st": g._st.copy(),
        "scalars": np.array([g._last_voltage, g._r_hat, g._r_hat_shown, g._start, g._pending, g.updates]),
    }


def assert_identical(x: dict[str, Any], y: dict[str, Any]) -> None:
    for key, value in x.items():
        np.testing.assert_array_equal(y[key], value, err_msg=key)  # NaN where NaN: equal


# --- GARIC: the kernels against the oracle, step by step -----------------------------------------------


@pytest.mark.parametrize("asn_update", ["aen-gradient", "reinforce"])
@pytest.mark.parametrize("kind", ASN_KINDS)
def test_garic_kernels_follow_the_numpy_oracle_step_by_step(kind: str, asn_update: str) -> None:
    g = make_garic(kind, fast=False, asn_update=asn_update)
    oracle = OracleGARIC(g)
    events = np.random.default_rng(1)
    seen = {"default": 0, "saturated": 0, "capped": 0, "overflow": 0}
    for x, noise, x_next, failure, r, event in hostile_stream(3, oracle.centres, 900):
        apply_event(g, event, events)
        oracle.sync()  # each step from the kernel's state: the step's arithmetic, not a drift
        feed(g, noise)
        applied = g.act(x)[0]
        close(applied, oracle.act(x, noise), "action")
        close(g.stats()["f"], oracle._f, "f")
        close(g.stats()["v"], oracle._v, "v")
        seen["default"] += oracle._den == 0.0
        seen["saturated"] += applied in g.action_limits
        seen["capped"] += -g._r_hat > 700.0
        seen["overflow"] += bool(np.any(np.abs(oracle._z @ oracle.a) > 710.0))
        before = {name: getattr(oracle, name).copy() for name in ("a", "b", "c", "w", "dw")}
        g.learn(r, x_next, failure)
        close(g._r_hat_shown, oracle.learn(r, x_next, failure), "r_hat")
        for name in ("a", "b", "c", "dw"):
            close(getattr(g, name), getattr(oracle, name), name, before[name], oracle.cond)
        added = np.maximum(
            np.abs(oracle.dw_added), np.abs(g.dw)
        )  # (the kernel's: unless a failure cleared it)
        close(g.asn.w, oracle.w, "w", before["w"], oracle.cond, increment=added)
    assert all(count > 0 for count in seen.values()), seen  # the stream reached every hostile case


def test_garic_refuses_a_nan_input_and_changes_nothing() -> None:
    for fast in [False] + ([True] if jit.available() else []):
        g = make_garic("gripper", fast)
        g.act(np.array([10.0, 500.0]))
        g.learn(0.1, np.array([11.0, 520.0]), False)
        before = full_state(g)
        for x in (np.array([math.nan, 10.0]), np.array([10.0, math.nan])):
            with pytest.raises(ValueError, match="NaN"):
                g.act(x)
        with pytest.raises(ValueError, match="fewer entries"):
            g.act(np.array([10.0]))
        assert_identical(before, full_state(g))


def test_garic_wakes_every_rule_when_a_state_is_loaded() -> None:
    """Rules whose momentum is 0 are skipped while their confidences stay in [0, 1]; a loaded
    state may put them anywhere, and the next learn clips them all, as the oracle's does."""
    g = make_garic("grid", fast=False)
    x = np.array([0.01, 0.02, 0.0, 0.1])
    for _ in range(30):
        g.act(x)
        g.learn(0.1, x, False)
    state = g.state_dict()
    state["arrays"]["w"][:] = np.linspace(-0.5, 1.5, state["arrays"]["w"].size).reshape(g.asn.w.shape)
    g.load_state_dict(state)
    oracle = OracleGARIC(g)
    for step in range(3):
        feed(g, 0.3)
        close(g.act(x)[0], oracle.act(x, 0.3), "action")
        g.learn(0.2, x, False)
        oracle.learn(0.2, x, False)
        close(g.asn.w, oracle.w, f"w after step {step}")
    assert g.asn.w.min() == 0.0 and g.asn.w.max() == 1.0


# --- GARIC: compiled == interpreted, bit for bit ---------------------------------------------------


@needs_numba
@pytest.mark.parametrize("asn_update", ["aen-gradient", "reinforce"])
@pytest.mark.parametrize("kind", ASN_KINDS)
def test_garic_compiled_is_the_interpreted_bit_for_bit(kind: str, asn_update: str) -> None:
    ref = make_garic(kind, fast=False, asn_update=asn_update)
    fast = make_garic(kind, fast=True, asn_update=asn_update)
    assert fast._act is not ref._act  # compiled: a numba dispatcher, not the function
    events = (np.random.default_rng(1), np.random.default_rng(1))
    for k, (x, noise, x_next, failure, r, event) in enumerate(hostile_stream(5, centres_of(ref.asn), 2500)):
        for g, rng in zip((ref, fast), events, strict=True):
            apply_event(g, event, rng)
            feed(g, noise)
        np.testing.assert_array_equal(fast.act(x), ref.act(x))
        ref.learn(r, x_next, failure)
        fast.learn(r, x_next, failure)
        if k % 50 == 0:
            assert_identical(full_state(ref), full_state(fast))
            assert fast.stats() == ref.stats()
        if k % 400 == 399:  # an interruption: the next transition is from the start state
            ref.interrupt()
            fast.interrupt()
    assert_identical(full_state(ref), full_state(fast))


@needs_numba
@pytest.mark.parametrize("kind", ASN_KINDS)
def test_garic_fast_and_reference_learners_end_in_the_same_state(kind: str) -> None:
    """Two learners built as the rig builds them (their own noise), on one input stream."""
    ref = make_garic(kind, fast=False)
    fast = make_garic(kind, fast=True)
    rng = np.random.default_rng(8)
    centres = centres_of(ref.asn)
    x = hostile_x(rng, centres)
    for k in range(3000):
        np.testing.assert_array_equal(fast.act(x), ref.act(x))
        x = hostile_x(rng, centres)
        failure = k % 150 == 149
        r = -1.0 if failure else float(rng.uniform(-0.2, 0.1))
        ref.learn(r, x, failure)
        fast.learn(r, x, failure)
    for name, value in ref.state_dict()["arrays"].items():
        assert np.array_equal(fast.state_dict()["arrays"][name], value), name
    assert fast.state_dict()["extra"] == ref.state_dict()["extra"]
    assert fast.stats() == ref.stats()


def test_garic_state_dict_loads_write_through_to_the_kernels() -> None:
    cores = [False] + ([True] if jit.available() else [])
    trained = make_garic("gripper", fast=False, seed=9)
    for _ in range(50):
        trained.act(np.array([10.0, 600.0]))
        trained.learn(-0.1, np.array([12.0, 650.0]), False)
    learners = [make_garic("gripper", fast=f, seed=2) for f in cores]
    actions = []
    for g in learners:
        g.load_state_dict(trained.state_dict())
        feed(g, 0.1)
        actions.append(g.act(np.array([20.0, 900.0]))[0])
        g.learn(0.05, np.array([20.0, 900.0]), False)
    twin = make_garic("gripper", fast=False, seed=2)
    twin.load_state_dict(trained.state_dict())
    oracle = OracleGARIC(twin)
    close(actions[0], oracle.act(np.array([20.0, 900.0]), 0.1), "action")
    oracle.learn(0.05, np.array([20.0, 900.0]), False)
    close(learners[0].asn.w, oracle.w, "w")
    for g in learners[1:]:
        assert actions[1] == actions[0]
        assert_identical(full_state(learners[0]), full_state(g))


@needs_numba
def test_kernels_have_explicit_signatures_and_refuse_other_types() -> None:
    for fn in jit.kernels_of(kernels):
        assert jit.signature_of(fn)
    g = make_garic("gripper", fast=True)
    with pytest.raises(TypeError, match="compiled for"):
        g._act(np.array([1, 2]), g._prm, g._asn, g._st, g._aen, g.asn.w, 0.0, 0.0, 0.0)
    # GARIC itself takes any 1-d observation: it converts what the kernel does not take.
    np.testing.assert_array_equal(
        g.act([10, 500]), make_garic("gripper", fast=False).act(np.array([10.0, 500.0]))
    )


# --- the helpers' hostile cases ------------------------------------------------------------------


def test_sigmoid_and_sigma_never_overflow_interpreted() -> None:
    assert kernels.sigmoid(-1e6) == 0.0 and kernels.sigmoid(1e6) == 1.0
    assert kernels.sigmoid(-kernels.EXP_MAX) > 0.0  # exp(EXP_MAX) is still finite
    assert kernels.sigmoid(-math.nextafter(kernels.EXP_MAX, math.inf)) == 0.0
    assert kernels.sigmoid(-math.inf) == 0.0 and kernels.sigmoid(math.inf) == 1.0
    assert math.isnan(kernels.sigmoid(math.nan))
    with np.errstate(over="ignore"):
        for s in (-800.0, -709.0, -30.0, 0.0, 2.5, 40.0):
            close(kernels.sigmoid(s), 1.0 / (1.0 + np.exp(-np.float64(s))), f"sigmoid({s})")
    assert kernels.sam_sigma(-1e308, 0.0, math.inf) == math.exp(700.0)
    assert kernels.sam_sigma(1e308, 0.0, math.inf) == 0.0
    assert kernels.sam_sigma(-5.0, 0.05, 2.0) == 2.0 and kernels.sam_sigma(5.0, 0.05, 2.0) == 0.05


@needs_numba
def test_compiled_helpers_at_the_edges_are_the_interpreted() -> None:
    """Through the GARIC kernels: huge AEN weights and r_hat, compiled and interpreted."""
    cases = []
    for fast in (False, True):
        g = make_garic("gripper", fast)
        g.a[...] = 1e306
        g.c[...] = 1e300
        feed(g, 0.5)
        out = [g.act(np.array([40.0, 1000.0]))[0]]
        g.learn(-1e300, np.array([50.0, 1100.0]), False)
        feed(g, -0.7)
        out.append(g.act(np.array([45.0, 1050.0]))[0])
        g.learn(1e300, np.array([1e6, -1e6]), False)
        cases.append((out, full_state(g)))
    assert cases[0][0] == cases[1][0]
    assert_identical(cases[0][1], cases[1][1])


# --- the network: activations, centre of sums, gradient, delta rule ------------------------------------


def networks(fast: bool) -> list[Any]:
    rng = np.random.default_rng(4)
    zero = NeurofuzzyNetwork(weights=np.zeros((20, 8)), default_output=1.25, fast=fast)
    return [
        NeurofuzzyNetwork(rng=rng, fast=fast),
        NeurofuzzyNetwork(slip_centres=np.linspace(0, 80, 9).tolist(), rng=rng, fast=fast),
        zero,
        FuzzyGrid(BEAM_CENTRES, BEAM_OUTPUTS, output_width=0.3, rng=rng, fast=fast),
        FuzzyGrid([(0.0, 1.0)], (-1.0, 1.0), rng=rng, fast=fast),  # one input, two rules
    ]


def test_network_kernels_follow_the_numpy_oracle() -> None:
    rng = np.random.default_rng(6)
    for net in networks(False):
        centres = centres_of(net)
        for _ in range(300):
            x = hostile_x(rng, centres)
            mu, y, den = net.evaluate_vector(x)
            want_mu = oracle_activations(x, centres)
            close(mu, want_mu, "mu")
            want_y, want_den = oracle_cos(net, want_mu, net.w)
            close((y, den), (want_y, want_den), "y, den")
            close(net.gradient_vector(x), oracle_gradient(net, want_mu, want_y, want_den), "dy/dw")
            if isinstance(net, NeurofuzzyNetwork):
                assert net.forward(x[0], x[1]) == y
        with pytest.raises(ValueError, match="NaN"):
            net.evaluate_vector(np.full(len(centres), math.nan))
    zero = networks(False)[2]
    assert zero.forward(30.0, 700.0) == 1.25 and not zero.gradient(30.0, 700.0).any()


def oracle_training(
    net: NeurofuzzyNetwork, x: np.ndarray, d: np.ndarray, order: list[int], dw: np.ndarray
) -> float:
    """The former delta_rule_step over one epoch."""
    sse = 0.0
    centres = centres_of(net)
    for k in order:
        mu = oracle_activations(x[k], centres)
        y, den = oracle_cos(net, mu, net.w)
        err = d[k] - y
        dw *= 0.5
        dw += (0.5 * err) * oracle_gradient(net, mu, y, den)
        net.w += dw
        np.clip(net.w, 0.0, 1.0, out=net.w)
        sse += err * err
    return sse


def teacher_like(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(-10.0, 100.0, n), rng.uniform(-200.0, 2800.0, n)])
    x[::7, 0] = 15.0  # on a centre
    x[::11, 1] = 2500.0
    return x, np.clip(3.0 - x[:, 1] / 800.0 + x[:, 0] / 40.0, -1.5, 5.0)


def test_supervised_training_follows_the_numpy_oracle_epoch_by_epoch() -> None:
    x, d = teacher_like(400, 1)
    net = NeurofuzzyNetwork(rng=np.random.default_rng(3))
    oracle = net.copy()
    dw = np.zeros_like(oracle.w)
    order = np.random.default_rng(5).permutation(len(d))
    for epoch in range(5):
        result = train_supervised(net, x, d, max_epochs=1, stop_mse=0.0, rng=np.random.default_rng(5))
        # train_supervised starts each call with dw = 0 and one epoch: so does the oracle here
        dw[...] = 0.0
        sse = oracle_training(oracle, x, d, order.tolist(), dw)
        close(result.mse_history[0], sse / (len(d) * 6.5**2), f"criterion {epoch}")
        close(net.w, oracle.w, f"w after epoch {epoch}")
        oracle.w[...] = net.w  # the next epoch from the kernel's weights


@needs_numba
def test_network_compiled_is_the_interpreted_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    for ref, fast in zip(networks(False), networks(True), strict=True):
        centres = centres_of(ref)
        for _ in range(300):
            x = hostile_x(rng, centres)
            a, b = ref.evaluate_vector(x), fast.evaluate_vector(x)
            np.testing.assert_array_equal(b[0], a[0])
            assert b[1:] == a[1:]
            np.testing.assert_array_equal(fast.gradient_vector(x), ref.gradient_vector(x))
        with pytest.raises(ValueError, match="NaN"):
            fast.evaluate_vector(np.full(len(centres), math.nan))
    x, d = teacher_like(3000, 2)
    results = []
    for fast in (False, True):
        net = NeurofuzzyNetwork(rng=np.random.default_rng(9), fast=fast)
        train = train_supervised(net, x, d, max_epochs=4, rng=np.random.default_rng(1))
        controller = [net.forward(s, f) for s, f in x[:200]]
        results.append((net.w.copy(), train.mse_history, controller))
    np.testing.assert_array_equal(results[1][0], results[0][0])
    assert results[1][1:] == results[0][1:]
    with pytest.raises(ValueError, match="NaN"):
        train_supervised(NeurofuzzyNetwork(fast=True), np.array([[1.0, math.nan]]), np.array([1.0]))


def test_an_epoch_is_its_single_steps() -> None:
    from learners.fuzzy import delta_rule_step

    x, d = teacher_like(300, 4)
    net = NeurofuzzyNetwork(rng=np.random.default_rng(2))
    twin = net.copy()
    train_supervised(net, x, d, max_epochs=1, shuffle=False)
    dw = np.zeros_like(twin.w)
    for k in range(len(d)):
        delta_rule_step(twin, x[k, 0], x[k, 1], d[k], dw)
    np.testing.assert_array_equal(net.w, twin.w)


def kernel_calls() -> dict[str, Callable[..., Any]]:
    return {fn.__name__: fn for fn in jit.kernels_of(kernels)}


def test_every_kernel_is_listed_and_used() -> None:
    from hil.core import numerics

    assert "learners.garic_kernels" in numerics.KERNEL_MODULES
    assert set(kernel_calls()) == {
        "network_evaluate",
        "network_gradient",
        "network_delta_rule",
        "network_delta_rule_epoch",
        "garic_act",
        "garic_learn",
    }
