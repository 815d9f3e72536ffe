"""``hil plot``: PNGs of a ``hil record`` MCAP file, per rig.

    hil plot FILE.mcap --out DIR

For each rig ``<rig>`` found in the channels ``hil/<rig>/<kind>``, whichever of these it has data for:

``<rig>-episodes.png``
    the learning curve: ticks per episode against the episode index, with a running median.
``<rig>-telemetry.png``
    the sensor readings, one axis per unit (labelled with it, the sensors named in its legend), the
    command (and the learner's request), the reward, against time since the recording started; spans
    where the mode is not ``active`` are shaded by mode. The names are the ticks' sensor fields, the
    units those of the rig's ``status`` replies in the recording (``hil record`` asks each daemon it
    sees); a recording of the older ticks with an unnamed ``obs`` array shows ``obs[i]``.
``<rig>-loop.png``
    loop lateness and compute time p99 (and p50) from the 1 Hz stats, against time.

Time is the receive time (MCAP ``log_time``) since the first message of the file: unlike the loop
clock ``t`` it keeps going across daemon restarts and is common to all rigs.

A file whose summary is missing (a recorder that was killed, ``FILE.mcap.part``) is read linearly as
far as it goes. Exit codes: 0 plotted (the written files are printed, one per line), 2 the file is
missing, not MCAP, or has no hil channels.
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Message

from hil.common.errors import RecordingError
from hil.common.tick_fields import TICK_FIELDS

EXIT_OK = 0
EXIT_USAGE = 2

MAX_POINTS = 20_000  # per plotted series; more only thickens the line and slows savefig
MEDIAN_WINDOW = 11  # episodes in the learning curve's running median
MODE_COLOURS = {"inactive": "0.6", "fault": "tab:orange", "estop": "tab:red"}
UNKNOWN_MODE_COLOUR = "tab:purple"
MAX_UNIT_AXES = 6  # sensor axes in the telemetry plot; sensors of further units share the last one
UNIT_LABELS = {"1": "flag (0/1)", "": "unit not recorded"}  # y labels other than the unit itself
OTHER_UNITS = "other units"  # the y label of the axis sensors beyond MAX_UNIT_AXES units share


@dataclass
class RigSeries:
    """What one rig's channels hold, in log-time order (times in s since the recording's start)."""

    telemetry_s: list[float] = field(default_factory=list)
    sensors: dict[str, list[float]] = field(default_factory=dict)
    """Each sensor's readings by name, in the order first seen, one per ``telemetry_s`` (NaN where
    a tick did not carry it)."""
    units: dict[str, str] = field(default_factory=dict)
    """Unit of each sensor, from the rig's status replies."""
    action: list[float] = field(default_factory=list)
    command: list[float] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    episode_index: list[int] = field(default_factory=list)
    episode_ticks: list[int] = field(default_factory=list)
    stats_s: list[float] = field(default_factory=list)
    lateness_p50_us: list[float] = field(default_factory=list)
    lateness_p99_us: list[float] = field(default_factory=list)
    compute_p50_us: list[float] = field(default_factory=list)
    compute_p99_us: list[float] = field(default_factory=list)


@dataclass
class Recording:
    """A decoded recording: per-rig series plus what could not be used.

    Attributes:
        rigs: series by rig id.
        hil_channels: topics under ``hil/``.
        skipped: messages that were not JSON objects of the expected shape.
        truncated: why reading stopped early (a file without summary), or None.
    """

    rigs: dict[str, RigSeries]
    hil_channels: list[str]
    skipped: int = 0
    truncated: str | None = None


@dataclass(frozen=True)
class PlotFile:
    """One PNG written; ``lines`` counts the lines drawn in it with at least two points."""

    path: Path
    lines: int


