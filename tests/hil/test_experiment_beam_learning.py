"""``hil experiment beam-learning``: per-seed results, the median, and the two figures as PNG."""

from __future__ import annotations

import json
from pathlib import Path

from hil.cli import main

ROOT = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_two_seeds_summary_and_plots(tmp_path: Path) -> None:
    summary = tmp_path / "bl.json"
    plots = tmp_path / "plots"
    rc = main([
        "experiment", "beam-learning", "--seeds", "2", "--config", str(ROOT / "deploy" / "beam-sim.toml"),
        "--stop-when-balanced", "400", "--max-failures", "500", "--jobs", "1", "--quiet",
        "--summary", str(summary), "--plots", str(plots),
    ])  # fmt: skip
    assert rc == 0
    s = json.loads(summary.read_text())
    assert s["seeds"] == [0, 1]
    assert len(s["failures_to_balance"]) == 2
    assert all(isinstance(f, int) and f > 0 for f in s["failures_to_balance"])
    assert s["median"] == sum(s["failures_to_balance"]) / 2
    for seed in ("0", "1"):
        episodes = s["episode_ticks"][seed]
        assert len(episodes) == s["failures_to_balance"][int(seed)]
    assert s["after_learning_median"]["mean_abs_command_V"] > 0
    for name in ("fig12.png", "fig13.png"):
        assert (plots / name).read_bytes()[:8] == PNG_MAGIC


def test_seed_that_does_not_balance_is_null_and_median_stays_honest(tmp_path: Path) -> None:
    summary = tmp_path / "bl.json"
    rc = main([
        "experiment", "beam-learning", "--seeds", "1", "--config", str(ROOT / "deploy" / "beam-sim.toml"),
        "--stop-when-balanced", "100000", "--max-failures", "3", "--jobs", "1", "--quiet",
        "--summary", str(summary),
    ])  # fmt: skip
    assert rc == 0
    s = json.loads(summary.read_text())
    assert s["failures_to_balance"] == [None]
    assert s["median"] is None and "did not balance" in s["median_note"]
