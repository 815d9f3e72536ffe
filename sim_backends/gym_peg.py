"""Gymnasium environment ``hil/PegInHole-v0`` over :class:`~sim_backends.bullet.peg.PegWorld`.

Action: the 5-DOF position command (x, y, z, theta1, theta2) in the robot's frame as seed 000's
network outputs it, normalised to [-1, 1] (:func:`sim_backends.tasks.peg.command_from_action`: x, y +-4 mm,
z from 30 mm deep to 6 mm above the surface, tilts +-5 deg about the nominal hole). Observation: the
11 sensed inputs (X, Y, Z mm; theta1, theta2 deg; Fx, Fy, Fz N; Mx, My, Mz N m). Reward: the
paper's evaluation in [0, 1] (:func:`sim_backends.tasks.peg.evaluation`). ``terminated`` at success (the true
tip 25 mm deep inside the bore); the 100-step limit is the registered ``TimeLimit``
(``max_episode_steps``), house style.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from sim_backends.tasks.peg import TRIAL_STEPS, command_from_action, evaluation

PEG_ID = "hil/PegInHole-v0"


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
            self._world.seed(seed)
        return self._world

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        world = self._ensure_world(seed)
        sensed = world.reset()
        return sensed.astype(np.float32), world.info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._world is None:
            raise RuntimeError("call reset() before step()")
        sensed = self._world.step(command_from_action(action))
        reward = evaluation(sensed[0:3], sensed[5:8])
        terminated = self._world.inserted()
        return sensed.astype(np.float32), reward, terminated, False, self._world.info()

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None


def register() -> None:
    """Register ``hil/PegInHole-v0`` with a 100-step TimeLimit (idempotent)."""
    if PEG_ID not in gymnasium.registry:
        gymnasium.register(id=PEG_ID, entry_point=f"{__name__}:PegInHoleEnv", max_episode_steps=TRIAL_STEPS)
