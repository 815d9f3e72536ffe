"""Who moves the peg in ``hil experiment peg-learning``: the SRV network of seed 000 and the baselines.

Every controller sees what the paper's controller saw, the 11 sensed inputs (X, Y, Z mm; theta1,
theta2 deg; Fx, Fy, Fz N; Mx, My, Mz N m), and answers with the 5-DOF position command (x, y, z mm,
theta1, theta2 deg) in the robot's own (sensed) frame, whose origin is the *nominal* hole: where the
robot believes the hole's axis meets the surface. It never sees the true peg, the true hole or the
trial's backlash offset.

The learner (seed 000, "Learning Peg-in-Hole Insertion"): "The network has 11 inputs ... The
network's five outputs form the position command (x, y, z, theta1, theta2) ... A PD servo loop
serves the robot to the position output by the network at each time step". In the default
``paper`` variant the SRV outputs therefore *are* the position command: output k maps to
``COMMAND_CENTER[k] + COMMAND_SCALE[k] * z_k`` (z_k clipped to [-1, 1]); the units (an output of 1
is 4 mm laterally, 18 mm in depth, 5 deg of tilt about a centre 12 mm below the surface) are the one
choice the paper leaves open, fixed so that [-1, 1] spans the region of the task (start disk plus
backlash laterally, the surface to 30 mm deep) before any learning run. The network is the paper's:
11 inputs, two hidden layers of 30 sigmoid units, 5 SRV outputs with linear means and
sigma = s(r_hat) = 1 - r_hat (eqs. 1-3, 8-10, 14, 16).

Variants that add knowledge the paper's controller did not have are selectable, named for what
they add, and never the default:

* ``relative-steps``: every output is a step from the sensed pose (0.5 mm, 1 mm in depth, 0.5 deg
  per unit), so a zero output holds still and the network need not reproduce its own position.
* ``axis-servo+descent+bounded``: the lateral outputs are deviations (1 mm, 1 deg per unit) from
  the nominal hole axis, i.e. a servo to the sensed axis; depth is a relative step on top of a
  built-in descent of 0.25 mm per step; the SRV means are bounded by tanh and the search is
  narrowed (sigma = max(0.1, 0.35 s(r_hat))).
* ``force-servo+relative-steps``: the depth axis is force-controlled (hybrid force/position control):
  output z sets the normal force to hold, 0-5 N, and an admittance law on the sensed Fz moves the
  arm to hold it; x and y are steps from the sensed position (3 mm per unit), the tilts absolute
  (10 deg per unit). Adds a force loop the paper's network had to learn itself, and steps that make
  the SRV search a random walk over the surface. Its lateral step (3 mm against 1 mm) was chosen on
  tuning seeds 0-1 (300 trials: 24 % against 18 % success over trials 150-300).

Baselines that do not learn, for the same trials:

* ``open-loop``: command the start pose pushed straight down to the bottom of the workspace and
  hold it (no feedback).
* ``pd-servo``: the paper's "PD position controller to directly servo the peg into the hole (given
  the nominal location of the hole)": a PD law on the sensed pose that first aligns with the nominal
  axis above the surface (lateral error < 0.05 mm, tilts < 0.1 deg), then descends along it.
* ``untrained``: the learner's network and interface as initialised, its learning rates 0 (its
  search included): what the learner's exploration achieves without learning.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from sim_backends.tasks.peg import COMMAND_CENTER, COMMAND_SCALE

INPUT_SCALE = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 0.5, 0.5, 0.5])
"""The 11 sensed inputs are divided by this (mm/5, deg/5, N/5, N m/0.5) so sigmoids see O(1) values."""

LEARNING_RATE = 0.05
"""Learning rate of the hidden layers, the SRV means and the r_hat weights (the paper gives none)."""


@dataclass(frozen=True)
class Variant:
    """The learner's action interface and settings (see the module docstring).

    Attributes:
        learning_rate: alpha_hidden = alpha_output = beta.
        sigma_scale, sigma_min: sigma = max(sigma_min, sigma_scale s(r_hat)), in output units.
        mean_bound: SRV means bounded to +-mean_bound by tanh; None = linear (eq. 1).
        mode: per output, "absolute" (center + scale * z), "relative" (sensed + scale * z) or
            "axis" (a deviation scale * z from the nominal hole axis, zero tilt).
        center: per output, the command of a zero absolute output.
        scale: per output, mm or deg per unit output.
        z_descent_mm: built-in descent per step added to a relative z command (mm).
        force_servo: z is force-controlled instead: output z sets the normal force
            ``center[2] + scale[2] * z`` (N) that an admittance law on the sensed Fz holds
            (``FORCE_SERVO_MM_PER_N`` of depth per N of force error per step).
    """

    learning_rate: float
    sigma_scale: float
    sigma_min: float
    mean_bound: float | None
    mode: tuple[str, str, str, str, str]
    center: tuple[float, float, float, float, float]
    scale: tuple[float, float, float, float, float]
    z_descent_mm: float = 0.0
    force_servo: bool = False


FORCE_SERVO_MM_PER_N = 1.0 / 4.7
"""Admittance of the ``force_servo`` variants' depth axis: one step closes the force error through
the wrist's nominal axial stiffness (4.7 N/mm), a dead-beat gain for a rigid surface."""


