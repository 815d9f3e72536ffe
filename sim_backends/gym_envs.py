"""Gymnasium environments over a whole simulated rig: ``hil/BallBeam-v0`` and ``hil/Gripper-v0``.

:class:`HilRigEnv` assembles the rig of a config file with :func:`hil.core.rig.build_rig` (backend, filter,
task, safety supervisor) on a :class:`~hil.core.clock.VirtualClock` and runs it in lockstep: one
:meth:`~HilRigEnv.step` is one loop period (docs/architecture.md), with the agent in the learner's place::

    safety.check(action, state) -> command; backend.write(command); clock += period_s;
    backend.read() -> reading; filter.update(reading, held command) -> state; task.evaluate(state)

The action is the actuator command in volts (the backend spec's range); the reward is the task's
reinforcement (beam: seed 000 eq. (19), 0 or -1 at an end; gripper: the MDP of seed 001 Fig. 4, scaled
by ``[task] reward_scale``); ``terminated`` is the task's failure (ball at an end, can dropped). The
task's recovery manoeuvre is not run inside ``step``: after a failure the agent calls ``reset``, which
rebuilds the simulated rig, since a simulation may teleport where a real rig may not. Time limits are a
wrapper (house style): the registered ids come with ``max_episode_steps`` and gymnasium's ``TimeLimit``.

Importing this module registers the environments (:func:`register_envs`, idempotent)::

    import gymnasium
    import sim_backends.gym_envs  # noqa: F401  (or gymnasium.make("sim_backends.gym_envs:hil/BallBeam-v0"))

    env = gymnasium.make("hil/BallBeam-v0")
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from hil.config import BulletBeamConfig, HilConfig, SimBackendConfig, load_config
from hil.core.backend import Command, SimulatedBackend
from hil.core.clock import VirtualClock
from hil.core.filters import State
from hil.core.rig import Rig, build_rig
from hil.core.safety import Decision
from hil.core.tasks import Evaluation

__all__ = [
    "BEAM_ID",
    "DEFAULT_CONFIGS",
    "GRIPPER_ID",
    "HilRigEnv",
    "register_envs",
]

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
BULLET_PACKAGE = Path(__file__).resolve().parent / "bullet"

BEAM_ID = "hil/BallBeam-v0"
GRIPPER_ID = "hil/Gripper-v0"

# (rig kind, backend) -> the rig config used when no ``config`` is given.
DEFAULT_CONFIGS: dict[tuple[str, str], Path] = {
    ("beam", "analytic"): DEPLOY / "beam-sim.toml",
    ("gripper", "analytic"): DEPLOY / "gripper-sim.toml",
    ("beam", "bullet"): DEPLOY / "beam-bullet.toml",
    ("gripper", "bullet"): DEPLOY / "gripper-bullet.toml",
}
BACKENDS = ("analytic", "bullet")

# Bounds of the beam's velocity estimates are not in the backend spec (velocities are not measured):
# they come from the physics, with a margin for the filter's transients.
BEAM_SPEED_MARGIN = 3.0
FLOAT = np.float32


def _default_config(rig: str, backend: str) -> Path:
    """The default config file for ``rig`` on ``backend``.

    Raises:
        ValueError: for an unknown rig or backend, or a backend that is not available yet.
    """
    if rig not in ("beam", "gripper"):
        raise ValueError(f"unknown rig {rig!r}: expected 'beam' or 'gripper'")
    if backend not in BACKENDS:
        raise ValueError(
            f"unknown backend {backend!r}: expected 'analytic' (the numpy models of sim_backends) or "
            "'bullet'; any other rig runs from a config, passed as config=..., whose [backend] section "
            'selects it (the bullet backend: [backend] kind = "bullet")'
        )
    path = DEFAULT_CONFIGS.get((rig, backend))
    if backend == "bullet" and (path is None or not path.exists() or not BULLET_PACKAGE.exists()):
        raise ValueError(
            f"backend 'bullet' is not available for the {rig} rig yet: the bullet backend is selected by a "
            'rig config with [backend] kind = "bullet" (expected deploy/beam-bullet.toml and '
            "sim_backends/bullet); pass config=<that file> once it exists"
        )
    assert path is not None  # every (rig, "analytic") pair has a default
    return path


class HilRigEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """A simulated hil rig as a Gymnasium environment, stepped in lockstep (see the module docstring).

    Args:
        rig: ``"beam"`` or ``"gripper"``: which default config to use when ``config`` is None.
        backend: ``"analytic"`` (default) or ``"bullet"``: which default config to use when ``config`` is
            None. Ignored when ``config`` is given (the config's ``[backend]`` decides).
        config: a rig config file (path) or a loaded :class:`~hil.config.HilConfig`; overrides ``rig``
            and ``backend``. Its backend must be a simulated one.
        observation: ``"filtered"``: what the learners see, ``task.observation(state)`` (beam: the
            Kalman estimate [x m, x' m/s, th rad, th' rad/s]; gripper: [slip mm/s, force mN]);
            ``"raw"``: the sensor values in backend-spec order (beam: position m, angle rad, left and
            right contact; gripper: slip, force, finger gap, contact, crush button, dropped).
            Values are saturated to the observation space, like an ADC; a value a dropout fault made
            missing stays NaN.
        render_mode: must be None (no render modes).

    Attributes:
        rig: the assembled rig of the current episode (rebuilt by every ``reset``).
        clock: its virtual clock.

    Raises:
        ValueError: for an unknown rig, backend, observation or render mode, or a config whose backend
            is not simulated.
        hil.common.errors.ConfigError: for an unreadable or invalid config file.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium reads the class attribute)

    def __init__(
        self,
        rig: Literal["beam", "gripper"] = "beam",
        backend: str = "analytic",
        config: str | Path | HilConfig | None = None,
        observation: Literal["filtered", "raw"] = "filtered",
        render_mode: str | None = None,
    ) -> None:
        if observation not in ("filtered", "raw"):
            raise ValueError(f"observation must be 'filtered' or 'raw', not {observation!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (render modes: none)")
        if config is None:
            config = _default_config(rig, backend)
        self.config: HilConfig = config if isinstance(config, HilConfig) else load_config(config)
        self.observation_kind = observation
        self.render_mode = render_mode
        self.period_s = self.config.rig.period_s
        self.clock = VirtualClock()
        self.rig: Rig = self._build(seed=0)
        spec = self.rig.backend.spec
        if len(spec.actuators) != 1:
            raise ValueError(f"HilRigEnv drives one actuator; this backend has {len(spec.actuators)}")
        act = spec.actuators[0]
        self.action_space = spaces.Box(np.array([act.lo], FLOAT), np.array([act.hi], FLOAT), dtype=FLOAT)
        lo, hi = self._observation_bounds()
        self.observation_space: spaces.Box = spaces.Box(lo, hi, dtype=FLOAT)
        self._state: State | None = None
        self._held_V = 0.0
        self._closed = False

    # -- assembly ----------------------------------------------------------------------------------
    def _build(self, seed: int) -> Rig:
        """A fresh rig on a fresh virtual clock at t = 0, its backend open."""
        self.clock = VirtualClock()
        # lockstep=True: learners with background work stay deterministic (the learner is unused, but
        # build_rig always makes one).
        rig = build_rig(self.config, clock=self.clock, seed=seed, lockstep=True)
        if not isinstance(rig.backend, SimulatedBackend):
            _close_rig(rig)
            raise ValueError(
                f"{self.config.rig.id}: backend kind {self.config.backend.kind!r} is not simulated; "
                "HilRigEnv runs in lockstep and needs a simulated backend"
            )
        rig.backend.open()
        return rig

    def _observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Finite bounds of the observations, from the backend spec (and the physics for velocities)."""
        spec = self.rig.backend.spec
        if self.observation_kind == "raw":
            lo = [s.lo for s in spec.sensors]
            hi = [s.hi for s in spec.sensors]
        elif self.config.rig.kind == "beam":
            pos = spec.sensors[spec.sensor_index("ball_position_m")]
            ang = spec.sensors[spec.sensor_index("beam_angle_rad")]
            beam = self.config.backend
            assert isinstance(beam, SimBackendConfig | BulletBeamConfig)  # a simulated beam (see _build)
            physics = beam.physics
            # Fastest ball: rolling the whole strip down the steepest beam (seed 000: x'' = (5/7) g sin th).
            accel = 5.0 / 7.0 * physics.g_m_s2 * math.sin(math.radians(physics.bumper_deg))
            speed = BEAM_SPEED_MARGIN * math.sqrt(2.0 * accel * (pos.hi - pos.lo))
            rate = BEAM_SPEED_MARGIN * physics.rate_at_full_rad_s  # the motor's steady-state rate at full V
            lo = [pos.lo, -speed, ang.lo, -rate]
            hi = [pos.hi, speed, ang.hi, rate]
        else:
            # The gripper's learners see the first sensors as filtered (slip, force): their ranges.
            n = len(self._probe_observation())
            lo = [s.lo for s in spec.sensors[:n]]
            hi = [s.hi for s in spec.sensors[:n]]
        return np.array(lo, FLOAT), np.array(hi, FLOAT)

    def _probe_observation(self) -> np.ndarray:
        """One filtered observation (for its length); the filter is reset afterwards."""
        rig = self.rig
        x = rig.task.observation(rig.filter.update(rig.backend.read(), 0.0))
        rig.filter.reset()
        return np.asarray(x)

    # -- the gymnasium API -------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Rebuild the simulated rig and return the first observation.

        The rig's seed is drawn from ``self.np_random``, so that ``reset(seed=s)`` always gives the same
        episode and later ``reset()`` calls continue a reproducible sequence of different ones.
        ``options`` is unused.
        """
        super().reset(seed=seed)
        rig_seed = int(self.np_random.integers(0, 2**31 - 1))
        _close_rig(self.rig)
        self.rig = self._build(rig_seed)
        self._held_V = 0.0
        state = self.rig.filter.update(self.rig.backend.read(), 0.0)
        # The task sees the first state too, as in the daemon's first tick (the gripper's MDP starts).
        evaluation = self.rig.task.evaluate(state, 0.0)
        self._state = state
        self._closed = False
        return self._observe(state), self._info(state, evaluation, None)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """One loop period: command ``action`` (V) through the safety supervisor, advance, sense, evaluate.

        Raises:
            RuntimeError: if called before ``reset`` or after ``close``.
        """
        if self._state is None or self._closed:
            raise RuntimeError("HilRigEnv.step() needs reset() first (and not after close())")
        rig = self.rig
        request_V = float(np.asarray(action, dtype=float).reshape(-1)[0])
        # The supervisor judges the command against the state it will act from, as in Session.tick.
        decision = rig.safety.check(request_V, self._state)
        rig.backend.write(Command(np.array((decision.command_V,)), decision.enable))
        self._held_V = decision.command_V if decision.enable else 0.0
        self.clock.advance(self.period_s)
        state = rig.filter.update(rig.backend.read(), self._held_V)
        evaluation = rig.task.evaluate(state, self._held_V)
        self._state = state
        info = self._info(state, evaluation, decision)
        return self._observe(state), float(evaluation.reinforcement), evaluation.failure, False, info

    def close(self) -> None:
        """Close the backend (safe state first); idempotent."""
        if not self._closed:
            _close_rig(self.rig)
            self._closed = True
        super().close()

    # -- helpers -----------------------------------------------------------------------------------
    def _observe(self, state: State) -> np.ndarray:
        x = state.reading.values if self.observation_kind == "raw" else self.rig.task.observation(state)
        # np.clip keeps NaN (a missing value stays visibly missing).
        return np.clip(np.asarray(x, dtype=FLOAT), self.observation_space.low, self.observation_space.high)

    def _info(self, state: State, evaluation: Evaluation, decision: Decision | None) -> dict[str, Any]:
        """Backend truth, this step's safety trips and command, and the task's verdict."""
        rig = self.rig
        info: dict[str, Any] = {
            "t": float(state.t),
            "truth": dict(rig.backend.truth),  # type: ignore[attr-defined]
            "safety_trips": tuple(decision.trips) if decision is not None else (),
            "command_V": float(decision.command_V) if decision is not None else 0.0,
            "enable": bool(decision.enable) if decision is not None else False,
            "trip_counts": dict(rig.safety.trips),
            "cause": evaluation.cause,
            "faults": tuple(sorted(state.reading.faults)),
        }
        mdp_state = getattr(rig.task, "mdp_state", None)
        if mdp_state is not None:
            info["mdp_state"] = mdp_state
        return info


def _close_rig(rig: Rig) -> None:
    """Close the backend and stop the (unused) learner's background work, if any."""
    rig.backend.close()
    close = getattr(rig.learner, "close", None)
    if callable(close):
        close()


def register_envs() -> None:
    """Register ``hil/BallBeam-v0``, ``hil/Gripper-v0``, ``hil/PegInHole-v0`` and
    ``hil/SnakeHeadLift-v0`` with gymnasium (idempotent)."""
    from sim_backends import gym_peg, gym_snake

    gym_peg.register()
    gym_snake.register()
    entry = f"{__name__}:HilRigEnv"
    for env_id, rig, steps in ((BEAM_ID, "beam", 1200), (GRIPPER_ID, "gripper", 600)):
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=entry,
                max_episode_steps=steps,  # 60 s of beam at 50 ms; 10.2 s of gripper at 17 ms
                kwargs={"rig": rig, "backend": "analytic"},
            )


register_envs()
