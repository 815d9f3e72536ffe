"""CanBackend on python-can's real ``virtual`` interface: the test plays the rig on a second bus of
the same (per-test unique) channel, with its own CanFrameCodec.

Bus failures are produced two ways, both on real virtual buses: shutting the backend's bus down
underneath its notifier (its next ``recv`` raises CanOperationError), and a small VirtualBus
subclass, made through the backend's ``bus_factory`` hook, whose ``recv`` raises once on request and
whose factory refuses to open while the test says the adapter is unplugged.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.can import CanBackend, CanFrameCodec, create_can_backend
from drivers.can.backend import backoff_delays, convert_bus_option, convert_bus_options
from hil.common.errors import BackendError
from hil.config import config_from_dict
from hil.config.drivers import CanBackendConfig
from hil.core.backend import Command, create_backend
from hil.core.clock import MonotonicClock, VirtualClock

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "deploy" / "beam.dbc"

SENSORS = [
    {"name": "ball_position_m", "message": "BEAM_SENSORS", "signal": "ball_position"},
    {"name": "beam_angle_rad", "message": "BEAM_SENSORS", "signal": "beam_angle"},
    {"name": "left_end", "message": "BEAM_SENSORS", "signal": "status", "bit": 0},
    {"name": "right_end", "message": "BEAM_SENSORS", "signal": "status", "bit": 1},
]
ACTUATORS = [{"name": "motor_voltage_V", "message": "BEAM_COMMAND", "signal": "motor_voltage"}]
FLAGS = [{"message": "BEAM_SENSORS", "signal": "status", "bit": 2, "fault": "sensor_fault"}]


def wait_until(predicate: Callable[[], bool], timeout: float = 3.0, what: str = "condition") -> None:
    """Poll ``predicate`` with short waits until true; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    pause = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        pause.wait(0.002)


def make_config(bus_channel: str, **backend: Any) -> CanBackendConfig:
    """A test config on the virtual bus ``bus_channel``; ``backend`` keys override the defaults."""
    table: dict[str, Any] = {
        "kind": "can",
        "interface": "virtual",
        "channel": bus_channel,
        "dbc": str(DBC),
        "sensors": SENSORS,
        "actuators": ACTUATORS,
        "flags": FLAGS,
        "reopen_backoff_s": [0.002, 0.02],
    }
    # TOML has no null: a None (bitrate, heartbeat) can only be set on the built dataclass.
    table.update({k: v for k, v in backend.items() if v is not None})
    config = config_from_dict({"rig": {"id": "can-test"}, "backend": table}).backend
    assert isinstance(config, CanBackendConfig)
    return dataclasses.replace(config, **{k: None for k, v in backend.items() if v is None})


@pytest.fixture
def channel() -> str:
    return f"hil-test-{uuid.uuid4().hex}"


@pytest.fixture
def rig(channel: str) -> Iterator[can.BusABC]:
    """The rig's side of the bus."""
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


@pytest.fixture
def rig_codec() -> CanFrameCodec:
    return CanFrameCodec.from_file(DBC)


@pytest.fixture
def backends() -> Iterator[list[CanBackend]]:
    """Backends made by a test; closed at teardown even if the test failed."""
    made: list[CanBackend] = []
    yield made
    for b in made:
        b.close()


@pytest.fixture
def make(channel: str, backends: list[CanBackend]) -> Callable[..., CanBackend]:
    def _make(
        clock: Any = None, recorder: can.Listener | None = None, bus_factory: Any = None, **backend: Any
    ) -> CanBackend:
        b = CanBackend(
            make_config(channel, **backend),
            clock=clock if clock is not None else VirtualClock(),
            recorder=recorder,
            bus_factory=bus_factory,
        )
        backends.append(b)
        return b

    return _make


def send_sensors(rig: can.BusABC, codec: CanFrameCodec, **signals: float) -> can.Message:
    msg = codec.encode("BEAM_SENSORS", signals)
    rig.send(msg)
    return msg


def received(backend: CanBackend, n: int) -> Callable[[], bool]:
    return lambda: backend.stats()["frames_rx"] >= n


