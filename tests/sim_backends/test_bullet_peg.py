"""The pybullet peg-in-hole world, its task, the gymnasium env and a short learning run."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from hil.tasks.peg import TARGET_MM, evaluation
from sim_backends.bullet.peg import CLEARANCE_MM, PegWorld


def _push_down(world: PegWorld, start: list[float], steps: int = 40) -> tuple[np.ndarray, float]:
    """Command straight down 1 mm/step from ``start``; returns the last sensed and max uncertainty."""
    world.reset(np.array(start, dtype=float), bias_mm=np.zeros(2))
    cmd = np.array(start, dtype=float)
    worst = 0.0
    sensed = world.sense()
    for _ in range(steps):
        cmd[2] = max(cmd[2] - 1.0, -27.0)
        sensed = world.step(cmd)
        worst = max(worst, world.position_uncertainty_mm())
        if world.inserted():
            break
    return sensed, worst


def test_world_builds_and_disconnects() -> None:
    import pybullet as p

    world = PegWorld(seed=0)
    sensed = world.reset()
    assert sensed.shape == (11,)
    world.close()
    world.close()  # idempotent
    assert not p.isConnected(physicsClientId=world.client)


def test_aligned_insertion_succeeds() -> None:
    with PegWorld(seed=1) as world:
        sensed, _ = _push_down(world, [0.0, 0.0, 2.0, 0.0, 0.0])
        assert world.inserted()
        assert np.max(np.abs(sensed[5:8])) < 2.0  # free sliding: small forces


def test_misaligned_insertion_jams_with_forces() -> None:
    with PegWorld(seed=2) as world:
        # 2.5 mm off: the compliant peg is deflected into the bore; the encoders do not see it.
        _, worst = _push_down(world, [2.5, 0.0, 2.0, 0.0, 0.0])
        assert worst > 10 * CLEARANCE_MM  # sensed vs true: at least 10x the clearance in contact
        # 4 mm off: the tip rests fully on the flat surface and jams.
        sensed, _ = _push_down(world, [4.0, 0.0, 2.0, 0.0, 0.0])
        assert not world.inserted()
        assert world.depth_mm() < 1.0
        assert sensed[7] > 20.0  # Fz: the wrist presses the peg onto the surface
        assert evaluation(sensed[0:3], sensed[5:8]) < 0.5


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


def test_short_learning_run_writes_summary(tmp_path: Path) -> None:
    from hil.experiments import peg_learning

    parser = argparse.ArgumentParser()
    peg_learning.add_arguments(parser)
    args = parser.parse_args(
        [
            "--seed",
            "0",
            "--trials",
            "6",
            "--summary",
            str(tmp_path / "s.json"),
            "--plots",
            str(tmp_path),
            "--quiet",
        ]
    )
    assert peg_learning.run(args) == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["trials"] == 6
    assert len(summary["per_trial"]["steps"]) == 6
    assert (tmp_path / "peg_learning.png").exists()


def test_variant_command_mapping() -> None:
    """paper: every output a relative step (zero holds still); nominal-path: x, y, tilts absolute
    deviations from the hole axis, z a relative step on top of the nominal descent."""
    from hil.experiments.peg_learning import STEP_LIMIT, VARIANTS, command_from_output

    current = np.array([4.0, -3.0, 2.0, 5.0, -6.0])
    zero, one = np.zeros(5), np.array([1.0, -1.0, -1.0, 0.5, -0.5])
    paper, nominal = VARIANTS["paper"], VARIANTS["nominal-path"]
    np.testing.assert_allclose(command_from_output(paper, zero, current), current)
    np.testing.assert_allclose(command_from_output(paper, one, current), current + one * STEP_LIMIT)
    np.testing.assert_allclose(command_from_output(nominal, zero, current), [0.0, 0.0, 1.75, 0.0, 0.0])
    np.testing.assert_allclose(command_from_output(nominal, one, current), [1.0, -1.0, 0.75, 0.5, -0.5])
    # The nominal path is the hole axis as sensed: it misses the true axis by the backlash offset.
    bias = np.array([0.3, -0.2])
    np.testing.assert_allclose(command_from_output(nominal, zero, current, bias), [-0.3, 0.2, 1.75, 0.0, 0.0])
    np.testing.assert_allclose(command_from_output(paper, zero, current, bias), current)  # relative


def test_summary_acceptance_needs_faster_insertions() -> None:
    from hil.experiments.peg_learning import summarize

    n = 800
    good = {"final_evaluation": [0.97] * n, "success": [1.0] * n, "steps": [40.0] * 100 + [25.0] * 700}
    assert summarize(good, 0, 1.0)["met"]
    slow = {**good, "steps": [25.0] * 100 + [40.0] * 700}  # eval and success fine, but slower
    s = summarize(slow, 0, 1.0)
    assert not s["insertion_time_improved"] and not s["met"]
    weak = {**good, "final_evaluation": [0.94] * n}
    assert not summarize(weak, 0, 1.0)["met"]


def test_nominal_path_keeps_successful_insertions_near_the_axis() -> None:
    """The first 10 trials of seed 0: the nominal-path interface ends its insertions with the lateral
    command within 1 mm of the axis (final evaluation >= 0.95 on average), whereas the paper's
    relative commands have drifted sideways by then (mean < 0.9 on the same seed)."""
    from hil.experiments.peg_learning import run_trials

    nominal = run_trials(0, 10, progress=False, variant="nominal-path")
    paper = run_trials(0, 10, progress=False, variant="paper")
    assert sum(nominal["success"]) == 10
    assert np.mean(nominal["final_evaluation"]) >= 0.95
    assert np.mean(paper["final_evaluation"]) < 0.9
