"""Peg-in-hole task (seed 000, "Learning Peg-in-Hole Insertion"): evaluation, success, trial length.

The paper computes, after every step, "an evaluation of the controller's performance r ranging from
0 to 1 with 1 denoting the best possible evaluation ... based on the new peg position and the forces
acting on the peg as

    r = max(0, 1 - 0.01 ||position error||)               if all forces <= 0.5 Kg
    r = max(0, 1 - 0.01 ||position error||) - 0.1 F_max   otherwise

where F_max denotes the largest magnitude force component." The position error is "determined from
the sensed position of the peg and the nominal location of the hole", i.e. the sensed position minus
the desired position "with the peg inserted in the hole". A trial "starts with the peg at a random
position and orientation with respect to the hole and ends either when the peg is successfully
inserted in the hole, or when 100 time steps have elapsed"; success is "inserted to a depth of 25 mm"
into the hole, i.e. the true tip 25 mm below the surface *inside the bore* (a simulated peg that went
through a wall is not inserted).

Choices the paper leaves open (documented):

* units: the position error is in millimetres (paper scale) of the sensed (X, Y, Z) only; the tilts
  are not part of it (the paper writes a position error; the 0.01 factor makes r = 0 at 100 mm,
  which only makes sense in mm for a 30 mm peg). Forces are in kgf (the paper's "Kg"); moments are
  not forces and do not enter F_max.
* range: the second branch can go below 0 (F_max > 10 kgf close to the hole); the paper says r
  ranges "from 0 to 1", so the result is clipped to [0, 1].
* desired position: the sensed wrist at full depth, (0, 0, -25 mm) in the hole frame (hole axis
  through the origin, the surface at Z = 0, Z up, the peg's tip as the reference point).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TRIAL_STEPS = 100  # "or when 100 time steps have elapsed"
SUCCESS_DEPTH_MM = 25.0  # "inserted to a depth of 25 mm into the hole"
FORCE_THRESHOLD_KGF = 0.5  # "if all forces <= 0.5 Kg"
POSITION_GAIN_PER_MM = 0.01  # 1 - 0.01 ||position error||
FORCE_GAIN_PER_KGF = 0.1  # - 0.1 F_max
G_N_PER_KGF = 9.80665
TARGET_MM = (0.0, 0.0, -SUCCESS_DEPTH_MM)  # desired sensed tip position: fully inserted

COMMAND_CENTER = np.array([0.0, 0.0, -12.0, 0.0, 0.0])
"""The position command (x, y, z mm, theta1, theta2 deg; robot frame) of a normalised action of 0."""
COMMAND_SCALE = np.array([4.0, 4.0, 18.0, 5.0, 5.0])
"""Command change per unit of normalised action: [-1, 1] spans x, y +-4 mm (the start disk plus
the backlash offset, with margin), z from 30 mm deep to 6 mm above the surface, tilts +-5 deg.
Fixed from the task's geometry before any learning run; the paper gives no units for its outputs."""


def command_from_action(action: Sequence[float] | np.ndarray) -> np.ndarray:
    """The absolute position command (mm, deg; robot frame) of a normalised action in [-1, 1]^5.

    Seed 000: "The network's five outputs form the position command (x, y, z, theta1, theta2)"; an
    action outside [-1, 1] is clipped first.

    Raises:
        ValueError: unless the action has five components.
    """
    a = np.asarray(action, dtype=float).ravel()
    if a.size != 5:
        raise ValueError(f"a peg action has 5 components, got {a.size}")
    return COMMAND_CENTER + COMMAND_SCALE * np.clip(a, -1.0, 1.0)


def evaluation(
    sensed_position_mm: Sequence[float] | np.ndarray,
    forces_n: Sequence[float] | np.ndarray,
    target_mm: Sequence[float] | np.ndarray = TARGET_MM,
) -> float:
    """The paper's evaluation r in [0, 1] of one step.

    Args:
        sensed_position_mm: sensed tip position (X, Y, Z) in mm, hole frame (extra entries ignored).
        forces_n: sensed force components (Fx, Fy, Fz) in N (extra entries, e.g. moments, ignored).
        target_mm: the desired position, default fully inserted (0, 0, -25 mm).

    Returns:
        r = max(0, 1 - 0.01 |error|) [- 0.1 F_max if any |F| > 0.5 kgf], clipped to [0, 1].

    Raises:
        ValueError: if fewer than three position or force components are given.
    """
    pos = np.asarray(sensed_position_mm, dtype=float).ravel()
    f = np.asarray(forces_n, dtype=float).ravel()
    if pos.size < 3 or f.size < 3:
        raise ValueError("need (X, Y, Z) and (Fx, Fy, Fz)")
    error = float(np.linalg.norm(pos[:3] - np.asarray(target_mm, dtype=float)[:3]))
    r = max(0.0, 1.0 - POSITION_GAIN_PER_MM * error)
    f_max = float(np.max(np.abs(f[:3]))) / G_N_PER_KGF
    if f_max > FORCE_THRESHOLD_KGF:
        r -= FORCE_GAIN_PER_KGF * f_max
    return float(min(1.0, max(0.0, r)))


def succeeded(depth_mm: float, in_bore: bool) -> bool:
    """The paper's success: the true tip at least 25 mm below the surface, with the peg in the bore.

    Args:
        depth_mm: the peg tip's true depth below the hole's surface (mm).
        in_bore: the tip lies laterally within the bore (a peg that went through a wall does not).
    """
    return bool(in_bore) and depth_mm >= SUCCESS_DEPTH_MM - 1e-9


@dataclass(frozen=True, slots=True)
class PegEvaluation:
    """One step's outcome: the evaluation r, success (ends the trial) and the step count."""

    reinforcement: float
    success: bool
    steps: int

    @property
    def done(self) -> bool:
        """The trial is over: success, or the 100 steps have elapsed."""
        return self.success or self.steps >= TRIAL_STEPS


class PegTask:
    """Counts the steps of a trial and evaluates each one (stateless apart from the step count)."""

    def __init__(self) -> None:
        self.steps = 0

    def reset(self) -> None:
        """Start a new trial."""
        self.steps = 0

    def evaluate(self, sensed: np.ndarray, inserted: bool) -> PegEvaluation:
        """Evaluate the state after one step.

        Args:
            sensed: the 11 sensed inputs (X, Y, Z mm; theta1, theta2 deg; Fx, Fy, Fz N; Mx, My, Mz N m).
            inserted: the world's truth (:func:`succeeded` of the true tip), which ends the trial;
                the evaluation itself sees only sensed values, as in the paper.
        """
        self.steps += 1
        r = evaluation(sensed[0:3], sensed[5:8])
        return PegEvaluation(r, bool(inserted), self.steps)
