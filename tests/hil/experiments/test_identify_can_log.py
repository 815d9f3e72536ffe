"""hil identify reads CAN logs: the frames of a BLF or ASC file, decoded by the CAN driver, become the
ticks the daemon saw (each command frame with the sensor frames before it).

CI-sized: the logs are written here with python-can's writers from frames that the project's codec
encodes from deploy/beam.dbc, carrying a motor of known K and tau; docs/identification.md has a real
log of the emulated rig behind slcan.
"""

from __future__ import annotations

import copy
import functools
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from drivers.can import CanFrameCodec
from hil.cli import main
from hil.config import HilConfig, load_config
from hil.experiments.identify import can_log
from hil.experiments.identify.beam import fit_motor
from hil.experiments.identify.can_log import read_can_log
from hil.experiments.identify.recording import RecordingError

ROOT = Path(__file__).resolve().parents[3]
EMULATED = ROOT / "deploy" / "beam-emulated.toml"  # a CAN backend on deploy/beam.dbc (never opened here)
SIMULATED = ROOT / "deploy" / "beam-sim-perturbed.toml"
K, TAU = 0.17, 0.13  # rad/s per V, s: the motor the frames carry
START = 1.7e9  # epoch seconds, as the interfaces stamp received frames
PERIOD, SENSOR_PERIOD, HEARTBEAT_PERIOD = 0.05, 0.01, 0.1  # s (the ICD's rates)
LAG = 0.003  # s from the tick's read to its command frame
BALL_M = 0.05


@pytest.fixture(scope="module")
def config() -> HilConfig:
    return load_config(EMULATED)


def commands(n: int) -> np.ndarray:
    """+-3 V held for 4 to 12 ticks, alternating (the beam zigzags, clear of its bumpers), then
    disabled for the last 10 ticks."""
    rng = np.random.default_rng(5)
    u: list[float] = []
    sign = 1.0
    while len(u) < n:
        u += [3.0 * sign] * int(rng.integers(4, 13))
        sign = -sign
    out = np.array(u[:n])
    out[-10:] = math.nan  # enable = 0
    return out


def frames(seconds: float = 30.0) -> list[can.Message]:
    """The bus of a beam whose motor is K, tau (exact steps at 1 ms), commanded by :func:`commands`
    every PERIOD (LAG after the sensor frame the tick read), sensors every SENSOR_PERIOD: copies, a
    test may change them."""
    return [copy.copy(m) for m in bus(seconds)]


@functools.cache
def bus(seconds: float) -> tuple[can.Message, ...]:
    codec = CanFrameCodec.from_file(ROOT / "deploy" / "beam.dbc")
    n = int(seconds / PERIOD)
    u = commands(n)
    out: list[can.Message] = []
    th = w = 0.0
    applied = 0.0
    dt = 0.001
    for step in range(int(seconds / dt)):
        t = step * dt
        k, r = divmod(step, round(PERIOD / dt))
        if r == round(LAG / dt) and k < n:
            enable = not math.isnan(u[k])
            # Disabled: a voltage with enable 0, which the rig does not apply (nor may the reader).
            msg = codec.encode("BEAM_COMMAND", {"motor_voltage": u[k] if enable else 2.0, "enable": enable})
            msg.is_rx = False
            out.append(stamp(msg, t))
            applied = u[k] if enable else 0.0
        if step % round(SENSOR_PERIOD / dt) == 0:
            msg = codec.encode("BEAM_SENSORS", {"ball_position": BALL_M, "beam_angle": th, "status": 0})
            out.append(stamp(msg, t))
        if step % round(HEARTBEAT_PERIOD / dt) == 0:
            out.append(stamp(codec.encode("RIG_HEARTBEAT", {"state": 2}), t))
        e = math.exp(-dt / TAU)
        th, w = th + K * applied * dt + (w - K * applied) * TAU * (1 - e), K * applied + (w - K * applied) * e
    return tuple(out)


def angle_of(msg: can.Message) -> float:
    """The beam angle a BEAM_SENSORS frame carries, rad (a codec of its own: its counter check must
    not refuse a frame looked at twice)."""
    frame = CanFrameCodec(dbc()).decode(msg)
    assert frame is not None
    return frame.signals["beam_angle"]


@functools.cache
def dbc() -> cantools.database.can.Database:
    return CanFrameCodec.from_file(ROOT / "deploy" / "beam.dbc").db


def stamp(msg: can.Message, t: float) -> can.Message:
    msg.timestamp = START + t
    msg.channel = 0
    return msg


