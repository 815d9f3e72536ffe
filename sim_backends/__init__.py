"""Simulated rigs behind hil's backend contract: analytic numpy models (and, later, pybullet).

Backends are created through :func:`create_analytic`, registered in :mod:`hil.core.backend` as ``"sim"``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hil.core.backend import SimulatedBackend
    from hil.core.clock import Clock


def create_analytic(config: Any, *, clock: Clock, seed: int = 0) -> SimulatedBackend:
    """The analytic simulator named by ``config.model``.

    Raises:
        BackendError: for an unknown model.
    """
    from hil.common.errors import BackendError

    if config.model == "beam":
        from sim_backends.beam import BeamSim

        return BeamSim(config, clock=clock, seed=seed)
    if config.model == "gripper":
        from sim_backends.gripper import GripperSim

        # Compiled or interpreted as the core selected now asks (sim_backends.gripper_kernels).
        return GripperSim(config, clock=clock, seed=seed)
    raise BackendError(f"no analytic simulator for model {config.model!r}")