def _number(value: Any) -> float:
    """A JSON value as a float for plotting; null (NaN on the wire) and non-numbers become NaN."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


def _iter_messages(f: IO[bytes]) -> Iterator[tuple[Channel, Message] | str]:
    """Messages of the file in log-time order; a final ``str`` says why reading stopped early.

    Raises:
        RecordingError: not an MCAP file.
    """
    try:
        reader = make_reader(f)
    except (McapError, struct.error, EOFError, ValueError) as exc:
        raise RecordingError(f"not an MCAP file: {exc}") from exc
    try:
        reader.get_summary()
    except (McapError, struct.error, EOFError, ValueError, OSError, StopIteration):
        pass  # no footer/summary: read linearly below
    else:
        try:
            for _schema, channel, message in reader.iter_messages():
                yield channel, message
            return
        except (McapError, struct.error, EOFError, ValueError) as exc:
            raise RecordingError(f"corrupt MCAP file: {exc}") from exc
    f.seek(0)
    found: list[tuple[Channel, Message]] = []
    reason = None
    try:
        for _schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
            found.append((channel, message))
    except (McapError, struct.error, EOFError, ValueError) as exc:
        reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    found.sort(key=lambda cm: cm[1].log_time)
    yield from found
    yield reason or "no summary section (recorder did not finish)"


def load(path: Path) -> Recording:
    """Read ``path`` (a ``hil record`` MCAP file) into per-rig series.

    Raises:
        RecordingError: the file is missing, unreadable, not MCAP, or has no ``hil/`` channels.
    """
    try:
        f = open(path, "rb")  # noqa: SIM115 -- closed below; a generator holds it meanwhile
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from exc
    rigs: dict[str, RigSeries] = {}
    topics: set[str] = set()
    skipped = 0
    truncated = None
    start_ns: int | None = None
    try:
        for item in _iter_messages(f):
            if isinstance(item, str):
                truncated = item
                break
            channel, message = item
            if start_ns is None:
                start_ns = message.log_time
            parts = channel.topic.split("/")
            if parts[0] != "hil" or len(parts) < 2:
                continue
            topics.add(channel.topic)
            if len(parts) != 3 or parts[2] not in ("telemetry", "episode", "stats", "status"):
                continue
            if channel.message_encoding != "json":
                skipped += 1
                continue
            try:
                payload = json.loads(message.data)
            except ValueError:
                payload = None
            if not isinstance(payload, dict):
                skipped += 1
                continue
            series = rigs.setdefault(parts[1], RigSeries())
            time_s = (message.log_time - start_ns) / 1e9
            if not _add(series, parts[2], payload, time_s):
                skipped += 1
    except RecordingError as exc:
        raise RecordingError(f"{path}: {exc}") from exc
    finally:
        f.close()
    if not topics:
        raise RecordingError(f"{path}: no hil/... channels in this MCAP file")
    return Recording(rigs=rigs, hil_channels=sorted(topics), skipped=skipped, truncated=truncated)


def readings(tick: dict[str, Any]) -> dict[str, float]:
    """The sensor readings of a telemetry tick by name: its fields other than the tick's own
    (:data:`hil.common.tick_fields.TICK_FIELDS`) that hold a number or null (NaN); the entries of an
    older tick's unnamed ``obs`` array as ``obs[i]``."""
    obs = tick.get("obs")
    if isinstance(obs, list):
        return {f"obs[{i}]": _number(v) for i, v in enumerate(obs)}
    return {
        name: _number(value) for name, value in tick.items() if name not in TICK_FIELDS and _is_reading(value)
    }


def _is_reading(value: Any) -> bool:
    """A number, or null (a NaN reading)."""
    return value is None or (isinstance(value, int | float) and not isinstance(value, bool))


def _add(series: RigSeries, kind: str, payload: dict[str, Any], time_s: float) -> bool:
    """Append one decoded message to ``series``; False if it lacks what the plots need."""
    if kind == "status":
        sensors = payload.get("sensors")
        if not isinstance(sensors, list):
            return True  # a status of an older daemon: no units, nothing wrong
        for channel in sensors:
            if isinstance(channel, dict) and isinstance(channel.get("name"), str):
                series.units[channel["name"]] = str(channel.get("unit", ""))
        return True
    if kind == "telemetry":
        n = len(series.telemetry_s)
        series.telemetry_s.append(time_s)
        for name, value in readings(payload).items():
            series.sensors.setdefault(name, [math.nan] * n).append(value)
        for values in series.sensors.values():
            if len(values) == n:  # a sensor this tick did not carry
                values.append(math.nan)
        series.action.append(_number(payload.get("action")))
        series.command.append(_number(payload.get("command")))
        series.reward.append(_number(payload.get("reward")))
        series.mode.append(str(payload.get("mode", "")))
        return True
    if kind == "episode":
        index, ticks = payload.get("index"), payload.get("ticks")
        if not isinstance(index, int) or not isinstance(ticks, int):
            return False
        series.episode_index.append(index)
        series.episode_ticks.append(ticks)
        return True
    loop = payload.get("loop")
    if not isinstance(loop, dict):
        return False
    lateness, compute = loop.get("lateness_us") or {}, loop.get("compute_us") or {}
    series.stats_s.append(time_s)
    series.lateness_p50_us.append(_number(lateness.get("p50")))
    series.lateness_p99_us.append(_number(lateness.get("p99")))
    series.compute_p50_us.append(_number(compute.get("p50")))
    series.compute_p99_us.append(_number(compute.get("p99")))
    return True


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _stride(n: int) -> int:
    return max(1, math.ceil(n / MAX_POINTS))