def rig_command(rig: can.BusABC, codec: CanFrameCodec) -> dict[str, float]:
    msg = rig.recv(timeout=3.0)
    assert msg is not None, "no command frame reached the rig"
    frame = codec.decode(msg)
    assert frame is not None and frame.name == "BEAM_COMMAND"
    return frame.signals


# ------------------------------------------------------------------ construction


def test_spec_comes_from_config_and_dbc(make: Callable[..., CanBackend]) -> None:
    b = make()
    sensors = {s.name: (s.unit, s.lo, s.hi) for s in b.spec.sensors}
    assert [s.name for s in b.spec.sensors] == ["ball_position_m", "beam_angle_rad", "left_end", "right_end"]
    assert sensors["ball_position_m"] == ("m", pytest.approx(-0.32768), pytest.approx(0.32767))
    assert sensors["beam_angle_rad"] == ("rad", pytest.approx(-3.2768), pytest.approx(3.2767))
    assert sensors["left_end"] == ("1", 0.0, 1.0)
    (motor,) = b.spec.actuators
    assert (motor.name, motor.unit, motor.lo, motor.hi) == ("motor_voltage_V", "V", -10.0, 10.0)
    assert motor.safe == 0.0


def test_spec_applies_scale_and_explicit_ranges(make: Callable[..., CanBackend]) -> None:
    b = make(
        sensors=[
            {
                "name": "ball_mm",
                "message": "BEAM_SENSORS",
                "signal": "ball_position",
                "unit": "mm",
                "scale": 1000.0,
            }
        ],
        actuators=[
            {
                "name": "motor_mV",
                "message": "BEAM_COMMAND",
                "signal": "motor_voltage",
                "unit": "mV",
                "scale": 0.001,
                "lo": -5000.0,
            }
        ],
    )
    (ball,) = b.spec.sensors
    assert (ball.unit, ball.lo, ball.hi) == ("mm", pytest.approx(-327.68), pytest.approx(327.67))
    (motor,) = b.spec.actuators
    assert (motor.unit, motor.lo, motor.hi) == ("mV", -5000.0, pytest.approx(10000.0))


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ({"sensors": [{"name": "x", "message": "BEAM_SENSORS", "signal": "ball_pos"}]}, "ball_pos"),
        ({"sensors": [{"name": "x", "message": "BEAM_SENSOR", "signal": "ball_position"}]}, "BEAM_SENSOR"),
        ({"actuators": [{"name": "u", "message": "BEAM_COMMAND", "signal": "voltage"}]}, "voltage"),
        ({"enable_signal": "enabled"}, "enabled"),
        ({"flags": [{"message": "BEAM_SENSORS", "signal": "state", "bit": 0}]}, "state"),
        ({"flags": [{"message": "BEAM_SENSORS", "signal": "status", "bit": 9}]}, "bit 9"),
        ({"heartbeat": {"message": "HEARTBEAT"}}, "HEARTBEAT"),
        ({"heartbeat": {"fault_code_signal": "code"}}, "code"),
    ],
)
def test_config_naming_something_not_in_the_dbc_is_refused(
    channel: str, override: dict[str, Any], named: str
) -> None:
    with pytest.raises(BackendError) as err:
        CanBackend(make_config(channel, **override), clock=VirtualClock())
    assert named in str(err.value)
    assert "beam.dbc" in str(err.value)


def test_missing_dbc_is_refused(channel: str, tmp_path: Path) -> None:
    with pytest.raises(BackendError, match=r"absent\.dbc"):
        CanBackend(make_config(channel, dbc=str(tmp_path / "absent.dbc")), clock=VirtualClock())


def test_registered_as_can(channel: str) -> None:
    b = create_backend("can", make_config(channel), clock=VirtualClock(), seed=3)
    assert isinstance(b, CanBackend)
    b.close()  # never opened: a no-op
    assert isinstance(create_can_backend(make_config(channel), clock=VirtualClock()), CanBackend)


