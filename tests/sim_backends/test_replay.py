"""The replay backend: a daemon's recording played back through filter, task, safety and learner.

The recordings are the daemon's own: ``hil run CONFIG --lockstep --telemetry`` with its Zenoh
publisher replaced by :class:`hil.telemetry.session_mcap.SessionFile`, which writes the ticks it
is handed in the form ``hil record`` writes. Everything runs in lockstep.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.common.errors import BackendError, RecordingError
from hil.config import ReplayBackendConfig, load_config
from hil.core.backend import Command, RecordingEnded
from hil.core.clock import MonotonicClock, VirtualClock
from hil.telemetry.session_mcap import SessionFile
from sim_backends.recording import RecordingReader, scan, ticks
from sim_backends.replay import create_replay

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"

# A beam whose supervisor has work to do: a low voltage limit and slew rate, a dropped ball
# position (NaN, then null in the recording) and a stuck angle (implausible: mode fault, and back).
TRIPPING = """
[[backend.faults]]
kind = "dropout"
sensor = "ball_position_m"
start_s = 20.0
duration_s = 0.5

[[backend.faults]]
kind = "stuck"
sensor = "beam_angle_rad"
start_s = 35.0
duration_s = 1.0

"""


def rig_config(tmp: Path, name: str, base: str = "beam-sim.toml", tripping: bool = False) -> Path:
    """A copy of a deploy config whose checkpoints go to ``tmp`` and whose telemetry is a client
    (no port to listen on: the tests' publisher is a file)."""
    text = (DEPLOY / base).read_text()
    text = text.replace('directory = "var/checkpoints/{rig_id}"', f'directory = "{tmp}/ckpt/{{rig_id}}"')
    if tripping:
        text = text.replace("voltage_limit_V = 10.0", "voltage_limit_V = 6.0")
        text = text.replace("slew_V_per_s = 400.0", "slew_V_per_s = 100.0")
        text = text.replace("[filter]\n", TRIPPING + "[filter]\n", 1)
        text += '\n[lifecycle]\nresume_after_fault = "auto"\n'
    text += '\n[telemetry]\nmode = "client"\n'
    path = tmp / name
    path.write_text(text)
    return path


class _FileTelemetry(SessionFile):
    """hil run's Zenoh publisher, replaced: what it would publish goes into an MCAP file."""

    out: Path

    def __init__(self, config: Any, rig_id: str, *, token: str | None = None) -> None:
        super().__init__(self.out, rig_id, library="test", chunk_size=4096)
        self.stats_provider: Callable[[], dict[str, Any]] | None = None
        self.last_error = ""

    def start(self) -> None:
        pass

    def close(self, metadata: Any = None) -> Path:
        return super().close(metadata)

    def stats(self) -> dict[str, Any]:
        return {"published": self.ticks}


def record_daemon(
    monkeypatch: pytest.MonkeyPatch, config: Path, out: Path, *args: str, summary: Path | None = None
) -> dict[str, Any]:
    """``hil run CONFIG --lockstep --telemetry ARGS``, its ticks recorded into ``out``; the summary."""
    import hil.telemetry.publisher as publisher

    recorder = type("Recorder", (_FileTelemetry,), {"out": out})
    monkeypatch.setattr(publisher, "Telemetry", recorder)
    summary = summary or out.with_suffix(".json")
    argv = ["run", str(config), "--lockstep", "--telemetry", "--quiet", "--summary", str(summary), *args]
    assert main(argv) == 0
    result: dict[str, Any] = json.loads(summary.read_text())
    return result


def replay(*args: str) -> int:
    return main(["replay", "run", "--quiet", *args])


def recorded_ticks(path: Path, rig: str | None = None) -> list[dict[str, Any]]:
    found = scan(path)
    return list(ticks(RecordingReader(path), found.select(rig).rig))


@pytest.fixture(scope="module")
def beam_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    """1000 ticks (50 s) of the tripping beam, seed 3, fresh: (config, recording, run summary)."""
    tmp = tmp_path_factory.mktemp("beam")
    config = rig_config(tmp, "beam.toml", tripping=True)
    out = tmp / "beam.mcap"
    with pytest.MonkeyPatch.context() as mp:
        summary = record_daemon(mp, config, out, "--ticks", "1000", "--seed", "3")
    return config, out, summary


def test_the_replay_reproduces_the_filter_states_and_the_safety_decisions(
    beam_recording: tuple[Path, Path, dict[str, Any]], tmp_path: Path
) -> None:
    config, recording, summary = beam_recording
    out = tmp_path / "replay.mcap"
    replay_summary = tmp_path / "replay.json"
    assert replay(str(config), "--recording", str(recording), "--out", str(out), "--seed", "3",
                  "--summary", str(replay_summary)) == 0  # fmt: skip
    a, b = recorded_ticks(recording), recorded_ticks(out)
    assert len(a) == len(b) == summary["ticks"] == 1000
    # The run is no trivial one: failures, every kind of trip the config provokes, a NaN reading.
    assert summary["failures"] > 0
    assert {"implausible", "slew"} <= {trip for tick in a for trip in tick["safety"]}
    assert {tick["mode"] for tick in a} == {"active", "fault"}
    assert any(tick["ball_position_m"] is None for tick in a)
    worst = 0.0
    for x, y in zip(a, b, strict=True):
        assert x["t"] == y["t"]
        assert x["filtered"].keys() == y["filtered"].keys()
        for key, value in x["filtered"].items():
            worst = max(worst, abs(value - y["filtered"][key]))
        assert (x["safety"], x["command"], x["mode"], x["failure"]) == (
            y["safety"], y["command"], y["mode"], y["failure"]
        )  # fmt: skip
    assert worst <= 1e-9
    played = json.loads(replay_summary.read_text())
    assert played["stop_reason"] == "recording_ended"
    assert played["backend_stats"]["ticks_played"] == 1000
    assert played["backend_stats"]["commands_differing"] == 0
    assert main(["replay", "diff", str(recording), str(out)]) == 0


def test_the_learners_commands_from_the_checkpoint_and_seed_the_recording_began_with(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = rig_config(tmp_path, "beam.toml")
    record_daemon(monkeypatch, config, tmp_path / "first.mcap", "--ticks", "600", "--seed", "5")
    checkpoints = sorted((tmp_path / "ckpt" / "beam-sim" / "lockstep-seed5").glob("*.ckpt"))
    assert checkpoints  # the exit checkpoint the second run resumes from
    recording = tmp_path / "second.mcap"
    summary = record_daemon(monkeypatch, config, recording, "--ticks", "600", "--seed", "5", "--resume")
    assert summary["checkpoint"]["resumed_from"] == str(checkpoints[-1])
    capsys.readouterr()

    same = tmp_path / "same.mcap"
    assert replay(str(config), "--recording", str(recording), "--out", str(same), "--seed", "5",
                  "--checkpoint", str(checkpoints[-1])) == 0  # fmt: skip
    assert main(["replay", "diff", str(recording), str(same)]) == 0
    assert recorded_ticks(recording) and any(tick["action"] for tick in recorded_ticks(recording))

    # A fresh learner is another learner: the diff says so (and the replay said where to start).
    fresh = tmp_path / "fresh.mcap"
    assert replay(str(config), "--recording", str(recording), "--out", str(fresh), "--seed", "5") == 0
    assert f"resumed from {checkpoints[-1]}" in capsys.readouterr().err
    assert main(["replay", "diff", str(recording), str(fresh)]) == 1
    report = capsys.readouterr().out
    assert "first difference at tick pair #0" in report and "action" in report


def test_a_replay_config_plays_its_recording_and_stops_at_its_end(
    beam_recording: tuple[Path, Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _config, recording, _summary = beam_recording
    (tmp_path / "rec.mcap").write_bytes(recording.read_bytes())
    config = tmp_path / "replay.toml"
    config.write_text(
        f'[rig]\nid = "beam-replay"\n\n[backend]\nkind = "replay"\nrecording = "rec.mcap"\n\n'
        f'[checkpoint]\ndirectory = "{tmp_path}/ckpt"\n'
    )
    loaded = load_config(config)
    assert isinstance(loaded.backend, ReplayBackendConfig)
    assert loaded.backend.recording == str(tmp_path / "rec.mcap")  # next to its config
    summary = tmp_path / "summary.json"
    assert main(["run", str(config), "--lockstep", "--quiet", "--summary", str(summary)]) == 0
    result = json.loads(summary.read_text())
    assert (result["stop_reason"], result["ticks"]) == ("recording_ended", 1000)
    assert result["backend_stats"]["ticks_recorded"] == 1000
    # Real time is refused: a replay's readings carry the recorded clock.
    assert main(["run", str(config), "--quiet", "--no-telemetry", "--no-api"]) == 1
    assert "lockstep only" in capsys.readouterr().err


def test_a_recording_of_another_rig_kind_is_refused(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gripper = rig_config(tmp_path, "gripper.toml", base="gripper-sim.toml")
    recording = tmp_path / "gripper.mcap"
    record_daemon(monkeypatch, gripper, recording, "--ticks", "60")
    capsys.readouterr()
    beam = rig_config(tmp_path, "beam.toml")
    assert replay(str(beam), "--recording", str(recording), "--out", str(tmp_path / "x.mcap")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a recording of a gripper rig" in err and "'beam'" in err
    assert not (tmp_path / "x.mcap").exists()
    # Its own kind replays.
    assert replay(str(gripper), "--recording", str(recording), "--out", str(tmp_path / "g.mcap")) == 0
    assert main(["replay", "diff", str(recording), str(tmp_path / "g.mcap")]) == 0


def test_a_truncated_recording_is_replayed_as_far_as_it_reads(
    beam_recording: tuple[Path, Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config, recording, _summary = beam_recording
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out.mcap"
    assert replay(str(config), "--recording", str(cut), "--out", str(out), "--seed", "3") == 0
    warning = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hil: warning:")]
    assert len(warning) == 1
    played = len(recorded_ticks(out))
    assert 0 < played < 1000
    assert f"of {len(data) // 2} (" in warning[0] and f"replaying the {played} ticks before it" in warning[0]
    # What was readable is what the daemon did.
    assert main(["replay", "diff", str(cut), str(out)]) == 0
    assert main(["replay", "diff", str(recording), str(out)]) == 1  # ... and the rest is missing


def test_a_missing_file_or_one_without_the_rigs_ticks_is_one_line_and_exit_2(
    beam_recording: tuple[Path, Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config, recording, _summary = beam_recording
    out = str(tmp_path / "out.mcap")
    empty = tmp_path / "no-ticks.mcap"
    SessionFile(empty, "beam-sim").close()  # a status, no tick
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    for path, rig, problem in (
        (tmp_path / "missing.mcap", None, "cannot read"),
        (empty, None, "no ticks"),
        (recording, "gripper-7", "no ticks of rig 'gripper-7' in the recording (ticks of: beam-sim)"),
        (garbage, None, "not an MCAP recording"),
        (tmp_path / "beam.toml", None, "not an MCAP recording"),
    ):
        if path.name == "beam.toml":
            path.write_text("[rig]\n")
        argv = [str(config), "--recording", str(path), "--out", out, *(["--rig", rig] if rig else [])]
        assert replay(*argv) == 2, path
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and problem in err, err
    assert not Path(out).exists()


def test_a_recording_of_several_rigs_needs_the_rig(tmp_path: Path) -> None:
    both = tmp_path / "both.mcap"
    sink = SessionFile(both, "a")
    sink.describe([("ball_position_m", "m"), ("beam_angle_rad", "rad")], [])
    for k in range(3):
        sink.publish_tick((0.05 * k, k, [0.01, 0.0], [], 0.0, 0.0, 0.0, False, (), 0.0, 0.0, "active"))
    sink._sink.write("hil/b/telemetry", json.dumps({"t": 0.0, "tick": 0, "force_mN": 1.0}).encode(), 0)
    sink.close()
    clock = VirtualClock()
    with pytest.raises(RecordingError, match=r"ticks of several rigs \(a, b\)"):
        create_replay(ReplayBackendConfig(recording=str(both)), clock=clock)
    backend = create_replay(ReplayBackendConfig(recording=str(both), rig="a"), clock=clock)
    assert [c.name for c in backend.spec.sensors] == ["ball_position_m", "beam_angle_rad"]
    assert backend.rig_kind == "beam" and backend.recording.rig_kind_from == "sensors"


def test_the_backend_plays_ticks_holds_the_recorded_command_and_ends(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    sink = SessionFile(path, "r")
    sink.status_provider = lambda: {"rig_kind": "gripper", "sensors": [{"name": "force_mN", "unit": "mN"}]}
    sink.describe([("force_mN", "mN")], [("force_mN", "mN")])
    t0 = 1234.5
    for k, (force, command) in enumerate([(1.5, 0.25), (math.nan, -1.0), (0.1 + 0.2, 3.0)]):
        sink.publish_tick(
            (t0 + 0.017 * k, k, [force], [force], 0.0, command, 0.0, False, (), 0.0, 0.0, "active")
        )
    sink.close()
    clock = VirtualClock()
    with pytest.raises(BackendError, match="lockstep only"):
        create_replay(ReplayBackendConfig(recording=str(path)), clock=MonotonicClock())
    backend = create_replay(ReplayBackendConfig(recording=str(path)), clock=clock)
    assert backend.rig_kind == "gripper" and backend.recording.units_from == "status"
    assert [(c.name, c.unit) for c in backend.spec.sensors] == [("force_mN", "mN")]
    with pytest.raises(RecordingError, match="a recording of a gripper rig"):
        backend.check_rig_kind("beam")
    backend.open()
    assert clock.now() == t0  # lockstep time starts at the recording's
    seen = []
    for _ in range(3):
        reading = backend.read()
        seen.append((reading.t, reading.values[0], backend.held_command_V()))
        backend.write(Command(reading.values * 0 + 0.25, enable=True))
    assert seen[0] == (t0, 1.5, 0.0)
    assert math.isnan(seen[1][1]) and seen[1][2] == 0.25  # null is NaN; the previous tick's command
    assert seen[2] == (t0 + 0.017 * 2, 0.1 + 0.2, -1.0)  # full precision
    with pytest.raises(RecordingEnded):
        backend.read()
    stats = backend.stats()
    assert (stats["ticks_played"], stats["commands_written"], stats["commands_differing"]) == (3, 3, 2)
    backend.reset()
    assert backend.read().values[0] == 1.5  # from the start again
    backend.close()
