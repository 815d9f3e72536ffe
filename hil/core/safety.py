"""The safety supervisor: the last word before the wire.

Given the command the controller asks for and the state it was computed from, it returns the
command that may be written, and the trips that shaped it. In order of precedence:

1. latched e-stop (needs an explicit :meth:`SafetySupervisor.clear`)  -> safe command
2. non-finite request (NaN/inf from a learner)                        -> safe command
3. the rig or its link reports trouble (``Reading.faults`` holds one of  -> safe command
   ``HALTING_FAULTS``: link down, heartbeat lost, the rig's own fault or
   e-stop state, stale data as the driver judges it)
   stale sensor data (frame older than ``stale_after_s``)              -> safe command
4. missing or implausible sensor data for ``implausible_trip_ticks``   -> safe command
   consecutive ticks, or a non-finite state estimate
5. clamp to +-``voltage_limit_V``
6. slew-rate limit against the last command written
7. no push further into a beam bumper the beam is resting on (0 V)

The safe command (0 V, amplifier disabled) and the bumper cut-off are always allowed immediately:
removing power never needs a ramp. Each trip is counted by kind. Apart from the e-stop latch, the
implausible-data counter and the last command (for the slew limit), the supervisor is a pure
function of its inputs, so it is tested without a rig.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import NamedTuple

import numpy as np

from hil.config import GripperSafetyConfig, SafetyConfig
from hil.core.filters import State

TRIP_KINDS = (
    "estop",
    "nonfinite_action",
    "rig",
    "stale",
    "implausible",
    "nonfinite_state",
    "clamp",
    "bumper",
    "force_limit",
    "slew",
)


HALTING_FAULTS = frozenset({"link_down", "heartbeat_lost", "rig_fault", "rig_estop", "stale", "sensor_fault"})
"""Faults a backend reports (``Reading.faults``) that stop control: a driver says ``stale`` by its
own, tighter threshold (a CAN rig's 10 ms frames are stale after 100 ms, within two 50 ms ticks);
``sensor_fault`` is the rig's own status bit saying its readings are not to be trusted."""


class Decision(NamedTuple):
    """The supervisor's verdict for one tick (immutable).

    Attributes:
        command_V: the voltage that may be written, V.
        enable: False when the safe command (amplifier off) is to be written.
        trips: kinds of the trips that shaped this command, in precedence order.
    """

    command_V: float
    enable: bool
    trips: tuple[str, ...] = ()

    @property
    def safe(self) -> bool:
        """True when this is the safe command."""
        return not self.enable


SAFE = Decision(0.0, False)


class SafetySupervisor:
    """Limits for the beam rig.

    Args:
        config: the limits and the rig geometry they refer to (``bumper_deg``): what the rig's
            integrator measured, never a simulator's physics.
        period_s: loop period, s (the slew limit per tick is ``slew_V_per_s * period_s``).
    """

    def __init__(self, config: SafetyConfig, period_s: float) -> None:
        self.config = config
        self.period_s = period_s
        self._lo = -config.voltage_limit_V
        self._hi = config.voltage_limit_V
        self._max_step = config.slew_V_per_s * period_s
        self._bumper = math.radians(config.bumper_deg - config.bumper_margin_deg)
        self._angle_ok = math.radians(config.angle_plausible_deg)
        self._position_ok = config.position_plausible_m
        self._last = 0.0
        self._bad_ticks = 0
        self._estop_reason: str | None = None
        self.trips: Counter[str] = Counter()

    # -- e-stop ----------------------------------------------------------------------------------
    @property
    def estopped(self) -> bool:
        """True while the e-stop is latched."""
        return self._estop_reason is not None

    @property
    def estop_reason(self) -> str | None:
        return self._estop_reason

    def estop(self, reason: str = "operator") -> None:
        """Latch the e-stop: only the safe command until :meth:`clear`."""
        if self._estop_reason is None:
            self._estop_reason = reason

    def clear(self) -> bool:
        """Release a latched e-stop. Returns True if one was latched."""
        was = self._estop_reason is not None
        self._estop_reason = None
        return was

    # -- the check -------------------------------------------------------------------------------
    def check(self, request_V: float, state: State) -> Decision:
        """The command that may be written for ``request_V`` given ``state``."""
        # Count missing/implausible readings on every tick, whatever else trips first: a NaN action
        # or an e-stop tick inside a dropout must not delay the implausible trip by a tick.
        implausible = self._implausible(state)
        self._bad_ticks = self._bad_ticks + 1 if implausible else 0
        if self._estop_reason is not None:
            return self._safe("estop")
        if not math.isfinite(request_V):
            return self._safe("nonfinite_action")
        reading = state.reading
        if reading.faults and not HALTING_FAULTS.isdisjoint(reading.faults):
            return self._safe("rig")
        if not reading.frame_age_s <= self.config.stale_after_s:  # NaN age: unknown, so stale
            return self._safe("stale")
        if implausible and self._bad_ticks >= self.config.implausible_trip_ticks:
            return self._safe("implausible")
        x = state.x
        if not self._finite_state(x):
            return self._safe("nonfinite_state")

        trips: list[str] = []
        u = request_V
        if u > self._hi:
            u = self._hi
            trips.append("clamp")
        elif u < self._lo:
            u = self._lo
            trips.append("clamp")
        step = u - self._last
        if step > self._max_step:
            u = self._last + self._max_step
            trips.append("slew")
        elif step < -self._max_step:
            u = self._last - self._max_step
            trips.append("slew")
        # The envelope rule comes after the slew limit: cutting a push to 0 V is always allowed,
        # like the safe command.
        envelope_trip = self._envelope(u, x)
        if envelope_trip:
            u = 0.0
            trips.append(envelope_trip)
        self._last = u
        if trips:
            self.trips.update(trips)
            return Decision(u, True, tuple(trips))
        return Decision(u, True)

    def _finite_state(self, x: np.ndarray) -> bool:
        return math.isfinite(x[2]) and math.isfinite(x[0])

    def _envelope(self, u: float, x: np.ndarray) -> str:
        """The trip kind if ``u`` would push the rig out of its envelope, else ""."""
        angle = x[2]
        if (angle >= self._bumper and u > 0.0) or (angle <= -self._bumper and u < 0.0):
            return "bumper"  # the beam rests on a bumper: never drive the motor into a stall
        return ""

    def _implausible(self, state: State) -> bool:
        values = state.reading.values
        pos, ang = values[0], values[1]
        # NaN compares False, so "not (|v| <= limit)" catches missing values too.
        return not (abs(pos) <= self._position_ok and abs(ang) <= self._angle_ok)

    def _safe(self, kind: str) -> Decision:
        self.trips[kind] += 1
        self._last = 0.0
        return Decision(0.0, False, (kind,))

    def note_written(self, command_V: float) -> None:
        """Tell the supervisor what was actually written outside :meth:`check`: the reference of
        the next slew step (clamped to the limit, so nothing beyond it can leak through)."""
        self._last = min(max(command_V, self._lo), self._hi) if math.isfinite(command_V) else 0.0


class GripperSafetySupervisor(SafetySupervisor):
    """Limits of the two-finger gripper: -1.5 .. +5 V, slew, and no closing at the force limit.

    State and readings are [slip mm/s, force mN, ...] (see ``sim_backends.gripper``).
    """

    def __init__(self, config: GripperSafetyConfig, period_s: float) -> None:
        self.config = config  # type: ignore[assignment]
        self.period_s = period_s
        self._lo = config.voltage_min_V
        self._hi = config.voltage_max_V
        self._max_step = config.slew_V_per_s * period_s
        self._force_limit = config.force_limit_mN
        self._last = 0.0
        self._bad_ticks = 0
        self._estop_reason = None
        self.trips = Counter()

    def _finite_state(self, x: np.ndarray) -> bool:
        return math.isfinite(x[0]) and math.isfinite(x[1])

    def _envelope(self, u: float, x: np.ndarray) -> str:
        return "force_limit" if u > 0.0 and x[1] >= self._force_limit else ""

    def _implausible(self, state: State) -> bool:
        values = state.reading.values
        slip, force = values[0], values[1]
        # The sensors clip to 0..80 mm/s and 0..2500 mN; anything else (or NaN) is not a reading.
        return not (-0.5 <= slip <= 80.5 and -5.0 <= force <= 2505.0)
