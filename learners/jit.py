"""The one place numba is imported: compiled versions of the hot path's kernels.

A kernel is a plain Python function over floats, ints and numpy arrays, written in the subset
numba compiles (no objects, no exceptions on the hot path). :func:`compiled` returns the
machine-code version, compiled on first use and cached on disk (numba's ``cache=True``: the
first process pays a few seconds per kernel, later ones load it in milliseconds); the function
itself stays the reference (the interpreted path, selected by ``HIL_CORE=reference`` or
``hil run --core reference``, see :mod:`hil.core.numerics`), so both run the same operations in
the same order. Importing this module imports nothing: numba (~0.5 s) is imported by the first
:func:`compiled` call only.

Without numba installed, :func:`compiled` returns the function unchanged (the fast path then
runs interpreted) and :func:`available` says so; ``hil bench`` reports it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

_compiled: dict[Callable[..., Any], Callable[..., Any]] = {}
_numba: Any = None
_missing = False


def available() -> bool:
    """True if numba can be imported (the fast path is compiled), else False (it runs interpreted)."""
    return _load() is not None


def _load() -> Any:
    global _numba, _missing
    if _numba is None and not _missing:
        try:
            import numba
        except ImportError:  # the fast path still runs, interpreted
            _missing = True
        else:
            _numba = numba
    return _numba


def compiled(kernel: F) -> F:
    """``kernel`` compiled to machine code (nopython, no GIL, cached on disk), memoised per process.

    Compilation happens at the first call of the returned function (numba compiles per argument
    types); a cache file written by an earlier process is loaded instead.
    """
    done = _compiled.get(kernel)
    if done is None:
        numba = _load()
        done = kernel if numba is None else numba.njit(cache=True, nogil=True)(kernel)
        _compiled[kernel] = done
    return done  # type: ignore[return-value]
