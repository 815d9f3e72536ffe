"""The beam's kernels: one source, interpreted (reference core) and compiled (fast core), bit for bit.

A difference of one rounding in one command grows, through the ball's double integrator and
unseen below the sensors' quantum, into a different reading after some thousand ticks and from
there into another run; so both cores run the same kernels (sim_backends/beam_kernel.py,
hil/core/kalman_kernel.py, hil/core/drift_kernel.py, learners/traces.py) and these tests ask for
equality of the two, not closeness: per kernel on hostile input, and of whole lockstep runs of
seeds 0-9 (failures, runs, modes, trips, the learner's and the filter's state). Each kernel is
also held to its textbook oracle (tests/numerics_oracles.py): filterpy to relative 1e-12, the
simulator's Python loop and the drift watch's deques bit for bit.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from numerics_oracles import BeamKalmanOracle, DriftOracle, beam_sensors, beam_substeps

from hil.config import load_config
from hil.core import drift_kernel, kalman_kernel, numerics
from hil.core.backend import Command, Fault, Reading
from hil.core.clock import VirtualClock
from hil.core.drift import _KIND_OF_GATE, RESUM_TICKS, DriftMonitor
from hil.core.filters import (
    GATE_MISSING,
    GATE_OUTSIDE,
    GATE_REJECT,
    GATE_RESYNC,
    GATE_USE,
    BeamKalmanFilter,
    Innovation,
    State,
)
from hil.core.kalman_kernel import GATE_REJECT as K_REJECT
from hil.core.kalman_kernel import GATE_RESYNC as K_RESYNC
from hil.core.kalman_kernel import GATE_USE as K_USE
from hil.experiments.core_equivalence import compare_seed, max_difference
from learners import jit
from sim_backends import beam_kernel
from sim_backends.beam import BeamSim

BEAM = load_config("deploy/beam-sim.toml")


def test_the_kernel_gate_codes_are_the_filters() -> None:
    assert (K_USE, K_REJECT, K_RESYNC) == (GATE_USE, GATE_REJECT, GATE_RESYNC)


def test_an_unknown_core_is_refused() -> None:
    with pytest.raises(ValueError, match="expected one of fast, reference"):
        numerics.use("quick")


def _hostile_readings(n: int, seed: int) -> list[tuple[Reading, float]]:
    """Readings with noise, outliers, missing values, steps that force re-synchronisation,
    closed end switches and a beam past its bumper; with the voltage held before each."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        pos = 0.12 * math.sin(k * 0.01) + rng.normal(0.0, 0.002)
        ang = 0.4 * math.cos(k * 0.007) + rng.normal(0.0, 0.0035)  # beyond the 20 deg bumper at times
        if rng.random() < 0.05:
            pos += rng.uniform(-0.03, 0.03)
        if 3000 <= k % 4000 < 3010:
            pos += 0.05  # a step held for 10 ticks: rejected 4 times, then taken
        if rng.random() < 0.01:
            pos = math.nan
        if rng.random() < 0.005:
            ang = math.nan
        if 5000 <= k < 5003:
            pos = ang = math.nan  # a whole frame missing: no update at all
        left, right = (1.0, 0.0) if rng.random() < 0.01 else (0.0, 1.0) if rng.random() < 0.01 else (0.0, 0.0)
        out.append((Reading(k * 0.05, np.array((pos, ang, left, right))), float(rng.uniform(-10.0, 10.0))))
    return out


def _both(build: object) -> tuple[object, object]:
    """The component ``build()`` makes, under the reference core and under the fast core."""
    made = []
    for core in ("reference", "fast"):
        with numerics.selected(core):
            made.append(build())  # type: ignore[operator]
    return made[0], made[1]


def test_the_kalman_kernel_is_one_source_interpreted_and_compiled() -> None:
    ref, fast = _both(lambda: BeamKalmanFilter(BEAM.filter, 0.05))
    assert isinstance(ref, BeamKalmanFilter) and isinstance(fast, BeamKalmanFilter)
    assert ref._kernel is kalman_kernel.beam_kalman_tick and fast._kernel is not ref._kernel
    statuses = set()
    for reading, u in _hostile_readings(8000, seed=3):
        a, b = ref.update(reading, u), fast.update(reading, u)
        assert np.array_equal(a.x, b.x) and np.array_equal(a.variance, b.variance)
        assert np.array_equal(np.array(a.innovation), np.array(b.innovation), equal_nan=True)
        assert a.rejected == b.rejected
        statuses.update(i.status for i in a.innovation)
    assert {GATE_USE, GATE_REJECT, GATE_RESYNC, GATE_MISSING, GATE_OUTSIDE} <= statuses  # every path
    assert ref.rejected_total == fast.rejected_total
    assert max_difference(ref.state_dict(), fast.state_dict()) == 0.0
    # A checkpoint moves between the cores: the fast filter continues from the reference's state.
    fast.load_state_dict(ref.state_dict())
    for reading, u in _hostile_readings(500, seed=4):
        assert np.array_equal(ref.update(reading, u).x, fast.update(reading, u).x)


