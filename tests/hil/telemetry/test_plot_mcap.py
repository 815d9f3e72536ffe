"""hil plot: PNGs from an MCAP written with hil.telemetry.record's sink (no Zenoh), and clear errors for bad
files."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest
from mcap.writer import Writer

from hil.telemetry import plot_mcap
from hil.telemetry.plot_mcap import load, mode_spans, running_median
from hil.telemetry.record import McapSink

RIG = "beam-1"
S = 1_000_000_000  # ns
T0 = 1_700_000_000 * S


def telemetry(i: int) -> dict[str, object]:
    mode = "inactive" if i < 20 else "fault" if 120 <= i < 150 else "active"
    return {
        "t": i * 0.05,
        "tick": i,
        "ball_position_m": 0.1 * math.sin(i / 10),
        "beam_angle_rad": None if i % 50 == 0 else 0.2 * math.cos(i / 10),
        "left_contact": 1.0 if i % 40 == 39 else 0.0,
        "filtered": {"ball_position_m": 0.1 * math.sin(i / 10), "ball_velocity_m_s": 0.0},
        "action": math.sin(i / 7),
        "command": 0.0 if mode != "active" else 0.9 * math.sin(i / 7),
        "reward": -1.0 if i % 40 == 39 else 0.0,
        "failure": i % 40 == 39,
        "safety": ["stale"] if mode == "fault" else [],
        "lateness_us": 20.0 + i % 5,
        "mode": mode,
    }


STATUS = {
    "rig": RIG,
    "mode": "inactive",
    "config_digest": "0123456789abcdef",
    "uptime_s": 0.1,
    "stats": None,
    "sensors": [
        {"name": "ball_position_m", "unit": "m"},
        {"name": "beam_angle_rad", "unit": "rad"},
        {"name": "left_contact", "unit": "1"},
    ],
    "state": [{"name": "ball_position_m", "unit": "m"}, {"name": "ball_velocity_m_s", "unit": "m/s"}],
}


def stats(i: int) -> dict[str, object]:
    loop = {
        "lateness_us": {"p50": 10.0 + i, "p99": 80.0 + 3 * i, "max": 200.0},
        "compute_us": {"p50": 150.0, "p99": 300.0 - i, "max": None},
        "overruns": 0,
    }
    return {"t": float(i), "ticks": 20 * i, "tick_rate_hz": 20.0, "failures": i, "longest_run_ticks": 40,
            "mode": "active", "loop": loop, "frames_rejected": 0, "learner": {},
            "telemetry": {"queued": 0, "published": 20 * i, "dropped": 0}}  # fmt: skip


def write_recording(
    path: Path, rigs: tuple[str, ...] = (RIG,), finish: bool = True, chunk_size: int = 1 << 20
) -> None:
    """A recording like hil record makes: telemetry at 20 Hz, stats at 1 Hz, 40 episodes, liveliness."""
    f = open(path, "wb")  # noqa: SIM115 -- an unfinished recording is closed without finish()
    sink = McapSink(f, chunk_size=chunk_size)
    for rig in rigs:
        sink.write_alive(f"hil/{rig}/alive", True, T0)
        sink.write(f"hil/{rig}/status", json.dumps(STATUS).encode(), T0 + 1)
    for i in range(400):
        for rig in rigs:
            t_ns = T0 + i * S // 20
            sink.write(f"hil/{rig}/telemetry", json.dumps(telemetry(i)).encode(), t_ns, t_ns - 1000)
            if i % 20 == 0:
                sink.write(f"hil/{rig}/stats", json.dumps(stats(i // 20)).encode(), t_ns)
            if i % 10 == 9:
                episode = {"index": i // 10, "ticks": 5 + (i // 10) ** 2, "return": -1.0, "cause": "end"}
                sink.write(f"hil/{rig}/episode", json.dumps(episode).encode(), t_ns)
    sink.write(f"hil/{rigs[0]}/event", json.dumps({"t": 1.0, "kind": "mode", "detail": {}}).encode(), T0 + S)
    if finish:
        sink.finish()
    f.close()


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    plot_mcap.add_arguments(parser)
    return parser.parse_args(argv)


def line_pixels(path: Path) -> int:
    """Strongly coloured pixels: lines (axes, text, grid and the light mode bands are grey or pale)."""
    import matplotlib.image

    image = matplotlib.image.imread(path)[..., :3]
    return int((image.max(axis=-1) - image.min(axis=-1) > 0.3).sum())


def test_plots_every_rig_and_prints_the_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mcap = tmp_path / "run.mcap"
    write_recording(mcap, rigs=(RIG, "gripper-2"))
    out = tmp_path / "plots" / "deeper"
    assert plot_mcap.run(_args(str(mcap), "--out", str(out))) == 0
    printed = capsys.readouterr().out.split()
    names = [
        f"{rig}-{kind}.png" for rig in ("beam-1", "gripper-2") for kind in ("episodes", "telemetry", "loop")
    ]
    assert sorted(Path(p).name for p in printed) == sorted(names)
    for name in names:
        png = out / name
        assert png.exists() and png.stat().st_size > 20_000, name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert line_pixels(png) > 2_000, name


def test_plot_functions_draw_lines(tmp_path: Path) -> None:
    mcap = tmp_path / "run.mcap"
    write_recording(mcap)
    recording = load(mcap)
    assert list(recording.rigs) == [RIG]
    assert recording.truncated is None and recording.skipped == 0
    series = recording.rigs[RIG]
    assert len(series.telemetry_s) == 400 and len(series.stats_s) == 20 and len(series.episode_ticks) == 40
    assert series.telemetry_s[0] == 0.0 and series.telemetry_s[-1] == pytest.approx(399 / 20)
    assert list(series.sensors) == ["ball_position_m", "beam_angle_rad", "left_contact"]
    assert math.isnan(series.sensors["beam_angle_rad"][0])  # null on the wire stays a gap
    assert series.units == {"ball_position_m": "m", "beam_angle_rad": "rad", "left_contact": "1"}
    plots = {p.path.name: p.lines for p in plot_mcap.plot_recording(recording, tmp_path / "out")}
    # learning curve: episodes + running median; telemetry: 3 sensors, command, request, reward; loop: 4
    assert plots == {f"{RIG}-episodes.png": 2, f"{RIG}-telemetry.png": 6, f"{RIG}-loop.png": 4}


def axis_texts(fig: object) -> list[tuple[str, list[str]]]:
    """(y label, legend texts) of each axis of a figure."""
    out = []
    for ax in fig.axes:  # type: ignore[attr-defined]
        legend = ax.get_legend()
        out.append((ax.get_ylabel(), [t.get_text() for t in legend.get_texts()] if legend else []))
    return out


def test_the_telemetry_plot_names_the_sensors_and_their_units(tmp_path: Path) -> None:
    import matplotlib.pyplot as plt

    mcap = tmp_path / "run.mcap"
    write_recording(mcap)
    fig = plot_mcap.telemetry_figure(RIG, load(mcap).rigs[RIG])
    try:
        texts = axis_texts(fig)
    finally:
        plt.close(fig)
    assert texts[:3] == [
        ("m", ["ball_position_m"]),
        ("rad", ["beam_angle_rad"]),
        ("flag (0/1)", ["left_contact"]),
    ]
    assert texts[3] == ("voltage (V)", ["command (V)", "request (V)"])


def test_many_units_share_the_last_sensor_axis_and_a_recording_without_units_still_plots() -> None:
    import matplotlib.pyplot as plt

    series = plot_mcap.RigSeries()
    tick = {"t": 0.0, "tick": 0, "action": 0.0, "command": 0.0, "reward": 0.0, "mode": "active"}
    names = [f"s{i}" for i in range(8)]
    plot_mcap._add(
        series, "status", {"sensors": [{"name": n, "unit": f"u{i}"} for i, n in enumerate(names)]}, 0
    )
    for k in range(3):
        assert plot_mcap._add(
            series, "telemetry", {**tick, "tick": k, **{n: float(k) for n in names}}, k * 0.1
        )
    axes = plot_mcap.unit_axes(series)
    assert len(axes) == plot_mcap.MAX_UNIT_AXES
    assert axes[-1] == (plot_mcap.OTHER_UNITS, ["s5", "s6", "s7"])
    fig = plot_mcap.telemetry_figure(RIG, series)
    try:
        assert axis_texts(fig)[plot_mcap.MAX_UNIT_AXES - 1][1] == ["s5 (u5)", "s6 (u6)", "s7 (u7)"]
    finally:
        plt.close(fig)
    # A tick of the older layout (an unnamed obs array), with no status in the recording.
    old = plot_mcap.RigSeries()
    plot_mcap._add(old, "telemetry", {**tick, "obs": [0.1, None], "filtered": [0.1, 0.0]}, 0.0)
    plot_mcap._add(old, "telemetry", {**tick, "ball_position_m": 0.2}, 0.1)  # a restart in the new layout
    assert list(old.sensors) == ["obs[0]", "obs[1]", "ball_position_m"]
    assert old.sensors["obs[0]"][0] == 0.1 and math.isnan(old.sensors["obs[0]"][1])
    assert math.isnan(old.sensors["ball_position_m"][0]) and old.sensors["ball_position_m"][1] == 0.2
    assert plot_mcap.unit_axes(old) == [("unit not recorded", ["obs[0]", "obs[1]", "ball_position_m"])]


def test_mode_spans_shade_what_is_not_active() -> None:
    times = [float(i) for i in range(8)]
    modes = ["inactive", "inactive", "active", "active", "fault", "active", "estop", "estop"]
    assert mode_spans(times, modes) == [(0.0, 2.0, "inactive"), (4.0, 5.0, "fault"), (6.0, 7.0, "estop")]
    assert mode_spans([], []) == []
    assert mode_spans([0.0, 1.0], ["active", "active"]) == []


def test_running_median_is_trailing() -> None:
    assert running_median([1, 100, 3, 4, 5], window=3) == [1.0, 50.5, 3.0, 4.0, 4.0]


def test_missing_file_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert plot_mcap.run(_args(str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o"))) == 2
    assert "nope.mcap: cannot open" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("content", [b"", b"hello, this is not an MCAP file at all\n" * 10, b"\x89MCAP0\r"])
def test_not_mcap_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes
) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    assert plot_mcap.run(_args(str(bad), "--out", str(tmp_path / "o"))) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_no_hil_channels_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        writer = Writer(f)
        writer.start()
        channel = writer.register_channel(topic="/camera/info", message_encoding="json", schema_id=0)
        writer.add_message(channel, log_time=1, data=b"{}", publish_time=1)
        writer.finish()
    assert plot_mcap.run(_args(str(other), "--out", str(tmp_path / "o"))) == 2
    assert "no hil/... channels" in capsys.readouterr().err


def test_only_liveliness_plots_nothing_but_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mcap = tmp_path / "alive.mcap"
    with open(mcap, "wb") as f:
        sink = McapSink(f)
        sink.write_alive(f"hil/{RIG}/alive", True, T0)
        sink.finish()
    assert plot_mcap.run(_args(str(mcap), "--out", str(tmp_path / "o"))) == 0
    captured = capsys.readouterr()
    assert captured.out == ""
    assert f"no telemetry, episodes or stats to plot (channels: hil/{RIG}/alive)" in captured.err


def test_unfinished_recording_is_plotted_as_far_as_it_goes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    part = tmp_path / "run.mcap.part"
    write_recording(part, finish=False, chunk_size=4096)  # a killed recorder: no summary, no footer
    data = part.read_bytes()
    part.write_bytes(data[: len(data) - 100])  # and cut inside a chunk
    recording = load(part)
    assert recording.truncated is not None
    assert 0 < len(recording.rigs[RIG].telemetry_s) < 400
    assert plot_mcap.run(_args(str(part), "--out", str(tmp_path / "o"))) == 0
    captured = capsys.readouterr()
    assert "read up to where it ends" in captured.err
    assert f"{RIG}-telemetry.png" in captured.out
