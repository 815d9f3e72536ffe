"""hil.core.rig assembly of the beam: the filter and the safety supervisor hold their own beliefs about the
rig ([filter], [safety]) and never read the simulated truth ([backend.physics], [backend.noise])."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.common.errors import ConfigError
from hil.config import BeamNoise, BeamPhysics, KalmanConfig, SafetyConfig, config_from_dict, load_config
from hil.core.backend import Reading
from hil.core.clock import VirtualClock
from hil.core.filters import BeamKalmanFilter, beam_model
from hil.core.rig import Rig, build_rig

ROOT = Path(__file__).resolve().parents[3]
BEAM_SIM = ROOT / "deploy" / "beam-sim.toml"
MISMATCH = ROOT / "deploy" / "beam-sim-mismatch.toml"
PERIOD_S = 0.05


def beam_table() -> dict[str, Any]:
    return tomllib.loads(BEAM_SIM.read_text())


def rig_from(table: dict[str, Any]) -> Rig:
    return build_rig(config_from_dict(table), clock=VirtualClock(), seed=0)


def kalman(rig: Rig) -> BeamKalmanFilter:
    assert isinstance(rig.filter, BeamKalmanFilter)
    return rig.filter


def test_defaults_are_the_nominal_rig() -> None:
    """The filter's and the supervisor's defaults are the simulator's nominal values, so a config
    that does not set them behaves exactly as when the filter read the simulated physics."""
    k, p, n, s = KalmanConfig(), BeamPhysics(), BeamNoise(), SafetyConfig()
    assert k.model_motor_gain_rad_s_per_V == p.rate_at_full_rad_s / p.voltage_max_V
    assert (k.model_tau_s, k.model_g_m_s2) == (p.tau_s, p.g_m_s2)
    assert (k.model_bumper_deg, k.model_end_m) == (p.bumper_deg, p.end_m)
    assert (k.position_sigma_m, k.angle_sigma_rad) == (n.position_sigma_m, n.angle_sigma_rad)
    assert s.bumper_deg == p.bumper_deg
    f, b = beam_model(p.rate_at_full_rad_s / p.voltage_max_V, p.tau_s, p.g_m_s2, PERIOD_S)
    kf = kalman(rig_from(beam_table())).kf
    assert np.array_equal(kf.F, f) and np.array_equal(kf.B, b)  # bit for bit


def test_the_filter_does_not_follow_the_simulated_physics() -> None:
    nominal = kalman(rig_from(beam_table()))
    table = beam_table()
    table["backend"]["physics"].update(
        tau_s=0.13, rate_at_full_rad_s=1.7, g_m_s2=9.0, bumper_deg=15.0, end_m=0.21
    )
    table["backend"]["noise"].update(position_sigma_m=0.003, angle_sigma_rad=0.01)
    rig = rig_from(table)
    assert rig.backend.config.physics.tau_s == 0.13  # the simulator did get the change ...
    moved = kalman(rig)
    for name in ("F", "B", "R", "Q"):  # ... the filter did not
        assert np.array_equal(getattr(moved.kf, name), getattr(nominal.kf, name)), name
    assert (moved._bumper, moved._end) == (nominal._bumper, nominal._end)
    assert rig.safety._bumper == math.radians(20.0 - SafetyConfig().bumper_margin_deg)


def test_filter_model_values_reach_the_filter() -> None:
    table = beam_table()
    table["filter"].update(
        model_motor_gain_rad_s_per_V=0.17,
        model_tau_s=0.13,
        model_g_m_s2=9.0,
        model_bumper_deg=15.0,
        model_end_m=0.15,
        position_sigma_m=0.003,
        angle_sigma_rad=0.01,
    )
    kf = kalman(rig_from(table))
    f, b = beam_model(0.17, 0.13, 9.0, PERIOD_S)
    assert np.array_equal(kf.kf.F, f) and np.array_equal(kf.kf.B, b)
    assert np.allclose(np.diag(kf.kf.R), [0.003**2, 0.01**2], rtol=0, atol=0)
    assert kf._bumper == math.radians(15.0)
    # The end stop the filter assumes is where an end contact puts the ball.
    s = kf.update(Reading(0.0, np.array([0.14, 0.0, 0.0, 1.0])), 0.0)
    assert s.x[0] == 0.15
    # The beam cannot be estimated past the bumpers it assumes (a reading past them initialises).
    kf.reset()
    s = kf.update(Reading(0.05, np.array([0.0, math.radians(17.0), 0.0, 0.0])), 0.0)
    assert s.x[2] == math.radians(15.0)


def test_safety_bumper_comes_from_the_safety_section() -> None:
    table = beam_table()
    table["backend"]["physics"]["bumper_deg"] = 10.0
    assert rig_from(table).safety._bumper == math.radians(20.0 - 0.5)
    table["safety"]["bumper_deg"] = 12.0
    assert rig_from(table).safety._bumper == math.radians(12.0 - 0.5)


def test_bumper_margin_must_be_inside_the_bumper() -> None:
    table = beam_table()
    table["safety"].update(bumper_deg=2.0, bumper_margin_deg=2.0)
    with pytest.raises(ConfigError, match=r"safety\.bumper_margin_deg: must be less than bumper_deg"):
        config_from_dict(table, source="rig.toml")


def test_the_mismatched_rig_differs_only_in_the_simulated_truth() -> None:
    nominal, mismatch = load_config(BEAM_SIM), load_config(MISMATCH)
    assert mismatch.filter == nominal.filter
    assert mismatch.safety == nominal.safety and mismatch.learner == nominal.learner
    assert mismatch.task == nominal.task
    p = mismatch.backend.physics  # type: ignore[union-attr]
    n = mismatch.backend.noise  # type: ignore[union-attr]
    assert (p.tau_s, p.rate_at_full_rad_s / p.voltage_max_V) == (0.13, pytest.approx(0.17))
    assert (n.position_sigma_m, n.outlier_probability) == (0.003, 0.02)
    changed = {
        "physics": {"tau_s": 0.13, "rate_at_full_rad_s": 1.7},
        "noise": {"position_sigma_m": 0.003, "outlier_probability": 0.02},
    }
    a, b = copy.deepcopy(tomllib.loads(BEAM_SIM.read_text())), tomllib.loads(MISMATCH.read_text())
    for table, keys in changed.items():
        a["backend"][table].update(keys)
    a["rig"]["id"], a["rig"]["description"] = b["rig"]["id"], b["rig"]["description"]
    # The quick-start rig holds port slot 0 (8080/7447); the mismatched one takes its derived slot,
    # so the two run side by side without clashing.
    assert a["rig"].pop("port_slot") == 0 and "port_slot" not in b["rig"]
    assert a == b


def test_a_rig_on_a_wire_refuses_backend_physics(tmp_path: Path) -> None:
    """The model a CAN rig's filter and supervisor use lives in [filter] and [safety] now; a config
    still carrying [backend.physics] is refused with where to put it, not silently ignored."""
    text = (ROOT / "deploy" / "beam-can.toml").read_text() + "\n[backend.physics]\ntau_s = 0.1\n"
    path = tmp_path / "beam-can.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == "backend.physics"
    assert "[filter] model_" in info.value.problem and "[safety] bumper_deg" in info.value.problem
    assert str(info.value).startswith(f"{path}: backend.physics: ")
