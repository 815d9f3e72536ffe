"""The ball-balancing task of seed 000: reinforcement of eq. (19) and the recovery after a failure.

    r = 0   if the ball is balanced,
    r = -1  if the ball hits either beam end.                                  (19)

"When a failure occurs (the ball hits either end of the beam) the number of steps until failure is
recorded and the ball is moved out of the failure zone by exerting a torque causing the beam to
move toward the opposite failure zone." A real rig has no reset, so neither does the simulation:
the recovery drives the beam until the ball is back inside ``recovery_exit_m`` and hands over.
"""

from __future__ import annotations

import math

import numpy as np

from hil.common.errors import HilError
from hil.config import BeamTaskConfig
from hil.core.filters import State
from hil.core.tasks import BALANCED, Evaluation

LEFT_FAILURE = Evaluation(-1.0, True, "left_end")
RIGHT_FAILURE = Evaluation(-1.0, True, "right_end")


class RecoveryTimeout(HilError):
    """The ball did not leave the failure zone within ``recovery_timeout_s`` (stuck or sensor fault)."""


class BeamBalanceTask:
    """Eq. (19) and the seed's recovery manoeuvre.

    Args:
        config: failure threshold, action gain and recovery parameters.
    """

    def __init__(self, config: BeamTaskConfig) -> None:
        self.config = config
        self._fail = config.fail_position_m
        self._side = 0  # +1 recovering from the right end, -1 from the left, 0 not recovering
        self._recovery_started_s = 0.0

    @property
    def recovering(self) -> bool:
        """True between a failure and the ball's return inside ``recovery_exit_m``."""
        return self._side != 0

    def evaluate(self, state: State, command_V: float = 0.0) -> Evaluation:
        """The reinforcement and failure signal for ``state`` (end-contact switches or |x| >= end)."""
        values = state.reading.values
        x = state.x[0]
        if x >= self._fail or (len(values) > 3 and values[3] > 0.5):
            return RIGHT_FAILURE
        if x <= -self._fail or (len(values) > 2 and values[2] > 0.5):
            return LEFT_FAILURE
        return BALANCED

    def begin_recovery(self, evaluation: Evaluation, t: float) -> None:
        """Start driving the ball away from the end named by ``evaluation.cause``."""
        self._side = 1 if evaluation.cause == "right_end" else -1
        self._recovery_started_s = t

    def abort_recovery(self) -> None:
        """Stop recovering without handing over (e-stop, fault)."""
        self._side = 0

    def recovery_command(self, state: State) -> float | None:
        """The voltage that continues the recovery, or None once the ball is clear (hand over).

        Ball at the right end (x > 0): tilt the beam positive, since x'' = -(5/7) g sin th moves
        the ball toward negative x; and the other way round at the left end. The tilt is held
        small (``recovery_angle_deg``) by a servo on the angle, so that the ball rolls out of the
        failure zone slowly enough for the learner to be able to catch it: the seed gives the
        direction of the torque, not its size, and a beam driven onto its far bumper would throw
        the ball into the other end before any controller could act.

        Raises:
            RecoveryTimeout: if the recovery has lasted longer than ``recovery_timeout_s``.
        """
        if self._side == 0:
            return None
        x = state.x[0]
        if math.isfinite(x) and abs(x) < self.config.recovery_exit_m:
            self._side = 0
            return None
        if state.t - self._recovery_started_s > self.config.recovery_timeout_s:
            self._side = 0
            raise RecoveryTimeout(
                f"ball still at x={x:+.3f} m after {self.config.recovery_timeout_s:g} s of recovery"
            )
        c = self.config
        target = self._side * math.radians(c.recovery_angle_deg)
        u = c.recovery_gain_V_per_rad * (target - state.x[2])
        return min(max(u, -c.recovery_voltage_V), c.recovery_voltage_V)

    # The generic name of the task contract; the beam's tests and docs say voltage.
    recovery_voltage = recovery_command

    def command_from_action(self, action: np.ndarray) -> float:
        """Volts for a learner's action: "the action is multiplied by a gain" (seed 000)."""
        return float(action[0]) * self.config.action_gain_V

    def observation(self, state: State) -> np.ndarray:
        """What the learner sees: the filtered [x, x', th, th']."""
        return state.x
