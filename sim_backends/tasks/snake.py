"""The head-lift task of seed 002: lift PIKo's head (the front module) as high as possible.

The thesis' final ("third") formulation (sections 4.1.1, 4.2, 4.4, 5.3):

* **State**: the head's coordinates in the vertical plane, (x', z) of eq. (4.1): x' is the head's
  horizontal distance from the origin (the projection of (x, y) on the unit vector towards the head,
  i.e. ||(x, y)||), z its height above the ground, m.
* **Action**: the angle each active pitch joint should present (the policy outputs angles, not
  increments: "they define the policies as the angle the joint should present"), rad, clipped to
  +-75 deg. Yaw joints are held at 0 (the lift is planar).
* **Reward**: the height gained by the step, r_t = z_{t+1} - z_t, m (the thesis' final strategy; the
  height itself was "too generous").
* **Episodes**: a fixed number of steps from the same start (straight, at rest on the ground); each
  action is held for ``control_period_s`` of simulated time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_backends.bullet.snake import JOINT_LIMIT_RAD, N_JOINTS, BulletSnake

STATE_LOW = (0.0, 0.0)  # x', z bounds of the state space, m (covers every reachable head position)
STATE_HIGH = (0.75, 0.55)


@dataclass(frozen=True)
class HeadLiftConfig:
    """Episode shape: ``steps`` actions per episode, each held ``control_period_s`` (s).

    ``active_joints`` is how many pitch joints the policy drives, counted from the head (the thesis
    activated joints from the front: 1, 2, then 3); the others are held straight.

    ``min_angle_rad`` is the lowest angle the policy may ask for (rad, >= -75 deg). The default is the
    full joint range; 0 restricts the policy to upward bends, which removes the local optimum of an
    arched-down body (see hil.experiments.snake_headlift) at the price of prior knowledge and of the
    poses that bend a joint down (the highest statically held pose bends the first joint down).
    """

    steps: int = 8
    control_period_s: float = 0.5
    active_joints: int = N_JOINTS
    min_angle_rad: float = -JOINT_LIMIT_RAD

    def __post_init__(self) -> None:
        if self.steps < 1 or self.control_period_s <= 0.0 or not 1 <= self.active_joints <= N_JOINTS:
            raise ValueError(f"bad head-lift config {self}")
        if not -JOINT_LIMIT_RAD - 1e-9 <= self.min_angle_rad < JOINT_LIMIT_RAD:
            raise ValueError(f"min_angle_rad must be in [-75, 75) deg, got {self.min_angle_rad}")


class HeadLiftTask:
    """State, action mapping and reward of the head lift over a :class:`BulletSnake`.

    Args:
        snake: the simulated robot (the task does not own it: the caller closes it).
        config: episode shape.
    """

    def __init__(self, snake: BulletSnake, config: HeadLiftConfig | None = None) -> None:
        self.snake = snake
        self.config = config or HeadLiftConfig()
        self.t = 0
        self._height = 0.0

    @property
    def action_low(self) -> np.ndarray:
        return np.full(self.config.active_joints, max(self.config.min_angle_rad, -JOINT_LIMIT_RAD))

    @property
    def action_high(self) -> np.ndarray:
        return np.full(self.config.active_joints, JOINT_LIMIT_RAD)

    def state(self) -> np.ndarray:
        """(x', z) of the head, m (eq. 4.1)."""
        x, y, z = self.snake.head_position()
        return np.array([math.hypot(x, y), z])

    def reset(self) -> np.ndarray:
        """Put the robot at the start and return the first state."""
        self.snake.reset()
        self.t = 0
        self._height = self.snake.head_height_m()
        return self.state()

    def pitch_targets(self, action: np.ndarray) -> np.ndarray:
        """All four pitch targets (tail to head, rad) for an action on the active (front) joints.

        Raises:
            ValueError: for an action of the wrong size.
        """
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.size != self.config.active_joints:
            raise ValueError(f"action needs {self.config.active_joints} angles, got {a.size}")
        targets = np.zeros(N_JOINTS)
        targets[N_JOINTS - a.size :] = np.clip(a, self.action_low, self.action_high)
        return targets

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Hold ``action`` for one control period; returns (next state, reward m, episode over)."""
        self.snake.set_targets(self.pitch_targets(action))
        self.snake.step(self.config.control_period_s)
        height = self.snake.head_height_m()
        reward = height - self._height  # the thesis' final reward: the height gained
        self._height = height
        self.t += 1
        return self.state(), reward, self.t >= self.config.steps

    @property
    def head_height_m(self) -> float:
        """The head's height after the last step (or reset), m."""
        return self._height