VARIANTS: dict[str, Variant] = {
    "paper": Variant(
        learning_rate=LEARNING_RATE,
        sigma_scale=1.0,
        sigma_min=0.0,
        mean_bound=None,
        mode=("absolute",) * 5,
        center=tuple(COMMAND_CENTER.tolist()),
        scale=tuple(COMMAND_SCALE.tolist()),
    ),
    "relative-steps": Variant(
        learning_rate=LEARNING_RATE,
        sigma_scale=1.0,
        sigma_min=0.0,
        mean_bound=None,
        mode=("relative",) * 5,
        center=(0.0,) * 5,
        scale=(0.5, 0.5, 1.0, 0.5, 0.5),
    ),
    "axis-servo+descent+bounded": Variant(
        learning_rate=LEARNING_RATE,
        sigma_scale=0.35,
        sigma_min=0.1,
        mean_bound=1.0,
        mode=("axis", "axis", "relative", "axis", "axis"),
        center=(0.0,) * 5,
        scale=(1.0, 1.0, 1.0, 1.0, 1.0),
        z_descent_mm=0.25,
    ),
    "force-servo+relative-steps": Variant(
        learning_rate=LEARNING_RATE,
        sigma_scale=1.0,
        sigma_min=0.0,
        mean_bound=None,
        mode=("relative", "relative", "relative", "absolute", "absolute"),
        center=(0.0, 0.0, 2.5, 0.0, 0.0),
        scale=(3.0, 3.0, 2.5, 10.0, 10.0),
        force_servo=True,
    ),
}
DEFAULT_VARIANT = "paper"


def command_from_output(variant: Variant, output: np.ndarray, sensed: np.ndarray) -> np.ndarray:
    """The 5-DOF position command (mm, deg, sensed frame) for the network's clipped outputs.

    Args:
        variant: the action interface.
        output: the emitted SRV outputs, shape (5,), in [-1, 1].
        sensed: the 11 sensed inputs the outputs were computed from (pose first, Fz at index 7).

    Returns:
        absolute: center + scale * output; relative: sensed + scale * output (z also minus the
        built-in descent); axis: scale * output about the nominal axis; a force-servoed z moves
        the sensed depth by the force error times ``FORCE_SERVO_MM_PER_N``. The world clamps it.
    """
    pose = np.asarray(sensed[:5], dtype=float)
    scale = np.asarray(variant.scale, dtype=float)
    mode = np.asarray(variant.mode)
    absolute = np.asarray(variant.center, dtype=float) + scale * output
    relative = pose + scale * output
    relative[2] -= variant.z_descent_mm
    axis = scale * output
    command = np.where(mode == "absolute", absolute, np.where(mode == "relative", relative, axis))
    if variant.force_servo:
        force_goal_n = variant.center[2] + scale[2] * output[2]
        command[2] = pose[2] - FORCE_SERVO_MM_PER_N * (force_goal_n - float(sensed[7]))
    return command


class Controller(abc.ABC):
    """One trial at a time: ``start`` with the first reading, then ``act``/``learn`` each step."""

    #: name in summaries and plots
    name: str = "controller"
    #: True if the controller changes with experience (its curve is a learning curve)
    learns: bool = False

    def start(self, sensed: np.ndarray) -> None:  # noqa: B027 - most controllers keep no trial state
        """A trial begins; ``sensed`` is its first reading."""

    @abc.abstractmethod
    def act(self, sensed: np.ndarray) -> np.ndarray:
        """The position command (mm, deg, sensed frame) for the current reading."""

    def learn(self, reinforcement: float, sensed: np.ndarray, done: bool) -> None:  # noqa: B027
        """The evaluation r of the last step, the new reading, and whether the trial ended."""

    def stats(self) -> dict[str, float]:
        """Diagnostics for progress lines (e.g. the learner's mean sigma)."""
        return {}


