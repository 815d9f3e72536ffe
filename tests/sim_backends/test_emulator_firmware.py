"""The emulated firmware on virtual time (watchdog, states, fault windows) and the slcan adapter on a pty."""

from __future__ import annotations

import math
import time
from pathlib import Path

import can
import pytest

from hil.config import load_config
from hil.core.clock import VirtualClock
from sim_backends import create_analytic
from sim_backends.emulator.firmware import FAULT, READY, RUNNING, EmulatorFault, Firmware
from sim_backends.emulator.slcan_device import SlcanPtyDevice

ROOT = Path(__file__).resolve().parents[2]


def firmware(*faults: EmulatorFault) -> tuple[Firmware, VirtualClock]:
    clock = VirtualClock()
    sim = create_analytic(load_config(ROOT / "deploy" / "beam-sim.toml").backend, clock=clock, seed=0)
    fw = Firmware(sim, faults)
    fw.start(clock.now())
    return fw, clock


def test_watchdog_zeroes_the_motor_200_ms_after_the_last_valid_command() -> None:
    fw, clock = firmware()
    fw.on_command(3.0, True, clock.now())
    assert fw.state == RUNNING
    clock.advance(0.19)
    fw.poll(clock.now())
    assert fw.state == RUNNING and fw.sim.truth["motor_voltage_V"] == 3.0
    clock.advance(0.02)
    fw.poll(clock.now())
    assert fw.state == FAULT and fw.fault_code == 1
    assert fw.sim.truth["motor_voltage_V"] == 0.0
    assert fw.stats.watchdog_trips == 1
    fw.on_command(0.0, False, clock.now())  # a valid command clears the fault
    assert fw.state == READY and fw.fault_code == 0
    fw.on_command(1.0, True, clock.now())
    assert fw.state == RUNNING


def test_watchdog_is_armed_by_the_first_command_only() -> None:
    fw, clock = firmware()
    clock.advance(10.0)
    fw.poll(clock.now())
    assert fw.state == READY and fw.stats.watchdog_trips == 0


def test_disabled_commands_keep_the_motor_off() -> None:
    fw, clock = firmware()
    fw.on_command(5.0, False, clock.now())
    assert fw.state == READY and fw.sim.truth["motor_voltage_V"] == 0.0


def test_fault_windows_count_from_the_first_command_and_time_the_host() -> None:
    fw, clock = firmware(EmulatorFault.parse("silence:start=1,duration=0.5"))
    clock.advance(5.0)
    assert not fw.silent(clock.now())  # no host yet: the fault clock has not started
    fw.on_command(1.0, True, clock.now())
    clock.advance(1.1)
    assert fw.silent(clock.now())
    clock.advance(0.08)
    fw.on_command(0.0, False, clock.now())  # the host noticed: safe command 0.18 s into the silence
    clock.advance(0.5)
    assert not fw.silent(clock.now())
    fw.on_command(1.0, True, clock.now())
    (record,) = fw.silences
    assert record.safe_after_s == pytest.approx(0.18)
    assert record.resumed_after_s == pytest.approx(0.18)


def test_probabilistic_faults_pick_their_fate() -> None:
    fw, clock = firmware(
        EmulatorFault.parse("frame_loss:p=1"), EmulatorFault.parse("corrupt_crc:start=0,p=1")
    )
    assert fw.frame_fate(clock.now()) == "send"  # before any host
    fw.on_command(0.0, False, clock.now())
    assert fw.frame_fate(clock.now()) == "lose"


@pytest.mark.parametrize(
    "text, problem",
    [
        ("melt", "unknown emulator fault"),
        ("silence:begin=1", "expected key=value"),
        ("frame_loss:p=2", "p must be in [0, 1]"),
        ("stuck", "needs sensor"),
        ("silence:start=x", "could not convert"),
    ],
)
def test_fault_parse_errors_say_what_is_wrong(text: str, problem: str) -> None:
    with pytest.raises(ValueError, match=problem.replace("[", r"\[").replace("]", r"\]")):
        EmulatorFault.parse(text)


def test_stuck_sensor_holds_its_value_while_active() -> None:
    fw, clock = firmware(EmulatorFault.parse("stuck:sensor=ball_position_m,start=0,duration=1"))
    fw.on_command(10.0, True, clock.now())  # tilt hard: the ball rolls
    held = fw.sample(clock.now()).values[0]
    clock.advance(0.5)
    assert fw.sample(clock.now()).values[0] == held
    clock.advance(0.6)
    assert fw.sample(clock.now()).values[0] != held
    assert math.isfinite(held)


def _pump(device: SlcanPtyDevice, until: float) -> can.Message | None:
    while time.monotonic() < until:
        msg = device.recv(0.05)
        if msg is not None:
            return msg
    return None


def test_slcan_pty_device_talks_to_python_can_slcan(tmp_path: Path) -> None:
    device = SlcanPtyDevice(tmp_path / "slcan")
    bus = can.Bus(interface="slcan", channel=str(tmp_path / "slcan"), bitrate=500_000, sleep_after_open=0)
    try:
        deadline = time.monotonic() + 5.0
        while not device.channel_open and time.monotonic() < deadline:
            device.recv(0.05)  # answers the host's C / S6 / O
        assert device.channel_open
        bus.send(can.Message(arbitration_id=0x210, data=bytes(range(8)), is_extended_id=False))
        got = _pump(device, time.monotonic() + 5.0)
        assert got is not None and got.arbitration_id == 0x210 and bytes(got.data) == bytes(range(8))
        assert device.send(can.Message(arbitration_id=0x110, data=b"\x01\x02\xff", is_extended_id=False))
        back = bus.recv(5.0)
        assert back is not None and back.arbitration_id == 0x110 and bytes(back.data) == b"\x01\x02\xff"
    finally:
        bus.shutdown()
        device.close()
    assert not (tmp_path / "slcan").exists()


def test_slcan_pty_device_rejects_garbage_and_keeps_going(tmp_path: Path) -> None:
    import os

    device = SlcanPtyDevice()
    fd = os.open(device.path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, b"O\r" + b"x" * 100 + b"\rt2102zz\rt21020102\r")
        frames = []
        deadline = time.monotonic() + 5.0
        while len(frames) < 1 and time.monotonic() < deadline:
            msg = device.recv(0.05)
            if msg is not None:
                frames.append(msg)
        assert [bytes(m.data) for m in frames] == [b"\x01\x02"]
        assert device.bad_lines >= 2
    finally:
        os.close(fd)
        device.close()
