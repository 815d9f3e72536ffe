"""The fast core against the reference (hil/core/numerics.py), beam rig: bit for bit.

A difference of one rounding in one command grows, through the ball's double integrator and
unseen below the sensors' quantum, into a different reading after some thousand ticks and from
there into another run; so the fast core's kernels reproduce the reference's floating-point
operations exactly (the Kalman filter's products go to the same BLAS routine), and these tests
ask for equality, not closeness: per component on hostile input, and of whole lockstep runs of
seeds 0-9 (failures, runs, modes, trips, the learner's and the filter's state)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.config import load_config
from hil.core import numerics
from hil.core.backend import Command, Fault, Reading
from hil.core.clock import VirtualClock
from hil.core.filters import GATE_REJECT, GATE_RESYNC, GATE_USE, BeamKalmanFilter
from hil.core.kalman_kernel import GATE_REJECT as K_REJECT
from hil.core.kalman_kernel import GATE_RESYNC as K_RESYNC
from hil.core.kalman_kernel import GATE_USE as K_USE
from hil.experiments.core_equivalence import compare_seed, max_difference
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
        left, right = (1.0, 0.0) if rng.random() < 0.01 else (0.0, 1.0) if rng.random() < 0.01 else (0.0, 0.0)
        out.append((Reading(k * 0.05, np.array((pos, ang, left, right))), float(rng.uniform(-10.0, 10.0))))
    return out


def test_the_fast_kalman_filter_is_the_reference_bit_for_bit() -> None:
    with numerics.selected("reference"):
        ref = BeamKalmanFilter(BEAM.filter, 0.05)
    with numerics.selected("fast"):
        fast = BeamKalmanFilter(BEAM.filter, 0.05)
    assert fast._kernel is not None and ref._kernel is None
    statuses = set()
    for reading, u in _hostile_readings(8000, seed=3):
        a, b = ref.update(reading, u), fast.update(reading, u)
        assert np.array_equal(a.x, b.x) and np.array_equal(a.variance, b.variance)
        assert np.array_equal(np.array(a.innovation), np.array(b.innovation), equal_nan=True)
        assert a.rejected == b.rejected
        statuses.update(i.status for i in a.innovation)
    assert {GATE_USE, GATE_REJECT, GATE_RESYNC} <= statuses  # every path was taken
    assert ref.rejected_total == fast.rejected_total
    assert max_difference(ref.state_dict(), fast.state_dict()) == 0.0
    # A checkpoint moves between the cores: the fast filter continues from the reference's state.
    fast.load_state_dict(ref.state_dict())
    for reading, u in _hostile_readings(500, seed=4):
        assert np.array_equal(ref.update(reading, u).x, fast.update(reading, u).x)


def test_the_fast_beam_simulator_is_the_reference_bit_for_bit() -> None:
    sims = []
    for core in ("reference", "fast"):
        with numerics.selected(core):
            clock = VirtualClock()
            sim = BeamSim(BEAM.backend, clock=clock, seed=5)  # type: ignore[arg-type]
            sim.inject(Fault("gain", None, 20.0, 10.0, 1.3))
            sim.open()
            sims.append((sim, clock))
    rng = np.random.default_rng(6)
    for k in range(9000):  # past two refills of the sensors' and the roughness' blocks
        u = float(rng.uniform(-12.0, 12.0))  # beyond the amplifier's 10 V: saturates, bumpers hit
        dt = 0.05 if k % 97 else 0.0731  # an odd interval: another sub-step count
        rows = []
        for sim, clock in sims:
            sim.write(Command(np.array((u,))))
            clock.advance(dt)
            rows.append((sim.read().values, sim.truth))
        (va, ta), (vb, tb) = rows
        assert np.array_equal(va, vb) and ta == tb


def test_the_fast_drift_watch_is_the_reference_bit_for_bit() -> None:
    """Fitting innovations, then a bias and an inflated variance (model_drift), then fitting
    again (model_fits); outliers, resyncs, impacts, missing and stale readings; past the
    recomputation of the sums (4096 ticks)."""
    from hil.core.drift import RESUM_TICKS, DriftMonitor
    from hil.core.filters import GATE_MISSING, GATE_OUTSIDE, Innovation, State

    monitors = []
    for core in ("reference", "fast"):
        with numerics.selected(core):
            monitors.append(DriftMonitor.for_filter(BeamKalmanFilter(BEAM.filter, 0.05), BEAM.filter, 0.05))
    ref, fast = monitors
    assert ref is not None and fast is not None and ref._kernel is None and fast._kernel is not None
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
        kinds += [kind for kind, _ in a]
        if k % 997 == 0:
            assert ref.stats() == fast.stats()
    assert "model_drift" in kinds and "model_fits" in kinds
    assert ref.stats() == fast.stats() and ref.drifting == fast.drifting


@pytest.mark.parametrize("seed", range(10))
def test_a_lockstep_run_is_the_same_under_both_cores(seed: int) -> None:
    c = compare_seed(BEAM, seed, max_ticks=2500)
    assert not c.mismatched, c.counts
    assert c.learner_diff == 0.0 and c.filter_diff == 0.0
    assert c.counts["failures"][0] > 5  # a learning run, failures and recoveries included


def test_without_a_jit_the_reference_core_runs_and_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    """Under systemd's MemoryDenyWriteExecute= numba cannot map code: nothing fails, the
    components are the reference's, and the run says why in one line."""
    from learners import jit

    monkeypatch.setattr(jit, "_numba", None)
    monkeypatch.setattr(jit, "_unavailable", "numba cannot compile here (Operation not permitted)")
    with numerics.selected("fast"):
        assert not numerics.fast() and numerics.core() == "reference"
        assert numerics.note() == (
            "the reference core runs: numba cannot compile here (Operation not permitted)"
        )
        assert BeamKalmanFilter(BEAM.filter, 0.05)._kernel is None
        assert BeamSim(BEAM.backend, clock=VirtualClock(), seed=0)._kernel is None  # type: ignore[arg-type]
    with numerics.selected("reference"):
        assert numerics.note() is None