def write(path: Path, msgs: list[can.Message], **options: Any) -> Path:
    writer: can.io.generic.MessageWriter
    writer = can.BLFWriter(path, **options) if path.suffix == ".blf" else can.ASCWriter(path)
    with writer:
        for msg in msgs:
            writer.on_message_received(msg)
    return path


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_each_command_frame_is_a_tick_with_the_sensors_before_it(
    tmp_path: Path, config: HilConfig, suffix: str
) -> None:
    msgs = frames()
    rec = read_can_log(write(tmp_path / f"beam{suffix}", msgs), config)
    n = int(30.0 / PERIOD)
    assert len(rec) == n and rec.rig == "beam-emulated" and rec.note == ""
    assert rec.units == {
        "ball_position_m": "m",
        "beam_angle_rad": "rad",
        "left_contact": "1",
        "right_contact": "1",
    }
    assert rec.t[0] == 0.0 and np.allclose(np.diff(rec.t), PERIOD, atol=1e-6)
    u = commands(n)
    assert np.allclose(rec.command, np.nan_to_num(u, nan=0.0), atol=5e-4)  # the DBC's 1 mV steps
    # The values are those of the sensor frame LAG before each command (the tick's read).
    sensors = [m for m in msgs if m.arbitration_id == 0x110]
    read = sensors[:: round(PERIOD / SENSOR_PERIOD)]
    assert np.array_equal(rec.sensors["beam_angle_rad"], [angle_of(m) for m in read])
    assert np.allclose(rec.sensors["ball_position_m"], BALL_M) and not rec.sensors["left_contact"].any()


def test_the_ticks_of_a_log_give_the_motor_back(tmp_path: Path, config: HilConfig) -> None:
    rec = read_can_log(write(tmp_path / "beam.blf", frames()), config)
    motor, _windows, _sigma = fit_motor(
        rec.t, rec.command, rec.sensors["beam_angle_rad"], math.radians(20), 0.2, 0.1, PERIOD
    )
    assert motor["motor_gain_rad_s_per_V"].value == pytest.approx(K, rel=0.01)
    assert motor["tau_s"].value == pytest.approx(TAU, rel=0.03)
    # The angle is read LAG before the command it answers: the fit sees it as command delay.
    assert motor["delay_s"].value == pytest.approx(LAG, abs=0.002)


def test_a_frame_with_a_bad_crc_or_a_repeated_counter_is_skipped_and_counted(
    tmp_path: Path, config: HilConfig
) -> None:
    msgs = frames(3.0)
    sensors = [i for i, m in enumerate(msgs) if m.arbitration_id == 0x110]
    bad = msgs[sensors[10]]  # the frame the third tick reads (t = 0.10 s)
    data = bytearray(bad.data)
    data[2] ^= 0x01  # a flipped bit of the angle; the crc in byte 7 no longer matches
    bad.data = data
    repeat = msgs[sensors[20]]  # the sixth tick's frame, sent twice: the copy repeats its counter
    again = copy.copy(repeat)
    again.timestamp += 1e-4
    msgs.insert(sensors[20] + 1, again)
    rec = read_can_log(write(tmp_path / "beam.blf", msgs), config)
    assert len(rec) == 60
    assert "skipped 2 frames the driver rejects (counter 1, crc 1)" in rec.note
    # The third tick falls back on the frame before the bad one (10 ms older).
    assert rec.sensors["beam_angle_rad"][2] == angle_of(msgs[sensors[9]]) != angle_of(bus(3.0)[sensors[10]])


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_truncated_log_gives_the_ticks_before_the_cut_and_says_so(
    tmp_path: Path, config: HilConfig, suffix: str
) -> None:
    options = {"max_container_size": 16 * 1024} if suffix == ".blf" else {}  # several BLF containers
    data = write(tmp_path / f"beam{suffix}", frames(), **options).read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) // 2])
    rec = read_can_log(cut, config)
    assert 100 < len(rec) < 500
    assert "truncated" in rec.note and "used what was readable" in rec.note, rec.note
    assert np.isfinite(rec.sensors["beam_angle_rad"]).all()


def test_the_frames_read_are_capped(
    tmp_path: Path, config: HilConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(can_log, "MAX_FRAMES", 1000)
    rec = read_can_log(write(tmp_path / "beam.asc", frames()), config)
    assert "only the first 1000 frames were read" in rec.note
    assert 0 < len(rec) < 1000 * PERIOD / SENSOR_PERIOD


def identify(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", "identify", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )


def test_a_log_without_command_frames_is_one_line_and_exit_2(tmp_path: Path) -> None:
    log = write(tmp_path / "rig-only.blf", [m for m in frames(1.0) if m.arbitration_id != 0x210])
    out = tmp_path / "x.toml"
    done = identify(str(log), "--config", str(EMULATED), "--out", str(out))
    assert done.returncode == 2
    assert done.stderr.startswith("hil identify: no BEAM_COMMAND frames: ") and done.stderr.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize(
    ("name", "config_path", "expected"),
    [
        ("beam.txt", EMULATED, "not a recording hil identify reads: .mcap (hil's recording) or a CAN log"),
        ("beam.blf", SIMULATED, "a CAN log needs a config with a CAN backend"),
        ("missing.asc", EMULATED, "no such file"),
    ],
)  # fmt: skip
def test_what_is_not_a_can_log_of_the_rig_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, config_path: Path, expected: str
) -> None:
    if name != "missing.asc":
        (tmp_path / name).write_bytes(b"")
    code = main(
        ["identify", str(tmp_path / name), "--config", str(config_path), "--out", str(tmp_path / "x.toml")]
    )
    err = capsys.readouterr().err
    assert code == 2 and expected in err and err.count("\n") == 1, err


def test_junk_with_a_blf_name_is_one_line(tmp_path: Path, config: HilConfig) -> None:
    junk = tmp_path / "junk.blf"
    junk.write_bytes(b"LOGG" + bytes(40))
    with pytest.raises(RecordingError, match=r"not a readable \.blf CAN log"):
        read_can_log(junk, config)
