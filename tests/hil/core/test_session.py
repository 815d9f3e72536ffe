"""A whole run in lockstep: determinism, checkpoints and resume, summaries, stop conditions."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config import HilConfig, load_config
from hil.core.checkpoint import CheckpointStore
from hil.core.clock import VirtualClock
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session

BEAM_SIM = Path(__file__).resolve().parents[3] / "deploy" / "beam-sim.toml"

VOLATILE = {"wall_s", "ticks_per_s", "loop", "checkpoint"}


def make_session(config: HilConfig, seed: int, tmp: Path | None = None, **options: Any) -> Session:
    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=seed)
    opts = RunOptions(seed=seed, lockstep=True, resume=False, checkpoints=tmp is not None, **options)
    return Session(rig, clock, opts, checkpoint_dir=tmp)


@pytest.fixture(scope="module")
def config() -> HilConfig:
    return load_config(BEAM_SIM)


def stable(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in VOLATILE}


def test_same_seed_same_summary(config: HilConfig) -> None:
    a = make_session(config, 3, max_ticks=6000).run()
    b = make_session(config, 3, max_ticks=6000).run()
    c = make_session(config, 4, max_ticks=6000).run()
    assert a["failures"] > 0
    assert stable(a) == stable(b)
    assert a["loop"]["ticks"] == b["loop"]["ticks"]
    assert stable(a) != stable(c)


def test_summary_has_the_documented_keys(config: HilConfig) -> None:
    s = make_session(config, 0, max_ticks=500).run()
    for key in (
        "rig",
        "backend",
        "learner",
        "seed",
        "ticks",
        "failures",
        "balanced",
        "longest_run_ticks",
        "wall_s",
        "ticks_per_s",
        "loop",
        "safety",
        "checkpoint",
    ):
        assert key in s, key
    for key in ("period_ms", "lateness_us", "compute_us", "overruns"):
        assert key in s["loop"], key
    for key in ("p50", "p99", "max"):
        assert key in s["loop"]["lateness_us"] and key in s["loop"]["compute_us"]
    assert set(s["safety"]) >= {"trips", "by_kind"}
    assert s["ticks"] == 500 and s["stop_reason"] == "ticks"
    assert s["loop"]["period_ms"] == 50.0


def test_stop_conditions(config: HilConfig) -> None:
    s = make_session(config, 1, max_failures=5).run()
    assert s["failures"] == 5 and s["stop_reason"] == "max_failures" and not s["balanced"]
    s = make_session(config, 1, duration_s=10.0).run()
    assert s["ticks"] == 200 and s["stop_reason"] == "duration"


def test_learning_balances_in_lockstep(config: HilConfig) -> None:
    """The seed-000 learner reaches 2000 failure-free ticks well within 1000 failures."""
    s = make_session(config, 0, stop_when_balanced=2000, max_failures=1000).run()
    assert s["balanced"], s["failures"]
    assert s["longest_run_ticks"] >= 2000
    assert s["failures"] < 600


def test_checkpoint_resume_restores_learner_exactly(config: HilConfig, tmp_path: Path) -> None:
    first = make_session(config, 2, tmp_path, max_ticks=3000)
    first.run()
    saved = first.rig.learner.state_dict()
    second = make_session(config, 2, tmp_path, max_ticks=1)
    assert second.resume()
    restored = second.rig.learner.state_dict()
    for name, array in saved["arrays"].items():
        np.testing.assert_array_equal(restored["arrays"][name], array)
    assert second.progress.ticks == 3000
    assert second.progress.failures == first.progress.failures


def test_corrupt_checkpoint_is_reported_and_previous_used(config: HilConfig, tmp_path: Path) -> None:
    s = make_session(config, 5, tmp_path, max_ticks=1000)
    s.run()  # exit checkpoint: #1
    older = s.rig.learner.state_dict()
    s2 = make_session(config, 5, tmp_path, max_ticks=1000)
    s2.resume()
    s2.run()  # exit checkpoint: #2, learned more
    newest = CheckpointStore(tmp_path).list()[-1].path
    blob = bytearray(newest.read_bytes())
    blob[-100] ^= 0xFF
    newest.write_bytes(bytes(blob))

    s3 = make_session(config, 5, tmp_path, max_ticks=1)
    assert s3.resume()
    assert s3.checkpoint_info["corrupt"] and s3.checkpoint_info["corrupt"][0]["path"] == str(newest)
    assert any(kind == "checkpoint_corrupt" for _, kind, _ in s3.events)
    for name, array in older["arrays"].items():
        np.testing.assert_array_equal(s3.rig.learner.state_dict()["arrays"][name], array)
    assert newest.exists()  # never deleted: a human may want it


def test_failures_trigger_recovery_not_teleport(config: HilConfig) -> None:
    s = make_session(config, 0, max_failures=3, record_trace=True)
    s.run()
    recovering = [r for r in s.trace_column("recovering") if r == 1.0]
    assert recovering, "a failure must be followed by the recovery manoeuvre"
    positions = np.array(s.trace_column("truth.ball_position_m"))
    # The true ball never jumps: consecutive true positions differ by what physics allows.
    assert np.max(np.abs(np.diff(positions))) < 0.1


def test_safety_keeps_every_written_command_in_limits(config: HilConfig) -> None:
    cfg = replace(config, safety=replace(config.safety, voltage_limit_V=3.0))
    s = make_session(cfg, 0, max_ticks=3000, record_trace=True)
    s.run()
    commands = np.array(s.trace_column("command_V"))
    assert np.max(np.abs(commands)) <= 3.0 + 1e-12
    assert s.rig.safety.trips["clamp"] > 0


def _rewrite_newest(tmp_path: Path, change: Any) -> Path:
    """Re-save the newest checkpoint with ``change`` applied to its payload: a valid checksum over
    bad content, as a buggy writer or a hostile file would have."""
    store = CheckpointStore(tmp_path)
    payload, info = store.load_latest()  # type: ignore[misc]
    change(payload)
    store.save(payload, created_s=info.created_s + 1.0)
    return store.list()[-1].path


def _nan_weights(payload: dict[str, Any]) -> None:
    name = next(iter(payload["learner"]["arrays"]))
    payload["learner"]["arrays"][name] = np.full_like(payload["learner"]["arrays"][name], np.nan)


def _wrong_shape(payload: dict[str, Any]) -> None:
    name = next(iter(payload["learner"]["arrays"]))
    payload["learner"]["arrays"][name] = np.zeros(3)


@pytest.mark.parametrize(
    "change",
    [_nan_weights, _wrong_shape, lambda p: p.pop("filter"), lambda p: p["progress"].clear()],
    ids=["nan-weights", "wrong-shape", "no-filter", "empty-progress"],
)
def test_a_checksum_valid_checkpoint_with_bad_content_is_corrupt_and_the_previous_used(
    config: HilConfig, tmp_path: Path, change: Any
) -> None:
    s = make_session(config, 5, tmp_path, max_ticks=500)
    s.run()
    good = s.rig.learner.state_dict()
    bad = _rewrite_newest(tmp_path, change)
    s2 = make_session(config, 5, tmp_path, max_ticks=1)
    assert s2.resume()
    assert s2.checkpoint_info["corrupt"][0]["path"] == str(bad)
    for name, array in good["arrays"].items():
        np.testing.assert_array_equal(s2.rig.learner.state_dict()["arrays"][name], array)
    # Saves after it never prune the checkpoint that validated in favour of the bad one.
    for _ in range(4):
        s2.save_checkpoint("test")
    assert bad.exists()


def test_the_progress_line_names_the_control_mode_and_ends_with_the_mode_it_stopped_in(
    config: HilConfig,
) -> None:
    """Off a terminal (a StringIO): plain lines, no carriage returns; the label is the session's
    control mode, with learning on or off (frozen) while active."""
    import io

    out = io.StringIO()
    session = make_session(config, 0, max_ticks=300, progress=out, progress_every_s=1e-9)
    session.run()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) >= 300
    assert all(line.endswith(" ticks/s") for line in lines)
    assert lines[-1].split()[:2] == ["learning", "300"]  # the mode the loop stopped in, all ticks
    session.mode = "active"
    session.learning = False
    assert session.control_label == "frozen"
    for mode in ("inactive", "fault", "estop"):
        session.mode = mode
        assert session.control_label == mode
        assert session.progress_text(None).startswith(f"{mode:<8} ")
    assert session.progress_text(None).endswith("     - ticks/s")
    assert len(session.progress_text(12345.0)) < 80
