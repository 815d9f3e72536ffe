"""``hil experiment gripper-sensor-failure`` end to end, small: the summary's keys and the plots."""

from __future__ import annotations

import json
from pathlib import Path

from hil.cli import main
from hil.experiments.gripper_sensor_failure import interactions_to_adapt

ROOT = Path(__file__).resolve().parents[2]


def test_interactions_to_adapt() -> None:
    assert interactions_to_adapt([0, 0, 0]) == 0
    assert interactions_to_adapt([2, 0, 0]) == 0  # every drop in the failure's own interaction
    assert interactions_to_adapt([1, 1, 0, 1, 0, 0]) == 3


def test_small_run_writes_summary_and_figures(tmp_path: Path) -> None:
    summary = tmp_path / "gsf.json"
    plots = tmp_path / "plots"
    rc = main([
        "experiment", "gripper-sensor-failure", "--config", str(ROOT / "deploy" / "gripper-sim.toml"),
        "--tests", "1", "--interactions", "2", "--quiet", "--summary", str(summary), "--plots", str(plots),
    ])  # fmt: skip
    assert rc == 0
    s = json.loads(summary.read_text())
    assert s["teacher"]["trials_kept"] == 15 and 7000 < s["teacher"]["samples"] < 9500
    for key in ("drops", "total_drops", "crushes"):
        assert set(s[key]) == {"supervised_normal", "supervised", "rl", "hybrid"}
    assert all(len(v) == 2 for v in s["drops"].values())
    assert set(s["interactions_to_adapt"]) == {"rl", "hybrid"}
    for name in ("fig9.png", "fig10.png", "fig11.png", "fig12.png"):
        assert (plots / name).read_bytes()[:4] == b"\x89PNG"
