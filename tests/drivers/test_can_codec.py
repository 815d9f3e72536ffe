"""CanFrameCodec against deploy/beam.dbc and the beam ICD (docs/icd.md)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can.codec import CanFrameCodec, DecodedFrame
from hil.common.errors import BackendError

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "deploy" / "beam.dbc"


def crc8_j1850_bitwise(data: bytes) -> int:
    """CRC-8/SAE-J1850 bit by bit, straight from its definition (independent of drivers.crc)."""
    crc = 0xFF  # init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) if crc & 0x80 else (crc << 1)
            crc &= 0xFF
    return crc ^ 0xFF  # xorout


@pytest.fixture
def codec() -> CanFrameCodec:
    return CanFrameCodec.from_file(DBC)


def frame(frame_id: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data, **kw)  # type: ignore[arg-type]


def test_bitwise_crc_reference_is_the_catalogued_crc() -> None:
    # The catalogue check value of CRC-8/SAE-J1850 validates the test's own reference.
    assert crc8_j1850_bitwise(b"123456789") == 0x4B


def test_dbc_matches_the_icd() -> None:
    db = cantools.database.load_file(str(DBC))
    assert [(m.frame_id, m.name, m.length, m.senders) for m in db.messages] == [
        (0x110, "BEAM_SENSORS", 8, ["RIG"]),
        (0x210, "BEAM_COMMAND", 8, ["HOST"]),
        (0x710, "RIG_HEARTBEAT", 8, ["RIG"]),
    ]
    layout = {
        m.name: [(s.name, s.start, s.length, s.is_signed, s.scale, s.minimum, s.maximum) for s in m.signals]
        for m in db.messages
    }
    assert layout["BEAM_SENSORS"] == [
        ("ball_position", 0, 16, True, 1e-5, -0.32768, 0.32767),
        ("beam_angle", 16, 16, True, 1e-4, -3.2768, 3.2767),
        ("status", 32, 8, False, 1, 0, 255),
        ("counter", 48, 4, False, 1, 0, 15),
        ("crc", 56, 8, False, 1, 0, 255),
    ]
    assert layout["BEAM_COMMAND"] == [
        ("motor_voltage", 0, 16, True, 1e-3, -10, 10),
        ("enable", 16, 1, False, 1, 0, 1),
        ("counter", 48, 4, False, 1, 0, 15),
        ("crc", 56, 8, False, 1, 0, 255),
    ]
    assert [s[:4] for s in layout["RIG_HEARTBEAT"]] == [
        ("state", 0, 8, False),
        ("fault_code", 8, 8, False),
        ("uptime_ms", 16, 32, False),
    ]
    assert all(s.byte_order == "little_endian" for m in db.messages for s in m.signals)
    assert set(db.get_message_by_name("BEAM_SENSORS").receivers) == {"HOST"}
    state = db.get_message_by_name("RIG_HEARTBEAT").get_signal_by_name("state")
    assert {int(k): str(v) for k, v in state.choices.items()} == {
        0: "boot",
        1: "ready",
        2: "running",
        3: "fault",
        4: "estop",
    }
    assert {n.name for n in db.nodes} == {"RIG", "HOST"}


def test_sensors_frame_bytes_by_hand(codec: CanFrameCodec) -> None:
    msg = codec.encode("BEAM_SENSORS", {"ball_position": 0.1, "beam_angle": -0.05, "status": 0b101})
    # ball_position 0.1 m / 1e-5 = 10000 = 0x2710; beam_angle -0.05 rad / 1e-4 = -500 = 0xFE0C;
    # status 5; byte 5 unused; counter 0 in the low nibble of byte 6.
    payload = bytes([0x10, 0x27, 0x0C, 0xFE, 0x05, 0x00, 0x00])
    assert crc8_j1850_bitwise(payload) == 0x24  # worked out once, pinned so the ICD value is visible
    assert bytes(msg.data) == payload + bytes([0x24])
    assert msg.arbitration_id == 0x110
    assert not msg.is_extended_id
    assert msg.dlc == 8

    second = codec.encode("BEAM_SENSORS", {"ball_position": 0.1, "beam_angle": -0.05, "status": 0b101})
    payload2 = payload[:6] + bytes([0x01])
    assert bytes(second.data) == payload2 + bytes([crc8_j1850_bitwise(payload2)])


def test_command_frame_bytes_by_hand(codec: CanFrameCodec) -> None:
    msg = codec.encode("BEAM_COMMAND", {"motor_voltage": -2.5, "enable": 1})
    # -2.5 V / 1e-3 = -2500 = 0xF63C; enable bit 16 = bit 0 of byte 2.
    payload = bytes([0x3C, 0xF6, 0x01, 0x00, 0x00, 0x00, 0x00])
    assert bytes(msg.data) == payload + bytes([crc8_j1850_bitwise(payload)])
    assert msg.arbitration_id == 0x210


def test_round_trip_decodes_physical_and_raw(codec: CanFrameCodec) -> None:
    rig = CanFrameCodec.from_file(DBC)
    sent = rig.encode("BEAM_SENSORS", {"ball_position": -0.1234, "beam_angle": 0.2, "status": 4})
    decoded = codec.decode(sent)
    assert isinstance(decoded, DecodedFrame)
    assert decoded.name == "BEAM_SENSORS"
    assert decoded.frame_id == 0x110
    assert decoded.signals["ball_position"] == pytest.approx(-0.1234)
    assert decoded.signals["beam_angle"] == pytest.approx(0.2)
    assert decoded.raw["ball_position"] == -12340
    assert decoded.raw["status"] == 4
    assert not codec.rejected


def test_heartbeat_choices_are_not_decoded(codec: CanFrameCodec) -> None:
    rig = CanFrameCodec.from_file(DBC)
    msg = rig.encode("RIG_HEARTBEAT", {"state": 4, "fault_code": 7, "uptime_ms": 123456})
    assert bytes(msg.data) == bytes([4, 7]) + (123456).to_bytes(4, "little") + bytes(2)
    decoded = codec.decode(msg)
    assert decoded is not None
    assert decoded.signals == {"state": 4.0, "fault_code": 7.0, "uptime_ms": 123456.0}
    # No counter and no crc in the heartbeat: the same frame twice is accepted twice.
    assert codec.decode(msg) is not None


def test_counter_rolls_mod_16_per_message(codec: CanFrameCodec) -> None:
    counters = [codec.encode("BEAM_SENSORS", {}).data[6] for _ in range(17)]
    assert counters == [*range(16), 0]
    # Each message has its own counter.
    assert codec.encode("BEAM_COMMAND", {}).data[6] == 0


def test_values_are_clamped_into_the_dbc_range(codec: CanFrameCodec) -> None:
    high = codec.decode(CanFrameCodec.from_file(DBC).encode("BEAM_COMMAND", {"motor_voltage": 25.0}))
    assert high is not None
    assert high.raw["motor_voltage"] == 10000
    msg = codec.encode("BEAM_SENSORS", {"ball_position": 1.0, "beam_angle": -99.0, "status": 300})
    assert int.from_bytes(msg.data[0:2], "little", signed=True) == 32767
    assert int.from_bytes(msg.data[2:4], "little", signed=True) == -32768
    assert msg.data[4] == 255


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_raise(codec: CanFrameCodec, bad: float) -> None:
    with pytest.raises(ValueError, match="finite"):
        codec.encode("BEAM_COMMAND", {"motor_voltage": bad})


def test_unknown_names_raise(codec: CanFrameCodec) -> None:
    with pytest.raises(ValueError, match="NO_SUCH"):
        codec.encode("NO_SUCH", {})
    with pytest.raises(ValueError, match="voltage"):
        codec.encode("BEAM_COMMAND", {"voltage": 1.0})


def test_bad_crc_is_rejected_and_counted(codec: CanFrameCodec) -> None:
    data = bytearray(CanFrameCodec.from_file(DBC).encode("BEAM_SENSORS", {"ball_position": 0.05}).data)
    data[7] ^= 0x01
    assert codec.decode(frame(0x110, bytes(data))) is None
    data[7] ^= 0x01
    data[0] ^= 0x80  # a flipped payload bit is caught too
    assert codec.decode(frame(0x110, bytes(data))) is None
    assert codec.rejected["crc"] == 2


def test_repeated_counter_is_rejected_and_counted(codec: CanFrameCodec) -> None:
    msg = CanFrameCodec.from_file(DBC).encode("BEAM_SENSORS", {"ball_position": 0.05})
    assert codec.decode(msg) is not None
    assert codec.decode(msg) is None
    assert codec.rejected["counter"] == 1
    # A skipped counter is not a repeat (frames get lost on a bus).
    rig = CanFrameCodec.from_file(DBC)
    for _ in range(5):
        rig.encode("BEAM_SENSORS", {})
    assert codec.decode(rig.encode("BEAM_SENSORS", {})) is not None
    # After a reconnect the last counter is forgotten.
    codec.reset_counters()
    assert codec.decode(msg) is not None
    assert codec.rejected["counter"] == 1


def test_other_rejections(codec: CanFrameCodec) -> None:
    good = CanFrameCodec.from_file(DBC).encode("BEAM_SENSORS", {})
    assert codec.decode(frame(0x110, bytes(good.data[:7]))) is None  # dlc 7
    assert codec.decode(frame(0x123, bytes(8))) is None
    assert codec.decode(can.Message(arbitration_id=0x110, is_extended_id=True, data=good.data)) is None
    assert codec.decode(frame(0x110, b"", is_remote_frame=True, dlc=8)) is None
    assert codec.decode(can.Message(is_error_frame=True, arbitration_id=0x110, data=bytes(8))) is None
    assert codec.rejected == {"length": 1, "unknown_id": 2, "malformed": 2}


def test_from_file_errors_name_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.dbc"
    with pytest.raises(BackendError, match=r"nope\.dbc"):
        CanFrameCodec.from_file(missing)
    garbage = tmp_path / "garbage.dbc"
    garbage.write_text("BO_ this is not a dbc\n")
    with pytest.raises(BackendError, match=r"garbage\.dbc"):
        CanFrameCodec.from_file(garbage)


def test_crc_outside_byte_7_is_refused(tmp_path: Path) -> None:
    text = DBC.read_text().replace(" SG_ crc : 56|8@1+", " SG_ crc : 40|8@1+", 1)
    odd = tmp_path / "odd.dbc"
    odd.write_text(text)
    with pytest.raises(BackendError, match=r"odd\.dbc.*byte 7"):
        CanFrameCodec.from_file(odd)


def test_cantools_cli_decodes_a_candump_line_of_our_frame(codec: CanFrameCodec) -> None:
    msg = codec.encode("BEAM_SENSORS", {"ball_position": 0.1, "beam_angle": -0.05, "status": 5})
    line = f"  vcan0  {msg.arbitration_id:03X}   [{msg.dlc}]  {' '.join(f'{b:02X}' for b in msg.data)}\n"
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(DBC)],
        input=line,
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    assert "BEAM_SENSORS(" in out
    assert "ball_position: 0.1 m" in out
    assert "beam_angle: -0.05 rad" in out


@settings(max_examples=400, deadline=None)
@given(
    frame_id=st.one_of(st.sampled_from([0x110, 0x210, 0x710]), st.integers(0, 0x1FFFFFFF)),
    extended=st.booleans(),
    data=st.binary(max_size=64),
    dlc=st.integers(0, 64),
    remote=st.booleans(),
    error=st.booleans(),
)
def test_decode_never_raises(
    frame_id: int, extended: bool, data: bytes, dlc: int, remote: bool, error: bool
) -> None:
    codec = CanFrameCodec.from_file(DBC)
    msg = can.Message(
        arbitration_id=frame_id,
        is_extended_id=extended,
        data=data,
        dlc=dlc,
        is_remote_frame=remote,
        is_error_frame=error,
        check=False,
    )
    result = codec.decode(msg)
    assert result is None or isinstance(result, DecodedFrame)
    assert sum(codec.rejected.values()) == (result is None)


@settings(max_examples=200, deadline=None)
@given(
    position=st.integers(-32768, 32767),
    angle=st.integers(-32768, 32767),
    status=st.integers(0, 255),
    n=st.integers(0, 40),
)
def test_sensor_round_trip_for_all_raw_values(position: int, angle: int, status: int, n: int) -> None:
    rig, host = CanFrameCodec.from_file(DBC), CanFrameCodec.from_file(DBC)
    for _ in range(n):
        rig.encode("BEAM_SENSORS", {})
    values = {"ball_position": position * 1e-5, "beam_angle": angle * 1e-4, "status": status}
    msg = rig.encode("BEAM_SENSORS", values)
    decoded = host.decode(msg)
    assert decoded is not None
    raw = decoded.raw
    assert (raw["ball_position"], raw["beam_angle"], raw["status"]) == (position, angle, status)
    assert decoded.raw["counter"] == n % 16
    assert decoded.raw["crc"] == crc8_j1850_bitwise(bytes(msg.data[:7]))
