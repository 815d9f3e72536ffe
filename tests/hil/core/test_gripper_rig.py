"""The gripper rig assembled from its configs: lockstep determinism, the learners that run it."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest

from hil.config import GripperKalmanConfig, load_config
from hil.core.clock import VirtualClock
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"
VOLATILE = {"wall_s", "ticks_per_s", "loop", "checkpoint"}


def run(config_name: str, seed: int, seconds: float) -> tuple[dict[str, Any], Session]:
    config = load_config(DEPLOY / config_name)
    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=seed, lockstep=True)
    session = Session(
        rig, clock, RunOptions(seed=seed, lockstep=True, duration_s=seconds, resume=False, checkpoints=False)
    )
    return session.run(), session


def test_gripper_lockstep_is_deterministic() -> None:
    a, _ = run("gripper-sim.toml", 3, 20.0)
    b, _ = run("gripper-sim.toml", 3, 20.0)
    c, _ = run("gripper-sim.toml", 4, 20.0)
    assert a["ticks"] == math.ceil(20.0 / 0.017)  # ticks at 0, 17 ms, ... up to 20 s
    stable = lambda s: {k: v for k, v in s.items() if k not in VOLATILE}  # noqa: E731
    assert stable(a) == stable(b)
    assert stable(a) != stable(c)


@pytest.mark.parametrize("name", ["gripper-sim.toml", "gripper-srv.toml"])
def test_each_learner_runs_the_gripper_within_limits(name: str) -> None:
    summary, _ = run(name, 0, 10.0)
    assert summary["rig"].startswith("gripper")
    assert summary["learner"] == ("garic" if name == "gripper-sim.toml" else "srv-boxes")
    assert summary["loop"]["period_ms"] == 17.0
    by_kind = summary["safety"]["by_kind"]
    assert set(by_kind) <= {"clamp", "slew", "force_limit"}


def test_the_gripper_runs_through_its_kalman_filter() -> None:
    """The same rig with ``[filter] kind = "gripper-kalman"``: GARIC sees filtered slip and force."""
    config = dataclasses.replace(load_config(DEPLOY / "gripper-sim.toml"), filter=GripperKalmanConfig())
    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=0, lockstep=True)
    session = Session(rig, clock, RunOptions(lockstep=True, duration_s=10.0, resume=False, checkpoints=False))
    summary = session.run()
    assert summary["filter"] == "gripper-kalman"
    assert summary["ticks"] == math.ceil(10.0 / 0.017)
    assert set(summary["safety"]["by_kind"]) <= {"clamp", "slew", "force_limit"}
    state = rig.filter.state_dict()
    assert state["kind"] == "gripper-kalman" and state["initialised"]


def test_garic_runs_the_beam_from_config() -> None:
    config = load_config(DEPLOY / "beam-garic.toml")
    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=0, lockstep=True)
    session = Session(rig, clock, RunOptions(lockstep=True, max_ticks=3000, resume=False, checkpoints=False))
    summary = session.run()
    assert summary["learner"] == "garic" and summary["rig"] == "beam-garic"
    assert summary["ticks"] == 3000
    assert "nonfinite_action" not in summary["safety"]["by_kind"]  # the critic did not diverge
    assert rig.learner.asn.n_rules == 180  # type: ignore[attr-defined]
