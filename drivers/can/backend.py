"""A rig on a CAN bus, through python-can and a DBC, behind hil's backend contract.

Threads (none of them is the loop's):

* the ``can.Notifier`` receiver thread: ``bus.recv`` -> :class:`~drivers.can.codec.CanFrameCodec`
  -> a latest-value cache stamped with ``clock.now()``. ``read()`` only looks at that cache, so the
  loop never waits for the bus.
* a supervisor thread ("can-reopen"): idle until the receiver reports a python-can error through
  ``Listener.on_error``; then it shuts the broken bus down and reopens it with exponential back-off
  (``config.reopen_backoff_s``) until it works again or ``close()`` is called.

Back-off delays are real-time waits of the supervisor thread (``threading.Event.wait``): a bus comes
back in wall-clock time whatever clock the loop runs on. Everything the loop sees (frame ages,
staleness, heartbeat timeouts) is measured on the injected clock.

Why one module of ~700 lines: :class:`CanBackend`'s receiver, supervisor and loop-facing methods
share one cache, one lock and one bus handle; the frame encoding is :mod:`drivers.can.codec`.
"""

from __future__ import annotations

import copy
import errno
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.can.codec import CanFrameCodec, DecodedFrame
from hil.common.errors import BackendError
from hil.config.drivers import CanBackendConfig
from hil.core.backend import Backend, BackendSpec, ChannelSpec, Command, Reading
from hil.core.clock import Clock

log = logging.getLogger(__name__)

RX_POLL_S = 0.05
"""``bus.recv`` timeout of the receiver thread, s: how long stopping it (close, reopen) may wait."""
SEND_TIMEOUT_S = 0.005
# Consecutive refused sends after which the link counts as down and the bus is reopened. A SocketCAN
# controller in bus-off refuses every send (ENETDOWN) while recv may just time out, so a receiver
# error alone would never notice it; one refused send (a momentarily full tx queue) is not trouble.
SEND_FAILURES_LINK_DOWN = 3
"""Longest a ``write`` waits for room in the interface's transmit buffer, s (a tenth of the beam's
50 ms tick); a full buffer (no ACK on the bus, bus-off) drops the frame instead of stalling the loop."""
NOTIFIER_STOP_TIMEOUT_S = 2.0
"""How long stopping a notifier waits for its receiver thread, s (it wakes every ``RX_POLL_S``)."""
SUPERVISOR_JOIN_TIMEOUT_S = 10.0
"""How long ``close`` waits for the supervisor, s (it may be inside a slow interface's open)."""
_PARK_S = 0.5
"""After reporting an error the receiver thread waits this long (s) for the supervisor to retire it,
instead of spinning on a broken bus (``can.Notifier`` keeps calling ``recv`` after a handled error)."""

BusFactory = Callable[..., can.BusABC]
"""Makes a bus from ``can.Bus`` keyword arguments (``interface``, ``channel``, ``bitrate``, options)."""

HEARTBEAT_FAULT_STATE = 3
HEARTBEAT_ESTOP_STATE = 4


def convert_bus_option(value: str) -> bool | int | float | str:
    """A ``bus_options`` string as the python type ``can.Bus`` expects.

    ``"true"`` / ``"false"`` (any case) -> bool, then int (``"0"``), then float (``"0.5"``),
    anything else stays a string.
    """
    text = value.strip()
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return value


def convert_bus_options(options: Mapping[str, str]) -> dict[str, Any]:
    """All of ``config.bus_options`` converted with :func:`convert_bus_option`."""
    return {key: convert_bus_option(value) for key, value in options.items()}


def backoff_delays(first_s: float, longest_s: float) -> Iterator[float]:
    """Reopen delays, s: ``first_s``, doubling, capped at ``longest_s``; endless."""
    delay = first_s
    while True:
        yield delay
        delay = min(delay * 2.0, longest_s)


@dataclass(frozen=True)
class _SensorBinding:
    message: str
    signal: str
    scale: float
    bit: int | None


@dataclass(frozen=True)
class _ActuatorBinding:
    signal: str
    scale: float
    lo: float
    hi: float
    safe: float


