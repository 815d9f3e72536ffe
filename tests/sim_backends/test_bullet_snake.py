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

from sim_backends.bullet.snake import (
    JOINT_GAP_M,
    JOINT_LIMIT_RAD,
    MAX_SPEED_RAD_S,
    MAX_TORQUE_NM,
    MODULE_HEIGHT_M,
    MODULE_MASS_KG,
    N_MODULES,
    PITCH_M,
    BulletSnake,
    module_mass_properties,
    module_profile,
    module_vertices,
)
from sim_backends.tasks.snake import HeadLiftConfig, HeadLiftTask

FLAT_HEAD_M = 0.070  # half the 0.140 m module height of the thesis' Table 2.1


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
    assert snake.head_height_m() == pytest.approx(FLAT_HEAD_M, abs=1e-3)
    snake.step(1.0)  # lying on the ground it stays at the Table 2.1 height: the hull margin is inside
    assert snake.module_positions()[:, 2] == pytest.approx([FLAT_HEAD_M] * N_MODULES, abs=5e-4)


def test_module_is_the_table_2_1_section_and_clears_a_75_deg_bend(snake: BulletSnake) -> None:
    cid = snake.physics_client_id
    lo, hi = (np.array(c) for c in p.getAABB(snake.robot, snake.head_link, physicsClientId=cid))
    # the AABB is padded by a few mm; the solid is 0.120 long, 0.130 wide, 0.140 high
    assert hi - lo == pytest.approx([0.120, 0.130, 0.140], abs=0.0065)
    verts = module_vertices()
    assert np.ptp(verts, axis=0) == pytest.approx([PITCH_M - 2 * JOINT_GAP_M, 0.130, 0.140])
    # every corner: its offset from the axis <= its distance from the nearer joint / tan(37.5 deg)
    d = PITCH_M / 2.0 - np.abs(verts[:, 0])
    across = np.max(np.abs(verts[:, 1:]), axis=1)
    assert np.all(across <= d / math.tan(math.radians(37.5)) + 1e-12)
    # ... and as pybullet collides them: bent to +-75 deg, neighbours touch at most (1 um)
    for joints in (snake.pitch_joints, snake.yaw_joints):
        for angle in (JOINT_LIMIT_RAD, -JOINT_LIMIT_RAD):
            for j in snake.joints:
                p.resetJointState(snake.robot, j, angle if j in joints else 0.0, physicsClientId=cid)
            for a, b in zip(snake.module_links, snake.module_links[1:], strict=False):
                near = p.getClosestPoints(snake.robot, snake.robot, 0.01, a, b, physicsClientId=cid)
                assert min(c[8] for c in near) > -1e-6
    with pytest.raises(ValueError):
        module_profile(-0.001)


def test_curled_up_the_head_stops_on_the_tail(snake: BulletSnake) -> None:
    # four 75 deg bends would put the head 25 mm into the tail: modules two apart collide
    snake.set_targets(np.radians([75.0, 75.0, 75.0, 75.0]))
    snake.step(4.0)
    cid = snake.physics_client_id
    tail, head = snake.module_links[0], snake.head_link
    near = p.getClosestPoints(snake.robot, snake.robot, 0.05, tail, head, physicsClientId=cid)
    assert near and min(c[8] for c in near) > -0.002


def test_inertia_is_that_of_the_module_solid(snake: BulletSnake) -> None:
    volume, moments = module_mass_properties()
    # between the full-section middle alone and a full 0.120 m box
    assert 0.130 * 0.140 * 0.0426 < volume < 0.130 * 0.140 * 0.120
    # a Monte Carlo estimate of the same solid agrees
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.075, -0.065, -0.07], [0.075, 0.065, 0.07], (400_000, 3))
    d = PITCH_M / 2.0 - np.abs(pts[:, 0])
    slope = 1.0 / math.tan(math.radians(37.5))
    inside = pts[(d >= JOINT_GAP_M) & np.all(np.abs(pts[:, 1:]) <= slope * d[:, None], axis=1)]
    assert len(inside) / len(pts) * 0.150 * 0.130 * 0.140 == pytest.approx(volume, rel=0.01)
    x, y, z = inside.T
    mc = MODULE_MASS_KG * np.array([np.mean(y * y + z * z), np.mean(x * x + z * z), np.mean(x * x + y * y)])
    assert np.array(moments) == pytest.approx(mc, rel=0.01)
    read_back = p.getDynamicsInfo(snake.robot, snake.head_link, physicsClientId=snake.physics_client_id)[2]
    assert read_back == pytest.approx(moments, rel=1e-5)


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
    assert snake.head_height_m() < FLAT_HEAD_M + 0.02


