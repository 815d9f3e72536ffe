"""The one place numba is imported: compiled versions of the hot path's kernels.

A kernel is a plain Python function over floats, ints and numpy arrays, written in the subset
numba compiles (no objects, no exceptions on the hot path). :func:`compiled` returns the
machine-code version, compiled on first use and cached on disk (numba's ``cache=True``: the
first process pays a few seconds per kernel, later ones load it in milliseconds); the function
itself stays the reference (the interpreted path, selected by ``HIL_CORE=reference`` or
``hil run --core reference``, see :mod:`hil.core.numerics`), so both run the same operations in
the same order. Importing this module imports nothing: numba (~0.5 s) is imported by the first
:func:`compiled` call only.

The cache goes next to the source (``__pycache__``), else to ``NUMBA_CACHE_DIR`` or the user's
cache directory; with none writable, every process compiles again (~20 s for the Kalman kernel
on this project's VM, before the loop starts: components compile their kernels when built).

Without numba, or where it may not map executable memory (the systemd unit's
``MemoryDenyWriteExecute=yes``), :func:`available` is False and the components build the
reference core instead (:func:`hil.core.numerics.fast`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

_compiled: dict[Callable[..., Any], Callable[..., Any]] = {}
_numba: Any = None
_unavailable: str | None = None


def available() -> bool:
    """True if numba imports and may compile here (the fast core can run); False without numba or
    where executable memory cannot be allocated (systemd's ``MemoryDenyWriteExecute=``)."""
    return _load() is not None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (one line), or None."""
    _load()
    return _unavailable


def _load() -> Any:
    global _numba, _unavailable
    if _numba is None and _unavailable is None:
        try:
            import numba
        except ImportError:
            _unavailable = "numba is not installed"
        except OSError as exc:  # llvmlite's check that it may map executable memory
            _unavailable = f"numba cannot compile here ({exc.strerror or exc})"
        else:
            _numba = numba
    return _numba


def compiled(kernel: F) -> F:
    """``kernel`` compiled to machine code (nopython, no GIL, cached on disk), memoised per process.

    Compilation happens at the first call of the returned function (numba compiles per argument
    types); a cache file written by an earlier process is loaded instead.

    Raises:
        RuntimeError: if numba is not :func:`available` (callers check first: the reference
            core runs instead).
    """
    done = _compiled.get(kernel)
    if done is None:
        numba = _load()
        if numba is None:
            raise RuntimeError(f"cannot compile {kernel.__name__}: {_unavailable}")
        try:
            done = numba.njit(cache=True, nogil=True)(kernel)
        except RuntimeError:  # no writable cache directory: compile in every process instead
            done = numba.njit(cache=False, nogil=True)(kernel)
        _compiled[kernel] = done
    return done  # type: ignore[return-value]