@dataclass(frozen=True)
class _FlagBinding:
    message: str
    signal: str
    bit: int
    fault: str


class _RxListener(can.Listener):
    """The notifier's listener for one opening of the bus (one *generation*)."""

    def __init__(self, backend: CanBackend, generation: int) -> None:
        self.backend = backend
        self.generation = generation
        self.retired = threading.Event()
        """Set when the supervisor or close() takes this generation down."""
        self.failed = False

    def on_message_received(self, msg: can.Message) -> None:
        self.backend._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self.backend._on_rx_error(self, exc)

    def stop(self) -> None:
        # Notifier.stop() calls this; the backend owns the lifecycle, nothing to flush here.
        pass


def device_absent(exc: BaseException) -> bool:
    """True if opening failed because the device is not there (an unplugged adapter, an interface
    not yet created), as opposed to a missing driver, an unknown interface or bad options."""
    if getattr(exc, "errno", None) in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        return True
    text = str(exc)
    return "No such device" in text or "No such file or directory" in text


class CanBackend(Backend):
    """A rig on a CAN bus (``[backend] kind = "can"``), e.g. the beam of the CAN ICD of docs/icd.md.

    Sensors, actuators, fault flags and the heartbeat are mapped onto DBC signals by the config
    (:class:`~hil.config.drivers.CanBackendConfig`). After a successful :meth:`open`, :meth:`read`
    and :meth:`write` never raise for transport trouble: a failed bus is reported as ``link_down``
    and reopened in the background.
    """

    def __init__(
        self,
        config: CanBackendConfig,
        *,
        clock: Clock,
        seed: int = 0,
        recorder: can.Listener | None = None,
        bus_factory: BusFactory | None = None,
    ) -> None:
        """Load the DBC and check the config against it; does not touch the bus.

        Args:
            config: the ``[backend]`` section.
            clock: the loop's clock; receive times and ages are measured on it.
            seed: unused (a real rig has no randomness to seed); accepted for the factory signature.
            recorder: optional ``can.Listener`` (e.g. ``can.Logger("run.blf")``) that gets every
                received frame and a copy (``is_rx=False``) of every sent one; stopped by close().
            bus_factory: makes the bus from ``can.Bus`` keyword arguments; ``can.Bus`` unless a test
                substitutes a bus class of its own.

        Raises:
            BackendError: if the DBC cannot be loaded, or the config names a message or signal that
                is not in it (the message names the missing one and the DBC file).
        """
        del seed
        self.config = config
        self._clock = clock
        self._recorder = recorder
        self._bus_factory: BusFactory = bus_factory if bus_factory is not None else can.Bus
        self._dbc_path = str(config.dbc)
        self._codec = CanFrameCodec.from_file(
            config.dbc, counter_signal=config.counter_signal, crc_signal=config.crc_signal
        )
        self.spec = self._build_spec()

        # Latest accepted frame per message name: (receive time on the clock, frame).
        self._cache: dict[str, tuple[float, DecodedFrame]] = {}
        self._cache_lock = threading.Lock()
        self._recorder_lock = threading.Lock()
        self._recorder_stopped = False

        # Bus, notifier and listener change together, under _bus_lock, by open/close/supervisor only.
        self._bus_lock = threading.Lock()
        self._lifecycle_lock = threading.Lock()
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._listener: _RxListener | None = None
        self._generation = 0
        self._supervisor: threading.Thread | None = None
        self._closing = threading.Event()
        self._trouble = threading.Event()
        self._is_open = False
        self._link_up = False
        self._open_t = self._clock.now()
        self._last_bus_error_t: float | None = None
        self._last_error = ""

        self._frames_rx = 0
        self._frames_tx = 0
        self._tx_dropped = 0
        self._tx_errors = 0
        self._tx_nonfinite = 0
        self._reconnects = 0
        self._reopen_attempts = 0
        self._bus_errors = 0
        self._link_errors = 0
        self._send_failures = 0  # consecutive refused sends (SEND_FAILURES_LINK_DOWN)
        self._recorder_errors = 0
        self._rx_internal_errors = 0

    # ------------------------------------------------------------------ construction

    def _missing(self, where: str, problem: str) -> BackendError:
        return BackendError(f"{self._dbc_path}: backend.{where}: {problem}")

    def _check_signal(self, where: str, message: str, signal: str) -> Any:
        try:
            msg = self._codec.db.get_message_by_name(message)
        except KeyError:
            raise self._missing(where, f"no message {message!r} in the CAN database") from None
        try:
            return msg.get_signal_by_name(signal)
        except KeyError:
            raise self._missing(where, f"no signal {signal!r} in message {message!r}") from None

    def _build_spec(self) -> BackendSpec:
        cfg = self.config
        sensors: list[ChannelSpec] = []
        bindings: list[_SensorBinding] = []
        for i, s in enumerate(cfg.sensors):
            where = f"sensors[{i}] ({s.name})"
            dbc_signal = self._check_signal(where, s.message, s.signal)
            if s.bit is not None:
                if s.bit >= dbc_signal.length:
                    raise self._missing(where, f"bit {s.bit} beyond the {dbc_signal.length}-bit {s.signal!r}")
                lo, hi, unit = 0.0, 1.0, s.unit or "1"
            else:
                m, n = (v * s.scale for v in self._codec.signal_limits(s.message, s.signal))
                lo, hi, unit = min(m, n), max(m, n), s.unit or (dbc_signal.unit or "")
            lo = s.lo if math.isfinite(s.lo) else lo
            hi = s.hi if math.isfinite(s.hi) else hi
            sensors.append(ChannelSpec(s.name, unit, lo, hi))
            bindings.append(_SensorBinding(s.message, s.signal, s.scale, s.bit))
        self._sensors: tuple[_SensorBinding, ...] = tuple(bindings)
        # frame_age_s is the age of the oldest message that feeds a sensor.
        self._sensor_messages = tuple(dict.fromkeys(b.message for b in bindings))

        actuators: list[ChannelSpec] = []
        act_bindings: list[_ActuatorBinding] = []
        self._tx_message: str | None = None
        for i, a in enumerate(cfg.actuators):
            where = f"actuators[{i}] ({a.name})"
            dbc_signal = self._check_signal(where, a.message, a.signal)
            if a.scale == 0:
                raise self._missing(where, "scale must not be 0")
            p, q = (v / a.scale for v in self._codec.signal_limits(a.message, a.signal))
            lo = a.lo if math.isfinite(a.lo) else min(p, q)
            hi = a.hi if math.isfinite(a.hi) else max(p, q)
            actuators.append(ChannelSpec(a.name, a.unit or (dbc_signal.unit or ""), lo, hi, a.safe))
            act_bindings.append(_ActuatorBinding(a.signal, a.scale, lo, hi, a.safe))
            self._tx_message = a.message
        self._actuators = tuple(act_bindings)
        self._enable_signal: str | None = None
        if self._tx_message is not None and cfg.enable_signal is not None:
            self._check_signal("enable_signal", self._tx_message, cfg.enable_signal)
            self._enable_signal = cfg.enable_signal

        flags: list[_FlagBinding] = []
        for i, f in enumerate(cfg.flags):
            where = f"flags[{i}] ({f.fault})"
            dbc_signal = self._check_signal(where, f.message, f.signal)
            if f.bit >= dbc_signal.length:
                raise self._missing(where, f"bit {f.bit} beyond the {dbc_signal.length}-bit {f.signal!r}")
            flags.append(_FlagBinding(f.message, f.signal, f.bit, f.fault))
        self._flags = tuple(flags)

        hb = cfg.heartbeat
        if hb is not None:
            self._check_signal("heartbeat.state_signal", hb.message, hb.state_signal)
            self._check_signal("heartbeat.fault_code_signal", hb.message, hb.fault_code_signal)
        return BackendSpec(sensors=tuple(sensors), actuators=tuple(actuators))

    # ------------------------------------------------------------------ bus lifecycle

    @property
    def codec(self) -> CanFrameCodec:
        """The frame codec (its ``rejected`` counter is what ``stats()`` reports)."""
        return self._codec

    @property
    def link_up(self) -> bool:
        """True while a bus is open and its receiver has reported no error."""
        return self._link_up

    def _bus_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"interface": self.config.interface, "channel": self.config.channel}
        if self.config.bitrate is not None:
            kwargs["bitrate"] = self.config.bitrate
        kwargs.update(convert_bus_options(self.config.bus_options))
        return kwargs

    def _install(self, bus: can.BusABC) -> None:
        """Start receiving on ``bus`` (caller holds _bus_lock and tore the previous bus down)."""
        self._generation += 1
        listener = _RxListener(self, self._generation)
        # Link state first: an error the new receiver reports at once must not be overwritten.
        self._bus, self._listener, self._link_up = bus, listener, True
        self._send_failures = 0
        try:
            self._notifier = can.Notifier(bus, [listener], timeout=RX_POLL_S)
        except Exception:
            self._bus, self._listener, self._link_up = None, None, False
            raise

    def _teardown(self) -> None:
        """Stop the receiver and shut the bus down (caller holds _bus_lock); never raises."""
        listener, notifier, bus = self._listener, self._notifier, self._bus
        self._listener, self._notifier, self._bus = None, None, None
        self._link_up = False
        if listener is not None:
            listener.retired.set()  # releases a receiver parked in on_error
        if notifier is not None:
            try:
                notifier.stop(timeout=NOTIFIER_STOP_TIMEOUT_S)
            except Exception as exc:  # a failing stop must not keep the bus open
                log.warning("CAN %s: stopping the receiver failed: %s", self.config.channel, exc)
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as exc:  # the bus is broken already; we are discarding it
                log.debug("CAN %s: shutdown of the old bus failed: %s", self.config.channel, exc)

    def open(self) -> None:
        """Open the bus and start receiving (a no-op if already open).

        An interface that is not there yet (:func:`device_absent`) is not an error: the backend
        opens with its link down and reopens with back-off until the interface appears.

        Raises:
            BackendError: one line naming interface and channel if python-can cannot open the bus
                for any other reason (unknown interface, no AF_CAN in this kernel, bad options).
        """
        with self._lifecycle_lock:
            if self._is_open:
                return
            kwargs = self._bus_kwargs()
            bus: can.BusABC | None
            try:
                bus = self._bus_factory(**kwargs)
            except Exception as exc:  # python-can interfaces raise CanError, OSError, ImportError, ...
                if not device_absent(exc):
                    raise BackendError(
                        f"cannot open CAN bus interface={self.config.interface!r} "
                        f"channel={self.config.channel!r}: {type(exc).__name__}: {exc}"
                    ) from exc
                # The interface is not there yet (adapter unplugged, can0 not up): a link fault,
                # not a failure to start. The supervisor below opens it when it appears; until
                # then read() reports link_down and the loop sends the safe command (to nobody).
                bus = None
                self._last_error = f"open: {type(exc).__name__}: {exc}"
            self._closing.clear()
            self._trouble.clear()
            self._codec.reset_counters()
            self._open_t = self._clock.now()
            if bus is not None:
                with self._bus_lock:
                    try:
                        self._install(bus)
                    except Exception as exc:
                        bus.shutdown()
                        raise BackendError(
                            f"cannot receive on CAN bus channel={self.config.channel!r}: {exc}"
                        ) from exc
            else:
                self._trouble.set()  # the supervisor starts its reopen attempts at once
            self._is_open = True
            self._supervisor = threading.Thread(
                target=self._supervise, name=f"can-reopen {self.config.channel}", daemon=True
            )
            self._supervisor.start()

    def _supervise(self) -> None:
        first_s, longest_s = self.config.reopen_backoff_s
        while True:
            self._trouble.wait()
            if self._closing.is_set():
                return
            with self._bus_lock:
                self._teardown()
            # After the teardown: a late on_error of the retired receiver is ignored, not re-armed.
            self._trouble.clear()
            # The rig's counters carry on while we are away; the first frame back must be accepted.
            self._codec.reset_counters()
            for delay in backoff_delays(first_s, longest_s):
                if self._closing.wait(delay):
                    return
                self._reopen_attempts += 1
                try:
                    bus = self._bus_factory(**self._bus_kwargs())
                except Exception as exc:  # keep trying: the adapter may be re-plugged at any time
                    self._last_error = f"reopen: {type(exc).__name__}: {exc}"
                    log.info(
                        "CAN %s: reopen failed (%s), next try in <= %.3g s",
                        self.config.channel,
                        exc,
                        min(delay * 2, longest_s),
                    )
                    continue
                with self._bus_lock:
                    if self._closing.is_set():
                        bus.shutdown()
                        return
                    try:
                        self._install(bus)
                    except Exception as exc:
                        self._last_error = f"reopen: {type(exc).__name__}: {exc}"
                        bus.shutdown()
                        continue
                self._reconnects += 1
                log.warning("CAN %s: bus reopened (reconnect %d)", self.config.channel, self._reconnects)
                break

    def close(self) -> None:
        """Send the safe command, stop all threads, shut the bus and stop the recorder (idempotent)."""
        with self._lifecycle_lock:
            if self._is_open:
                self.safe()
                self._closing.set()
                self._trouble.set()  # wakes the supervisor so that it sees _closing
                if self._supervisor is not None:
                    self._supervisor.join(SUPERVISOR_JOIN_TIMEOUT_S)
                    if self._supervisor.is_alive():
                        log.error("CAN %s: reopen thread did not stop", self.config.channel)
                    self._supervisor = None
                with self._bus_lock:
                    self._teardown()
                self._is_open = False
            with self._recorder_lock:
                if self._recorder is not None and not self._recorder_stopped:
                    self._recorder_stopped = True
                    try:
                        self._recorder.stop()
                    except Exception as exc:  # a failing log file must not stop the shutdown
                        log.warning("CAN recorder stop failed: %s", exc)

    # ------------------------------------------------------------------ receiver thread

    def _record(self, msg: can.Message) -> None:
        with self._recorder_lock:
            if self._recorder is None or self._recorder_stopped:
                return
            try:
                self._recorder.on_message_received(msg)
            except Exception as exc:  # a full disk must not take the bus down
                self._recorder_errors += 1
                if self._recorder_errors == 1:
                    log.warning("CAN recorder failed: %s", exc)

    def _on_frame(self, msg: can.Message) -> None:
        # Runs in the notifier thread: anything raised here would come back as on_error and make the
        # backend reopen a healthy bus, so nothing may escape.
        try:
            now = self._clock.now()
            self._record(msg)
            # Counters last, so that whoever sees a count change also sees its effect.
            if msg.is_error_frame:
                self._last_bus_error_t = now
                self._bus_errors += 1
                return
            frame = self._codec.decode(msg)
            if frame is not None:
                with self._cache_lock:
                    self._cache[frame.name] = (now, frame)
            self._frames_rx += 1
        except Exception as exc:
            self._rx_internal_errors += 1
            log.exception("CAN %s: receive handler failed: %s", self.config.channel, exc)

    def _on_rx_error(self, listener: _RxListener, exc: Exception) -> None:
        if listener.retired.is_set() or listener.generation != self._generation:
            return  # an error of a bus already being replaced
        if not listener.failed:
            listener.failed = True
            self._link_up = False
            self._link_errors += 1
            self._last_error = f"{type(exc).__name__}: {exc}"
            log.warning("CAN %s: bus error, reopening: %s", self.config.channel, self._last_error)
            self._trouble.set()
        listener.retired.wait(_PARK_S)

    # ------------------------------------------------------------------ frames <-> channels

    @property
    def command_message(self) -> str | None:
        """The DBC message the actuators are sent in (None: the config maps no actuator)."""
        return self._tx_message

    def sensor_values(self, frames: Mapping[str, DecodedFrame]) -> np.ndarray:
        """Every sensor's value, in the order of ``spec.sensors`` and in its unit, from the latest
        accepted frame of each message (``frames``: message name -> frame); NaN for a sensor whose
        message is not in ``frames``. What :meth:`read` reports, also for a log read back offline."""
        values = np.full(len(self._sensors), math.nan)
        for i, b in enumerate(self._sensors):
            frame = frames.get(b.message)
            if frame is None:
                continue
            if b.bit is None:
                values[i] = frame.signals[b.signal] * b.scale
            else:
                values[i] = float((frame.raw[b.signal] >> b.bit) & 1)
        return values

    def command_values(self, frame: DecodedFrame) -> tuple[np.ndarray, bool]:
        """The actuator values (in ``spec.actuators`` order and units) and the enable that a frame of
        :attr:`command_message` carries: the inverse of :meth:`write`'s encoding (signal / scale).
        Without an enable signal the command counts as enabled.

        Raises:
            ValueError: if ``frame`` is not a frame of the command message.
        """
        if frame.name != self._tx_message:
            raise ValueError(f"{frame.name} is not the command message {self._tx_message}")
        values = np.array([frame.signals[a.signal] / a.scale for a in self._actuators], dtype=float)
        enable = self._enable_signal is None or frame.raw[self._enable_signal] != 0
        return values, enable

    # ------------------------------------------------------------------ loop thread

    def read(self) -> Reading:
        """The latest value of every sensor, at once (no bus I/O).

        ``values`` are NaN for a sensor never received; ``frame_age_s`` is ``clock.now()`` minus the
        receive time of the oldest message feeding the sensors (inf if one was never received);
        ``faults`` may hold ``stale``, ``link_down``, ``heartbeat_lost``, ``rig_fault``,
        ``rig_estop``, ``bus_error`` and the configured flag names. Never raises.
        """
        now = self._clock.now()
        with self._cache_lock:
            cache = dict(self._cache)
        values = self.sensor_values({name: entry[1] for name, entry in cache.items()})
        faults: set[str] = set()
        if self._sensor_messages:
            times = [cache[m][0] if m in cache else -math.inf for m in self._sensor_messages]
            age = max(0.0, now - min(times))
            if age > self.config.stale_after_s:
                faults.add("stale")
        else:
            age = 0.0
        if not self._link_up:
            faults.add("link_down")
        if self._last_bus_error_t is not None and now - self._last_bus_error_t <= self.config.stale_after_s:
            faults.add("bus_error")
        for f in self._flags:
            entry = cache.get(f.message)
            if entry is not None and (entry[1].raw[f.signal] >> f.bit) & 1:
                faults.add(f.fault)
        hb = self.config.heartbeat
        if hb is not None:
            entry = cache.get(hb.message)
            # Before the first heartbeat the rig gets timeout_s of grace from open().
            last_t = entry[0] if entry is not None else self._open_t
            if now - last_t > hb.timeout_s:
                faults.add("heartbeat_lost")
            if entry is not None:
                state = entry[1].raw[hb.state_signal]
                if state == HEARTBEAT_FAULT_STATE:
                    faults.add("rig_fault")
                elif state == HEARTBEAT_ESTOP_STATE:
                    faults.add("rig_estop")
        return Reading(t=now, values=values, frame_age_s=age, faults=frozenset(faults))

    def write(self, command: Command) -> None:
        """Encode ``command`` into the command message and send it; dropped (and counted) while the
        link is down or the interface refuses it.

        ``enable=False`` sends the safe values with the enable signal cleared. A NaN or infinite
        value also sends the safe command (counted as ``tx_nonfinite``): a bad number must not reach
        the motor, and the rig's 200 ms command watchdog must not be what stops it.

        Raises:
            ValueError: if ``command.values`` does not have one value per actuator.
        """
        if self._tx_message is None:
            return
        values = np.asarray(command.values, dtype=float).reshape(-1)
        if values.shape != (len(self._actuators),):
            raise ValueError(
                f"command has {values.size} values, the backend has {len(self._actuators)} actuators"
            )
        enable = bool(command.enable)
        if not np.all(np.isfinite(values)):
            self._tx_nonfinite += 1
            enable = False
        if not enable:
            values = np.array([a.safe for a in self._actuators], dtype=float)
        self._send_command(values, enable)

    def safe(self) -> None:
        """Send one command with every actuator at its safe value and enable cleared (idempotent)."""
        if self._tx_message is None:
            return
        self._send_command(np.array([a.safe for a in self._actuators], dtype=float), False)

    def _send_command(self, values: np.ndarray, enable: bool) -> None:
        assert self._tx_message is not None
        bus = self._bus
        if bus is None or not self._link_up:
            self._tx_dropped += 1
            return
        signals: dict[str, float] = {
            a.signal: min(max(float(v), a.lo), a.hi) * a.scale
            for a, v in zip(self._actuators, values, strict=True)
        }
        if self._enable_signal is not None:
            signals[self._enable_signal] = 1.0 if enable else 0.0
        msg = self._codec.encode(self._tx_message, signals)
        try:
            bus.send(msg, timeout=SEND_TIMEOUT_S)
        except Exception as exc:  # full tx buffer, bus-off, bus shut down by a reopen: drop, never raise
            self._tx_dropped += 1
            self._tx_errors += 1
            self._last_error = f"send: {type(exc).__name__}: {exc}"
            self._send_failures += 1
            if self._send_failures >= SEND_FAILURES_LINK_DOWN and self._link_up:
                self._link_up = False
                self._link_errors += 1
                log.warning(
                    "CAN %s: %d sends refused in a row (%s), reopening",
                    self.config.channel,
                    self._send_failures,
                    self._last_error,
                )
                self._trouble.set()
            return
        self._send_failures = 0
        self._frames_tx += 1
        if self._recorder is not None:
            sent = copy.copy(msg)
            sent.is_rx = False
            sent.channel = self.config.channel
            # Log time, not control logic: the interfaces stamp received frames with epoch time,
            # so a sent copy gets the same scale to interleave correctly in the log.
            sent.timestamp = time.time()
            self._record(sent)

    def stats(self) -> dict[str, int | float | str]:
        """Counters since construction.

        ``frames_rx`` counts every data frame received (accepted or not); ``rejected_other`` is
        length + malformed rejections; frames with ids not in the DBC (other nodes' traffic) are
        ``ignored_unknown_id``, not rejections. ``heartbeat_state`` is -1 before the first heartbeat.
        """
        rejected = self._codec.rejected
        hb_state = -1
        hb_fault_code = -1
        hb = self.config.heartbeat
        if hb is not None:
            with self._cache_lock:
                entry = self._cache.get(hb.message)
            if entry is not None:
                hb_state = entry[1].raw[hb.state_signal]
                hb_fault_code = entry[1].raw[hb.fault_code_signal]
        link = "up" if self._link_up else "down"
        if not self._is_open:
            link = "closed"
        return {
            "frames_rx": self._frames_rx,
            "frames_tx": self._frames_tx,
            "rejected_crc": rejected["crc"],
            "rejected_counter": rejected["counter"],
            "rejected_other": rejected["length"] + rejected["malformed"],
            "ignored_unknown_id": rejected["unknown_id"],
            "tx_dropped": self._tx_dropped,
            "tx_errors": self._tx_errors,
            "tx_nonfinite": self._tx_nonfinite,
            "reconnects": self._reconnects,
            "reopen_attempts": self._reopen_attempts,
            "bus_errors": self._bus_errors,
            "link_errors": self._link_errors,
            "recorder_errors": self._recorder_errors,
            "rx_internal_errors": self._rx_internal_errors,
            "heartbeat_state": hb_state,
            "rig_fault_code": hb_fault_code,
            "link": link,
            "last_error": self._last_error,
            "dbc": Path(self._dbc_path).name,
        }


def create_can_backend(
    config: CanBackendConfig, *, clock: Clock, seed: int = 0, recorder: can.Listener | None = None
) -> CanBackend:
    """The factory registered as ``"can"`` in :data:`hil.core.backend.BACKENDS`.

    Raises:
        BackendError: see :class:`CanBackend`.
    """
    return CanBackend(config, clock=clock, seed=seed, recorder=recorder)


__all__ = [
    "BusFactory",
    "CanBackend",
    "backoff_delays",
    "convert_bus_option",
    "convert_bus_options",
    "create_can_backend",
]
