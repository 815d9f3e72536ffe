"""``hil replay diff``: tick by tick, numbers within --tol, decisions exactly; exit 0, 1 or 2."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.telemetry.session_mcap import SessionFile

BASE: dict[str, Any] = {"x": 0.01, "v": -0.2, "action": 0.5, "command": 0.5, "safety": (), "mode": "active"}


def write(path: Path, n: int = 10, rig: str = "beam-sim", **changed: dict[str, Any]) -> Path:
    """``n`` ticks of one rig; ``changed`` maps a tick (``k5``) to the fields that differ there."""
    sink = SessionFile(path, rig)
    sink.describe([("ball_position_m", "m")], [("ball_position_m", "m"), ("ball_velocity_m_s", "m/s")])
    for k in range(n):
        f = {**BASE, **changed.get(f"k{k}", {})}
        sink.publish_tick((
            0.05 * k, k, [f["x"]], [f["x"], f["v"]], f["action"], f["command"], 0.0, False, f["safety"],
            12.0, 0.0, f["mode"],
        ))  # fmt: skip
    sink.close()
    return path


def diff(a: Path, b: Path, *args: str) -> int:
    return main(["replay", "diff", str(a), str(b), *args])


def test_equal_recordings_are_equal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = write(tmp_path / "a.mcap"), write(tmp_path / "b.mcap", rig="replay")  # rigs may differ
    assert diff(a, b) == 0
    out = capsys.readouterr().out
    assert "equal within 1e-09: 10 ticks" in out and "first difference" not in out
    assert "filtered.ball_velocity_m_s" in out


def test_a_number_beyond_the_tolerance_is_a_difference_and_within_it_none(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = write(tmp_path / "a.mcap")
    b = write(tmp_path / "b.mcap", k5={"v": -0.2 + 1e-6}, k7={"v": -0.2 + 3e-6})
    assert diff(a, b) == 1
    out = capsys.readouterr().out
    assert "first difference at tick pair #5 (A tick 5, B tick 5, t 0.25" in out
    assert "filtered.ball_velocity_m_s -0.2 vs -0.199999" in out
    row = next(line for line in out.splitlines() if line.startswith("filtered.ball_velocity_m_s "))
    assert row.split()[1:] == ["3e-06", "2"]  # the largest difference, and on how many ticks
    assert "differ: 2 of 10 ticks out of tolerance 1e-09" in out
    assert diff(a, b, "--tol", "1e-5") == 0
    assert diff(a, b, "--tol", "2e-6") == 1


def test_decisions_are_compared_exactly_and_a_missing_value_differs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = write(tmp_path / "a.mcap")
    for name, change in (
        ("safety", {"safety": ("slew",)}),
        ("mode", {"mode": "fault"}),
        ("command", {"command": 0.0}),
        ("action", {"action": math.nan}),  # null on one side only
    ):
        b = write(tmp_path / f"{name}.mcap", k3=change)
        assert diff(a, b, "--tol", "10") == (0 if name == "command" else 1), name
        out = capsys.readouterr().out
        if name != "command":  # within 10 V: numbers have a tolerance, decisions none
            first = next(line for line in out.splitlines() if line.startswith("first difference"))
            assert "#3 (A tick 3" in first and f"): {name} " in first, first


def test_a_missing_tail_is_a_difference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = write(tmp_path / "a.mcap", n=8), write(tmp_path / "b.mcap", n=10)
    assert diff(a, b) == 1
    assert "differ: 0 of 8 ticks out of tolerance 1e-09; B has 2 ticks more" in capsys.readouterr().out


def test_unreadable_input_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = write(tmp_path / "a.mcap")
    empty = tmp_path / "empty.mcap"
    SessionFile(empty, "beam-sim").close()
    for other, problem in ((tmp_path / "none.mcap", "cannot read"), (empty, "no ticks")):
        assert diff(a, other) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and problem in err
    assert diff(a, a, "--rig", "other") == 2
    assert "no ticks of rig 'other'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        diff(a, a, "--tol", "-1")
    assert stop.value.code == 2