def test_the_kalman_kernel_follows_filterpy() -> None:
    """filterpy's KalmanFilter (its BLAS products sum in their own order): within 1e-12 relative of
    the state's scale, tick by tick, through outliers, resyncs, missing values and projections."""
    kernel = BeamKalmanFilter(BEAM.filter, 0.05)
    oracle = BeamKalmanOracle(BEAM.filter, 0.05)
    scale_x = np.array([0.19, 0.3, 0.35, 1.0])  # the state's ranges: m, m/s, rad, rad/s
    for reading, u in _hostile_readings(8000, seed=5):
        s = kernel.update(reading, u)
        x, variance, gates = oracle.update(reading.values.tolist(), u)
        assert [i.status for i in s.innovation if i.status in (GATE_USE, GATE_REJECT, GATE_RESYNC)] == [
            g
            for g, i in zip(gates, s.innovation, strict=False)
            if i.status in (GATE_USE, GATE_REJECT, GATE_RESYNC)
        ]
        assert np.all(np.abs(s.x - x) <= 1e-12 * np.maximum(np.abs(x), scale_x)), (s.x, x)
        np.testing.assert_allclose(s.variance, variance, rtol=1e-12, atol=1e-18)


def _beam_sims() -> list[tuple[BeamSim, VirtualClock]]:
    sims = []
    for core in ("reference", "fast"):
        with numerics.selected(core):
            clock = VirtualClock()
            sim = BeamSim(BEAM.backend, clock=clock, seed=5)  # type: ignore[arg-type]
            sim.inject(Fault("gain", None, 20.0, 10.0, 1.3))
            sim.open()
            sims.append((sim, clock))
    return sims


def test_the_beam_simulator_is_one_source_interpreted_and_compiled() -> None:
    """Saturated voltages (bumpers and end stops hit), a motor gain fault, odd intervals (another
    sub-step count), past two refills of the sensors' and the roughness' blocks."""
    sims = _beam_sims()
    assert sims[0][0]._kernel is beam_kernel.advance_beam and sims[1][0]._kernel is not sims[0][0]._kernel
    rng = np.random.default_rng(6)
    ends = 0
    for k in range(9000):
        u = float(rng.uniform(-12.0, 12.0))  # beyond the amplifier's 10 V: saturates
        dt = 0.05 if k % 97 else 0.0731
        rows = []
        for sim, clock in sims:
            sim.write(Command(np.array((u,))))
            clock.advance(dt)
            rows.append((sim.read().values, sim.truth))
        (va, ta), (vb, tb) = rows
        assert np.array_equal(va, vb) and ta == tb
        ends += bool(va[2] or va[3])
    assert ends > 100  # the end stops were part of it


def test_the_beam_kernel_is_its_python_loop_and_sensor_model_bit_for_bit() -> None:
    """advance_beam and beam_sample (interpreted and compiled) against the model's plain Python
    loop over Python floats (tests/numerics_oracles.py), on random states far outside normal."""
    ph, nz = BEAM.backend.physics, BEAM.backend.noise  # type: ignore[union-attr]
    sim = BeamSim(BEAM.backend, clock=VirtualClock(), seed=0)  # type: ignore[arg-type]
    p = sim._kp
    rng = np.random.default_rng(11)
    kernels = (beam_kernel.advance_beam, jit.compiled(beam_kernel.advance_beam))
    for _ in range(3000):
        state = (
            float(rng.uniform(-0.25, 0.25)),
            float(rng.uniform(-3.0, 3.0)),
            float(rng.uniform(-0.5, 0.5)),
            float(rng.uniform(-5.0, 5.0)),
        )
        n = int(rng.integers(0, 30))
        h = float(rng.uniform(1e-4, 0.01))
        u = float(rng.uniform(-10.0, 10.0))
        walk = rng.standard_normal(40)
        noise = np.ascontiguousarray(np.hstack((rng.standard_normal((4, 2)), rng.random((4, 2)))))
        noise[0, 2] = 0.0  # an outlier
        expected = beam_substeps(
            state, n=n, h=h, u=u, walk=walk.tolist(), tau=ph.tau_s, k=p[beam_kernel.P_K], g=ph.g_m_s2,
            end=ph.end_m, bumper=math.radians(ph.bumper_deg), damping=ph.ball_damping_per_s,
            roughness=ph.roughness_m_s_sqrt_s,
        )  # fmt: skip
        reading = beam_sensors(
            expected[0], expected[2], tuple(noise[1].tolist()), nz, ph.strip_half_length_m, ph.end_m, 0.0
        )
        for fn in kernels:
            s, out = np.array(state), np.empty(4)
            fn(s, p, walk, 0, n, h, u, noise, 1, out)
            assert tuple(s.tolist()) == expected
            assert tuple(out.tolist()) == reading


