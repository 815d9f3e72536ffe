"""The drift watch on the simulated beam in lockstep (hil.experiments.drift_watch): a 30 % change of
the motor's gain under an excitation is seen within 10 s, 10 minutes without one raise nothing,
and the model fits again once the change is undone. Virtual time: 10 minutes run in seconds."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from hil.config import FaultConfig, HilConfig, load_config
from hil.experiments.drift_watch import SquareWave, _watch, run_seed, with_gain_change

ROOT = Path(__file__).resolve().parents[3]
OPTIONS = {
    "change_at_s": 20.0,
    "after_s": 10.0,
    "silent_s": 600.0,
    "balanced_ticks": 6000,
    "amplitude_V": 10.0,
    "square_period_s": 0.6,
}


@pytest.fixture(scope="module")
def config() -> HilConfig:
    return load_config(ROOT / "deploy" / "beam-sim.toml")


@pytest.mark.parametrize("gain", [1.3, 0.7])
def test_a_30_percent_gain_change_under_excitation_fires_within_10_s(config: HilConfig, gain: float) -> None:
    r = run_seed(config, 0, "square", gain=gain, **{**OPTIONS, "silent_s": 60.0})
    change = r["change"]
    assert change["false_alarms"] == 0
    assert change["latency_s"] is not None and change["latency_s"] <= 10.0, change["events"]
    assert change["channel"] == "beam_angle_rad"  # the motor turns the beam: its angle misfits first


@pytest.mark.parametrize("command", ["square", "learner"])
def test_ten_minutes_without_a_change_raise_nothing(config: HilConfig, command: str) -> None:
    """The excitation (the model's linear range at full scale) and the learner learning from scratch
    (failures, end-stop impacts and recoveries all along): no model_drift in 600 s of rig time."""
    r = run_seed(config, 0, command, gain=1.3, **{**OPTIONS, "after_s": 0.0})
    assert r["silent"]["events"] == []
    assert r["silent"]["ticks"] == 12_000
    assert all(0.0 < v < 1.0 for v in r["silent"]["peak_nis_over_bound"].values())


def test_the_model_fits_again_when_the_gain_is_back(config: HilConfig) -> None:
    fault = FaultConfig(kind="gain", start_s=20.0, duration_s=15.0, magnitude=1.3)
    changed = replace(config, backend=replace(config.backend, faults=(fault,)))
    r = _watch(
        changed,
        seed=0,
        rig_seed=0,
        learner=SquareWave(10.0, 0.6, config.rig.period_s, config.task.action_gain_V),
        learner_state=None,
        duration_s=60.0,
    )
    angle = [(e["kind"], e["t"]) for e in r["events"] if e["channel"] == "beam_angle_rad"]
    assert [kind for kind, _ in angle] == ["model_drift", "model_fits"]
    assert 20.0 < angle[0][1] <= 30.0 and 35.0 < angle[1][1] <= 45.0  # within a window of the end


def test_a_gain_change_is_a_fault_of_the_analytic_beam_only(config: HilConfig) -> None:
    changed = with_gain_change(config, 5.0, 1.3)
    assert changed.backend.faults[-1] == FaultConfig(kind="gain", start_s=5.0, magnitude=1.3)  # type: ignore[union-attr]
    gripper = load_config(ROOT / "deploy" / "gripper-sim.toml")
    with pytest.raises(TypeError, match="analytic beam"):
        with_gain_change(replace(config, backend=gripper.backend), 5.0, 1.3)
