"""Configuration of the real-hardware backends: CAN (``kind = "can"``) and serial (``kind = "serial"``).

A CAN rig is described by a DBC file and a mapping from DBC signals to the backend's sensors and
actuators, so a new rig needs a DBC and a config, not code (``docs/hardware.md``)::

    [backend]
    kind = "can"
    interface = "socketcan"      # any python-can interface: slcan, pcan, kvaser, vector, virtual, ...
    channel = "can0"
    dbc = "beam.dbc"             # relative to this config file

    [[backend.sensors]]
    name = "ball_position_m"
    message = "BEAM_SENSORS"
    signal = "ball_position"

The serial backend speaks the gripper ICD of ``docs/icd.md`` (COBS frames with CRC-16), whose fields
are fixed, so it only needs the port.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from hil.common.tick_fields import channel_name_problem
from hil.config.tomlconf import field_range


@dataclass(frozen=True)
class CanSensorSignal:
    """One backend sensor fed by a DBC signal.

    The value is the signal's physical value (after the DBC's factor and offset) times ``scale``;
    with ``bit`` set it is that bit of the signal's raw integer value (0 or 1), for status flags.
    """

    name: str
    """Backend sensor name (``ball_position_m``): what filters, tasks and telemetry see."""
    message: str
    """DBC message carrying the signal (``BEAM_SENSORS``)."""
    signal: str
    """DBC signal name (``ball_position``)."""
    unit: str = ""
    """SI unit of the sensor (defaults to the DBC signal's unit)."""
    scale: float = 1.0
    """Multiplies the DBC physical value (to convert units)."""
    bit: int | None = field(default=None, metadata=field_range(0, 63))
    """Read this bit of the raw signal instead of its value (a flag sensor, 0 or 1)."""
    lo: float = -math.inf
    """Lowest plausible value, sensor unit (defaults to the DBC signal's minimum)."""
    hi: float = math.inf
    """Highest plausible value, sensor unit (defaults to the DBC signal's maximum)."""


@dataclass(frozen=True)
class CanActuatorSignal:
    """One backend actuator written into a DBC signal of the command message."""

    name: str
    """Backend actuator name (``motor_voltage_V``)."""
    message: str
    """DBC message the command goes out in (``BEAM_COMMAND``); one frame per tick."""
    signal: str
    """DBC signal (``motor_voltage``)."""
    unit: str = ""
    scale: float = 1.0
    """The DBC physical value is the actuator value times this."""
    lo: float = -math.inf
    """Lowest value accepted, actuator unit (defaults to the DBC signal's minimum)."""
    hi: float = math.inf
    """Highest value accepted, actuator unit (defaults to the DBC signal's maximum)."""
    safe: float = 0.0
    """Value in the safe state, actuator unit."""


@dataclass(frozen=True)
class CanFaultFlag:
    """A status bit of a received message that the backend reports as a fault name."""

    message: str
    signal: str
    bit: int = field(metadata=field_range(0, 63))
    fault: str = "sensor_fault"
    """Name put into ``Reading.faults`` while the bit is set."""


@dataclass(frozen=True)
class CanHeartbeat:
    """The rig's heartbeat message (docs/icd.md ``RIG_HEARTBEAT``)."""

    message: str = "RIG_HEARTBEAT"
    state_signal: str = "state"
    fault_code_signal: str = "fault_code"
    timeout_s: float = field(default=0.35, metadata=field_range(0.0, 60.0, lo_open=True))
    """No heartbeat for this long (3.5 periods of 100 ms) is the fault ``heartbeat_lost``."""


@dataclass(frozen=True)
class CanBackendConfig:
    """``[backend]`` with ``kind = "can"``: a rig on a CAN bus, through python-can and a DBC."""

    kind: Literal["can"] = "can"
    interface: str = "socketcan"
    """python-can interface name, passed through (socketcan, slcan, pcan, kvaser, vector, virtual,
    udp_multicast, ...)."""
    channel: str = "can0"
    """python-can channel, passed through (``can0``, ``/dev/ttyACM0``, ``239.74.163.2``, ...)."""
    bitrate: int | None = field(default=500_000, metadata=field_range(1))
    """Bus bit rate, bit/s (docs/icd.md: 500 kbit/s); None leaves the interface's own setting."""
    bus_options: dict[str, str] = field(default_factory=dict)
    """Further keyword arguments for ``can.Bus``, as strings (``sleep_after_open = "0"``); numbers
    and booleans are converted (``"0"`` -> 0, ``"true"`` -> True)."""
    dbc: str = "beam.dbc"
    """The CAN database; a relative path is taken relative to the config file."""
    sensors: tuple[CanSensorSignal, ...] = ()
    actuators: tuple[CanActuatorSignal, ...] = ()
    enable_signal: str | None = "enable"
    """Signal of the command message that carries ``Command.enable`` (None: the message has none)."""
    counter_signal: str = "counter"
    """Rolling counter signal (uint4, +1 mod 16 per frame) in every message that has it."""
    crc_signal: str = "crc"
    """CRC-8/SAE-J1850 signal over bytes 0-6, in every message that has it."""
    flags: tuple[CanFaultFlag, ...] = ()
    heartbeat: CanHeartbeat | None = field(default_factory=CanHeartbeat)
    """The rig's heartbeat (None: the rig sends none)."""
    stale_after_s: float = field(default=0.1, metadata=field_range(0.0, 60.0, lo_open=True))
    """A sensor message older than this is reported in ``Reading.faults`` as ``stale``; the safety
    supervisor acts on ``frame_age_s`` with its own threshold."""
    reopen_backoff_s: tuple[float, float] = field(default=(0.1, 5.0), metadata=field_range(0.001, 3600.0))
    """After a bus error the bus is reopened after the first delay, doubling up to the second, s."""

    def validate(self) -> None:
        lo, hi = self.reopen_backoff_s
        if not lo <= hi:
            raise ValueError(
                ("reopen_backoff_s", f"must be (first, longest) with first <= longest, got {lo}, {hi}")
            )
        names = [s.name for s in self.sensors]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(("sensors", f"duplicate sensor names {sorted(dup)}"))
        for name in names:
            problem = channel_name_problem(name)  # each reading is a named field of the telemetry tick
            if problem is not None:
                raise ValueError(("sensors", f"sensor name {problem}"))
        messages = {a.message for a in self.actuators}
        if len(messages) > 1:
            raise ValueError(
                ("actuators", f"all actuators must be in one command message, got {sorted(messages)}")
            )


@dataclass(frozen=True)
class SerialBackendConfig:
    """``[backend]`` with ``kind = "serial"``: the gripper on a serial port (the gripper ICD, docs/icd.md)."""

    kind: Literal["serial"] = "serial"
    port: str = "/dev/ttyUSB0"
    """Serial device (or any pyserial URL); a udev symlink such as ``/dev/hil-gripper`` survives
    re-plugging (``docs/hardware.md``)."""
    baudrate: int = field(default=115_200, metadata=field_range(1))
    stale_after_s: float = field(default=0.025, metadata=field_range(0.0, 60.0, lo_open=True))
    """A SENSORS frame older than this (5 periods of 5 ms) is reported as ``stale``."""
    heartbeat_timeout_s: float = field(default=0.35, metadata=field_range(0.0, 60.0, lo_open=True))
    """No HEARTBEAT for this long is the fault ``heartbeat_lost``."""
    reconnect_backoff_s: tuple[float, float] = field(default=(0.05, 2.0), metadata=field_range(0.001, 3600.0))
    """After the port fails (unplugged), reopen after the first delay, doubling up to the second, s."""
    voltage_min_V: float = field(default=-1.5, metadata=field_range(-100.0, 0.0))
    voltage_max_V: float = field(default=5.0, metadata=field_range(0.0, 100.0))

    def validate(self) -> None:
        lo, hi = self.reconnect_backoff_s
        if not lo <= hi:
            raise ValueError(
                ("reconnect_backoff_s", f"must be (first, longest) with first <= longest, got {lo}, {hi}")
            )


__all__ = [
    "CanActuatorSignal",
    "CanBackendConfig",
    "CanFaultFlag",
    "CanHeartbeat",
    "CanSensorSignal",
    "SerialBackendConfig",
]