def test_scripted_pose_lifts_the_head(snake: BulletSnake) -> None:
    snake.set_targets(np.radians([0.0, 0.0, 75.0, 0.0]))
    snake.step(4.0)
    # two modules raised 75 deg about the third joint: head centre at 0.225 sin 75 above the axis
    expected = MODULE_HEIGHT_M / 2.0 + 0.225 * math.sin(math.radians(75.0))
    assert snake.head_height_m() == pytest.approx(expected, abs=0.01)
    snake.reset()
    assert snake.head_height_m() == pytest.approx(FLAT_HEAD_M, abs=1e-3)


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
        ["--episodes", "6", "--eval-every", "3", "--steps", "3", "--random-episodes", "2", "--no-search",
         "--summary", str(summary), "--plots", str(tmp_path)]
    )  # fmt: skip
    assert snake_headlift.run(args) == 0
    data = json.loads(summary.read_text())
    assert len(data["learning"]["episode_head_height_m"]) == 6
    assert [e["episode"] for e in data["learning"]["greedy_eval"]] == [3, 6]
    assert data["max_head_height_m"] is None
    assert isinstance(data["learning"]["learned_held_static"], bool)
    assert data["learning"]["learned_held_head_height_m"] > 0.0
    base = data["baselines"]
    assert set(base) == {"straight", "untrained", "curl_max", "random", "wall_s"}
    # the zero command holds the body flat; the untrained learner (zero weights) does the same
    assert base["straight"]["head_height_m"] == pytest.approx(FLAT_HEAD_M, abs=1e-3)
    assert base["untrained"]["head_height_m"] == pytest.approx(base["straight"]["head_height_m"])
    assert base["random"]["episodes"] == 2
    assert base["random"]["best_head_height_m"] >= base["random"]["head_height_m"]
    assert base["straight"]["fraction_of_max"] is None  # no search, no maximum
    assert (tmp_path / "snake_headlift.png").exists()


class _BowlSnake:
    """A stand-in for BulletSnake whose head height is a bowl over the pitch angles (no physics).

    The top is at ``OPTIMUM_DEG``, with the first joint bent down; the tail rises with a positive
    first joint (a counterweight), so the grounded and upward-only maxima differ from the top.
    """

    OPTIMUM_DEG = (-30.0, 40.0, 60.0, 10.0)

    def __init__(self) -> None:
        self.targets = np.zeros(4)

    def reset(self) -> None:
        self.targets = np.zeros(4)

    def set_targets(self, pitch_rad: np.ndarray) -> None:
        self.targets = np.clip(np.asarray(pitch_rad, dtype=float), -JOINT_LIMIT_RAD, JOINT_LIMIT_RAD)

    def step(self, duration_s: float) -> None:
        pass

    def head_height_m(self) -> float:
        return 0.3 - 0.5 * float(np.sum((self.targets - np.radians(self.OPTIMUM_DEG)) ** 2))

    def joint_angles(self) -> np.ndarray:
        return np.concatenate([self.targets, np.zeros(4)])

    def module_positions(self) -> np.ndarray:
        pos = np.zeros((N_MODULES, 3))
        pos[:, 2] = FLAT_HEAD_M
        pos[0, 2] += 0.1 * max(0.0, float(self.targets[0]))
        return pos


def test_search_reports_the_maximum_and_the_restricted_maxima() -> None:
    from hil.experiments import snake_headlift

    found = snake_headlift.search_maximum(_BowlSnake())
    assert found["pose_pitch_deg"] == pytest.approx(_BowlSnake.OPTIMUM_DEG, abs=1.25)
    assert found["max_head_height_m"] == pytest.approx(0.3, abs=1e-3)
    # upward bends only: the first joint stops at 0, the others still reach the top
    assert found["pose_upward_only_deg"][0] == 0.0
    assert min(found["pose_upward_only_deg"]) >= 0.0
    assert found["max_upward_only_m"] < found["max_head_height_m"]
    # a bent-down first joint keeps this tail on the ground: the grounded maximum is the top
    assert found["max_tail_on_ground_m"] == pytest.approx(found["max_head_height_m"], abs=1e-3)


def test_the_search_shows_its_progress_as_plain_lines_off_a_terminal() -> None:
    """The grid's poses with the time left, then each refinement's start and step (every line here:
    a line is due at every check), on a stream that is not a terminal: plain lines only."""
    import io

    from hil.common.progress import ProgressLine
    from hil.experiments import snake_headlift

    out = io.StringIO()
    logged: list[str] = []
    snake_headlift.search_maximum(_BowlSnake(), logged.append, ProgressLine(out, every_s=1e-9))
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    total = len(snake_headlift.GRID_DEG) ** 4
    first = f"snake-headlift: grid 1/{total} poses"
    assert any(line.startswith(first) and "s left" in line for line in lines)
    assert not any(f"grid {total}/{total}" in line for line in lines)  # the log line says it is done
    for what in ("any pose", "tail on the ground", "upward bends only"):
        assert any(f"refining ({what}) from start 1/" in line for line in lines), what
    assert logged[0].startswith(f"grid: {total} poses") and logged[-1].startswith("refined: ")
