"""The gripper's Kalman filter on the analytic gripper's own sensor models: it reduces the force
noise, follows a real step (a drop) and a sensor offset instead of hiding them, and survives
missing values and hostile checkpoint state."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil.config import GripperKalmanConfig
from hil.config.gripper import DisturbanceConfig, GripperInitial, GripperSimConfig
from hil.core.backend import Command, Reading
from hil.core.clock import VirtualClock
from hil.core.filters import (
    GATE_MISSING,
    GATE_OUTSIDE,
    GATE_REJECT,
    GATE_RESYNC,
    GATE_USE,
    GripperKalmanFilter,
)
from sim_backends.gripper import GripperSim

PERIOD = 0.017


def _run(
    config: GripperSimConfig, volts: list[float], seed: int = 0
) -> tuple[list[Reading], list[dict[str, float]]]:
    """Readings and truths of the analytic gripper under a voltage sequence, one per 17 ms tick."""
    clock = VirtualClock()
    sim = GripperSim(config, clock=clock, seed=seed)
    sim.open()
    readings, truths = [], []
    for u in volts:
        sim.write(Command(np.array([u])))
        clock.advance(PERIOD)
        readings.append(sim.read())
        truths.append(sim.truth)
    sim.close()
    return readings, truths


def _quiet(**backend: object) -> GripperSimConfig:
    """The can put in and squeezed at 3 V, the experimenter still (no pulls, no mass changes)."""
    return dataclasses.replace(
        GripperSimConfig(
            disturbance=DisturbanceConfig(script="none"), initial=GripperInitial(extra_mass_g=20.0)
        ),
        **backend,
    )


def _filtered(readings: list[Reading]) -> np.ndarray:
    kf = GripperKalmanFilter(GripperKalmanConfig(), PERIOD)
    return np.array([kf.update(r, 0.0).x for r in readings])


def test_filtered_force_is_closer_to_the_true_force_than_the_reading() -> None:
    readings, truths = _run(_quiet(), [3.0] * 600)
    est = _filtered(readings)
    hold = slice(200, 600)  # settled: 3 V holds about 1500 mN
    true_f = np.array([t["grip_force_mN"] for t in truths])[hold]
    raw_f = np.array([r.values[1] for r in readings])[hold]
    assert 1000.0 < true_f.mean() < 2000.0
    raw_rms = float(np.sqrt(np.mean((raw_f - true_f) ** 2)))
    kf_rms = float(np.sqrt(np.mean((est[hold, 1] - true_f) ** 2)))
    assert 3.0 < raw_rms < 8.0  # the strain gauge's 5 mN noise and 2 mN steps
    assert kf_rms < 0.9 * raw_rms  # 4.1 against 4.8 mN measured: the noise is small beside the force


def test_a_drop_and_an_offset_are_followed_not_filtered_away() -> None:
    # Squeeze, then open hard: the force falls to zero within a few ticks (a real step).
    volts = [3.0] * 300 + [-1.5] * 100
    readings, truths = _run(_quiet(force_offset_mN=200.0, force_offset_from_s=3.0), volts)
    est = _filtered(readings)
    t = np.array([r.t for r in readings])
    true_f = np.array([tr["grip_force_mN"] for tr in truths])
    # The offset from 3.0 s: within 3 ticks the estimate reads the offset too (a filter cannot
    # tell a constant offset from a real force and must not pretend to).
    k = int(np.argmax(t >= 3.0))
    assert np.all(np.abs(est[k + 3 : 290, 1] - (true_f[k + 3 : 290] + 200.0)) < 25.0)
    # Opening: once the true force is 0, the estimate is back at the reading (offset only) in 3 ticks.
    zero = int(np.argmax((np.arange(len(true_f)) > 300) & (true_f == 0.0)))
    assert zero > 300
    assert np.all(np.abs(est[zero + 3 :, 1] - 200.0) < 25.0)


def test_missing_values_keep_the_estimate_and_are_counted() -> None:
    kf = GripperKalmanFilter(GripperKalmanConfig(), PERIOD)
    kf.update(Reading(0.0, np.array([0.0, 800.0, 60.0, 1.0, 0.0, 0.0])), 0.0)
    for i in range(1, 20):
        kf.update(Reading(i * PERIOD, np.array([0.0, 800.0, 60.0, 1.0, 0.0, 0.0])), 0.0)
    s = kf.update(Reading(20 * PERIOD, np.array([math.nan, math.nan, 60.0, 1.0, 0.0, 0.0])), 0.0)
    assert s.rejected == 2 and kf.rejected_total == 2
    assert s.x.tolist() == pytest.approx([0.0, 800.0], abs=5.0)
    first = GripperKalmanFilter(GripperKalmanConfig(), PERIOD).update(
        Reading(0.0, np.array([math.nan, math.inf, 0.0, 0.0, 0.0, 0.0])), 0.0
    )
    assert np.all(np.isfinite(first.x)) and first.rejected == 2


def test_estimates_stay_physical() -> None:
    kf = GripperKalmanFilter(GripperKalmanConfig(), PERIOD)
    for i in range(30):
        s = kf.update(Reading(i * PERIOD, np.array([0.0, 0.0 if i % 2 else 4.0, 60.0, 0.0, 0.0, 0.0])), 0.0)
        assert s.x[0] >= 0.0 and 0.0 <= s.x[1] <= 2500.0


def test_state_dict_round_trip_and_refusals() -> None:
    readings, _ = _run(_quiet(), [3.0] * 80)
    a = GripperKalmanFilter(GripperKalmanConfig(), PERIOD)
    for r in readings[:60]:
        a.update(r, 0.0)
    b = GripperKalmanFilter(GripperKalmanConfig(), PERIOD)
    b.load_state_dict(a.state_dict())
    for r in readings[60:]:
        assert b.update(r, 0.0).x.tolist() == a.update(r, 0.0).x.tolist()
    state = a.state_dict()
    with pytest.raises(ValueError, match="not 'gripper-kalman'"):
        b.load_state_dict({**state, "kind": "kalman"})
    with pytest.raises(ValueError, match="non-finite"):
        b.load_state_dict({**state, "x": np.full(3, math.nan)})
    with pytest.raises(ValueError):
        b.load_state_dict({**state, "P": np.zeros(5)})


def test_innovations_of_slip_and_force() -> None:
    readings, _ = _run(_quiet(), [3.0] * 120)
    kf = GripperKalmanFilter(GripperKalmanConfig(), PERIOD)
    assert kf.update(readings[0], 0.0).innovation == ()
    assert GripperKalmanFilter.MEASURED_CHANNELS == (("slip_mm_s", "mm/s"), ("force_mN", "mN"))
    statuses = set()
    for r in readings[1:]:
        force_0, rate_0, slip_0 = kf.state_dict()["x"][:, 0]  # the prior: constant rate, slip held
        slip, force = kf.update(r, 0.0).innovation
        assert slip.value == pytest.approx(r.values[0] - slip_0)
        assert force.value == pytest.approx(r.values[1] - (force_0 + PERIOD * rate_0))
        assert slip.variance > 0.0 and force.variance > 0.0
        statuses |= {slip.status, force.status}
    assert GATE_USE in statuses and statuses <= {GATE_USE, GATE_REJECT, GATE_RESYNC, GATE_OUTSIDE}
    missing = kf.update(Reading(2.1, np.array([math.nan, math.inf, 60.0, 1.0, 0.0, 0.0])), 0.0)
    assert [i.status for i in missing.innovation] == [GATE_MISSING, GATE_MISSING]
    # A force predicted below zero (the grip released while the force was falling) is no fit test.
    kf = GripperKalmanFilter(GripperKalmanConfig(), PERIOD)
    ramp = [400.0 - 10.0 * i for i in range(40)] + [0.0, 0.0]  # 10 mN a tick down to 0, then 0
    statuses = []
    for i, f in enumerate(ramp):
        s = kf.update(Reading(i * PERIOD, np.array([0.0, f, 60.0, 1.0, 0.0, 0.0])), 0.0)
        statuses += [inn.status for inn in s.innovation[1:]]
    assert statuses[:38] == [GATE_USE] * 38
    assert statuses[-1] == GATE_OUTSIDE and s.innovation[1].value == pytest.approx(10.0)  # predicted -10 mN
