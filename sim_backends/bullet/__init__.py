"""pybullet rigs behind hil's backend contract, registered in :mod:`hil.core.backend` as ``"bullet"``.

pybullet is imported only when a backend is created, so importing :mod:`hil` (or this package) never
loads it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hil.core.backend import SimulatedBackend
    from hil.core.clock import Clock


INSTALL_BULLET = "pip install 'hil[bullet]' (or pip install -e '.[bullet]' in a checkout)"
"""How to get pybullet, which the daemon's dependencies leave out (a CAN or serial rig needs none of it)."""


def create_bullet(config: Any, *, clock: Clock, seed: int = 0) -> SimulatedBackend:
    """The pybullet simulator named by ``config.model``.

    Raises:
        BackendError: for an unknown model, or if pybullet is not installed or cannot connect.
    """
    from hil.common.errors import BackendError

    if config.model == "beam":
        try:
            from sim_backends.bullet.beam import BulletBeam
        except ImportError as exc:
            raise BackendError(f"bullet backend needs pybullet ({exc}): {INSTALL_BULLET}") from exc
        return BulletBeam(config, clock=clock, seed=seed)
    if config.model == "gripper":
        try:
            from sim_backends.bullet.gripper import BulletGripper
        except ImportError as exc:
            raise BackendError(f"bullet backend needs pybullet ({exc}): {INSTALL_BULLET}") from exc
        return BulletGripper(config, clock=clock, seed=seed)
    raise BackendError(f"no pybullet simulator for model {config.model!r}")
