"""One lockstep run of a simulated rig, as the experiments and the teacher use it."""

from __future__ import annotations

from typing import Any

from hil.config import HilConfig
from hil.core.session import Session
from learners.base import Learner


def run_lockstep(
    config: HilConfig,
    *,
    seed: int,
    rig_seed: int | None = None,
    learner: Learner | None = None,
    learner_state: dict[str, Any] | None = None,
    record_trace: bool = False,
    close_learner: bool = True,
    **limits: Any,
) -> tuple[Session, dict[str, Any]]:
    """Build the rig of ``config`` on virtual time and run it until ``limits`` (``max_ticks``,
    ``duration_s``, ``stop_when_balanced``, ``max_failures``), with no checkpoints.

    Args:
        seed: the run's seed (in the summary); also the rig's unless ``rig_seed`` is given.
        learner: replaces the rig's own learner (which is closed), e.g. one carried over from
            an earlier run; ``learner_state`` instead loads a state into the rig's own.
        close_learner: stop the learner's background work at the end (False to hand it on).

    Returns:
        The session (for its trace and rig) and its summary.
    """
    from hil.core.clock import VirtualClock
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions

    clock = VirtualClock()
    rig = build_rig(config, clock=clock, seed=seed if rig_seed is None else rig_seed, lockstep=True)
    if learner is not None:
        rig.learner.close()
        rig.learner = learner
    if learner_state is not None:
        rig.learner.load_state_dict(learner_state)
    options = RunOptions(
        seed=seed,
        lockstep=True,
        resume=False,
        checkpoints=False,
        record_trace=record_trace,
        close_learner=close_learner,
        **limits,
    )
    session = Session(rig, clock, options)
    return session, session.run()
