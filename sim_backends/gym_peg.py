"""Gymnasium environment ``hil/PegInHole-v0`` over :class:`~sim_backends.bullet.peg.PegWorld`.

Action: 5 position-command deltas in [-1, 1], scaled by ``STEP_LIMIT`` (mm, mm, mm, deg, deg per step)
and added to the current commanded tip frame. Observation: the 11 sensed inputs (X, Y, Z mm; theta1,
theta2 deg; Fx, Fy, Fz N; Mx, My, Mz N m). Reward: the paper's evaluation in [0, 1]
(:func:`hil.tasks.peg.evaluation`). ``terminated`` at success (25 mm depth); the 100-step limit is the
registered ``TimeLimit`` (``max_episode_steps``), house style.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from hil.tasks.peg import TRIAL_STEPS, evaluation, succeeded

PEG_ID = "hil/PegInHole-v0"
STEP_LIMIT = np.array([0.5, 0.5, 1.0, 0.5, 0.5])  # mm, mm, mm, deg, deg per step at |action| = 1


class PegInHoleEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """The peg-in-hole world and task as a gymnasium environment (one pybullet client per env)."""

    metadata = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(self) -> None:
        self.action_space = spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(11,), dtype=np.float32)
        self._world: Any = None

    def _ensure_world(self, seed: int | None) -> Any:
        from sim_backends.bullet.peg import PegWorld

        if self._world is None:
            self._world = PegWorld(seed=seed)
        elif seed is not None:
            self._world.rng = np.random.default_rng(seed)
        return self._world

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        world = self._ensure_world(seed)
        sensed = world.reset()
        return sensed.astype(np.float32), world.info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._world is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=float).reshape(5), -1.0, 1.0)
        sensed = self._world.step(self._world.command + a * STEP_LIMIT)
        reward = evaluation(sensed[0:3], sensed[5:8])
        terminated = succeeded(self._world.depth_mm())
        return sensed.astype(np.float32), reward, terminated, False, self._world.info()

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None


def register() -> None:
    """Register ``hil/PegInHole-v0`` with a 100-step TimeLimit (idempotent)."""
    if PEG_ID not in gymnasium.registry:
        gymnasium.register(id=PEG_ID, entry_point=PegInHoleEnv, max_episode_steps=TRIAL_STEPS)
