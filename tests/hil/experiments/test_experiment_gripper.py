"""``hil experiment gripper-sensor-failure`` end to end, small: the summary's keys, the plots, several
seeds with an offset sweep, and a rerun that reuses the finished seeds."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest

from hil.cli import main
from hil.experiments.gripper_sensor_failure import interactions_to_adapt, parse_offsets, parse_seeds

ROOT = Path(__file__).resolve().parents[3]


def test_interactions_to_adapt() -> None:
    assert interactions_to_adapt([0, 0, 0]) == 0
    assert interactions_to_adapt([2, 0, 0]) == 0  # every drop in the failure's own interaction
    assert interactions_to_adapt([1, 1, 0, 1, 0, 0]) == 3


def test_seed_and_offset_lists() -> None:
    assert parse_seeds("10-13") == [10, 11, 12, 13]
    assert parse_seeds("3") == [3]
    assert parse_seeds("1,4-5") == [1, 4, 5]
    for bad in ("", "a-b", "5-3", "-1", "1-", "0-5000"):
        with pytest.raises(ValueError):
            parse_seeds(bad)
    assert parse_offsets("0,100,200") == [0.0, 100.0, 200.0]
    for bad in ("", "x", "nan", "1e9", ",".join(["1"] * 51)):
        with pytest.raises(ValueError):
            parse_offsets(bad)


def test_small_run_writes_summary_and_figures(tmp_path: Path) -> None:
    summary = tmp_path / "gsf.json"
    plots = tmp_path / "plots"
    # The paper's teacher (15 good trials, ~8200 samples) but 3 epochs of back-propagation, not 60:
    # what is checked here is the run's shape (its summary, its figures), not how well the rules
    # fit, and the 57 epochs more were three quarters of this test's time.
    rc = main([
        "experiment", "gripper-sensor-failure", "--config", str(ROOT / "deploy" / "gripper-sim.toml"),
        "--tests", "1", "--interactions", "2", "--max-epochs", "3", "--quiet", "--summary", str(summary),
        "--plots", str(plots),
    ])  # fmt: skip
    assert rc == 0
    s = json.loads(summary.read_text())
    assert s["seeds"] == [0] and s["teacher_trials"] == 15 and s["max_epochs"] == 3
    one = s["per_seed"]["0"]
    assert one["teacher"]["trials_kept"] == 15 and 7000 < one["teacher"]["samples"] < 9500
    assert one["teacher"]["epochs"] == 3
    for key in ("drops", "total_drops", "crushes"):
        assert set(one[key]) == {"supervised_normal", "supervised", "rl", "hybrid"}
    assert all(len(v) == 2 for v in one["drops"].values())
    assert set(one["interactions_to_adapt"]) == {"rl", "hybrid"}
    assert "traces" not in one
    for name in ("fig9.png", "fig10.png", "fig11.png", "fig12.png"):
        assert (plots / name).read_bytes()[:4] == b"\x89PNG"


def test_several_seeds_with_a_sweep_report_medians_and_resume(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    summary = tmp_path / "gsf.json"
    # Each seed's rules from 2 good teacher trials and 2 epochs (the paper's 15 and 60 are what the
    # small run above checks): what is checked here is the seeds' plumbing (one result per seed,
    # medians across them, the results file, resume), which is the same whatever the rules are,
    # and the teacher and training were nine tenths of this test's time.
    args = [
        "experiment", "gripper-sensor-failure", "--config", str(ROOT / "deploy" / "gripper-sim.toml"),
        "--seeds", "3-4", "--tests", "1", "--interactions", "1", "--interaction-s", "3",
        "--teacher-trials", "2", "--max-epochs", "2", "--offsets", "0,400", "--summary", str(summary),
    ]  # fmt: skip
    assert main(args) == 0
    s = json.loads(summary.read_text())
    assert s["seeds"] == [3, 4] and set(s["per_seed"]) == {"3", "4"}
    for seed in ("3", "4"):
        assert set(s["per_seed"][seed]["offset_sweep_supervised_drops"]) == {"0", "400"}
        assert s["per_seed"][seed]["teacher"]["trials_kept"] == 2
        assert s["per_seed"][seed]["teacher"]["epochs"] == 2
    med = s["median"]
    assert set(med["total_drops"]) == {"supervised_normal", "supervised", "rl", "hybrid"}
    assert set(med["offset_sweep_supervised_drops"]) == {"0", "400"}
    rows = [s["per_seed"][seed] for seed in ("3", "4")]
    for mode, value in med["total_drops"].items():
        assert value == statistics.median(r["total_drops"][mode] for r in rows), mode
    for offset, value in med["offset_sweep_supervised_drops"].items():
        assert value == statistics.median(r["offset_sweep_supervised_drops"][offset] for r in rows)
    units = [json.loads(line).get("unit") for line in (tmp_path / "gsf.jsonl").read_text().splitlines()]
    assert sorted(units[1:]) == ["3", "4"]  # a header, then one line per seed
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0  # everything is on disk: nothing runs again
    err = capsys.readouterr().err
    assert err.count("(from gsf.jsonl)") == 2 and "teacher" not in err, err
    assert json.loads(summary.read_text())["per_seed"] == s["per_seed"]
    assert main([*args[:-2], "--seeds", "4-3", "--summary", str(summary)]) == 2
