"""hil identify on the gripper: an excitation run of a gripper whose drive and pads differ from the
nominal model, and the identifier recovering them (force per volt, drive rise, friction) from the
recording alone, where the nominal model is far off.

CI-sized: deploy/gripper-sim-perturbed.toml in lockstep; docs/identification.md has the same over
the serial ICD behind a pty, in real time.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from hil.cli import main
from hil.config import load_config

ROOT = Path(__file__).resolve().parents[3]
PERTURBED = ROOT / "deploy" / "gripper-sim-perturbed.toml"
TRUTH = {
    "stall_force_mN_per_V": 420.0,
    "speed_per_V_mm_s": 7.0,
    "tau_s": 0.06,
    "mu_static": 0.42,
    "mu_kinetic": 0.36,
    "mu_per_mm_s": 0.005,
}
NOMINAL = {"stall_force_mN_per_V": 500.0, "mu_static": 0.5, "mu_kinetic": 0.45, "tau_s": 0.05}
FORCE_SIGMA_MN, GAP_SIGMA_MM = 5.0, 0.02


def _excite(out: Path, name: str, *extra: str) -> Path:
    rec = out / f"{name}.mcap"
    code = main(
        ["experiment", "excite", str(PERTURBED), "--lockstep", "--duration", "100", "--seed", "3",
         "--quiet", "--record", str(rec), *extra]
    )  # fmt: skip
    assert code == 0
    return rec


@pytest.fixture(scope="module")
def excited(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """100 s of ramps from up to 4.5 V down to -1.5 V on the perturbed gripper, recorded tick by tick."""
    out = tmp_path_factory.mktemp("gripper-excite")
    _excite(out, "gripper", "--signal", "ramps", "--hold", "2", "--amplitude", "3", "--offset", "1.5")
    return out


def test_identify_recovers_the_perturbed_gripper_the_nominal_model_is_not(excited: Path) -> None:
    out, report, sim = excited / "id.toml", excited / "id.json", excited / "sim.toml"
    code = main(
        ["identify", str(excited / "gripper.mcap"), "--config", str(PERTURBED), "--out", str(out),
         "--report", str(report), "--sim-out", str(sim), "--hold-out", "30"]
    )  # fmt: skip
    assert code == 0
    result = json.loads(report.read_text())
    params = {name: e["value"] for name, e in result["params"].items()}
    for name, truth in TRUTH.items():
        assert abs(params[name] / truth - 1) < 0.05, (name, params[name])
    for name, value in NOMINAL.items():  # the rig differs from the nominal model by more than that
        assert abs(value / TRUTH[name] - 1) > 0.1
    assert abs(params["force_sigma_mN"] / FORCE_SIGMA_MN - 1) < 0.1
    # Open loop on the 30 s the fit never saw: within twice the sensors' noise, the nominal far off.
    held, nominal = result["fit"]["held_out"], result["fit"]["held_out_nominal_model"]
    assert held["force_contact_rms_mN"] < 2 * FORCE_SIGMA_MN
    assert held["gap_free_rms_mm"] < 2 * GAP_SIGMA_MM
    assert held["force_contact_rms_mN"] < 0.2 * nominal["force_contact_rms_mN"]
    table = tomllib.loads(out.read_text())
    assert table["backend"]["physics"]["stall_force_mN_per_V"] == pytest.approx(
        params["stall_force_mN_per_V"]
    )
    assert table["filter"] == {
        "kind": "gripper-kalman",
        "force_sigma_mN": pytest.approx(params["force_sigma_mN"]),
    }
    # The identified simulator is a config hil run takes, on the identified physics.
    config = load_config(sim)
    assert config.rig.id == "gripper-sim-perturbed-identified"
    assert config.backend.physics.mu_static == pytest.approx(params["mu_static"])  # type: ignore[union-attr]
    assert config.backend.disturbance.script == "none"  # type: ignore[union-attr]
    assert main(["run", str(sim), "--lockstep", "--ticks", "300", "--quiet", "--fresh"]) == 0


def test_a_grip_that_never_slips_leaves_the_friction_unidentified(
    excited: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Steps between 2.5 and 4.5 V hold the can hard all along: no slip, so no friction to fit."""
    rec = _excite(
        excited, "firm", "--signal", "steps", "--hold", "0.3", "--amplitude", "1", "--offset", "3.5"
    )
    capsys.readouterr()
    assert main(["identify", str(rec), "--config", str(PERTURBED), "--out", str(excited / "x.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hil identify: not identifiable") and "\n" not in err
    assert not (excited / "x.toml").exists()


def test_a_beam_recording_is_refused_for_a_gripper(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = tmp_path / "beam.mcap"
    assert main(["run", str(ROOT / "deploy" / "beam-sim.toml"), "--lockstep", "--ticks", "100", "--quiet",
                 "--fresh", "--record", str(rec)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["identify", str(rec), "--config", str(PERTURBED), "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err
    assert "another rig kind" in err and err.count("\n") == 1


def test_a_can_mass_that_is_no_mass_is_refused(excited: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    argv = ["identify", str(excited / "gripper.mcap"), "--config", str(PERTURBED), "--out",
            str(excited / "y.toml"), "--can-mass-g", "nan"]  # fmt: skip
    assert main(argv) == 2
    assert "--can-mass-g" in capsys.readouterr().err