@pytest.mark.parametrize(("interface", "chan"), [("no_such_interface", "x"), ("socketcan", "hilnope0")])
def test_open_failure_is_one_backend_error(
    make: Callable[..., CanBackend], interface: str, chan: str
) -> None:
    b = make(interface=interface, channel=chan)
    with pytest.raises(BackendError) as err:
        b.open()
    assert interface in str(err.value)
    assert chan in str(err.value)
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------ bus options


def test_bus_option_strings_are_converted() -> None:
    assert convert_bus_option("true") is True
    assert convert_bus_option("FALSE") is False
    assert convert_bus_option("0") == 0 and isinstance(convert_bus_option("0"), int)
    assert convert_bus_option("-3") == -3
    assert convert_bus_option("1.5") == 1.5
    assert convert_bus_option("1e-3") == 0.001
    assert convert_bus_option("can0") == "can0"
    assert convert_bus_option("") == ""
    assert convert_bus_options({"fd": "true", "sjw": "2"}) == {"fd": True, "sjw": 2}


def test_bus_gets_interface_channel_bitrate_and_converted_options(
    make: Callable[..., CanBackend], channel: str
) -> None:
    calls: list[dict[str, Any]] = []

    def factory(**kwargs: Any) -> can.BusABC:
        calls.append(kwargs)
        return can.Bus(**kwargs)

    b = make(bus_factory=factory, bus_options={"rx_queue_size": "16", "preserve_timestamps": "false"})
    b.open()
    b.close()
    nobitrate = make(bus_factory=factory, bitrate=None)
    nobitrate.open()
    nobitrate.close()
    assert calls == [
        {
            "interface": "virtual",
            "channel": channel,
            "bitrate": 500_000,
            "rx_queue_size": 16,
            "preserve_timestamps": False,
        },
        {"interface": "virtual", "channel": channel},
    ]


def test_bus_option_takes_effect_on_the_real_bus(make: Callable[..., CanBackend]) -> None:
    # receive_own_messages = "true" must reach VirtualBus as True: the backend then hears its own command.
    b = make(bus_options={"receive_own_messages": "true"})
    b.open()
    b.write(Command(np.array([1.0])))
    wait_until(received(b, 1), what="own command frame")
    assert b.codec.rejected.total() == 0


# ------------------------------------------------------------------ receiving


def test_read_before_any_frame(make: Callable[..., CanBackend]) -> None:
    clock = VirtualClock(100.0)
    b = make(clock=clock)
    b.open()
    r = b.read()
    assert r.t == 100.0
    assert np.isnan(r.values).all()
    assert r.frame_age_s == math.inf
    assert r.faults == {"stale"}  # the heartbeat gets timeout_s of grace from open()
    stats = b.stats()
    assert stats["heartbeat_state"] == -1
    assert stats["link"] == "up"


