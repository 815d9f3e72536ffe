"""The gripper's fast core against its reference (hil.core.numerics).

Whole rigs: for seeds 0-9, the gripper rig built under ``numerics.selected("reference")`` and
under ``"fast"`` runs the same failures and longest run, and ends with the same filter state and
learner state (every state_dict array to 1e-9). Components: the fast simulator reads and writes as
GripperSim does, step by step (bit for bit, truth included); the fast Kalman filter follows
filterpy's (LeanKalmanFilter) to 1e-12 relative on random sequences with outliers, resyncs and
missing readings; GARIC's kernels give the reference's actions and learned state. The kernels are
also run interpreted (the plain functions), which is what the fast core is without numba.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import sim_backends.gripper_kernels as gripper_kernels
from hil.config import HilConfig, config_from_dict
from hil.config.filter import GripperKalmanConfig
from hil.config.gripper import DisturbanceConfig, GripperPhysics, GripperSimConfig
from hil.core import gripper_kalman_kernel, numerics
from hil.core.backend import Command, Reading
from hil.core.clock import VirtualClock
from hil.core.filters import GripperKalmanFilter
from hil.experiments.lockstep import run_lockstep
from sim_backends.gripper import FastGripperSim, GripperSim

ROOT = Path(__file__).resolve().parents[3]
PERIOD_S = 0.017


def _config(filter_kind: str | None = None) -> HilConfig:
    table = tomllib.loads((ROOT / "deploy" / "gripper-sim.toml").read_text())
    if filter_kind is not None:
        table["filter"] = {"kind": filter_kind}
    return config_from_dict(table, source="gripper-sim.toml")


def _run(config: HilConfig, core: str, seed: int, ticks: int) -> tuple[dict[str, Any], Any, Any]:
    with numerics.selected(core):
        session, summary = run_lockstep(config, seed=seed, max_ticks=ticks)
    return summary, session.rig.filter.state_dict(), session.rig.learner.state_dict()


def _same_state(ref: dict[str, Any], fast: dict[str, Any], atol: float) -> None:
    assert ref.keys() == fast.keys()
    for key, value in ref.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_allclose(fast[key], value, rtol=0.0, atol=atol, err_msg=key)
        elif isinstance(value, dict):
            _same_state(value, fast[key], atol)
        else:
            assert fast[key] == value, key


# --- whole rigs ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(10))
def test_gripper_rig_fast_core_runs_as_the_reference(seed: int) -> None:
    config = _config()
    ref_summary, ref_filter, ref_learner = _run(config, "reference", seed, 3000)
    fast_summary, fast_filter, fast_learner = _run(config, "fast", seed, 3000)
    assert fast_summary["failures"] == ref_summary["failures"]
    assert fast_summary["longest_run_ticks"] == ref_summary["longest_run_ticks"]
    _same_state(ref_filter, fast_filter, 0.0)  # the raw filter: the readings themselves
    _same_state(ref_learner, fast_learner, 1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_gripper_rig_with_the_kalman_filter_runs_as_the_reference(seed: int) -> None:
    config = _config("gripper-kalman")
    ref_summary, ref_filter, ref_learner = _run(config, "reference", seed, 2000)
    fast_summary, fast_filter, fast_learner = _run(config, "fast", seed, 2000)
    assert fast_summary["failures"] == ref_summary["failures"]
    assert fast_summary["longest_run_ticks"] == ref_summary["longest_run_ticks"]
    assert fast_filter["rejected_total"] == ref_filter["rejected_total"]
    np.testing.assert_allclose(fast_filter["x"], ref_filter["x"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(fast_filter["P"], ref_filter["P"], rtol=1e-12, atol=1e-9)
    _same_state(ref_learner, fast_learner, 1e-9)


def test_the_cores_build_their_own_components() -> None:
    config = _config("gripper-kalman")
    for core, sim in (("reference", GripperSim), ("fast", FastGripperSim)):
        with numerics.selected(core):
            session, _ = run_lockstep(config, seed=0, max_ticks=1)
        rig = session.rig
        assert type(rig.backend) is sim
        assert rig.filter._fast is (core == "fast")  # type: ignore[attr-defined]
        assert rig.learner._fast is (core == "fast")  # type: ignore[attr-defined]


def test_importing_the_gripper_does_not_import_numba() -> None:
    code = (
        "import sys, hil.core.filters, hil.core.rig, sim_backends.gripper, learners.garic\n"
        "assert 'numba' not in sys.modules, 'numba imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)


# --- the simulator ------------------------------------------------------------------------------


def _sim_configs() -> list[GripperSimConfig]:
    base = GripperSimConfig(
        disturbance=DisturbanceConfig(script="paper", minor_every_s=(0.5, 1.5)),
        force_offset_mN=200.0,
        force_offset_from_s=2.0,
    )
    return [
        base,
        dataclasses.replace(base, physics=GripperPhysics(self_locking=False, friction="rubber")),
        dataclasses.replace(
            base,
            disturbance=DisturbanceConfig(
                script="none",
                mass_changes=((0.5, 20.0), (1.2, 5.0)),
                pulses=((0.3, 0.8, 0.2), (1.0, -0.5, 0.1)),
                mass_ramp_s=0.2,
                replace_after_s=0.3,
            ),
        ),
    ]


def _same_reading(a: Reading, b: Reading) -> None:
    assert a.t == b.t
    np.testing.assert_array_equal(a.values, b.values)
    assert a.frame_age_s == b.frame_age_s or (
        a.frame_age_s != a.frame_age_s and b.frame_age_s != b.frame_age_s
    )
    assert a.faults == b.faults


@pytest.mark.parametrize("interpreted", [False, True], ids=["compiled", "interpreted"])
@pytest.mark.parametrize("which", range(3))
def test_fast_simulator_reads_and_writes_as_the_reference(which: int, interpreted: bool) -> None:
    config = _sim_configs()[which]
    ticks = 400 if interpreted else 2500
    clocks = VirtualClock(), VirtualClock()
    ref = GripperSim(config, clock=clocks[0], seed=7)
    fast = FastGripperSim(config, clock=clocks[1], seed=7)
    if interpreted:
        fast._kernel = gripper_kernels.gripper_step  # the plain function: what numba compiles
    rng = np.random.default_rng(which)
    for sim in (ref, fast):
        sim.open()
    t = 0.0
    for k in range(ticks):
        # Mostly the loop's period, sometimes a short or a long step (other sub-step counts).
        t += PERIOD_S if k % 7 else float(rng.choice((0.0004, 0.0031, 0.05)))
        u = float(rng.uniform(-1.5, 5.0)) if k % 50 < 40 else -1.5
        for clock in clocks:
            clock.sleep_until(t)
        _same_reading(ref.read(), fast.read())
        if k % 11 == 0:  # a second read at the same time: the slip reading held, a new draw
            _same_reading(ref.read(), fast.read())
        if k % 13 == 0:  # a write later than the read: the write advances the simulator first
            t += 0.005
            for clock in clocks:
                clock.sleep_until(t)
        ref.write(Command(np.array([u]), enable=k % 29 != 0))
        fast.write(Command(np.array([u]), enable=k % 29 != 0))
        assert fast.truth == ref.truth
        if k == ticks // 2:
            ref.reset(3)
            fast.reset(3)
            assert fast.truth == ref.truth
    assert fast.experimenter._pulse_i == ref.experimenter._pulse_i
    assert fast.experimenter._mass_i == ref.experimenter._mass_i


def test_fast_simulator_exercises_the_drop_and_the_ramp() -> None:
    """The step-by-step test above is only as good as the states it visits."""
    config = _sim_configs()[2]
    clock = VirtualClock()
    sim = FastGripperSim(config, clock=clock, seed=7)
    sim.open()
    seen = set()
    t = 0.0
    for k in range(600):
        t += PERIOD_S
        clock.sleep_until(t)
        sim.read()
        sim.write(Command(np.array([4.0 if k % 200 < 120 else -1.5])))
        seen.add(sim._can)
        if sim._ramp[3]:
            seen.add("ramp")
    assert {0, 1, 2, "ramp"} <= seen


# --- the Kalman filter ----------------------------------------------------------------------------


def _kalman_readings(rng: np.random.Generator, n: int) -> list[Reading]:
    out = []
    force = 800.0
    for k in range(n):
        force = max(0.0, force + rng.normal(0.0, 20.0))
        slip = abs(rng.normal(0.0, 2.0))
        f_read = force + rng.normal(0.0, 5.0)
        if k % 37 == 5:
            f_read += 900.0  # an outlier (gated), twice in a row now and then (a resync)
        if k % 37 == 6 and k % 2:
            f_read += 900.0
        if k % 53 == 9:
            slip += 60.0
        if k % 97 == 13:
            slip = float("nan")  # a missing reading
        if k % 89 == 21:
            f_read = float("nan")
        out.append(Reading(k * PERIOD_S, np.array([slip, f_read, 20.0, 1.0, 0.0, 0.0])))
    return out


@pytest.mark.parametrize("interpreted", [False, True], ids=["compiled", "interpreted"])
def test_fast_kalman_follows_filterpy(interpreted: bool) -> None:
    config = GripperKalmanConfig(gate_max_rejects=1)
    with numerics.selected("reference"):
        ref = GripperKalmanFilter(config, PERIOD_S)
    with numerics.selected("fast"):
        fast = GripperKalmanFilter(config, PERIOD_S)
    if interpreted:
        fast._kernel = gripper_kalman_kernel.gripper_kalman_step
    gates = set()
    for reading in _kalman_readings(np.random.default_rng(5), 600 if interpreted else 1500):
        a = ref.update(reading, 0.0)
        b = fast.update(reading, 0.0)
        np.testing.assert_allclose(b.x, a.x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(b.variance, a.variance, rtol=1e-12, atol=1e-12)
        assert b.rejected == a.rejected
        assert [i.status for i in b.innovation] == [i.status for i in a.innovation]
        for ia, ib in zip(a.innovation, b.innovation, strict=True):
            np.testing.assert_allclose(ib.value, ia.value, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(ib.variance, ia.variance, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(fast.kf.P, ref.kf.P, rtol=1e-12, atol=1e-9)
        gates.update(i.status for i in a.innovation)
    assert ref.rejected_total == fast.rejected_total > 0
    assert ref._consecutive == fast._consecutive
    assert {0, 1, 2, 3} <= gates  # use, reject, resync and missing all happened
    # A checkpoint round trip keeps the fast filter on the reference's track.
    fast.load_state_dict(ref.state_dict())
    reading = Reading(1e3, np.array([1.0, 700.0, 20.0, 1.0, 0.0, 0.0]))
    np.testing.assert_allclose(fast.update(reading, 0.0).x, ref.update(reading, 0.0).x, rtol=1e-12)


# --- the raw filter ------------------------------------------------------------------------------


def test_fast_raw_filter_passes_readings_as_the_reference() -> None:
    from hil.core.filters import RawFilter

    with numerics.selected("reference"):
        ref = RawFilter(2)
    with numerics.selected("fast"):
        fast = RawFilter(2)
    assert fast._fast and not ref._fast
    for reading in _kalman_readings(np.random.default_rng(8), 500):
        a = ref.update(reading, 0.0)
        b = fast.update(reading, 0.0)
        np.testing.assert_array_equal(b.x, a.x)
        np.testing.assert_array_equal(b.variance, a.variance)
        assert (b.t, b.rejected, b.innovation) == (a.t, a.rejected, a.innovation)
    assert fast.rejected_total == ref.rejected_total > 0
    _same_state(ref.state_dict(), fast.state_dict(), 0.0)
