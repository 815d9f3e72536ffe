"""hil bench's learners and realtime_ratio sections at CI size: structure and behaviour, no timings."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.experiments import bench_learners, bench_realtime
from hil.experiments.bench import format_markdown

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def section() -> dict:
    return bench_learners.run_learners(ticks=60, warmup=60, repeats=1, sizes=2)


def test_every_learner_is_measured_at_its_smallest_and_largest_size(section: dict) -> None:
    learners = section["learners"]
    assert set(learners) == set(bench_learners.SIZE_UNIT)
    expected = {
        "srv-boxes dense": (180, 20_000),
        "ase-ace sparse": (180, 20_000),
        "garic reference": (20, 500),
        "garic fast": (20, 500),
        "peg": (1_600, 71_434),  # 11-30-30-5 and 11-256-256-5, with the bias weights
    }
    for name, (small, large) in expected.items():
        assert [r["size"] for r in learners[name]["rows"]] == [small, large]
    assert [r["detail"] for r in learners["peg"]["rows"]] == ["11-30-30-5", "11-256-256-5"]
    cacla = [r["size"] for r in learners["cacla"]["rows"]]
    assert 10 <= cacla[0] <= 25 and 900 <= cacla[1] <= 1_100
    for entry in learners.values():
        for r in entry["rows"]:
            assert 0 < r["p50_us"] <= r["p90_us"] and r["mean_us"] > 0 and r["finite"]
        assert entry["slope"]["overall"] is not None


def test_sparse_learners_touch_a_small_part_of_the_large_grid(section: dict) -> None:
    # Behaviour rather than time: per tick the sparse update visits the boxes with a live trace,
    # a small part of the 20,000 (the dense one visits all of them).
    for name in ("srv-boxes sparse", "ase-ace sparse"):
        small, large = section["learners"][name]["rows"]
        assert 0 < small["touched_per_tick"] <= 180
        assert 0 < large["touched_per_tick"] < 0.05 * large["size"]
    assert "touched_per_tick" not in section["learners"]["srv-boxes dense"]["rows"][0]


def test_slopes_of_a_power_law() -> None:
    sizes = [10.0, 100.0, 1000.0]
    s = bench_learners.slopes(sizes, [3.0 * n**0.5 for n in sizes])
    assert s == {"overall": 0.5, "top": 0.5}
    assert bench_learners.slopes([10.0], [1.0]) == {"overall": None, "top": None}


def test_markdown_has_a_table_per_learner_and_the_slopes(section: dict) -> None:
    text = "\n".join(bench_learners.format_markdown(section))
    for name in section["learners"]:
        assert f"| {name}: " in text
    assert "| learner | sizes | slope of p50" in text and "| 11-256-256-5 |" in text


def test_plot_writes_a_png(section: dict, tmp_path: Path) -> None:
    out = tmp_path / "img" / "costs.png"
    bench_learners.plot(section, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match="must be >= 1"):
        bench_learners.run_learners(ticks=0)


def test_micro_measures_every_work_in_every_mode() -> None:
    micro = bench_realtime.run_micro(n=5, period_ms=2.0, spin_us=400.0)
    assert set(micro["works"]) == set(bench_realtime.WORKS)
    for row in micro["works"].values():
        for mode in bench_realtime.MODES:
            assert row[mode]["n"] == 5 and 0 < row[mode]["p50_us"] <= row[mode]["max_us"]
        assert set(row["ratio_p50"]) == {"sleep", "sleep_spin"}
    with pytest.raises(ValueError, match="bad micro bench settings"):
        bench_realtime.run_micro(n=5, period_ms=0.3, spin_us=400.0)


def _stages(p50: float) -> dict:
    return {s: {"p50": p50, "p99": 2 * p50, "max": 3 * p50} for s in ("read", "learn")}


def test_stage_ratios_divide_real_time_by_lockstep_for_the_same_config() -> None:
    loops = {
        "50ms": {
            v: {"compute_us": {"p50": 500.0}, "stages_us": _stages(100.0 if v == "hil" else 50.0)}
            for v in ("naive", "hil", "hil_fifo")
        }
    }
    lockstep = {
        "beam (analytic)": {
            "config": "deploy/beam-sim.toml",
            "compute_us": {"p50": 50.0},
            "stages_us": _stages(10.0),
        },
        "worlds_steps_per_s": {"peg": 1.0},
    }
    out = bench_realtime.stage_ratios(loops, lockstep, {50: "deploy/beam-sim.toml", 17: "x.toml"})
    assert list(out) == ["50ms"]
    stages = out["50ms"]["stages"]
    assert stages["read"]["hil"]["ratio"] == 10.0 and stages["read"]["hil_fifo"]["ratio"] == 5.0
    assert stages["tick"]["hil"] == {"realtime_p50_us": 500.0, "ratio": 10.0}
    text = "\n".join(bench_realtime.format_markdown({"stages": out}))
    assert "| 50ms | **tick** | 50.0 | 500.0 | 10.0x | 500.0 | 10.0x |" in text


def test_only_runs_the_chosen_sections(tmp_path: Path) -> None:
    js, md, png = tmp_path / "b.json", tmp_path / "b.md", tmp_path / "b.png"
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "bench", "--only", "learners,realtime-ratio",
         "--learner-ticks", "20", "--learner-warmup", "20", "--learner-repeats", "1",
         "--learner-sizes", "2", "--rt-n", "3",
         "--json", str(js), "--markdown", str(md), "--plot", str(png)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(js.read_text())
    assert result["sections"] == ["learners", "realtime_ratio"]
    assert "loops" not in result and "lockstep" not in result and "zenoh" not in result
    assert set(result["learners"]["learners"]) == set(bench_learners.SIZE_UNIT)
    assert "needs the loops and lockstep" in result["realtime_ratio"]["stages_skipped"]
    assert md.read_text() == format_markdown(result)
    assert png.exists() and "srv-boxes sparse:" in proc.stderr


def test_unknown_section_is_refused() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "bench", "--only", "learners,nope"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "unknown section(s) ['nope']" in proc.stderr