def test_round_half_even_is_pythons_round() -> None:
    """(Compiled, it is checked through beam_sample against Python's round above.)"""
    values = [0.5, 1.5, 2.5, -0.5, -1.5, 2.4999999999999996, 1e15 + 0.5, 2.0**52 + 1, -0.0, 7.0]
    for v in values:
        assert beam_kernel.round_half_even(v) == round(v)
    for v in (math.inf, -math.inf):
        assert beam_kernel.round_half_even(v) == v
    assert math.isnan(beam_kernel.round_half_even(math.nan))


def test_the_drift_kernel_is_one_source_and_its_deque_oracle_bit_for_bit() -> None:
    """Fitting innovations, then a bias and an inflated variance (model_drift), then fitting
    again (model_fits); outliers, resyncs, impacts, missing and stale readings; past the
    recomputation of the sums (4096 ticks)."""
    ref, fast = _both(lambda: DriftMonitor.for_filter(BeamKalmanFilter(BEAM.filter, 0.05), BEAM.filter, 0.05))
    assert isinstance(ref, DriftMonitor) and isinstance(fast, DriftMonitor)
    assert ref._kernel is drift_kernel.drift_tick and fast._kernel is not ref._kernel
    oracle = DriftOracle(ref)
    rng = np.random.default_rng(8)
    statuses = (GATE_USE, GATE_USE, GATE_USE, GATE_USE, GATE_REJECT, GATE_RESYNC, GATE_OUTSIDE, GATE_MISSING)
    kinds: list[str] = []
    for k in range(RESUM_TICKS + 3000):
        drifting = 2000 <= k < 2600
        innovations = []
        for sigma in (0.002, 0.0035):
            s = sigma * sigma
            value = rng.normal(0.5 * sigma if drifting else 0.0, 2.0 * sigma if drifting else sigma)
            status = statuses[int(rng.integers(len(statuses)))]
            innovations.append(Innovation(math.nan if status == GATE_MISSING else value, s, status))
        age = 0.04 if rng.random() < 0.01 else 0.0  # stale now and then
        reading = Reading(k * 0.05, np.zeros(4), age)
        state = State(k * 0.05, np.zeros(4), np.zeros(4), reading, 0, tuple(innovations))
        a, b = ref.update(state), fast.update(state)
        assert a == b
        names = [ch for ch, _ in ref._names]
        assert [(d["channel"], kind) for kind, d in a] == [
            (names[c], kind) for c, kind in oracle.update(innovations, age > 0.025, _KIND_OF_GATE)
        ]
        kinds += [kind for kind, _ in a]
        if k % 997 == 0:
            assert ref.stats() == fast.stats()
            for c in range(2):
                assert ref._sums[c].tolist() == oracle.sums[c]
    assert "model_drift" in kinds and "model_fits" in kinds
    assert ref.stats() == fast.stats() and ref.drifting == fast.drifting


@pytest.mark.parametrize("seed", range(10))
def test_a_lockstep_run_is_the_same_under_both_cores(seed: int) -> None:
    c = compare_seed(BEAM, seed, max_ticks=2500)
    assert not c.mismatched, c.counts
    assert c.learner_diff == 0.0 and c.filter_diff == 0.0
    assert c.counts["failures"][0] > 5  # a learning run, failures and recoveries included


