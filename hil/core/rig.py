"""Rig assembly: a config in, the parts of one tick out (backend, filter, task, learner, safety).

This is the one place that knows which implementation each config ``kind`` selects. Learners are
registered here by name; backends through :mod:`hil.core.backend`'s registry; kinds that installed
plugins bring (:mod:`hil.config.plugins`) are built by the plugin's own factory.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np

from hil.common.errors import PluginError
from hil.config import (
    ASEACEConfig,
    GARICConfig,
    GripperKalmanConfig,
    GripperSafetyConfig,
    GripperTaskConfig,
    HilConfig,
    HybridConfig,
    LearnerConfig,
    RawFilterConfig,
    SRVBoxesConfig,
)
from hil.config.plugins import create_from_plugin, plugin_for
from hil.core import numerics
from hil.core.backend import Backend, Fault, FaultKind, SimulatedBackend, create_backend
from hil.core.clock import Clock
from hil.core.drift import DriftMonitor
from hil.core.filters import (
    BeamKalmanFilter,
    DifferencingFilter,
    Filter,
    GripperKalmanFilter,
    RawFilter,
    State,
)
from hil.core.safety import GripperSafetySupervisor, SafetySupervisor
from hil.core.tasks import Evaluation
from hil.core.tasks.beam import BeamBalanceTask
from hil.core.tasks.gripper import GripperGraspTask
from learners.ase_ace import ASEACE
from learners.base import UNDERFLOW, Learner
from learners.boxes import Boxes

__all__ = ["LEARNERS", "SPARSE_TRACE_FLOOR", "Rig", "build_learner", "build_rig", "seed_sequence"]

SPARSE_TRACE_FLOOR = UNDERFLOW
"""Trace floor of the rigs' boxes learners (``trace_floor``, trace units): sparse traces, whose
step is one kernel (interpreted by the reference core, compiled by the fast one).

The dense update (``trace_floor = 0``, the papers' bookkeeping) zeroes traces below UNDERFLOW
(1e-150) every 128 updates; dropping boxes at that same floor and moment makes the sparse update
bit-identical to it (tests/learners/test_sparse_traces.py). A
larger floor (1e-16 was tried) halves the active boxes but changes the SRV runs by ~1e-3 in the
weights: a box whose critic stays exactly 0 instead of reaching -1e-40 does not search (sigma =
s(q) is 0 at q = 0), and then its actor trace misses an increment of full size. Measured in
docs/BENCHMARKS.md, "Sparse eligibility traces"."""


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
        trace_floor=SPARSE_TRACE_FLOOR,
        fast=numerics.fast(),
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
        trace_floor=SPARSE_TRACE_FLOOR,
        fast=numerics.fast(),
    )


def _network(cfg: GARICConfig, rng: np.random.Generator) -> Any:
    """GARIC's ASN: a fuzzy grid over ``cfg.inputs``, else the gripper's slip x force network; its
    kernels compiled under the fast core."""
    from learners.fuzzy import FuzzyGrid, NeurofuzzyNetwork

    if cfg.inputs:
        grid = FuzzyGrid(
            cfg.inputs,
            cfg.outputs or cfg.fuzzy.output_centres_V,
            output_width=cfg.fuzzy.output_width_V,
            rng=rng,
            fast=numerics.fast(),
        )
        if cfg.initial_rules:
            load_rules(grid, Path(cfg.initial_rules))
        return grid
    f = cfg.fuzzy
    net = NeurofuzzyNetwork(
        slip_centres=f.slip_centres_mm_s,
        force_centres=f.force_centres_mN,
        output_centres=f.output_centres_V,
        output_width=f.output_width_V,
        rng=rng,  # random confidences unless initial_rules seeds them
        fast=numerics.fast(),
    )
    if cfg.initial_rules:
        load_rules(net, Path(cfg.initial_rules))
    return net


def load_rules(net: Any, path: Path) -> None:
    """Load rule confidences saved by ``hil teach`` (an .npz with an array ``w``) into ``net``.

    Raises:
        ValueError: if the file is missing or unreadable, or the shape differs (the CLI reports it
            as a config error naming ``learner``).
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            w = np.array(data["w"], dtype=float)
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"cannot read rule confidences from {path} (made by `hil teach`): {exc}") from exc
    if w.shape != net.w.shape:
        raise ValueError(f"{path}: rule confidences have shape {w.shape}, expected {net.w.shape}")
    net.w[...] = w


def _garic(cfg: GARICConfig, rng: np.random.Generator) -> Learner:
    from learners.garic import GARIC

    return GARIC(
        _network(cfg, rng),
        rng,
        input_scales=cfg.input_scales or None,
        action_limits=cfg.action_limits,
        eta=cfg.eta,
        momentum=cfg.momentum,
        beta1=cfg.beta1,
        beta2=cfg.beta2,
        gamma=cfg.gamma,
        asn_update=cfg.asn_update,
        fast=numerics.fast(),
    )


def _hybrid(cfg: HybridConfig, rng: np.random.Generator) -> Learner:
    from learners.hybrid import Hybrid

    inputs, targets = load_dataset(Path(cfg.dataset)) if cfg.dataset else (np.zeros((0, 2)), np.zeros(0))
    return Hybrid(
        _network(cfg, rng),
        rng,
        dataset=(inputs, targets),
        keep_ok_s=cfg.keep_ok_s,
        tolerance=cfg.overwrite_tolerance,
        lr=cfg.retrain_lr,
        retrain_momentum=cfg.retrain_momentum,
        max_epochs=cfg.retrain_max_epochs,
        eta=cfg.eta,
        momentum=cfg.momentum,
        beta1=cfg.beta1,
        beta2=cfg.beta2,
        gamma=cfg.gamma,
        asn_update=cfg.asn_update,
        fast=numerics.fast(),
    )


