"""What every pybullet rig shares: one physics client per backend, its life cycle, and the clock.

A subclass sets ``label`` (for messages), builds its world in ``reset`` (on ``self._cid``), keeps
the held actuator value in ``self._u`` (0 is the safe state) and implements ``advance``, ``write``
and ``_sample``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import pybullet as p

from hil.common.errors import BackendError
from hil.core.backend import Reading, SimulatedBackend

if TYPE_CHECKING:
    from hil.core.clock import Clock

STEP_EPS = 1e-6  # in steps: clock times a rounding error short of a step boundary still reach it


class BulletClientBackend(SimulatedBackend):
    """The pybullet client and the open/close/safe/read contract of a simulated rig."""

    label = "bullet rig"
    config: object
    _clock: Clock
    _cid: int = -1
    _opened: bool = False
    _u: float = 0.0
    _t: float = 0.0
    _h: float  # the pybullet step, s (set by the subclass)

    def open(self) -> None:
        """Start using the rig at the clock's current time (reconnects after ``close``).

        Raises:
            BackendError: if pybullet cannot connect.
        """
        if self._cid < 0:
            self._connect()
            self.reset()
        self._opened = True
        self._restart_clock()

    def close(self) -> None:
        """Put the actuator in its safe state and disconnect the pybullet client (idempotent)."""
        if self._opened:
            self.safe()
        self._opened = False
        if self._cid >= 0:
            if p.isConnected(physicsClientId=self._cid):
                p.disconnect(physicsClientId=self._cid)
            self._cid = -1

    def safe(self) -> None:
        """Zero the actuator (idempotent)."""
        if self._cid >= 0:
            self._sync()
        self._u = 0.0

    def read(self) -> Reading:
        """The sensors at the clock's time. Raises BackendError before ``open``."""
        if not self._opened:
            raise BackendError(f"{self.label}: read() before open()")
        self._sync()
        return self._sample()

    @property
    def physics_client_id(self) -> int:
        """The pybullet client of this rig (-1 once closed)."""
        return self._cid

    def _sample(self) -> Reading:
        raise NotImplementedError

    def _connect(self) -> None:
        try:
            cid = p.connect(p.GUI if getattr(self.config, "gui", False) else p.DIRECT)
        except p.error as exc:  # pybullet raises its own error type when a GUI cannot open
            raise BackendError(f"{self.label}: cannot connect to pybullet: {exc}") from exc
        if cid < 0:
            raise BackendError(f"{self.label}: cannot connect to pybullet")
        self._cid = cid

    def _restart_clock(self) -> None:
        self._t = self._clock.now()
        self._t0 = self._t  # the time of pybullet step 0
        self._steps = 0

    def _steps_due(self, dt_s: float) -> int:
        """Move the backend's time on by ``dt_s`` (s); the whole pybullet steps now due (0: none).

        Physics runs in whole steps of ``_h`` counted from ``_t0``, so any split of the same time
        into reads and writes gives the same trajectory.

        Raises:
            BackendError: once closed.
        """
        if dt_s <= 0:
            return 0
        if self._cid < 0:
            raise BackendError(f"{self.label}: advance() after close()")
        self._t += dt_s
        target = math.floor((self._t - self._t0) / self._h + STEP_EPS)
        n = target - self._steps
        if n <= 0:
            return 0
        self._steps = target
        return n

    def _sync(self) -> None:
        dt = self._clock.now() - self._t
        if dt > 0:
            self.advance(dt)
