"""``hil experiment beam-learning``: per-seed results, the median, the two figures as PNG, the
held-out seeds and the baselines that do not learn."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from hil.config import HilConfig, load_config
from hil.experiments.beam_learning import configure, lqr_gain, run_seed

ROOT = Path(__file__).resolve().parents[3]
MISMATCH = ROOT / "deploy" / "beam-sim-mismatch.toml"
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


def test_first_seed_runs_the_held_out_seeds_and_the_summary_says_which(tmp_path: Path) -> None:
    summary = tmp_path / "bl.json"
    rc = main([
        "experiment", "beam-learning", "--seeds", "2", "--first-seed", "10",
        "--config", str(ROOT / "deploy" / "beam-sim-mismatch.toml"),
        "--stop-when-balanced", "100000", "--max-failures", "3", "--jobs", "1", "--quiet",
        "--summary", str(summary),
    ])  # fmt: skip
    assert rc == 0
    s = json.loads(summary.read_text())
    assert s["seeds"] == [10, 11]
    assert [r["seed"] for r in s["per_seed"]] == [10, 11]
    assert sorted(s["episode_ticks"]) == ["10", "11"]
    assert s["baseline"] is None


def test_unknown_baseline_is_refused() -> None:
    config = load_config(MISMATCH)
    with pytest.raises(ValueError, match="unknown baseline 'pid'"):
        configure(config, None, None, "pid")
    untrained = configure(config, None, None, "untrained").learner
    assert (untrained.alpha, untrained.beta) == (0.0, 0.0)
    search = configure(config, None, None, "search-only").learner
    assert (search.alpha, search.beta) == (0.0, config.learner.beta)  # type: ignore[union-attr]


def test_overrides_the_config_cannot_take(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--learner keeps the boxes (GARIC has none); --filter picks the beam's estimator (not "raw")."""
    with pytest.raises(ValueError, match="learner 'garic' does not have"):
        configure(load_config(ROOT / "deploy" / "beam-garic.toml"), None, "srv-boxes")
    with pytest.raises(ValueError, match="filter 'raw' is not"):
        configure(load_config(ROOT / "deploy" / "gripper-srv.toml"), "kalman", None)
    assert main(["experiment", "beam-learning", "--config", str(ROOT / "deploy" / "beam-garic.toml"),
                 "--learner", "ase-ace", "--quiet", "--summary", str(tmp_path / "s.json")]) == 2  # fmt: skip
    assert "beam-garic.toml: learner.kind: the ase-ace learner takes" in capsys.readouterr().err


def _trials(config: HilConfig, baseline: str | None) -> list[int]:
    r = run_seed(config, 0, stop_when_balanced=100_000, max_failures=MECHANISM_FAILURES, baseline=baseline)
    assert r["failures"] == MECHANISM_FAILURES
    trials = r["episode_ticks"]
    assert r["mean_trial_ticks"] == pytest.approx(sum(trials) / len(trials), abs=0.01)
    return trials[1:]  # the first trial starts near the centre at rest; every later one after recovery


MECHANISM_FAILURES = 100


def test_on_the_mismatched_rig_learning_lengthens_trials_and_not_learning_does_not() -> None:
    """Within 100 failures on the mismatched rig (the filter's model nominal, the motor slower and
    weaker, the strip noisier), the SRV learner's trials grow while the open loop's and the
    untrained learner's stay as short as the recovery leaves them; the untrained SRV learner is the
    open loop command for command (its untrained critic predicts no failure: no search)."""
    config = load_config(MISMATCH)
    learning = _trials(configure(config, None, None), None)
    open_loop = _trials(config, "open-loop")
    untrained = _trials(configure(config, None, None, "untrained"), "untrained")
    assert untrained == open_loop

    def early_late(trials: list[int]) -> tuple[float, float]:
        return sum(trials[:20]) / 20, sum(trials[-20:]) / 20

    early, late = early_late(learning)
    assert late > 1.8 * early, (early, late)
    early, late = early_late(open_loop)
    assert late < 1.2 * early, (early, late)
    assert max(open_loop) < max(learning)


def test_lqr_baseline_is_designed_on_the_filter_model_and_holds_the_mismatched_rig() -> None:
    """The LQR gain comes from [filter]'s model; it stabilises that model and the mismatched rig's
    (slower, weaker motor) linearised model, and in closed loop keeps the ball up from the start."""
    import numpy as np

    from hil.core.filters import beam_model

    config = load_config(MISMATCH)
    k = lqr_gain(config)
    for gain, tau in ((0.2, 0.1), (0.17, 0.13)):  # the filter's model, the simulated rig
        f, b = beam_model(gain, tau, 9.81, config.rig.period_s)
        assert max(abs(np.linalg.eigvals(f - b @ k[None, :]))) < 0.95
    r = run_seed(config, 0, stop_when_balanced=2000, max_failures=5, baseline="lqr")
    assert r["balanced"] and r["failures"] == 0


def test_a_baseline_the_learner_cannot_run_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main([
        "experiment", "beam-learning", "--seeds", "1", "--config", str(ROOT / "deploy" / "beam-garic.toml"),
        "--baseline", "untrained", "--jobs", "1", "--quiet", "--summary", str(tmp_path / "bl.json"),
    ])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "learner.kind" in err[0] and "'garic'" in err[0], err
