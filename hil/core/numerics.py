"""Which numerical core runs the loop's kernels: ``fast`` (the default) or ``reference``.

Every numerical path of the hot loop is a kernel (:mod:`learners.jit`): a plain Python function
that is the one implementation of what it computes (:data:`KERNEL_MODULES`). ``reference`` runs
the kernels interpreted, ``fast`` runs them compiled by numba. Both perform the same scalar IEEE
operations in the same order with libm's functions, and no kernel calls a numpy ufunc or BLAS, so
on one machine the two give the same runs bit for bit (failures, runs and learned state:
``hil experiment core-equivalence``, tests/hil/core/test_numerics.py and
test_numerics_gripper.py), under every CPU-feature setting of numpy, OpenBLAS and numba
(tests/hil/core/test_cpu_settings.py). The reference core is what runs where numba cannot compile
(the systemd unit's ``MemoryDenyWriteExecute=yes``), and where a process should not pay numba's
start-up.

The choice is made per process: the ``HIL_CORE`` environment variable (inherited by the
experiments' worker processes), or ``hil run --core``; components read it when they are built.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

CORES = ("fast", "reference")
ENV = "HIL_CORE"

KERNEL_MODULES = (
    "sim_backends.beam_kernel",
    "sim_backends.gripper_kernels",
    "hil.core.kalman_kernel",
    "hil.core.gripper_kalman_kernel",
    "hil.core.drift_kernel",
    "learners.traces",
    "learners.garic_kernels",
)
"""Every module that defines kernels (:func:`learners.jit.kernel`): ``hil kernels`` compiles them
all (``make`` runs it after installing, so that the first run loads them from numba's cache)."""


def _from_env() -> tuple[str, str | None]:
    value = os.environ.get(ENV, "fast").strip().lower() or "fast"
    if value not in CORES:
        return "fast", f"{ENV}={value!r}: expected one of {', '.join(CORES)}"
    return value, None


_core, _env_problem = _from_env()


def env_problem() -> str | None:
    """What is wrong with ``HIL_CORE`` (the ``hil`` command stops with this line), or None."""
    return _env_problem


def requested() -> str:
    """The core asked for: ``"fast"`` or ``"reference"``."""
    return _core


def fast() -> bool:
    """True if components built now should use the fast core: it is asked for and numba can
    compile here (:func:`learners.jit.available`; else the reference runs, see :func:`note`)."""
    if _core != "fast":
        return False
    from learners import jit

    return jit.available()


def core() -> str:
    """The core that components built now use: ``"fast"`` or ``"reference"``."""
    return "fast" if fast() else "reference"


def note() -> str | None:
    """One line when the fast core was asked for but cannot run here (the reference runs), else None."""
    if _core != "fast":
        return None
    from learners import jit

    reason = jit.unavailable_reason()
    return None if reason is None else f"the reference core runs: {reason}"


def use(name: str) -> None:
    """Select the core for components built from now on (and this process's worker processes).

    Raises:
        ValueError: if ``name`` is not one of :data:`CORES`.
    """
    global _core
    if name not in CORES:
        raise ValueError(f"core {name!r}: expected one of {', '.join(CORES)}")
    _core = name
    os.environ[ENV] = name


@contextmanager
def selected(name: str) -> Iterator[None]:
    """Build with core ``name`` inside the block, then restore the previous choice."""
    previous, previous_env = _core, os.environ.get(ENV)
    use(name)
    try:
        yield
    finally:
        use(previous)
        if previous_env is None:  # the environment as it was, for the processes started later
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = previous_env
