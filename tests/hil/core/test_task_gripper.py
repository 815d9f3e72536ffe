"""The gripper's MDP (seed 001 Fig. 4): state classification, rewards, drops and re-grasping."""

from __future__ import annotations

import numpy as np
import pytest

from hil.config import GripperRewards, GripperTaskConfig
from hil.core.backend import Reading
from hil.core.filters import State
from hil.core.tasks.gripper import (
    CRUSHING,
    MDP_STATES,
    NOT_TOUCHING,
    OK,
    SLIPPING,
    GripperGraspTask,
    transitions,
)

PERIOD = 0.017


def state(slip: float, force: float, crush: float = 0.0, t: float = 0.0) -> State:
    values = np.array([slip, force, 60.0, 1.0 if force > 0 else 0.0, crush, 0.0])
    return State(t, np.array([slip, force]), np.zeros(2), Reading(t, values))


@pytest.fixture
def task() -> GripperGraspTask:
    return GripperGraspTask(GripperTaskConfig(reward_scale=1.0), PERIOD)  # the figure's own numbers


def test_reward_scale_multiplies_every_reward() -> None:
    scaled = GripperGraspTask(GripperTaskConfig(reward_scale=0.02), PERIOD)
    plain = GripperGraspTask(GripperTaskConfig(reward_scale=1.0), PERIOD)
    for t in (scaled, plain):
        t.evaluate(state(0.0, 1000.0))
    a = scaled.evaluate(state(0.0, 1000.0)).reinforcement
    b = plain.evaluate(state(0.0, 1000.0)).reinforcement
    assert a == pytest.approx(0.02 * b) and b > 0


def test_classification(task: GripperGraspTask) -> None:
    assert task.classify(state(0.0, 0.0)) == NOT_TOUCHING
    assert task.classify(state(0.0, 800.0)) == OK
    assert task.classify(state(5.0, 800.0)) == SLIPPING
    assert task.classify(state(0.0, 2100.0, crush=1.0)) == CRUSHING  # the button overrides


def test_staying_in_ok_earns_the_papers_reward(task: GripperGraspTask) -> None:
    task.evaluate(state(0.0, 1000.0))  # not_touching -> OK
    # t_ok is the time already spent in OK before this tick: 0 on the first tick that stays.
    r = task.evaluate(state(0.0, 1000.0)).reinforcement
    assert r == pytest.approx(20.0 * (2500.0 - 1000.0) / 2500.0)
    for _ in range(58):
        task.evaluate(state(0.0, 1000.0))
    r = task.evaluate(state(0.0, 1000.0)).reinforcement  # 59 ticks already in OK
    assert r == pytest.approx(20.0 * 1500.0 / (2500.0 * (1.0 + 59 * PERIOD)))


def test_time_dependent_reward_for_leaving_a_bad_state(task: GripperGraspTask) -> None:
    rewards = GripperRewards()
    task.evaluate(state(0.0, 1000.0))
    task.evaluate(state(5.0, 1000.0))  # OK -> slipping: fixed punishment
    for _ in range(9):
        stay = task.evaluate(state(5.0, 1000.0)).reinforcement
    assert stay < 0.0
    r = task.evaluate(state(0.0, 1100.0)).reinforcement  # slipping (entered + 9 ticks) -> OK
    assert r == pytest.approx(rewards.into_ok_from_slipping * (1.0 + 9 * PERIOD))
    assert task.reward(OK, SLIPPING, 2.0, 900.0) == rewards.into_slipping
    assert task.reward(OK, CRUSHING, 0.0, 2100.0) == rewards.into_crushing


def test_drop_is_force_falling_after_a_grip_and_then_regrasp(task: GripperGraspTask) -> None:
    assert not task.evaluate(state(0.0, 200.0)).failure  # never gripped: not a drop
    task.evaluate(state(0.0, 900.0))
    ev = task.evaluate(state(30.0, 100.0, t=1.0))
    assert ev.failure and ev.cause == "drop" and ev.reinforcement == GripperRewards().drop
    assert task.drops == 1
    task.begin_recovery(ev, 1.0)
    assert task.recovering
    assert task.recovery_command(state(0.0, 0.0, t=1.5)) == GripperTaskConfig().reopen_voltage_V
    assert task.recovery_command(state(0.0, 0.0, t=2.0)) is None
    assert not task.recovering and task.mdp_state == NOT_TOUCHING


def test_transition_probabilities_sum_to_one_and_use_alpha_beta() -> None:
    table = transitions(0.85, 0.12)
    assert {s for s, _ in table} == set(MDP_STATES)
    for probabilities in table.values():
        assert sum(probabilities.values()) == pytest.approx(1.0)
        assert all(0.0 <= p <= 1.0 for p in probabilities.values())
    assert table[(SLIPPING, "grip")][OK] == 0.85
    assert table[(SLIPPING, "grip")][CRUSHING] == 0.12


def test_expected_reward_prefers_grip_when_slipping(task: GripperGraspTask) -> None:
    assert task.expected_reward(SLIPPING, "grip", 0.5) > task.expected_reward(SLIPPING, "release", 0.5)


def test_action_map() -> None:
    task = GripperGraspTask(GripperTaskConfig(action_gain_V=3.25, action_offset_V=1.75), PERIOD)
    assert task.command_from_action(np.array([1.0])) == pytest.approx(5.0)
    assert task.command_from_action(np.array([-1.0])) == pytest.approx(-1.5)
    assert GripperGraspTask.action_name(2.0) == "grip" and GripperGraspTask.action_name(-0.5) == "release"
