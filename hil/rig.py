"""Rig assembly: a config in, the parts of one tick out (backend, filter, task, learner, safety).

This is the one place that knows which implementation each config ``kind`` selects. Learners are
registered here by name; backends through :mod:`hil.backend`'s registry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.backend import Backend, Fault, SimulatedBackend, create_backend
from hil.clock import Clock
from hil.config import ASEACEConfig, HilConfig, LearnerConfig, SRVBoxesConfig
from hil.filters import BeamKalmanFilter, DifferencingFilter, Filter
from hil.safety import SafetySupervisor
from hil.tasks.beam import BeamBalanceTask
from learners.ase_ace import ASEACE
from learners.base import Learner
from learners.boxes import Boxes

__all__ = ["LEARNERS", "Rig", "build_learner", "build_rig", "seed_sequence"]


def _srv_boxes(cfg: SRVBoxesConfig, rng: np.random.Generator) -> Learner:
    from learners.actor_critic import SRVBoxesActorCritic

    return SRVBoxesActorCritic(
        Boxes(cfg.boxes.ranges, cfg.boxes.segments),
        rng,
        alpha=cfg.alpha,
        beta=cfg.beta,
        gamma=cfg.gamma,
        lambda_actor=cfg.lambda_actor,
        lambda_critic=cfg.lambda_critic,
        sigma_scale=cfg.sigma_scale,
        sigma_min=cfg.sigma_min,
        sigma_max=cfg.sigma_max,
        mean_limit=cfg.mean_limit,
    )


def _ase_ace(cfg: ASEACEConfig, rng: np.random.Generator) -> Learner:
    return ASEACE(
        Boxes(cfg.boxes.ranges, cfg.boxes.segments),
        rng,
        alpha=cfg.alpha,
        beta=cfg.beta,
        delta=cfg.delta,
        gamma=cfg.gamma,
        lambda_=cfg.lambda_,
        noise_sigma=cfg.noise_sigma,
        action_magnitude=cfg.action_magnitude,
    )


LEARNERS: dict[str, Callable[[Any, np.random.Generator], Learner]] = {
    "srv-boxes": _srv_boxes,
    "ase-ace": _ase_ace,
}


def build_learner(cfg: LearnerConfig, rng: np.random.Generator) -> Learner:
    """The learner selected by ``cfg.kind``."""
    return LEARNERS[cfg.kind](cfg, rng)


def seed_sequence(seed: int) -> tuple[int, int]:
    """Independent seeds for the simulated backend and the learner of one run."""
    backend, learner = np.random.SeedSequence(seed).spawn(2)
    return int(backend.generate_state(1)[0]), int(learner.generate_state(1)[0])


@dataclass
class Rig:
    """The assembled parts of one rig."""

    config: HilConfig
    backend: Backend
    filter: Filter
    task: BeamBalanceTask
    learner: Learner
    safety: SafetySupervisor

    @property
    def simulated(self) -> bool:
        return isinstance(self.backend, SimulatedBackend)


def build_rig(config: HilConfig, *, clock: Clock, seed: int) -> Rig:
    """Assemble the rig described by ``config`` on ``clock``, seeded by ``seed``.

    Raises:
        BackendError: if the backend cannot be created.
    """
    backend_seed, learner_seed = seed_sequence(seed)
    backend = create_backend(config.backend.kind, config.backend, clock=clock, seed=backend_seed)
    if isinstance(backend, SimulatedBackend):
        for f in config.backend.faults:
            backend.inject(Fault(f.kind, f.sensor, f.start_s, f.duration_s, f.magnitude))  # type: ignore[arg-type]
    physics = config.backend.physics
    period = config.rig.period_s
    filt: Filter
    if config.filter.kind == "kalman":
        filt = BeamKalmanFilter(config.filter, physics, period)
    else:
        filt = DifferencingFilter(period)
    learner = build_learner(config.learner, np.random.default_rng(learner_seed))
    safety = SafetySupervisor(config.safety, physics, period)
    return Rig(config, backend, filt, BeamBalanceTask(config.task), learner, safety)
