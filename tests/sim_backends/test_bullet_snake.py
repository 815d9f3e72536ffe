"""Tests for the pybullet PIKo snake (seed 002): the documented build, joint and torque limits, a
scripted head lift, the gymnasium environment and a short learning run of the experiment."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from hil.tasks.snake import HeadLiftConfig, HeadLiftTask
from sim_backends.bullet.snake import (
    JOINT_LIMIT_RAD,
    MAX_SPEED_RAD_S,
    MAX_TORQUE_NM,
    MODULE_HEIGHT_M,
    MODULE_MASS_KG,
    N_MODULES,
    PITCH_M,
    BulletSnake,
)


@pytest.fixture
def snake() -> Iterator[BulletSnake]:
    s = BulletSnake()
    cid = s.physics_client_id
    yield s
    s.close()
    assert not p.isConnected(physicsClientId=cid)


def test_build_matches_the_documented_robot(snake: BulletSnake) -> None:
    info = snake.info()
    assert info["module_masses_kg"] == pytest.approx([MODULE_MASS_KG] * N_MODULES)
    for lim in info["joint_limits"]:
        assert lim["lower"] == pytest.approx(-math.radians(75.0))
        assert lim["upper"] == pytest.approx(math.radians(75.0))
        assert lim["effort"] == pytest.approx(11.5)
        assert lim["velocity"] == pytest.approx(math.radians(28.0))
    pos = snake.module_positions()
    assert np.diff(pos[:, 0]) == pytest.approx([PITCH_M] * (N_MODULES - 1))
    assert snake.head_height_m() == pytest.approx(MODULE_HEIGHT_M / 2.0, abs=1e-3)


def test_close_disconnects_and_is_idempotent() -> None:
    s = BulletSnake()
    cid = s.physics_client_id
    s.close()
    s.close()
    assert not p.isConnected(physicsClientId=cid)
    assert s.physics_client_id == -1


def test_joint_limits_speed_and_torque_hold(snake: BulletSnake) -> None:
    snake.set_targets(np.radians([0.0, 0.0, 200.0, 200.0]))  # beyond the limit: clipped to 75 deg
    peak_rate, peak_torque = 0.0, 0.0
    for _ in range(40):
        snake.step(0.1)
        peak_rate = max(peak_rate, float(np.max(np.abs(snake.joint_rates()))))
        peak_torque = max(peak_torque, float(np.max(np.abs(snake.joint_torques()))))
    angles = snake.joint_angles()
    assert np.all(np.abs(angles) <= JOINT_LIMIT_RAD + math.radians(0.5))
    assert angles[2] == pytest.approx(JOINT_LIMIT_RAD, abs=math.radians(1.0))
    assert peak_rate <= MAX_SPEED_RAD_S * 1.05
    assert peak_torque <= MAX_TORQUE_NM + 1e-6


def test_torque_limit_cannot_lift_four_modules(snake: BulletSnake) -> None:
    # Holding four modules out horizontally needs ~14.7 Nm at the tail joint, more than 11.5 Nm:
    # the tail tips up instead of the four front modules lifting together.
    snake.set_targets(np.radians([75.0, 0.0, 0.0, 0.0]))
    snake.step(4.0)
    assert snake.head_height_m() < 0.06


def test_scripted_pose_lifts_the_head(snake: BulletSnake) -> None:
    snake.set_targets(np.radians([0.0, 0.0, 75.0, 0.0]))
    snake.step(4.0)
    # two modules raised 75 deg about the third joint: head centre at 0.225 sin 75 above the axis
    expected = MODULE_HEIGHT_M / 2.0 + 0.225 * math.sin(math.radians(75.0))
    assert snake.head_height_m() == pytest.approx(expected, abs=0.01)
    snake.reset()
    assert snake.head_height_m() == pytest.approx(MODULE_HEIGHT_M / 2.0, abs=1e-3)


def test_task_reward_is_height_gained(snake: BulletSnake) -> None:
    task = HeadLiftTask(snake, HeadLiftConfig(steps=3, control_period_s=0.5, active_joints=2))
    s0 = task.reset()
    total, done, n = 0.0, False, 0
    while not done:
        _, r, done = task.step(np.radians([75.0, 0.0]))
        total += r
        n += 1
    assert n == 3
    assert total == pytest.approx(task.head_height_m - s0[1])
    assert task.head_height_m > s0[1] + 0.1
    with pytest.raises(ValueError):
        task.step(np.zeros(3))


def test_gym_env_passes_check_env() -> None:
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from sim_backends.gym_snake import ENV_ID, SnakeHeadLiftEnv, register

    env = SnakeHeadLiftEnv(steps=3, control_period_s=0.2)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()
    register()
    register()  # idempotent
    made = gymnasium.make(ENV_ID, steps=2, control_period_s=0.1)
    try:
        obs, _ = made.reset(seed=1)
        assert made.observation_space.contains(obs)
        _, r, term, trunc, _info = made.step(made.action_space.sample())
        assert not term and not trunc and isinstance(r, float)
        _, _, _, trunc, _ = made.step(made.action_space.sample())
        assert trunc
    finally:
        made.close()


def test_short_learning_run_writes_summary(tmp_path: Path) -> None:
    from hil.experiments import snake_headlift

    parser = argparse.ArgumentParser()
    snake_headlift.add_arguments(parser)
    summary = tmp_path / "s.json"
    args = parser.parse_args(
        ["--episodes", "6", "--eval-every", "3", "--steps", "3", "--no-search", "--summary", str(summary),
         "--plots", str(tmp_path)]
    )  # fmt: skip
    assert snake_headlift.run(args) == 0
    data = json.loads(summary.read_text())
    assert len(data["learning"]["episode_head_height_m"]) == 6
    assert [e["episode"] for e in data["learning"]["greedy_eval"]] == [3, 6]
    assert data["max_head_height_m"] is None
    assert (tmp_path / "snake_headlift.png").exists()
