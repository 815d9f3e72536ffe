"""The control mode follows the rig's link: active -> fault (safe command) -> active, in lockstep.

The backend is the analytic beam behind a wrapper that plays a link going down for a while, as a
driver reports it (``link_down`` and ``stale`` in ``Reading.faults``, the last values ageing), the
way ``drivers/can`` does when its bus fails.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config import load_config
from hil.core.backend import Command, Reading, SimulatedBackend
from hil.core.clock import VirtualClock
from hil.core.rig import build_rig
from hil.core.safety import HALTING_FAULTS
from hil.core.session import RunOptions, Session

BEAM_SIM = Path(__file__).resolve().parents[3] / "deploy" / "beam-sim.toml"


class LinkDownFor:
    """Wraps a simulated backend; between ``down_s`` and ``up_s`` the link is down: the reading is
    the last one received, ageing, with the driver's faults; commands do not reach the rig."""

    def __init__(self, inner: SimulatedBackend, clock: VirtualClock, down_s: float, up_s: float, fault: str):
        self.at: dict[float, Any] = {}  # rig time -> an action to run on the first read at or after it
        self.inner = inner
        self.clock = clock
        self.spec = inner.spec
        self.down_s, self.up_s, self.fault = down_s, up_s, fault
        self._last: Reading | None = None
        self.commands_lost = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _down(self) -> bool:
        return self.down_s <= self.clock.now() < self.up_s

    def read(self) -> Reading:
        for when in [w for w in self.at if w <= self.clock.now()]:
            self.at.pop(when)()
        if self._down() and self._last is not None:
            age = self.clock.now() - self._last.t
            return self._last._replace(frame_age_s=age, faults=frozenset({self.fault, "stale"}))
        self._last = self.inner.read()
        return self._last

    def write(self, command: Command) -> None:
        if self._down():
            self.commands_lost += 1
            self.inner.write(Command(np.zeros(1), enable=False))  # the rig's watchdog stops the motor
            return
        self.inner.write(command)


def auto_resume(config: Any) -> Any:
    return replace(config, lifecycle=replace(config.lifecycle, resume_after_fault="auto"))


@pytest.mark.parametrize("fault", ["link_down", "heartbeat_lost", "rig_fault"])
def test_link_trouble_sends_safe_command_and_control_resumes(fault: str) -> None:
    """``resume_after_fault = "auto"``: control resumes by itself once the link is back."""
    assert fault in HALTING_FAULTS
    clock = VirtualClock()
    config = auto_resume(load_config(BEAM_SIM))
    rig = build_rig(config, clock=clock, seed=2)
    rig.backend = LinkDownFor(rig.backend, clock, down_s=15.0, up_s=16.5, fault=fault)  # type: ignore[assignment]
    session = Session(rig, clock, RunOptions(seed=2, lockstep=True, resume=False, checkpoints=False,
                                             max_ticks=800, record_trace=True))  # fmt: skip
    summary = session.run()
    changes = summary["control_mode"]["changes"]
    assert [c["mode"] for c in changes] == ["active", "fault", "active"], changes
    start, down, up = changes
    assert start["tick"] == 0 and start["previous"] == "inactive"
    assert down["tick"] == 300 and fault in down["faults"] and down["trips"] == ["rig"]
    assert up["tick"] == 330  # 1.5 s at 50 ms
    assert summary["control_mode"]["ticks"] == {"active": 770, "fault": 30}
    command = np.array(session.trace_column("command_V"))  # one row per tick
    assert np.all(command[300:330] == 0.0)
    assert np.any(command[:300] != 0.0) and np.any(command[330:] != 0.0)  # the learner drives again
    assert summary["safety"]["by_kind"]["rig"] == 30
    assert all(math.isfinite(v) for v in command)


def test_a_sim_fault_that_is_not_a_link_fault_does_not_stop_control() -> None:
    """A simulated sensor offset is the learner's problem, not a reason to stop."""
    config = load_config(BEAM_SIM)
    from hil.config import FaultConfig

    backend = replace(config.backend, faults=(FaultConfig("offset", "ball_position_m", 1.0, 2.0, 0.01),))
    clock = VirtualClock()
    rig = build_rig(replace(config, backend=backend), clock=clock, seed=1)
    summary = Session(rig, clock, RunOptions(seed=1, lockstep=True, resume=False, checkpoints=False,
                                             max_ticks=200)).run()  # fmt: skip
    assert summary["control_mode"]["ticks"] == {"active": 200}
    assert [c["mode"] for c in summary["control_mode"]["changes"]] == ["active"]


def test_a_fault_stays_latched_until_an_explicit_clear() -> None:
    """The default lifecycle: fault -> active only after a clear, even once the link is back."""
    clock = VirtualClock()
    config = load_config(BEAM_SIM)
    assert config.lifecycle.resume_after_fault == "clear"
    rig = build_rig(config, clock=clock, seed=2)
    wrapper = LinkDownFor(rig.backend, clock, down_s=15.0, up_s=16.5, fault="link_down")
    rig.backend = wrapper  # type: ignore[assignment]
    session = Session(rig, clock, RunOptions(seed=2, lockstep=True, resume=False, checkpoints=False,
                                             max_ticks=600, record_trace=True))  # fmt: skip
    results: list[Any] = []
    wrapper.at[20.0] = lambda: results.append(session.inbox.submit("clear", source="test"))
    summary = session.run()
    changes = summary["control_mode"]["changes"]
    assert [(c["mode"], c["tick"]) for c in changes] == [("active", 0), ("fault", 300), ("active", 401)]
    command = np.array(session.trace_column("command_V"))
    # The link came back at tick 330: still latched. The clear was sent during tick 400 (from the
    # backend's read) and applied at the start of the next tick.
    assert np.all(command[300:401] == 0.0)
    assert np.any(command[401:] != 0.0)
    (clear,) = results
    assert clear.result["ok"] is True and clear.result["tick"] == 401 and clear.result["was_latched"] is True