def _drawn_lines(fig: Any) -> int:
    return sum(1 for ax in fig.axes for line in ax.get_lines() if len(line.get_xdata()) >= 2)


def running_median(values: Sequence[float], window: int = MEDIAN_WINDOW) -> list[float]:
    """The median of each value and the up to ``window - 1`` values before it."""
    import numpy as np

    data = np.asarray(values, dtype=float)
    return [float(np.median(data[max(0, i - window + 1) : i + 1])) for i in range(len(data))]


def mode_spans(times_s: Sequence[float], modes: Sequence[str]) -> list[tuple[float, float, str]]:
    """Maximal runs where the mode is not ``active``: (start s, end s, mode).

    A run ends at the time of the next sample (the mode held until then) or at the last sample.
    """
    spans: list[tuple[float, float, str]] = []
    start = 0
    for i in range(1, len(modes) + 1):
        if i == len(modes) or modes[i] != modes[start]:
            if modes[start] != "active":
                end = times_s[i] if i < len(modes) else times_s[-1]
                spans.append((times_s[start], end, modes[start]))
            start = i
    return spans


def plot_episodes(rig: str, series: RigSeries, path: Path) -> PlotFile:
    """The learning curve of ``rig``: ticks per episode against the episode index, running median."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    ticks = series.episode_ticks
    ax.plot(series.episode_index, ticks, lw=0.8, marker=".", ms=3, alpha=0.7, label="ticks per episode")
    ax.plot(series.episode_index, running_median(ticks), lw=1.6, label=f"running median ({MEDIAN_WINDOW})")
    if ticks and min(ticks) > 0 and max(ticks) / min(ticks) > 100:
        ax.set_yscale("log")  # early episodes are short and late ones long: both stay readable
    ax.set_xlabel("episode index")
    ax.set_ylabel("ticks per episode")
    ax.set_title(f"{rig}: learning curve ({len(ticks)} episodes)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, plt, path)


def unit_axes(series: RigSeries) -> list[tuple[str, list[str]]]:
    """The telemetry plot's sensor axes: (y label, sensor names) per unit, in the order the
    sensors were first seen; beyond :data:`MAX_UNIT_AXES` units the rest share one axis."""
    by_unit: dict[str, list[str]] = {}
    for name in series.sensors:
        by_unit.setdefault(series.units.get(name, ""), []).append(name)
    axes = [(UNIT_LABELS.get(unit, unit), names) for unit, names in by_unit.items()]
    if len(axes) > MAX_UNIT_AXES:
        rest = [name for _, names in axes[MAX_UNIT_AXES - 1 :] for name in names]
        axes = [*axes[: MAX_UNIT_AXES - 1], (OTHER_UNITS, rest)]
    return axes


def telemetry_figure(rig: str, series: RigSeries) -> Any:
    """The figure of :func:`plot_telemetry`: one axis per sensor unit, command, reward."""
    import numpy as np
    from matplotlib.patches import Patch

    plt = _pyplot()
    step = _stride(len(series.telemetry_s))
    t = np.asarray(series.telemetry_s)[::step]
    sensor_axes = unit_axes(series)
    rows = len(sensor_axes) + 2
    fig, axes = plt.subplots(rows, 1, figsize=(10, 1.9 * rows + 1.2), dpi=110, sharex=True, squeeze=False)
    axes = list(axes[:, 0])
    for ax, (label, names) in zip(axes, sensor_axes, strict=False):
        for name in names:
            unit = series.units.get(name, "")
            shown = f"{name} ({unit})" if label == OTHER_UNITS and unit else name
            ax.plot(t, np.asarray(series.sensors[name])[::step], lw=0.8, label=shown)
        ax.set_ylabel(label)
        if len(names) <= 10:
            ax.legend(fontsize=7, loc="upper right")
    ax_cmd, ax_rew = axes[-2], axes[-1]
    ax_cmd.plot(t, np.asarray(series.command)[::step], lw=0.9, label="command (V)")
    ax_cmd.plot(t, np.asarray(series.action)[::step], lw=0.6, ls="--", alpha=0.8, label="request (V)")
    ax_cmd.set_ylabel("voltage (V)")
    ax_cmd.legend(fontsize=7, loc="upper right")
    ax_rew.plot(t, np.asarray(series.reward)[::step], lw=0.8, color="tab:green")
    ax_rew.set_ylabel("reward")
    ax_rew.set_xlabel("time since recording start (s)")
    spans = mode_spans(series.telemetry_s, series.mode)
    for start, end, mode in spans:
        for ax in axes:
            ax.axvspan(start, end, color=MODE_COLOURS.get(mode, UNKNOWN_MODE_COLOUR), alpha=0.2, lw=0)
    if spans:
        shown_modes = sorted({mode for _, _, mode in spans})
        handles = [
            Patch(color=MODE_COLOURS.get(m, UNKNOWN_MODE_COLOUR), alpha=0.3, label=m) for m in shown_modes
        ]
        ax_rew.legend(handles=handles, fontsize=7, loc="upper right", title="not active", title_fontsize=7)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"{rig}: telemetry ({len(series.telemetry_s)} ticks, every {step} drawn)")
    return fig


def plot_telemetry(rig: str, series: RigSeries, path: Path) -> PlotFile:
    """Sensor readings (one axis per unit), command, reward of ``rig`` against time; non-active
    modes shaded."""
    return _save(telemetry_figure(rig, series), _pyplot(), path)


def plot_loop(rig: str, series: RigSeries, path: Path) -> PlotFile:
    """Loop lateness and compute time p99 (solid) and p50 (dashed) of ``rig`` from its stats."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    t = series.stats_s
    (late,) = ax.plot(t, series.lateness_p99_us, lw=1.2, label="lateness p99")
    ax.plot(t, series.lateness_p50_us, lw=0.8, ls="--", color=late.get_color(), label="lateness p50")
    (comp,) = ax.plot(t, series.compute_p99_us, lw=1.2, label="compute p99")
    ax.plot(t, series.compute_p50_us, lw=0.8, ls="--", color=comp.get_color(), label="compute p50")
    ax.set_xlabel("time since recording start (s)")
    ax.set_ylabel("lateness, compute (us)")
    ax.set_title(f"{rig}: loop timing (stats, {len(t)} samples)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, plt, path)


def _save(fig: Any, plt: Any, path: Path) -> PlotFile:
    lines = _drawn_lines(fig)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return PlotFile(path=path, lines=lines)


def plot_recording(recording: Recording, out_dir: Path) -> list[PlotFile]:
    """Write every plot ``recording`` has data for into ``out_dir`` (created if needed).

    Raises:
        OSError: ``out_dir`` or a PNG could not be written.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[PlotFile] = []
    for rig, series in sorted(recording.rigs.items()):
        if series.episode_ticks:
            written.append(plot_episodes(rig, series, out_dir / f"{rig}-episodes.png"))
        if series.telemetry_s:
            written.append(plot_telemetry(rig, series, out_dir / f"{rig}-telemetry.png"))
        if series.stats_s:
            written.append(plot_loop(rig, series, out_dir / f"{rig}-loop.png"))
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``hil plot`` arguments to ``parser``."""
    parser.add_argument("file", type=Path, metavar="FILE.mcap", help="a recording made by hil record")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="where the PNGs go")


def run(args: argparse.Namespace) -> int:
    """Plot ``args.file`` into ``args.out``; print the files written; return the exit code."""
    try:
        recording = load(args.file)
    except RecordingError as exc:
        print(f"hil plot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if recording.truncated:
        print(f"hil plot: {args.file}: read up to where it ends: {recording.truncated}", file=sys.stderr)
    if recording.skipped:
        print(f"hil plot: {recording.skipped} messages of unexpected shape skipped", file=sys.stderr)
    try:
        written = plot_recording(recording, args.out)
    except OSError as exc:
        print(f"hil plot: cannot write to {args.out}: {exc}", file=sys.stderr)
        return 1
    if not written:
        print(
            f"hil plot: {args.file}: no telemetry, episodes or stats to plot "
            f"(channels: {', '.join(recording.hil_channels)})",
            file=sys.stderr,
        )
    for plot in written:
        print(plot.path)
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.telemetry.plot_mcap``: the same as ``hil plot``."""
    parser = argparse.ArgumentParser(prog="hil plot", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
