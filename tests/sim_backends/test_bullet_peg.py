"""The pybullet peg-in-hole world: contact that stops the peg, success inside the bore, trials that
only a controller with feedback can win, and the task and gymnasium env over it."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from sim_backends.bullet.peg import CLEARANCE_MM, PegWorld, PegWorldConfig
from sim_backends.tasks.peg import TARGET_MM, command_from_action, evaluation, succeeded

PENETRATION_BOUND_MM = 0.1 * CLEARANCE_MM  # at most 10 % of the clearance, at the paper's scale


def _push(world: PegWorld, start: list[float], steps: int = 40, tilt_to_zero: bool = False) -> np.ndarray:
    """Command ``start`` pushed down to the workspace floor (tilts straightened if asked), no bias."""
    sensed = world.reset(np.array(start, dtype=float), bias_mm=np.zeros(2))
    cmd = np.array(start, dtype=float)
    cmd[2] = -30.0
    if tilt_to_zero:
        cmd[3:] = 0.0
    for _ in range(steps):
        sensed = world.step(cmd)
        if world.inserted():
            break
    return sensed


def test_world_builds_and_disconnects() -> None:
    import pybullet as p

    world = PegWorld(seed=0)
    sensed = world.reset()
    assert sensed.shape == (11,)
    world.close()
    world.close()  # idempotent
    assert not p.isConnected(physicsClientId=world.client)


def test_aligned_peg_slides_in_freely() -> None:
    with PegWorld(seed=1) as world:
        sensed = _push(world, [0.0, 0.0, 2.0, 0.0, 0.0])
        assert world.inserted()
        assert world.lateral_offset_mm() <= CLEARANCE_MM * 1.1
        assert np.max(np.abs(sensed[5:8])) < 1.0  # free sliding: small forces
        assert world.max_penetration_mm < PENETRATION_BOUND_MM


def test_offset_peg_lands_on_the_surface_and_the_arm_stalls() -> None:
    """0.5 mm off the axis (3 x the clearance) with no chamfer: the peg stays on the surface, the
    arm pushes with its force limit and its encoders report where it stalled, not the command."""
    with PegWorld(seed=2) as world:
        sensed = _push(world, [0.5, 0.0, 2.0, 0.0, 0.0])
        assert not world.inserted()
        assert world.depth_mm() < 0.1
        limit = world.config.arm_force_limit_n
        assert sensed[7] == pytest.approx(limit, abs=0.5)  # Fz: the wrist presses the peg down
        assert sensed[2] == pytest.approx(-limit / world.config.k_axial_n_per_mm, abs=0.1)
        assert evaluation(sensed[0:3], sensed[5:8]) < 0.7  # 25 mm short, and the force penalty


def test_tilted_peg_wedges_by_geometry_and_goes_in_once_straightened() -> None:
    """A peg tilted 10 deg, its tip 0.3 mm off the axis: pushed down at that tilt the leading corner
    enters and the peg wedges between the bore wall and the rim (two-point contact) a few mm deep;
    the same start with the tilt straightened during the push is inserted. No script: the
    difference is the contact geometry alone."""
    start = [0.0, 0.3, 2.0, 10.0, 0.0]
    with PegWorld(seed=3) as world:
        sensed = _push(world, start)
        assert not world.inserted()
        assert 0.5 < world.depth_mm() < 10.0  # in, but only partly
        assert sensed[7] > 0.9 * world.config.arm_force_limit_n  # pushed as hard as the arm can
        _push(world, start, steps=60, tilt_to_zero=True)
        assert world.inserted()


def test_penetration_stays_within_a_tenth_of_the_clearance_under_hard_pushes() -> None:
    """Trials of deliberate hard pushes (to the arm's force limit, lateral and tilt wiggles, the
    peg landing anywhere from the bore to the flat surface): no contact ever interpenetrates by
    more than 10 % of the 0.175 mm clearance. (The experiment reports the same bound over all its
    trials.)"""
    rng = np.random.default_rng(11)
    worst = 0.0
    with PegWorld(seed=4) as world:
        for _ in range(16):
            start = np.array([*rng.uniform(-2.0, 2.0, 2), 1.0, *rng.uniform(-10.0, 10.0, 2)])
            world.reset(start, bias_mm=np.zeros(2))
            for _ in range(25):
                cmd = start.copy()
                cmd[2] = -30.0
                cmd[:2] += rng.normal(0.0, 1.0, 2)
                cmd[3:] = np.clip(start[3:] + rng.normal(0.0, 3.0, 2), -10.0, 10.0)
                world.step(cmd)
                if world.depth_mm() >= 25.0:
                    break
            worst = max(worst, world.max_penetration_mm)
    assert 0.0 < worst <= PENETRATION_BOUND_MM


def test_a_peg_through_a_wall_is_not_a_success() -> None:
    assert succeeded(25.0, in_bore=True)
    assert not succeeded(25.0, in_bore=False)
    assert not succeeded(24.9, in_bore=True)
    with PegWorld(seed=5) as world:
        world.reset(np.array([0.0, 0.0, 2.0, 0.0, 0.0]), bias_mm=np.zeros(2))
        import pybullet as p

        # Teleport the peg into the wall beside the bore, 26 mm deep: deep enough, but not in the bore.
        p.resetBasePositionAndOrientation(
            world.peg, [0.05, 0.0, -0.11], [0, 0, 0, 1], physicsClientId=world.client
        )
        assert world.depth_mm() > 25.0
        assert not world.in_bore() and not world.inserted()


def test_sensed_position_misses_the_true_peg_by_the_backlash() -> None:
    """The encoders report the arm plus the trial's offset: in free space the sensed and true tip
    differ by exactly the offset, which is 10x the clearance or more on typical trials."""
    with PegWorld(seed=6) as world:
        offsets = []
        for _ in range(20):
            world.reset()
            offsets.append(world.position_uncertainty_mm())
            np.testing.assert_allclose(
                world.position_uncertainty_mm(), np.linalg.norm(world.bias_mm), atol=1e-6
            )
        assert max(offsets) <= world.config.backlash_mm + 1e-9
        assert np.median(offsets) > 5 * CLEARANCE_MM


def test_trials_are_the_same_whoever_runs_them() -> None:
    """The trial stream (start pose, offset) is separate from the noise: the n-th trial of a seed
    is the same whatever was commanded before it."""
    a, b = PegWorld(seed=7), PegWorld(seed=7)
    try:
        starts_a, starts_b = [], []
        for _ in range(3):
            a.reset()
            starts_a.append((a.command.copy(), a.bias_mm.copy()))
            a.step(np.array([0.0, 0.0, -30.0, 0.0, 0.0]))
        for _ in range(3):
            b.reset()
            starts_b.append((b.command.copy(), b.bias_mm.copy()))
            for _ in range(3):
                b.step(np.array([1.0, -1.0, 5.0, 3.0, -3.0]))
        for (ca, ba), (cb, bb) in zip(starts_a, starts_b, strict=True):
            np.testing.assert_array_equal(ca, cb)
            np.testing.assert_array_equal(ba, bb)
    finally:
        a.close()
        b.close()


def test_arm_moves_at_its_servo_speed() -> None:
    config = PegWorldConfig()
    with PegWorld(config, seed=8) as world:
        world.reset(np.array([0.0, 0.0, 10.0, 0.0, 0.0]), bias_mm=np.zeros(2))
        sensed = world.step(np.array([5.0, 0.0, 10.0, 0.0, 0.0]))
        per_step = config.arm_speed_mm_s * config.period_s
        assert sensed[0] == pytest.approx(per_step, abs=0.05)


def test_evaluation_range_and_equation() -> None:
    assert evaluation(TARGET_MM, [0, 0, 0]) == pytest.approx(1.0)
    assert evaluation([0, 0, 0], [0, 0, 0]) == pytest.approx(0.75)  # 25 mm error
    assert evaluation([0, 0, 0], [0, 0, 0.4 * 9.80665]) == pytest.approx(0.75)  # below 0.5 kgf
    assert evaluation([0, 0, 0], [0, 0, 2 * 9.80665]) == pytest.approx(0.55)  # - 0.1 * 2 kgf
    assert evaluation([0, 0, 500], [0, 0, 0]) == 0.0
    assert evaluation([0, 0, 0], [100, 0, 0]) == 0.0  # clipped at 0
    rng = np.random.default_rng(0)
    for _ in range(100):
        r = evaluation(rng.normal(0, 50, 3), rng.normal(0, 10, 3))
        assert 0.0 <= r <= 1.0


def test_action_maps_to_absolute_position_commands() -> None:
    np.testing.assert_allclose(command_from_action(np.zeros(5)), [0.0, 0.0, -12.0, 0.0, 0.0])
    np.testing.assert_allclose(command_from_action([1, -1, 1, -1, 1]), [4.0, -4.0, 6.0, -5.0, 5.0])
    np.testing.assert_allclose(command_from_action([3, 0, -3, 0, 0]), [4.0, 0.0, -30.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        command_from_action([0, 0, 0])


def test_gym_env_check_env() -> None:
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from sim_backends.gym_peg import PEG_ID, PegInHoleEnv, register

    env = PegInHoleEnv()
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()
    register()
    register()
    env = gymnasium.make(PEG_ID)
    try:
        env.reset(seed=0)
        for _ in range(100):
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            assert 0.0 <= float(r) <= 1.0
            if terminated or truncated:
                break
        assert terminated or truncated
    finally:
        env.close()