def load_dataset(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A labelled dataset saved by ``hil teach``: inputs (N, 2) [slip, force], targets (N,) V."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return np.array(data["inputs"], dtype=float), np.array(data["targets"], dtype=float)
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"cannot read a labelled dataset from {path} (made by `hil teach`): {exc}") from exc


LEARNERS: dict[str, Callable[[Any, np.random.Generator], Learner]] = {
    "srv-boxes": _srv_boxes,
    "ase-ace": _ase_ace,
    "garic": _garic,
    "hybrid": _hybrid,
}


def build_learner(cfg: LearnerConfig, rng: np.random.Generator) -> Learner:
    """The learner selected by ``cfg.kind`` (a built-in or an installed plugin's).

    Raises:
        PluginError: if a plugin's factory fails or returns no :class:`~learners.base.Learner` of its kind.
    """
    if plugin_for(cfg) is None:
        return LEARNERS[cfg.kind](cfg, rng)
    learner = create_from_plugin(cfg, Learner, rng)
    if learner.kind != cfg.kind:
        # The kind is what a checkpoint is matched by: a mismatch would load another learner's state.
        raise PluginError(f"learner plugin {cfg.kind!r} made a learner whose kind is {learner.kind!r}")
    return learner


def seed_sequence(seed: int) -> tuple[int, int]:
    """Independent seeds for the simulated backend and the learner of one run."""
    backend, learner = np.random.SeedSequence(seed).spawn(2)
    return int(backend.generate_state(1)[0]), int(learner.generate_state(1)[0])


class Task(Protocol):
    """The task contract (docs/architecture.md): reinforcement and failure, recovery, and the action map."""

    @property
    def recovering(self) -> bool: ...

    def evaluate(self, state: State, command_V: float = 0.0) -> Evaluation: ...

    def begin_recovery(self, evaluation: Evaluation, t: float) -> None: ...

    def abort_recovery(self) -> None: ...

    def recovery_command(self, state: State) -> float | None: ...

    def command_from_action(self, action: np.ndarray) -> float: ...

    def observation(self, state: State) -> np.ndarray: ...


# What a task plugin's object must have (Task is a Protocol: isinstance cannot check it).
_TASK_METHODS = (
    "evaluate",
    "begin_recovery",
    "abort_recovery",
    "recovery_command",
    "command_from_action",
    "observation",
)


@dataclass
class Rig:
    """The assembled parts of one rig."""

    config: HilConfig
    backend: Backend
    filter: Filter
    task: Task
    learner: Learner
    safety: SafetySupervisor
    drift: DriftMonitor | None = None
    """Watches the filter's innovations for a model that no longer fits (None: a filter without a model)."""

    @property
    def simulated(self) -> bool:
        return isinstance(self.backend, SimulatedBackend)


def build_rig(
    config: HilConfig,
    *,
    clock: Clock,
    seed: int,
    lockstep: bool = False,
    backend_options: dict[str, Any] | None = None,
) -> Rig:
    """Assemble the rig described by ``config`` on ``clock``, seeded by ``seed``.

    ``lockstep`` makes learners with background work (the hybrid) deterministic;
    ``backend_options`` go to the backend's factory (``recorder`` for a CAN backend).

    Raises:
        BackendError: if the backend cannot be created.
        RecordingError: a replay's recording is unusable, or of another rig kind than ``config.rig.kind``.
    """
    backend_seed, learner_seed = seed_sequence(seed)
    backend = create_backend(
        config.backend.kind, config.backend, clock=clock, seed=backend_seed, **(backend_options or {})
    )
    check_rig_kind = getattr(backend, "check_rig_kind", None)
    if callable(check_rig_kind):  # a replay: its recording is of one rig kind, which must be this one
        check_rig_kind(config.rig.kind)
    if isinstance(backend, SimulatedBackend):
        # The simulated backends' configs have faults; the wire backends' and a plugin's may not.
        for f in getattr(config.backend, "faults", ()):
            # FaultConfig's choices() are FaultKind's names
            backend.inject(Fault(cast(FaultKind, f.kind), f.sensor, f.start_s, f.duration_s, f.magnitude))
    period = config.rig.period_s
    filt: Filter
    task: Task
    safety: SafetySupervisor
    if plugin_for(config.filter) is not None:
        filt = create_from_plugin(config.filter, Filter, period)
    elif isinstance(config.filter, RawFilterConfig):
        filt = RawFilter(2)
    elif isinstance(config.filter, GripperKalmanConfig):
        filt = GripperKalmanFilter(config.filter, period)
    elif config.filter.kind == "kalman":
        # The filter's model is its own ([filter]): it never reads the simulated truth.
        filt = BeamKalmanFilter(config.filter, period)
    else:
        filt = DifferencingFilter(period)
    if plugin_for(config.task) is not None:
        task = create_from_plugin(config.task, None, period)
        missing = [name for name in _TASK_METHODS if not callable(getattr(task, name, None))]
        if missing:
            raise PluginError(f"task plugin {config.task.kind!r} made a task without {', '.join(missing)}")
    elif isinstance(config.task, GripperTaskConfig):
        task = GripperGraspTask(config.task, period)
    else:
        task = BeamBalanceTask(config.task)
    if isinstance(config.safety, GripperSafetyConfig):
        safety = GripperSafetySupervisor(config.safety, period)
    else:
        safety = SafetySupervisor(config.safety, period)
    learner = build_learner(config.learner, np.random.default_rng(learner_seed))
    if hasattr(learner, "deterministic"):
        learner.deterministic = lockstep
    drift = DriftMonitor.for_filter(filt, config.filter, period)
    return Rig(config, backend, filt, task, learner, safety, drift)