def test_sensor_values_age_and_staleness(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    clock = VirtualClock()
    b = make(clock=clock, stale_after_s=0.1)
    b.open()
    send_sensors(rig, rig_codec, ball_position=0.1, beam_angle=-0.05, status=0b001)
    wait_until(received(b, 1), what="sensor frame")
    r = b.read()
    np.testing.assert_allclose(r.values, [0.1, -0.05, 1.0, 0.0])
    assert r.frame_age_s == 0.0
    assert "stale" not in r.faults
    clock.advance(0.1)
    r = b.read()
    assert r.frame_age_s == pytest.approx(0.1)
    assert "stale" not in r.faults
    clock.advance(0.01)
    r = b.read()
    assert "stale" in r.faults
    np.testing.assert_allclose(r.values, [0.1, -0.05, 1.0, 0.0])  # last values are kept
    send_sensors(rig, rig_codec, ball_position=-0.02)
    wait_until(received(b, 2), what="second sensor frame")
    r = b.read()
    assert r.values[0] == pytest.approx(-0.02)
    assert r.frame_age_s == 0.0
    assert "stale" not in r.faults


def test_frame_age_is_that_of_the_oldest_message_feeding_sensors(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    clock = VirtualClock()
    b = make(
        clock=clock,
        sensors=[*SENSORS, {"name": "rig_uptime_ms", "message": "RIG_HEARTBEAT", "signal": "uptime_ms"}],
    )
    b.open()
    send_sensors(rig, rig_codec, ball_position=0.01)
    wait_until(received(b, 1))
    assert b.read().frame_age_s == math.inf  # the heartbeat-fed sensor has never been received
    clock.advance(0.03)
    rig.send(rig_codec.encode("RIG_HEARTBEAT", {"state": 2, "uptime_ms": 5000}))
    wait_until(received(b, 2))
    clock.advance(0.02)
    r = b.read()
    assert r.frame_age_s == pytest.approx(0.05)
    assert r.values[-1] == 5000.0


def test_status_flags(make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec) -> None:
    b = make()
    b.open()
    send_sensors(rig, rig_codec, status=0b110)
    wait_until(received(b, 1))
    r = b.read()
    assert (r.values[2], r.values[3]) == (0.0, 1.0)
    assert "sensor_fault" in r.faults
    send_sensors(rig, rig_codec, status=0b010)
    wait_until(received(b, 2))
    assert "sensor_fault" not in b.read().faults


def test_bad_crc_is_rejected_and_counted(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    b = make()
    b.open()
    good = rig_codec.encode("BEAM_SENSORS", {"ball_position": 0.07})
    bad = can.Message(
        arbitration_id=good.arbitration_id,
        is_extended_id=False,
        data=bytes(good.data[:7]) + bytes([good.data[7] ^ 0xFF]),
    )
    rig.send(bad)
    wait_until(received(b, 1))
    assert b.stats()["rejected_crc"] == 1
    assert np.isnan(b.read().values[0])
    rig.send(good)
    wait_until(received(b, 2))
    assert b.read().values[0] == pytest.approx(0.07)
    assert b.stats()["rejected_crc"] == 1


def test_repeated_counter_is_rejected_and_counted(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    b = make()
    b.open()
    first = send_sensors(rig, rig_codec, ball_position=0.05)
    wait_until(received(b, 1))
    # Same counter as the frame before, valid CRC: build it with a fresh codec (counter 0 again).
    repeat = CanFrameCodec.from_file(DBC).encode("BEAM_SENSORS", {"ball_position": 0.09})
    assert repeat.data[6] == first.data[6]
    rig.send(repeat)
    wait_until(received(b, 2))
    stats = b.stats()
    assert (stats["rejected_counter"], stats["rejected_crc"]) == (1, 0)
    assert b.read().values[0] == pytest.approx(0.05)


def test_other_traffic_and_malformed_frames_are_counted_not_fatal(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    b = make()
    b.open()
    rig.send(can.Message(arbitration_id=0x7DF, is_extended_id=False, data=bytes(8)))  # someone else
    rig.send(can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(6)))  # short
    rig.send(can.Message(arbitration_id=0x110, is_extended_id=False, is_remote_frame=True, dlc=8))
    send_sensors(rig, rig_codec, ball_position=0.03)
    wait_until(received(b, 4))
    stats = b.stats()
    assert (stats["ignored_unknown_id"], stats["rejected_other"]) == (1, 2)
    assert b.read().values[0] == pytest.approx(0.03)
    assert b.link_up


def test_error_frames_count_as_bus_errors(make: Callable[..., CanBackend], rig: can.BusABC) -> None:
    clock = VirtualClock()
    b = make(clock=clock, stale_after_s=0.1)
    b.open()
    rig.send(can.Message(is_error_frame=True, arbitration_id=0x040, data=bytes(8)))  # CAN_ERR_BUSOFF
    wait_until(lambda: b.stats()["bus_errors"] == 1, what="error frame")
    assert "bus_error" in b.read().faults
    assert b.stats()["frames_rx"] == 0
    clock.advance(0.11)
    assert "bus_error" not in b.read().faults


def test_heartbeat_states_and_loss(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    clock = VirtualClock()
    b = make(clock=clock, heartbeat={"timeout_s": 0.35})
    b.open()
    assert "heartbeat_lost" not in b.read().faults
    clock.advance(0.36)
    assert "heartbeat_lost" in b.read().faults  # never received since open

    def beat(state: int, n: int) -> frozenset[str]:
        rig.send(rig_codec.encode("RIG_HEARTBEAT", {"state": state, "fault_code": 10 + state}))
        wait_until(received(b, n), what=f"heartbeat {state}")
        return b.read().faults & {"heartbeat_lost", "rig_fault", "rig_estop"}

    assert beat(2, 1) == set()
    assert (b.stats()["heartbeat_state"], b.stats()["rig_fault_code"]) == (2, 12)
    assert beat(3, 2) == {"rig_fault"}
    assert beat(4, 3) == {"rig_estop"}
    assert b.stats()["heartbeat_state"] == 4
    clock.advance(0.35)
    assert b.read().faults & {"heartbeat_lost", "rig_estop"} == {"rig_estop"}
    clock.advance(0.01)
    assert b.read().faults & {"heartbeat_lost", "rig_estop"} == {"heartbeat_lost", "rig_estop"}
    assert beat(1, 4) == set()


def test_no_heartbeat_configured(make: Callable[..., CanBackend]) -> None:
    clock = VirtualClock()
    b = make(clock=clock, heartbeat=None)
    b.open()
    clock.advance(10.0)
    assert "heartbeat_lost" not in b.read().faults
    assert b.stats()["heartbeat_state"] == -1


# ------------------------------------------------------------------ sending


def test_commands_reach_the_rig(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    b = make()
    b.open()
    b.write(Command(np.array([3.3])))
    first = rig_command(rig, rig_codec)
    assert (first["motor_voltage"], first["enable"], first["counter"]) == (pytest.approx(3.3), 1.0, 0.0)
    b.write(Command(np.array([20.0])))  # beyond the spec range: clamped, not raised
    assert rig_command(rig, rig_codec)["motor_voltage"] == 10.0
    b.write(Command(np.array([5.0]), enable=False))
    off = rig_command(rig, rig_codec)
    assert (off["motor_voltage"], off["enable"], off["counter"]) == (0.0, 0.0, 2.0)
    b.write(Command(np.array([math.nan])))
    nan = rig_command(rig, rig_codec)
    assert (nan["motor_voltage"], nan["enable"]) == (0.0, 0.0)
    b.safe()
    b.safe()
    assert [rig_command(rig, rig_codec)["enable"] for _ in range(2)] == [0.0, 0.0]
    b.close()
    last = rig_command(rig, rig_codec)  # close() sends the safe command first
    assert (last["motor_voltage"], last["enable"]) == (0.0, 0.0)
    stats = b.stats()
    assert (stats["frames_tx"], stats["tx_nonfinite"], stats["tx_dropped"]) == (7, 1, 0)
    assert rig_codec.rejected.total() == 0
    with pytest.raises(ValueError, match="actuators"):
        b.write(Command(np.array([1.0, 2.0])))


def test_write_and_read_before_open_do_not_raise(make: Callable[..., CanBackend]) -> None:
    b = make()
    b.write(Command(np.array([1.0])))
    assert b.stats()["tx_dropped"] == 1
    assert "link_down" in b.read().faults
    assert b.stats()["link"] == "closed"


def test_recorder_gets_received_and_sent_frames(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec, tmp_path: Path
) -> None:
    path = tmp_path / "run.asc"
    b = make(recorder=can.Logger(str(path)))
    b.open()
    send_sensors(rig, rig_codec, ball_position=0.1)
    wait_until(received(b, 1))
    b.write(Command(np.array([2.0])))
    rig_command(rig, rig_codec)
    b.close()  # also stops (flushes and closes) the recorder
    log = [(m.arbitration_id, m.is_rx, bytes(m.data)) for m in can.LogReader(str(path))]
    rx = [entry for entry in log if entry[1]]
    tx = [entry for entry in log if not entry[1]]
    assert [entry[0] for entry in rx] == [0x110]
    assert [entry[0] for entry in tx] == [0x210, 0x210]  # the command and close()'s safe command
    decoded = CanFrameCodec.from_file(DBC).decode(
        can.Message(arbitration_id=0x210, is_extended_id=False, data=tx[0][2])
    )
    assert decoded is not None and decoded.signals["motor_voltage"] == pytest.approx(2.0)


# ------------------------------------------------------------------ link loss and reconnect


def test_backoff_doubles_up_to_the_longest() -> None:
    assert list(itertools.islice(backoff_delays(0.1, 0.5), 6)) == [0.1, 0.2, 0.4, 0.5, 0.5, 0.5]


def test_bus_shut_down_underneath_is_reopened(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    b = make()
    b.open()
    frame = send_sensors(rig, rig_codec, ball_position=0.04)
    wait_until(received(b, 1))
    old = b._bus
    assert old is not None
    old.shutdown()  # the notifier's next recv raises CanOperationError("Cannot operate on a closed bus")
    wait_until(lambda: b.stats()["reconnects"] == 1 and b.link_up, what="reconnect")
    assert b._bus is not old
    stats = b.stats()
    assert (stats["link_errors"], stats["link"]) == (1, "up")
    assert "closed bus" in str(stats["last_error"])
    # The receive counters were forgotten: the very same frame (same counter) is accepted again.
    rig.send(frame)
    wait_until(received(b, 2))
    assert b.stats()["rejected_counter"] == 0
    b.write(Command(np.array([1.5])))
    assert rig_command(rig, rig_codec)["motor_voltage"] == pytest.approx(1.5)


class FlakyVirtualBus(VirtualBus):
    """A real virtual bus whose recv raises once when ``fail_recv`` is set (an adapter yanked out)."""

    def __init__(self, channel: str, fail_recv: threading.Event, **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        self._fail_recv = fail_recv

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._fail_recv.is_set():
            self._fail_recv.clear()
            raise can.CanOperationError("adapter unplugged (test)")
        return super()._recv_internal(timeout)


class FlakyAdapter:
    """A bus factory: opens FlakyVirtualBus instances while ``present`` is set, refuses otherwise."""

    def __init__(self) -> None:
        self.fail_recv = threading.Event()
        self.present = threading.Event()
        self.present.set()
        self.opens = 0
        self.refused = 0

    def __call__(self, *, interface: str, channel: str, **kwargs: Any) -> can.BusABC:
        assert interface == "virtual"
        if not self.present.is_set():
            self.refused += 1
            raise can.CanInitializationError("no such adapter (test)")
        self.opens += 1
        return FlakyVirtualBus(channel, self.fail_recv, **kwargs)


def test_recv_error_reports_link_down_and_reopens_with_backoff(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    adapter = FlakyAdapter()
    b = make(clock=MonotonicClock(), bus_factory=adapter, reopen_backoff_s=[0.002, 0.01])
    b.open()
    send_sensors(rig, rig_codec, ball_position=0.02)
    wait_until(received(b, 1))

    adapter.present.clear()  # unplugged: the reopen attempts fail ...
    adapter.fail_recv.set()  # ... after the receiver's next recv raised
    wait_until(lambda: "link_down" in b.read().faults, what="link_down")
    wait_until(lambda: adapter.refused >= 3, what="repeated reopen attempts")
    b.write(Command(np.array([1.0])))  # dropped and counted, never raised
    r = b.read()
    assert r.values[0] == pytest.approx(0.02)  # the last value stays, aging
    stats = b.stats()
    assert (stats["link"], stats["reconnects"], stats["tx_dropped"]) == ("down", 0, 1)
    assert "no such adapter" in str(stats["last_error"])

    adapter.present.set()  # plugged back in
    wait_until(lambda: b.stats()["reconnects"] == 1 and "link_down" not in b.read().faults, what="reconnect")
    stats = b.stats()
    assert stats["reopen_attempts"] == adapter.refused + 1
    assert (stats["link_errors"], adapter.opens) == (1, 2)
    send_sensors(rig, rig_codec, ball_position=-0.06)
    wait_until(lambda: b.read().values[0] == pytest.approx(-0.06), what="sensors after reconnect")
    b.write(Command(np.array([-4.0])))
    assert rig_command(rig, rig_codec)["motor_voltage"] == pytest.approx(-4.0)


class BusOffVirtualBus(VirtualBus):
    """A real virtual bus whose controller is bus-off while ``off`` is set: every send is refused as
    SocketCAN refuses it (ENETDOWN), while recv keeps working (it just sees no traffic)."""

    def __init__(self, channel: str, off: threading.Event, **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        self._off = off

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._off.is_set():
            raise can.CanOperationError("Failed to transmit: [Errno 100] Network is down")
        super().send(msg, timeout)


def test_refused_sends_report_link_down_and_reopen(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    from drivers.can.backend import SEND_FAILURES_LINK_DOWN

    off = threading.Event()
    opens: list[BusOffVirtualBus] = []

    def factory(*, interface: str, channel: str, **kwargs: Any) -> can.BusABC:
        opens.append(BusOffVirtualBus(channel, off, **kwargs))
        return opens[-1]

    b = make(clock=MonotonicClock(), bus_factory=factory, reopen_backoff_s=[0.002, 0.01])
    b.open()
    off.set()
    for _ in range(SEND_FAILURES_LINK_DOWN - 1):  # a refused send or two is not yet a dead link
        b.write(Command(np.array([1.0])))
    assert b.stats()["link"] == "up" and b.stats()["tx_errors"] == SEND_FAILURES_LINK_DOWN - 1
    b.write(Command(np.array([1.0])))
    wait_until(lambda: "link_down" in b.read().faults or b.stats()["reopen_attempts"] > 0, what="link_down")
    assert b.stats()["link_errors"] == 1
    off.clear()  # the controller restarted
    wait_until(lambda: b.stats()["reconnects"] == 1 and "link_down" not in b.read().faults, what="reconnect")
    b.write(Command(np.array([-2.0])))
    assert rig_command(rig, rig_codec)["motor_voltage"] == pytest.approx(-2.0)
    assert len(opens) == 2 and b.stats()["tx_errors"] == SEND_FAILURES_LINK_DOWN


def test_close_while_reopening_stops_everything(make: Callable[..., CanBackend]) -> None:
    adapter = FlakyAdapter()
    b = make(bus_factory=adapter, reopen_backoff_s=[0.002, 0.005])
    b.open()
    adapter.present.clear()
    adapter.fail_recv.set()
    wait_until(lambda: adapter.refused >= 2, what="reopen attempts")
    b.close()  # the leak fixture checks that the receiver and reopen threads are gone
    assert b.stats()["link"] == "closed"
    assert "link_down" in b.read().faults


def test_open_close_are_idempotent_and_reopenable(
    make: Callable[..., CanBackend], rig: can.BusABC, rig_codec: CanFrameCodec
) -> None:
    b = make()
    b.open()
    b.open()
    b.close()
    b.close()
    b.open()
    send_sensors(rig, rig_codec, ball_position=0.011)
    wait_until(received(b, 1))
    assert b.read().values[0] == pytest.approx(0.011)
    b.close()


def test_an_absent_interface_is_a_link_fault_until_it_appears(
    make: Callable[..., CanBackend], channel: str
) -> None:
    """can0 not up yet at start (ENODEV): the backend opens with link_down and reopens with
    back-off; once the interface exists (here: the real python-can virtual bus) the link is up.
    The factory fakes only the absence, which needs an interface this kernel cannot create."""
    import errno

    attempts: list[int] = []

    def factory(**kwargs: Any) -> can.BusABC:
        attempts.append(1)
        if len(attempts) <= 3:
            raise OSError(errno.ENODEV, "No such device")
        return can.Bus(**kwargs)

    b = make(bus_factory=factory, clock=MonotonicClock(), reopen_backoff_s=[0.005, 0.02])
    b.open()
    assert not b.link_up
    assert "link_down" in b.read().faults
    wait_until(lambda: b.link_up, timeout=5.0, what="the backend to open the interface")
    assert len(attempts) == 4
    b.close()