def test_a_compiled_kernel_refuses_other_types_at_once() -> None:
    """Explicit signatures: a call that would need a new specialisation (seconds of compiling on
    the loop's thread) raises a TypeError naming the kernel instead, in well under a millisecond
    once the message is built."""
    fast = jit.compiled(beam_kernel.advance_beam)
    s, p, walk, noise, out = (
        np.zeros(4),
        np.zeros(beam_kernel.N_PARAMS),
        np.zeros(4),
        np.zeros((1, 4)),
        np.zeros(4),
    )
    fast(s, p, walk, 0, 0, 0.001, 1, noise, -1, out)  # an int voltage converts safely: no compile
    t0 = time.perf_counter()
    with pytest.raises(TypeError, match=r"kernel advance_beam is compiled for .* only"):
        fast(s.astype(np.float32), p, walk, 0, 0, 0.001, 0.0, noise, -1, out)
    with pytest.raises(TypeError, match="kernel advance_beam"):
        fast(s[::2], p, walk, 0, 0, 0.001, 0.0, noise, -1, out)  # not contiguous
    assert time.perf_counter() - t0 < 0.5
    assert len(fast.signatures) == 1  # type: ignore[attr-defined]


def test_every_kernel_module_is_listed_and_every_kernel_compiles() -> None:
    """``hil kernels`` (and so ``make``) compiles what numerics.KERNEL_MODULES lists: every module
    of the project that marks a kernel is there."""
    import importlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    marked = set()
    for top in ("hil", "sim_backends", "learners"):
        for path in (root / top).rglob("*.py"):
            if "@kernel(" in path.read_text() or "@jit.kernel(" in path.read_text():
                marked.add(".".join(path.relative_to(root).with_suffix("").parts))
    assert marked == set(numerics.KERNEL_MODULES)
    for name in numerics.KERNEL_MODULES:
        assert list(jit.kernels_of(importlib.import_module(name))), name
    timings = jit.compile_modules(numerics.KERNEL_MODULES)
    assert {name.rsplit(".", 1)[0] for name, _ in timings} == set(numerics.KERNEL_MODULES)


def test_without_a_jit_the_kernels_run_interpreted_and_say_so(monkeypatch: pytest.MonkeyPatch) -> None:
    """Under systemd's MemoryDenyWriteExecute= numba cannot map code: nothing fails, the
    components run their kernels interpreted (the reference core), and the run says why in one line."""
    monkeypatch.setattr(jit, "_numba", None)
    monkeypatch.setattr(jit, "_unavailable", "numba cannot compile here (Operation not permitted)")
    with numerics.selected("fast"):
        assert not numerics.fast() and numerics.core() == "reference"
        assert numerics.note() == (
            "the reference core runs: numba cannot compile here (Operation not permitted)"
        )
        assert BeamKalmanFilter(BEAM.filter, 0.05)._kernel is kalman_kernel.beam_kalman_tick
        sim = BeamSim(BEAM.backend, clock=VirtualClock(), seed=0)  # type: ignore[arg-type]
        assert sim._kernel is beam_kernel.advance_beam
    with numerics.selected("reference"):
        assert numerics.note() is None


def test_no_kernel_calls_numpy_maths_or_blas() -> None:
    """What keeps a kernel independent of the CPU: inside the functions marked kernel or helper,
    numpy is used for arrays and exact scalar operations only (no ufunc such as np.exp, whose loop
    numpy picks per CPU; no np.dot or @, which OpenBLAS sums in its own order)."""
    import ast
    import importlib
    import inspect

    allowed = {"ndarray", "empty", "zeros", "floor", "int64", "float64", "uint8", "nan", "inf"}
    for name in numerics.KERNEL_MODULES:
        module = importlib.import_module(name)
        tree = ast.parse(inspect.getsource(module))
        for node in ast.walk(tree):
            if not isinstance(node, ast.FunctionDef):
                continue
            marks = {ast.unparse(d).split("(")[0] for d in node.decorator_list}
            if not marks & {"kernel", "jit.kernel", "helper", "jit.helper"}:
                continue
            for inner in ast.walk(node):
                if (
                    isinstance(inner, ast.Attribute)
                    and isinstance(inner.value, ast.Name)
                    and inner.value.id == "np"
                ):
                    assert inner.attr in allowed, f"{name}.{node.name} uses np.{inner.attr}"
                assert not (isinstance(inner, ast.BinOp) and isinstance(inner.op, ast.MatMult)), node.name
                assert not (isinstance(inner, ast.Attribute) and inner.attr == "dot"), node.name
