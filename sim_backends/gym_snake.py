"""gymnasium environment over the pybullet PIKo head lift (seed 002): ``hil/SnakeHeadLift-v0``.

The world is :class:`sim_backends.bullet.snake.BulletSnake` and the task :class:`sim_backends.tasks.snake.
HeadLiftTask`, the same as the learning experiment:

* observation: float32 [x', z, pitch_0..pitch_3] - the thesis' state (the head's (x', z), m) plus the
  measured pitch angles (rad), which a generic agent needs for the Markov property;
* action: float32 target angles of the active pitch joints, rad, in +-75 deg;
* reward: the head height gained by the step, m; the episode is truncated after ``steps`` actions
  (never terminated: nothing fails in a head lift).

pybullet is loaded only when an environment is created. Call :func:`register` (idempotent) to make
``gymnasium.make("hil/SnakeHeadLift-v0")`` work.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

ENV_ID = "hil/SnakeHeadLift-v0"
OBS_LOW = np.array([0.0, 0.0] + [-np.pi / 2] * 4, dtype=np.float32)
OBS_HIGH = np.array([1.0, 1.0] + [np.pi / 2] * 4, dtype=np.float32)


class SnakeHeadLiftEnv(gymnasium.Env):
    """PIKo lifting its head, as a gymnasium environment.

    Args:
        steps: actions per episode.
        control_period_s: how long each action is held, s of simulated time.
        active_joints: pitch joints driven by the action, counted from the head (1..4).
        render_mode: only None is supported.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(
        self,
        steps: int = 8,
        control_period_s: float = 0.5,
        active_joints: int = 4,
        render_mode: str | None = None,
    ) -> None:
        from sim_backends.bullet.snake import JOINT_LIMIT_RAD
        from sim_backends.tasks.snake import HeadLiftConfig

        self.config = HeadLiftConfig(
            steps=steps, control_period_s=control_period_s, active_joints=active_joints
        )
        self.render_mode = render_mode
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        lim = np.full(active_joints, JOINT_LIMIT_RAD, dtype=np.float32)
        self.action_space = spaces.Box(-lim, lim, dtype=np.float32)
        self._snake: Any = None
        self._task: Any = None

    def _ensure(self) -> None:
        if self._snake is None:
            from sim_backends.bullet.snake import BulletSnake
            from sim_backends.tasks.snake import HeadLiftTask

            self._snake = BulletSnake()
            self._task = HeadLiftTask(self._snake, self.config)

    def _obs(self, state: np.ndarray) -> np.ndarray:
        pitch = self._snake.joint_angles()[:4]
        obs = np.concatenate([state, pitch]).astype(np.float32)
        return np.clip(obs, OBS_LOW, OBS_HIGH)  # pybullet may overshoot a joint limit by a hair

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Back to the start pose (deterministic: the seed only seeds ``self.np_random``)."""
        super().reset(seed=seed)
        self._ensure()
        state = self._task.reset()
        return self._obs(state), {"head_height_m": self._task.head_height_m}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Hold the target angles for one control period. Raises ValueError for a wrong-size action."""
        if self._task is None:
            raise RuntimeError("step() before reset()")
        state, reward, over = self._task.step(np.asarray(action, dtype=float))
        return self._obs(state), float(reward), False, over, {"head_height_m": self._task.head_height_m}

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self._snake is not None:
            self._snake.close()
            self._snake = None
            self._task = None


def register() -> None:
    """Register ``hil/SnakeHeadLift-v0`` with gymnasium (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:SnakeHeadLiftEnv", kwargs={})
