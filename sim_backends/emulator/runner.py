"""``hil emulate``: a simulated rig in real time behind the real wire, speaking its ICD like firmware.

Transports (``--transport``):

* ``can:slcan:pty`` -- a pseudo-terminal that plays a USB-CAN adapter (slcan) with the beam behind it;
  the host uses python-can's ``slcan`` interface on the printed path (or ``--link``).
* ``can:INTERFACE:CHANNEL`` -- any python-can bus (``can:socketcan:can0``,
  ``can:udp_multicast:239.74.163.2``).
* ``serial:pty`` -- a pseudo-terminal speaking the gripper's serial ICD; ``serial:PATH`` a real port.

The emulator prints one line ``hil emulate: <rig> on <transport> at <path>`` once it is sending, and
on exit (duration over, SIGTERM or SIGINT) writes ``--summary`` with what the firmware saw: frames
sent, commands accepted and rejected, watchdog trips, state changes, and for each ``silence`` fault
how soon the host answered with the safe command and how soon it resumed.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hil.common.errors import BackendError, ConfigError
from hil.config import HilConfig
from hil.core.backend import Fault
from hil.core.clock import MonotonicClock
from sim_backends.emulator.firmware import EmulatorFault, Firmware
from sim_backends.emulator.links import BeamCanLink, DevicePort, GripperSerialLink, Link, PtyPort

DEFAULT_DBC = Path(__file__).resolve().parents[2] / "deploy" / "beam.dbc"


@dataclass(frozen=True)
class Transport:
    """A parsed ``--transport``: ``kind`` can or serial; ``interface`` (can only); ``channel``."""

    kind: str
    interface: str
    channel: str

    @classmethod
    def parse(cls, text: str) -> Transport:
        """Parse ``can:INTERFACE:CHANNEL`` or ``serial:PATH|pty``.

        Raises:
            ValueError: for any other form.
        """
        kind, _, rest = text.partition(":")
        if kind == "can":
            interface, sep, channel = rest.partition(":")
            if not (interface and sep and channel):
                raise ValueError(f"--transport {text!r}: expected can:INTERFACE:CHANNEL (can:slcan:pty)")
            return cls("can", interface, channel)
        if kind == "serial" and rest:
            return cls("serial", "", rest)
        raise ValueError(f"--transport {text!r}: expected can:INTERFACE:CHANNEL, serial:PATH or serial:pty")


def _bus_option(value: str) -> Any:
    low = value.lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(value)
        except ValueError:
            pass
    return value


class Emulator:
    """One emulated rig on one transport (see the module docstring).

    Raises:
        ConfigError: if the config's backend is not a simulated rig, or the rig does not fit the transport.
        BackendError: if the transport cannot be opened.
    """

    def __init__(
        self,
        config: HilConfig,
        transport: Transport,
        *,
        faults: tuple[EmulatorFault, ...] = (),
        seed: int = 0,
        link: Path | None = None,
        bus_options: dict[str, str] | None = None,
        dbc: Path = DEFAULT_DBC,
        config_path: str = "<config>",
        echo: bool = False,
    ) -> None:
        from sim_backends import create_analytic

        if config.backend.kind != "sim":
            raise ConfigError(
                config_path, "backend.kind", "hil emulate runs a simulated rig: give it a sim config"
            )
        rig = config.rig.kind
        if (rig == "beam") != (transport.kind == "can"):
            want = "can:..." if rig == "beam" else "serial:..."
            raise ConfigError(config_path, "rig.kind", f"the {rig} rig speaks {want}, not {transport.kind}")
        self.clock = MonotonicClock()
        sim = create_analytic(config.backend, clock=self.clock, seed=seed)
        for f in config.backend.faults:  # the sim config's own sensor faults play behind the wire too
            sim.inject(Fault(f.kind, f.sensor, f.start_s, f.duration_s, f.magnitude))  # type: ignore[arg-type]
        self.firmware = Firmware(sim, faults, rng=np.random.default_rng(seed + 1))
        self.transport = transport
        self.path = ""
        self._closers: list[Any] = []
        self.link: Link = self._make_link(transport, link, bus_options or {}, dbc)
        self.link.echo = echo
        self._unplugs = [f for f in faults if f.kind == "unplug"]
        if self._unplugs and not (transport.kind == "serial" and transport.channel == "pty"):
            raise ValueError(
                "fault unplug: only on serial:pty (a real port cannot be pulled out by software)"
            )

    def _make_link(self, t: Transport, link: Path | None, options: dict[str, str], dbc: Path) -> Link:
        if t.kind == "serial":
            port = PtyPort(link) if t.channel == "pty" else self._device(t.channel)
            self.path = port.path
            return GripperSerialLink(self.firmware, self.clock, port)
        from drivers.can.codec import CanFrameCodec

        codec = CanFrameCodec.from_file(dbc)
        if t.interface == "slcan" and t.channel == "pty":
            from sim_backends.emulator.slcan_device import SlcanPtyDevice

            device = SlcanPtyDevice(link)
            self._closers.append(device.close)
            self.path = device.path
            return BeamCanLink(self.firmware, self.clock, device, codec)
        import can

        kwargs = {k: _bus_option(v) for k, v in options.items()}
        kwargs.setdefault("bitrate", 500_000)
        try:
            bus = can.Bus(interface=t.interface, channel=t.channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BackendError(f"emulator: cannot open CAN {t.interface}:{t.channel}: {exc}") from exc
        self._closers.append(bus.shutdown)
        self.path = t.channel
        return BeamCanLink(self.firmware, self.clock, bus, codec)

    @staticmethod
    def _device(path: str) -> DevicePort:
        try:
            return DevicePort(path)
        except Exception as exc:  # pyserial raises SerialException (an OSError subclass) or ValueError
            raise BackendError(f"emulator: cannot open serial port {path}: {exc}") from exc

    def run(
        self, *, duration_s: float | None, stop: threading.Event, announce: TextIO | None
    ) -> dict[str, Any]:
        """Run until ``duration_s`` has passed or ``stop`` is set; returns the summary."""
        fw, link, clock = self.firmware, self.link, self.clock
        start = clock.now()
        fw.start(start)
        link.start()
        if announce is not None:
            rig = "beam" if self.transport.kind == "can" else "gripper"
            print(f"hil emulate: {rig} on {self.transport_text()} at {self.path}", file=announce, flush=True)
        period = link.sensor_period_s
        beats_every = max(1, round(link.heartbeat_period_s / period))
        unplugged = False
        k = 0
        late_ticks = 0
        try:
            while not stop.is_set():
                deadline = start + k * period
                wait = deadline - clock.now()
                if wait > 0 and stop.wait(wait):
                    break
                now = clock.now()
                if now - deadline > period:
                    late_ticks += 1
                if duration_s is not None and now - start >= duration_s:
                    break
                fw.poll(now)
                if self._unplugs:
                    unplug = fw.unplugged(now)
                    if unplug and not unplugged:
                        link.port.unplug()  # type: ignore[attr-defined]
                    elif unplugged and not unplug:
                        link.port.replug()  # type: ignore[attr-defined]
                    unplugged = unplug
                if not fw.silent(now):
                    if not link.echo:
                        link.send_sensors(now)
                    if k % beats_every == 0:
                        link.send_heartbeat(now)
                k += 1
        finally:
            link.close()
            for close in self._closers:
                close()
            fw.stop()
        summary = fw.summary()
        summary.update(
            transport=self.transport_text(),
            path=self.path,
            ran_s=round(clock.now() - start, 3),
            late_ticks=late_ticks,
            link=link.stats(),
        )
        return summary

    def transport_text(self) -> str:
        t = self.transport
        return f"can:{t.interface}:{t.channel}" if t.kind == "can" else f"serial:{t.channel}"