class SRVNetworkController(Controller):
    """Seed 000's SRV back-propagation network behind a :class:`Variant`'s action interface.

    Args:
        variant: action interface and learning settings.
        rng: the network's generator (initial weights and search noise).
        learn: False freezes the network as initialised (the ``untrained`` baseline).
    """

    def __init__(self, variant: Variant, rng: np.random.Generator, *, learn: bool = True) -> None:
        from learners.srv_backprop import SRVBackpropNetwork

        self.variant = variant
        self.learns = learn
        self.name = "learner" if learn else "untrained"
        rate = variant.learning_rate if learn else 0.0
        self.net = SRVBackpropNetwork(
            len(INPUT_SCALE),
            rng,
            hidden=(30, 30),
            n_outputs=5,
            action_low=-1.0,
            action_high=1.0,
            alpha_hidden=rate,
            alpha_output=rate,
            beta=rate,
            sigma_scale=variant.sigma_scale,
            sigma_min=variant.sigma_min,
            mean_bound=variant.mean_bound,
        )

    def start(self, sensed: np.ndarray) -> None:
        self.net.end_episode()

    def act(self, sensed: np.ndarray) -> np.ndarray:
        output = self.net.act(np.asarray(sensed, dtype=float) / INPUT_SCALE)
        return command_from_output(self.variant, output, sensed)

    def learn(self, reinforcement: float, sensed: np.ndarray, done: bool) -> None:
        # Each step's evaluation is immediate (the paper's r after "the new peg position"): eq. (2)
        # credits the step just taken; the end of a trial only ends the pending step.
        self.net.learn(reinforcement, np.asarray(sensed, dtype=float) / INPUT_SCALE, done)

    def stats(self) -> dict[str, float]:
        return self.net.stats()


class OpenLoopPush(Controller):
    """The start pose pushed straight down to the workspace floor, held all trial (no feedback).

    Args:
        floor_mm: the commanded depth (the workspace clamp's lowest z).
    """

    name = "open-loop"

    def __init__(self, floor_mm: float = -30.0) -> None:
        self.floor_mm = float(floor_mm)
        self._command = np.zeros(5)

    def start(self, sensed: np.ndarray) -> None:
        self._command = np.array(sensed[:5], dtype=float)
        self._command[2] = self.floor_mm

    def act(self, sensed: np.ndarray) -> np.ndarray:
        return self._command.copy()


class PDServo(Controller):
    """A PD law on the sensed pose toward the nominal hole: align above the surface, then descend.

    command = sensed + kp e + kd (e - e_prev), e = goal - sensed, where the goal is the nominal axis
    at the start height until the lateral error is below ``align_mm`` and the tilts below
    ``align_deg``, then the axis at ``floor_mm``.

    Args:
        kp, kd: proportional and derivative gains (per step).
        align_mm, align_deg: alignment tolerance before the descent.
        floor_mm: the depth it descends to.
    """

    name = "pd-servo"

    def __init__(
        self,
        kp: float = 1.0,
        kd: float = 0.2,
        align_mm: float = 0.05,
        align_deg: float = 0.1,
        floor_mm: float = -30.0,
    ) -> None:
        self.kp, self.kd = float(kp), float(kd)
        self.align_mm, self.align_deg = float(align_mm), float(align_deg)
        self.floor_mm = float(floor_mm)
        self._height = 0.0
        self._aligned = False
        self._previous: np.ndarray | None = None

    def start(self, sensed: np.ndarray) -> None:
        self._height = float(sensed[2])
        self._aligned = False
        self._previous = None

    def act(self, sensed: np.ndarray) -> np.ndarray:
        pose = np.asarray(sensed[:5], dtype=float)
        if (
            not self._aligned
            and np.all(np.abs(pose[:2]) < self.align_mm)
            and np.all(np.abs(pose[3:]) < self.align_deg)
        ):
            self._aligned = True
        goal = np.array([0.0, 0.0, self.floor_mm if self._aligned else self._height, 0.0, 0.0])
        error = goal - pose
        derivative = np.zeros(5) if self._previous is None else error - self._previous
        self._previous = error
        return pose + self.kp * error + self.kd * derivative


CONTROLLERS = ("learner", "open-loop", "pd-servo", "untrained")
"""Controller names ``--controllers`` accepts; ``learner`` is the selected variant, learning."""


def make_controller(name: str, variant: Variant, seed: int) -> Controller:
    """The controller ``name`` for one seed; ``learner`` and ``untrained`` use ``variant``, their
    generator seeded by ``seed`` (so the untrained network is the learner's starting point).

    Raises:
        KeyError: for an unknown name.
    """
    if name == "learner":
        return SRVNetworkController(variant, np.random.default_rng(seed))
    if name == "untrained":
        return SRVNetworkController(variant, np.random.default_rng(seed), learn=False)
    if name == "open-loop":
        return OpenLoopPush()
    if name == "pd-servo":
        return PDServo()
    raise KeyError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
