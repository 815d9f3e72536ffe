"""hil bench: the plumbing (variants, summaries, tables), on short real runs; no timing is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.config import load_config
from hil.experiments.bench import VARIANTS, format_markdown, variant_config

ROOT = Path(__file__).resolve().parents[3]


def test_variant_config_renames_relocates_and_adds_sections(tmp_path: Path) -> None:
    out = variant_config(
        ROOT / "deploy" / "beam-sim.toml",
        tmp_path / "v.toml",
        "bench-x",
        tmp_path / "ck",
        {"realtime": {"spin_us": 0.0, "gc_freeze": False}, "api": {"enabled": False}},
    )
    config = load_config(out)
    assert config.rig.id == "bench-x"
    assert config.checkpoint.path("bench-x") == tmp_path / "ck"
    assert config.realtime.spin_us == 0.0 and not config.realtime.gc_freeze and not config.api.enabled
    with pytest.raises(ValueError, match="already has a \\[realtime\\] section"):
        variant_config(out, tmp_path / "w.toml", "y", tmp_path / "ck2", {"realtime": {"spin_us": 1.0}})


def test_bench_runs_every_variant_and_writes_json_and_markdown(tmp_path: Path) -> None:
    js, md = tmp_path / "b.json", tmp_path / "b.md"
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "bench", "--duration", "1", "--periods", "50", "--skip-lockstep",
         "--skip-wire", "--skip-learners", "--skip-realtime-ratio",  # each has its own test
         "--zenoh-n", "50", "--sched-fifo", "0", "--json", str(js), "--markdown", str(md)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(js.read_text())
    row = result["loops"]["50ms"]
    for v in VARIANTS:
        assert row[v]["ticks"] >= 15 and row[v]["learner"] == "srv-boxes"
        assert set(row[v]["stages_us"]) == {"read", "filter", "learn", "safety", "write", "publish"}
    assert row["naive"]["realtime"]["spin_us"] == 0.0 and row["naive"]["realtime"]["gc"] is None
    assert row["hil"]["realtime"]["gc"]["frozen_objects"] > 0
    assert row["hil_reference"]["core"] == "reference" and row["hil"]["core"] == "fast"
    assert result["zenoh"]["put"]["received"] == 50
    text = md.read_text()
    assert text == format_markdown(result)
    assert text.count("| 50ms (beam-sim, srv-boxes) |") == 4 and "put to a subscriber" in text


def test_unknown_period_is_refused() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "bench", "--periods", "20"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "no rig for [20] ms" in proc.stderr


def test_the_lockstep_rows_run_both_cores_and_say_whether_the_runs_agree(tmp_path: Path) -> None:
    from hil.experiments.bench import run_lockstep_both

    row = run_lockstep_both("deploy/beam-sim.toml", 60.0, tmp_path)  # 1,200 ticks each
    assert row["core"] == "fast" and row["reference"]["core"] == "reference"
    assert row["ticks"] == row["reference"]["ticks"] == 1200 and row["failures"] > 0
    assert row["same_run"] is True and row["speedup"] > 0
    text = format_markdown(
        {"machine": {"date": "d", "cpus": 2, "cpu_model": "c", "kernel": "k", "python": "p",
                     "load_average_at_start": [0.0, 0.0, 0.0]},
         "lockstep": {"beam (analytic)": row}}
    )  # fmt: skip
    assert "| beam (analytic) | 1,200 |" in text and "| yes |" in text
