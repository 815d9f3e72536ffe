"""Record, excite, identify: the daemon records its own ticks, an excitation run drives the rig
through its supervisor, and hil identify recovers a perturbed beam that the nominal model is not.

CI-sized: the perturbed beam (deploy/beam-sim-perturbed.toml) in lockstep; docs/identification.md
has the same behind the wire, in real time.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from hil.cli import main
from hil.experiments.identify.recording import read_recording

ROOT = Path(__file__).resolve().parents[3]
PERTURBED = ROOT / "deploy" / "beam-sim-perturbed.toml"
TRUTH = {"tau_s": 0.13, "motor_gain": 0.17, "position_sigma_m": 0.003, "offset_m": 0.002}
NOMINAL = {"tau_s": 0.10, "motor_gain": 0.20}


@pytest.fixture(scope="module")
def excited(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """90 s of PRBS on the perturbed beam, recorded tick by tick."""
    out = tmp_path_factory.mktemp("excite")
    code = main(
        ["experiment", "excite", str(PERTURBED), "--lockstep", "--duration", "120", "--seed", "3",
         "--signal", "prbs", "--amplitude", "3", "--quiet", "--record", str(out / "beam.mcap"),
         "--summary", str(out / "summary.json")]
    )  # fmt: skip
    assert code == 0
    return out


def test_run_record_keeps_every_tick_with_the_sensors_units(excited: Path) -> None:
    summary = json.loads((excited / "summary.json").read_text())
    assert summary["record"]["dropped"] == 0 and summary["record"]["error"] is None
    rec = read_recording(excited / "beam.mcap")
    assert len(rec) == summary["ticks"] == 2400
    assert rec.units["ball_position_m"] == "m" and rec.units["beam_angle_rad"] == "rad"
    # The commands are the signal's (through the supervisor), not a learner's: they span the amplitude.
    assert rec.command.min() <= -2.9 and rec.command.max() >= 2.9
    assert (
        summary["failures"] > 0
    )  # the ball reached the ends: the task's recovery ran and the rig stayed safe


def test_identify_recovers_the_perturbed_beam_the_nominal_model_is_not(excited: Path) -> None:
    out = excited / "beam-id.toml"
    report = excited / "beam-id.json"
    code = main(
        ["identify", str(excited / "beam.mcap"), "--config", str(PERTURBED), "--out", str(out),
         "--report", str(report), "--hold-out", "30"]
    )  # fmt: skip
    assert code == 0
    params = json.loads(report.read_text())["params"]
    found = {
        "tau_s": params["tau_s"]["value"],
        "motor_gain": params["motor_gain_rad_s_per_V"]["value"],
        "position_sigma_m": params["position_sigma_m"]["value"],
    }
    for name, value in found.items():
        assert abs(value / TRUTH[name] - 1) < 0.05, (name, value)
    assert abs(params["position_offset_m"]["value"] - TRUTH["offset_m"]) < 0.0005
    for name, value in NOMINAL.items():  # the world differs from the nominal model by more than that
        assert abs(value / TRUTH[name] - 1) > 0.1
    fit = json.loads(report.read_text())["fit"]
    # On data it was not fitted on, the identified model runs open loop far closer than the nominal one.
    assert fit["held_out"]["angle_rms_rad"] < 0.5 * fit["held_out_nominal_model"]["angle_rms_rad"]
    table = tomllib.loads(out.read_text())
    assert table["filter"]["model_tau_s"] == pytest.approx(found["tau_s"])
    assert table["backend"]["physics"]["rate_at_full_rad_s"] == pytest.approx(10 * found["motor_gain"])
    assert table["backend"]["faults"][0]["magnitude"] == pytest.approx(params["position_offset_m"]["value"])


def test_a_recording_that_never_moved_the_command_is_not_identifiable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The untrained SRV learner sends 0 V until its critic has learned: nothing to identify."""
    rec = tmp_path / "still.mcap"
    assert main(["run", str(PERTURBED), "--lockstep", "--ticks", "300", "--quiet", "--fresh",
                 "--record", str(rec)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["identify", str(rec), "--config", str(PERTURBED), "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hil identify: not identifiable") and "\n" not in err
    assert not (tmp_path / "x.toml").exists()


def test_a_truncated_recording_is_used_as_far_as_it_reads(excited: Path, tmp_path: Path) -> None:
    data = (excited / "beam.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rec = read_recording(cut)
    assert 0 < len(rec) < 2400
    assert "truncated" in rec.note


def test_a_recording_of_another_rig_kind_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = tmp_path / "gripper.mcap"
    assert main(["run", str(ROOT / "deploy" / "gripper-sim.toml"), "--lockstep", "--ticks", "100", "--quiet",
                 "--fresh", "--record", str(rec)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["identify", str(rec), "--config", str(PERTURBED), "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err
    assert "another rig kind" in err and err.count("\n") == 1


def test_not_a_recording_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 100)
    assert main(["identify", str(junk), "--config", str(PERTURBED), "--out", str(tmp_path / "x.toml")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_a_learner_moves_to_another_rig_with_init_from(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """--init-from loads the learner another run checkpointed, says where it came from in the
    summary, and refuses another learner's state with one line."""
    from hil.core.checkpoint import read_checkpoint

    monkeypatch.chdir(tmp_path)  # the configs' checkpoints go to var/checkpoints under it
    assert (
        main(["run", str(ROOT / "deploy" / "beam-sim.toml"), "--lockstep", "--ticks", "3000", "--quiet"]) == 0
    )
    source_dir = tmp_path / "var" / "checkpoints" / "beam-sim" / "lockstep-seed0"
    learned = read_checkpoint(sorted(source_dir.glob("*.ckpt"))[-1])["learner"]["arrays"]
    summary = tmp_path / "s.json"
    capsys.readouterr()
    run = ["run", str(PERTURBED), "--lockstep", "--ticks", "1", "--quiet"]
    assert main([*run, "--init-from", str(source_dir), "--summary", str(summary)]) == 0
    origin = json.loads(summary.read_text())["checkpoint"]["transferred_from"]
    assert origin["rig"] == "beam-sim" and origin["ticks"] == 3000
    assert "learner from" in capsys.readouterr().err
    target_dir = tmp_path / "var" / "checkpoints" / "beam-sim-perturbed" / "lockstep-seed0"
    moved = read_checkpoint(sorted(target_dir.glob("*.ckpt"))[-1])["learner"]["arrays"]
    # One tick later the arrays are the source's but for that tick's own small update.
    change = sum(float(abs(moved[n] - a).sum()) for n, a in learned.items())
    total = sum(float(abs(a).sum()) for a in learned.values())
    assert total > 0 and change < 0.01 * total
    gripper = ROOT / "deploy" / "gripper-sim.toml"
    assert (
        main(["run", str(gripper), "--lockstep", "--ticks", "5", "--quiet", "--init-from", str(source_dir)])
        == 1
    )
    err = capsys.readouterr().err
    assert "state is for learner 'srv-boxes', not 'garic'" in err and err.count("\n") == 1


def test_learning_on_the_identified_simulator_transfers_to_the_rig(
    excited: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The workflow's point, seed 0 in lockstep: a learner trained on the simulator identified from
    the perturbed beam needs far fewer failures on that beam than one learning there from scratch."""
    monkeypatch.chdir(tmp_path)
    sim = tmp_path / "identified.toml"
    out = tmp_path / "id.toml"
    assert main(["identify", str(excited / "beam.mcap"), "--config", str(PERTURBED), "--out", str(out),
                 "--sim-out", str(sim)]) == 0  # fmt: skip
    stop = ["--lockstep", "--stop-when-balanced", "12000", "--max-failures", "1000", "--quiet"]
    assert main(["run", str(sim), *stop, "--summary", "learn.json"]) == 0
    assert json.loads(Path("learn.json").read_text())["balanced"]
    learned = tmp_path / "var" / "checkpoints" / "beam-sim-perturbed-identified" / "lockstep-seed0"
    assert main(["run", str(PERTURBED), *stop, "--init-from", str(learned), "--summary", "moved.json"]) == 0
    assert main(["run", str(PERTURBED), *stop, "--fresh", "--summary", "scratch.json"]) == 0
    moved = json.loads(Path("moved.json").read_text())
    scratch = json.loads(Path("scratch.json").read_text())
    assert moved["balanced"] and scratch["balanced"]
    assert 5 * moved["failures"] <= scratch["failures"], (moved["failures"], scratch["failures"])
