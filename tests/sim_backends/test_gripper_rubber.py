"""The rubber-pad world of the analytic gripper (``friction = "rubber"``) and the minimum-force
teacher: a load inside the creep band creeps and is caught, a load past the friction peak runs away
faster than a 17 ms controller can re-squeeze, where the rate-strengthening pads catch the same
slip; weights go in over ``mass_ramp_s``; the teacher eases off towards the minimum force and lets
go of the keys above it. Virtual time throughout.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from hil.config import load_config
from hil.config.gripper import (
    DisturbanceConfig,
    GripperInitial,
    GripperNoise,
    GripperPhysics,
    GripperSimConfig,
)
from hil.core.backend import Command
from hil.core.clock import VirtualClock
from hil.experiments.teacher import COARSE_KEYS_V, KeyboardTeacher, TeacherPolicy
from sim_backends.gripper import GripperSim

PERIOD_S = 0.017
SLIP = 0
RUBBER = GripperPhysics(
    self_locking=False,
    friction="rubber",
    mu_static=0.5,
    mu_creep_peak=0.55,
    creep_speed_mm_s=5.0,
    mu_kinetic=0.35,
    weakening_speed_mm_s=40.0,
    mu_per_mm_s=0.0,
    contact_length_mm=20.0,
)
OLD = GripperPhysics(self_locking=False, contact_length_mm=20.0)  # rate-strengthening pads
QUIET = GripperNoise(slip_sigma_mm_s=0.0, force_sigma_mN=0.0, gap_sigma_mm=0.0)


def _sim(physics: GripperPhysics, pull_N: float, *, extra_g: float = 40.0) -> tuple[GripperSim, VirtualClock]:
    """A 70 g can held at 1.5 V (750 mN at the stall; 687 mN holds it statically) and one
    half-sine pull of ``pull_N`` over 0.4 s from 2 s."""
    dist = DisturbanceConfig(script="none", replace_after_s=math.inf, pulses=((2.0, pull_N, 0.4),))
    initial = GripperInitial(gap_mm=66.0, extra_mass_g=extra_g)
    cfg = GripperSimConfig(physics=physics, noise=QUIET, disturbance=dist, initial=initial)
    clock = VirtualClock()
    sim = GripperSim(cfg, clock=clock, seed=0)
    sim.open()
    return sim, clock


def _hold_then_react(physics: GripperPhysics, pull_N: float, react_ticks: int) -> dict[str, float]:
    """Hold at 1.5 V; ``react_ticks`` after the slip sensor first counts, go to 5 V (the fastest
    possible re-squeeze). Returns whether it dropped and the largest slip reading."""
    sim, clock = _sim(physics, pull_N)
    seen = None
    peak = 0.0
    for i in range(int(3.5 / PERIOD_S)):
        u = 5.0 if seen is not None and i >= seen + react_ticks else 1.5
        sim.write(Command(np.array([u])))
        clock.advance(PERIOD_S)
        r = sim.read()
        if seen is None and r.values[SLIP] > 0.0:
            seen = i
        peak = max(peak, float(r.values[SLIP]))
        if sim.truth["dropped"] > 0.5:
            return {"dropped": 1.0, "peak": peak}
    return {"dropped": 0.0, "peak": peak}


def test_a_load_inside_the_creep_band_creeps_slowly_and_is_caught() -> None:
    # 687 + 80 mN of load on 750 mN of grip: above static (750), below the peak (825).
    out = _hold_then_react(RUBBER, 0.08, react_ticks=4)
    assert out["dropped"] == 0.0
    assert 0.0 < out["peak"] <= 5.0  # a creep the sensor sees, inside the band


def test_a_load_past_the_peak_runs_away_unless_the_grip_is_rebuilt_at_once() -> None:
    # Past 2 mu_peak F the rubber lets go, and the faster the can slides the less holds it: a
    # 0.4 N pull on 750 mN of grip is caught by 5 V one tick after the first count but lost with
    # the teacher's 70 ms reaction; 0.8 N is lost even at one tick. The rate-strengthening pads
    # catch every one of them (the old world's "every slip is catchable").
    assert _hold_then_react(RUBBER, 0.4, react_ticks=1)["dropped"] == 0.0
    assert _hold_then_react(RUBBER, 0.4, react_ticks=4)["dropped"] == 1.0
    assert _hold_then_react(RUBBER, 0.8, react_ticks=1)["dropped"] == 1.0
    for pull, react in ((0.4, 4), (0.8, 1), (0.8, 4)):
        assert _hold_then_react(OLD, pull, react_ticks=react)["dropped"] == 0.0


def test_rubber_physics_needs_a_peak_at_or_above_static() -> None:
    with pytest.raises(ValueError, match="mu_creep_peak"):
        dataclasses.replace(RUBBER, mu_creep_peak=0.4).validate()


def test_weights_go_in_over_the_ramp() -> None:
    dist = DisturbanceConfig(
        script="none", replace_after_s=math.inf, mass_changes=((1.0, 40.0),), mass_ramp_s=0.5
    )
    cfg = GripperSimConfig(physics=RUBBER, noise=QUIET, disturbance=dist, initial=GripperInitial(gap_mm=60.0))
    clock = VirtualClock()
    sim = GripperSim(cfg, clock=clock, seed=0)
    sim.open()
    sim.write(Command(np.array([3.0])))
    seen = []
    for _ in range(int(2.0 / 0.05)):
        clock.advance(0.05)
        sim.read()
        seen.append((clock.now(), sim.truth["extra_mass_g"]))
    at = dict((round(t, 2), m) for t, m in seen)
    assert at[1.0] == 0.0 and at[1.25] == pytest.approx(20.0, abs=1.0) and at[1.5] == pytest.approx(40.0)


def _teacher(**kw: object) -> KeyboardTeacher:
    return KeyboardTeacher(TeacherPolicy(kind="minimum-force", reaction_ticks=0, **kw))  # type: ignore[arg-type]


def test_minimum_force_teacher_eases_off_then_steps_up_at_incipient_slip() -> None:
    t = _teacher(ease_every_ticks=5)
    volts = [float(t.act(np.array([0.0, 750.0]))[0]) for _ in range(30)]
    assert volts[0] == pytest.approx(1.5) and volts[-1] < 1.5  # fine key down while nothing slips
    assert all(b <= a for a, b in itertools.pairwise(volts))
    assert float(t.act(np.array([1.0, 500.0]))[0]) == COARSE_KEYS_V[2]  # incipient slip: squeeze
    held = float(t.act(np.array([0.0, 520.0]))[0])  # slip stopped: hold margin above what held it
    assert held == pytest.approx((520.0 + 100.0) / 500.0, abs=0.05)


def test_minimum_force_teacher_lets_go_of_the_keys_when_the_force_is_far_above_the_need() -> None:
    t = _teacher()
    t.act(np.array([1.0, 400.0]))
    t.act(np.array([0.0, 400.0]))  # target now 500 mN
    assert float(t.act(np.array([0.0, 1200.0]))[0]) == 0.0
    assert float(t.act(np.array([0.0, 100.0]))[0]) == COARSE_KEYS_V[2]  # far below: squeeze
    with pytest.raises(ValueError, match="teacher kind"):
        KeyboardTeacher(TeacherPolicy(kind="other"))


def test_the_rubber_deploy_config_loads_and_infers_a_drop_at_zero_force() -> None:
    cfg = load_config("deploy/gripper-sim-rubber.toml")
    assert cfg.backend.physics.friction == "rubber"
    assert cfg.task.drop_force_mN < cfg.task.touch_force_mN + 1.0  # "falls to zero"
    assert cfg.backend.disturbance.mass_ramp_s > 0.0
