"""Property tests: no bytes on the wire make a decoder raise out of a backend.

The decoders have their own properties (``test_can_codec.py``, ``test_serial_protocol.py``); these
drive arbitrary traffic through each backend's receive path (the function its receiver thread
calls with every frame or chunk) and then read: nothing may raise, every value stays finite or NaN
within the channel's range, and the counters only grow.
"""

from __future__ import annotations

import math
import os
import tty
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.can import CanBackend
from drivers.serial import SerialBackend
from hil.config import load_config
from hil.core.clock import VirtualClock

ROOT = Path(__file__).resolve().parents[2]

frames = st.builds(
    lambda i, ext, data, dlc, remote, err: can.Message(
        arbitration_id=i if ext else i & 0x7FF,
        is_extended_id=ext,
        data=data,
        dlc=dlc,
        is_remote_frame=remote,
        is_error_frame=err,
        check=False,
    ),
    st.sampled_from([0x110, 0x210, 0x710, 0x7FF, 0]) | st.integers(0, 0x1FFFFFFF),
    st.booleans(),
    st.binary(max_size=8),
    st.integers(0, 15),
    st.booleans(),
    st.booleans(),
)


def _valid_sensor_frames(backend: CanBackend) -> list[can.Message]:
    codec = backend.codec
    return [codec.encode("BEAM_SENSORS", {"ball_position": 0.01 * k, "beam_angle": 0.0}) for k in range(3)]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(traffic=st.lists(frames, max_size=40), interleave=st.booleans())
def test_no_can_traffic_makes_the_can_backend_raise(traffic: list[can.Message], interleave: bool) -> None:
    clock = VirtualClock()
    config = load_config(ROOT / "deploy" / "beam-can.toml")
    backend = CanBackend(replace(config.backend, interface="virtual", channel="props"), clock=clock)
    if interleave:
        traffic = [m for pair in zip(traffic, _valid_sensor_frames(backend) * 20, strict=False) for m in pair]
    for msg in traffic:
        backend._on_frame(msg)  # what the notifier thread does with each frame
        clock.advance(0.001)
        reading = backend.read()
        for value, spec in zip(reading.values, backend.spec.sensors, strict=True):
            assert math.isnan(value) or spec.lo <= value <= spec.hi
    stats = backend.stats()
    assert stats["rx_internal_errors"] == 0
    counters = {k: v for k, v in stats.items() if k.startswith(("frames_", "rejected_", "ignored_", "bus_"))}
    assert counters and all(v >= 0 for v in counters.values())
    assert stats["frames_rx"] == sum(1 for m in traffic if not m.is_error_frame)


@pytest.fixture
def serial_backend(tmp_path: Path) -> Iterator[SerialBackend]:
    master, slave = os.openpty()
    tty.setraw(slave)
    link = tmp_path / "gripper"
    link.symlink_to(os.ttyname(slave))
    config = load_config(ROOT / "deploy" / "gripper-serial.toml")
    backend = SerialBackend(replace(config.backend, port=str(link)), clock=VirtualClock())
    backend.open()
    try:
        yield backend
    finally:
        backend.close()
        link.unlink()
        os.close(master)
        os.close(slave)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    chunks=st.lists(st.binary(max_size=300) | st.sampled_from([b"\x00", b"\x00\x00", b"\x01"]), max_size=30)
)
def test_no_bytes_make_the_serial_backend_raise(serial_backend: SerialBackend, chunks: list[bytes]) -> None:
    for chunk in chunks:
        serial_backend._ingest(chunk)  # what the reader thread does with each chunk it reads
        reading = serial_backend.read()
        for value, spec in zip(reading.values, serial_backend.spec.sensors, strict=True):
            assert math.isnan(value) or spec.lo <= value <= spec.hi
    assert serial_backend._decoder.pending_bytes <= 256
