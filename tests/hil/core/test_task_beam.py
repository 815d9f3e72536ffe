"""Tests for hil.core.tasks.beam: eq. (19) and the recovery manoeuvre, alone and in closed loop with the
sim."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil.config import BeamInitial, BeamNoise, BeamPhysics, BeamTaskConfig, KalmanConfig, SimBackendConfig
from hil.core.backend import Command, Reading
from hil.core.clock import VirtualClock
from hil.core.filters import BeamKalmanFilter, State
from hil.core.tasks import BALANCED, Evaluation
from hil.core.tasks.beam import LEFT_FAILURE, RIGHT_FAILURE, BeamBalanceTask, RecoveryTimeout
from sim_backends.beam import BeamSim

PERIOD_S = 0.05
CONFIG = BeamTaskConfig()


def make_state(
    position: float, angle: float = 0.0, *, left: float = 0.0, right: float = 0.0, t: float = 0.0
) -> State:
    reading = Reading(t, np.array([position, angle, left, right]))
    return State(t, x=np.array([position, 0.0, angle, 0.0]), variance=np.zeros(4), reading=reading)


# ---------------------------------------------------------------------- eq. (19)


@pytest.mark.parametrize("x", [0.0, 0.1, -0.1, 0.1899, -0.1899])
def test_balanced_inside(x: float) -> None:
    ev = BeamBalanceTask(CONFIG).evaluate(make_state(x))
    assert ev == BALANCED
    assert ev.reinforcement == 0.0
    assert not ev.failure
    assert ev.cause == ""


@pytest.mark.parametrize(
    ("x", "left", "right", "cause"),
    [
        (0.19, 0.0, 0.0, "right_end"),
        (0.25, 0.0, 0.0, "right_end"),
        (-0.19, 0.0, 0.0, "left_end"),
        (-0.3, 0.0, 0.0, "left_end"),
        (0.0, 0.0, 1.0, "right_end"),  # the contact switch alone is enough
        (0.0, 1.0, 0.0, "left_end"),
        (0.17, 0.0, 1.0, "right_end"),
        (-0.17, 1.0, 0.0, "left_end"),
    ],
)
def test_failure_at_the_ends(x: float, left: float, right: float, cause: str) -> None:
    ev = BeamBalanceTask(CONFIG).evaluate(make_state(x, left=left, right=right))
    assert ev == Evaluation(-1.0, True, cause)
    assert ev == (RIGHT_FAILURE if cause == "right_end" else LEFT_FAILURE)


def test_failure_threshold_is_configurable() -> None:
    task = BeamBalanceTask(dataclasses.replace(CONFIG, fail_position_m=0.1))
    assert task.evaluate(make_state(0.1)).cause == "right_end"
    assert task.evaluate(make_state(0.09)) == BALANCED


def test_evaluate_with_only_two_sensor_values() -> None:
    state = State(0.0, np.array([0.0, 0.0, 0.0, 0.0]), np.zeros(4), Reading(0.0, np.array([0.0, 0.0])))
    assert BeamBalanceTask(CONFIG).evaluate(state) == BALANCED


# ---------------------------------------------------------------------- recovery


def test_not_recovering_returns_none() -> None:
    task = BeamBalanceTask(CONFIG)
    assert not task.recovering
    assert task.recovery_voltage(make_state(0.19)) is None


@pytest.mark.parametrize(("failure", "x", "sign"), [(RIGHT_FAILURE, 0.19, 1.0), (LEFT_FAILURE, -0.19, -1.0)])
def test_recovery_tilts_toward_the_opposite_side(failure: Evaluation, x: float, sign: float) -> None:
    task = BeamBalanceTask(CONFIG)
    task.begin_recovery(failure, t=0.0)
    assert task.recovering
    target = math.radians(CONFIG.recovery_angle_deg)
    # Level beam: the servo asks for the target tilt, positive after a right-end failure.
    u = task.recovery_voltage(make_state(x, 0.0, t=0.05))
    assert u == pytest.approx(sign * CONFIG.recovery_gain_V_per_rad * target)
    assert 0.0 < sign * u <= CONFIG.recovery_voltage_V
    # Beam tilted the wrong way (how it got there): the push is limited to recovery_voltage_V.
    u = task.recovery_voltage(make_state(x, -sign * math.radians(10.0), t=0.1))
    assert u == sign * CONFIG.recovery_voltage_V
    # At the target tilt the servo holds it; beyond it, it pulls back.
    assert task.recovery_voltage(make_state(x, sign * target, t=0.15)) == pytest.approx(0.0, abs=1e-12)
    assert sign * task.recovery_voltage(make_state(x, sign * 2 * target, t=0.2)) < 0.0
    u = task.recovery_voltage(make_state(x, sign * math.radians(20.0), t=0.25))
    assert u == -sign * CONFIG.recovery_voltage_V


def test_recovery_hands_over_inside_exit() -> None:
    task = BeamBalanceTask(CONFIG)
    task.begin_recovery(RIGHT_FAILURE, t=0.0)
    assert task.recovery_voltage(make_state(0.16, t=0.5)) is not None
    assert task.recovery_voltage(make_state(CONFIG.recovery_exit_m, t=0.55)) is not None  # |x| < exit
    assert task.recovering
    assert task.recovery_voltage(make_state(0.1499, t=0.6)) is None
    assert not task.recovering
    assert task.recovery_voltage(make_state(0.19, t=0.65)) is None  # over until the next failure


def test_recovery_continues_through_nan_position() -> None:
    task = BeamBalanceTask(CONFIG)
    task.begin_recovery(LEFT_FAILURE, t=0.0)
    assert task.recovery_voltage(make_state(math.nan, t=0.05)) is not None
    assert task.recovering


def test_recovery_timeout() -> None:
    task = BeamBalanceTask(CONFIG)
    task.begin_recovery(RIGHT_FAILURE, t=100.0)
    assert task.recovery_voltage(make_state(0.19, t=100.0 + CONFIG.recovery_timeout_s - 0.05)) is not None
    with pytest.raises(RecoveryTimeout, match="after 10 s"):
        task.recovery_voltage(make_state(0.19, t=100.0 + CONFIG.recovery_timeout_s + 0.05))
    assert not task.recovering


def test_abort_recovery() -> None:
    task = BeamBalanceTask(CONFIG)
    task.begin_recovery(LEFT_FAILURE, t=0.0)
    task.abort_recovery()
    assert not task.recovering
    assert task.recovery_voltage(make_state(-0.19)) is None


# ---------------------------------------------------------------------- closed loop with the sim


@pytest.mark.parametrize(("end", "cause"), [(0.19, "right_end"), (-0.19, "left_end")])
def test_recovery_in_closed_loop_brings_ball_back_gently(end: float, cause: str) -> None:
    physics = BeamPhysics(roughness_m_s_sqrt_s=0.0)
    config = SimBackendConfig(
        physics=physics,
        noise=BeamNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        # The ball rests against the end bumper of a beam tilted down toward it.
        initial=BeamInitial(position_m=end, position_spread_m=0.0, angle_deg=-math.copysign(2.0, end)),
    )
    clock = VirtualClock()
    sim = BeamSim(config, clock=clock, seed=0)
    sim.open()
    kf = BeamKalmanFilter(KalmanConfig(), PERIOD_S)
    task = BeamBalanceTask(CONFIG)
    bumper = math.radians(physics.bumper_deg)

    clock.advance(PERIOD_S)
    reading = sim.read()
    assert reading.values[3 if end > 0 else 2] == 1.0
    state = kf.update(reading, 0.0)
    ev = task.evaluate(state)
    assert ev.failure
    assert ev.cause == cause
    task.begin_recovery(ev, state.t)

    u = 0.0
    max_angle = 0.0
    handed_over_at = None
    for _ in range(round(5.0 / PERIOD_S)):
        v = task.recovery_voltage(state)
        if v is None:
            handed_over_at = state.t
            break
        assert abs(v) <= CONFIG.recovery_voltage_V
        u = v
        sim.write(Command(np.array([u])))
        clock.advance(PERIOD_S)
        state = kf.update(sim.read(), u)
        max_angle = max(max_angle, abs(sim.truth["beam_angle_rad"]))
    assert handed_over_at is not None, "recovery did not hand over within 5 s"
    truth = sim.truth
    assert abs(truth["ball_position_m"]) < CONFIG.recovery_exit_m + 0.005
    assert math.copysign(1.0, truth["ball_position_m"]) == math.copysign(1.0, end)  # not thrown across
    assert handed_over_at < 3.0
    assert max_angle < bumper - math.radians(5.0)  # nowhere near the beam bumpers
    # the beam tilted toward the opposite side (positive after a right-end failure)
    assert math.copysign(1.0, truth["beam_angle_rad"]) == math.copysign(1.0, end)
    assert abs(truth["ball_velocity_m_s"]) < 0.5
    assert truth["ball_velocity_m_s"] * end < 0.0  # rolling back toward the middle
