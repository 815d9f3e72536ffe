"""The one place numba is imported: one source for every numerical kernel, run interpreted or compiled.

A kernel is a plain Python function over floats, ints and numpy arrays, written in the subset numba
compiles, and it is *the* implementation of what it computes: the reference core
(``HIL_CORE=reference``, :mod:`hil.core.numerics`) calls the function itself, the fast core calls
its machine-code version from :func:`compiled`. Both run the same scalar IEEE operations in source
order, so on one machine they give the same results bit for bit. What keeps the compiled code from
depending on the CPU it runs on:

* only scalar float operations and libm's functions (``math.exp``, ``math.sin``, ...) inside a
  kernel: no numpy ufunc (numpy picks an AVX-512, AVX2 or SSE loop at run time, and its AVX-512
  ``exp`` differs from libm's in the last bit for ~5 % of inputs) and no BLAS call (OpenBLAS picks a
  kernel per CPU, and its blocking sets the order of a sum); exact numpy operations such as
  ``np.floor`` on a scalar are allowed;
* no ``fastmath`` (it lets LLVM reorder sums and fuse multiply-adds), no ``parallel``, and Intel's
  SVML vector maths off (``NUMBA_DISABLE_INTEL_SVML``, set before numba is imported);
* explicit signatures (:func:`kernel`): each kernel is compiled once, for the types its callers
  pass, when its component is built; a call with other types raises ``TypeError`` at once instead
  of compiling a new specialisation inside the loop (seconds, on the loop's thread).

A function that kernels call is marked :func:`helper`: interpreted it is an ordinary call, compiled
it is compiled into the kernel (numba's ``register_jitable``). A helper must live in the module of
the kernels that call it: numba's disk cache notices a change of the kernel's own source file only.

Compiled code is cached on disk (numba's ``cache=True``): next to the source (``__pycache__``),
else in ``NUMBA_CACHE_DIR`` or the user's cache directory; with none writable each process compiles
again (``hil kernels`` shows how long that takes). Importing this module imports nothing: numba
(~0.5 s) is imported by the first :func:`compiled` call only.

Without numba, or where it may not map executable memory (the systemd unit's
``MemoryDenyWriteExecute=yes``), :func:`available` is False and the components run the same
kernels interpreted (:func:`hil.core.numerics.fast`).
"""

from __future__ import annotations

import importlib
import os
import time
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

SIGNATURE_ATTRIBUTE = "__kernel_signature__"

_compiled: dict[Callable[..., Any], Callable[..., Any]] = {}
_helpers: list[Callable[..., Any]] = []
_registered: set[Callable[..., Any]] = set()
_numba: Any = None
_unavailable: str | None = None


def kernel(signature: str) -> Callable[[F], F]:
    """Mark a function as a kernel compiled for ``signature`` only (numba's signature syntax, e.g.
    ``"float64(float64[::1], int64)"``); the function is returned unchanged (it stays the
    interpreted implementation), and nothing is imported."""

    def mark(fn: F) -> F:
        setattr(fn, SIGNATURE_ATTRIBUTE, signature)
        return fn

    return mark


def helper(fn: F) -> F:
    """Mark a function that kernels call: returned unchanged (an ordinary call when interpreted),
    compiled into the calling kernels once numba is loaded."""
    _helpers.append(fn)
    if _numba is not None:
        _register(fn)
    return fn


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
        # SVML would vectorise math.exp and friends with Intel's own routines, which round
        # differently from libm's: results would depend on whether the package is installed.
        os.environ["NUMBA_DISABLE_INTEL_SVML"] = "1"
        try:
            import numba
            from numba.extending import register_jitable  # noqa: F401  (checked here, used below)
        except ImportError:
            _unavailable = "numba is not installed"
        except OSError as exc:  # llvmlite's check that it may map executable memory
            _unavailable = f"numba cannot compile here ({exc.strerror or exc})"
        else:
            _numba = numba
            _load_registries_without_blas()
            for fn in _helpers:
                _register(fn)
    return _numba


def _load_registries_without_blas() -> None:
    """Load numba's numpy support now, telling it that SciPy's BLAS is absent.

    numba loads it at the first compile or cache load, and on the way imports
    ``scipy.linalg.cython_blas`` to see whether ``np.dot`` can be compiled: about 0.75 s of
    SciPy on this project's VM, in every process. No kernel may call BLAS (its results depend on
    the CPU), so the check is answered "no" at once. Where SciPy's BLAS is already imported, or
    numba's internals differ, this does nothing and numba loads as it would.
    """
    import sys

    name = "scipy.linalg.cython_blas"
    if name in sys.modules:
        return
    sys.modules[name] = None  # type: ignore[assignment]  # makes that import raise ImportError
    try:
        from numba.core.registry import cpu_target

        cpu_target.target_context.refresh()
        cpu_target.typing_context.refresh()
    except Exception:  # an optimisation only: numba loads them itself otherwise
        pass
    finally:
        if sys.modules.get(name, 0) is None:
            del sys.modules[name]


def _register(fn: Callable[..., Any]) -> None:
    if fn not in _registered:
        from numba.extending import register_jitable

        register_jitable(fn)
        _registered.add(fn)


def signature_of(fn: Callable[..., Any]) -> str:
    """The signature a :func:`kernel` was marked with.

    Raises:
        TypeError: if ``fn`` is not marked as a kernel.
    """
    signature = getattr(fn, SIGNATURE_ATTRIBUTE, None)
    if not isinstance(signature, str):
        raise TypeError(f"{fn.__qualname__} is not marked as a kernel (learners.jit.kernel)")
    return signature


def compiled(fn: F) -> F:
    """The machine-code version of kernel ``fn`` for its signature: compiled now (or loaded from
    numba's disk cache), memoised per process; no GIL held while it runs.

    Raises:
        RuntimeError: if numba is not :func:`available` (callers check first: the interpreted
            kernel runs instead).
        TypeError: if ``fn`` is not marked as a kernel.
    """
    done = _compiled.get(fn)
    if done is None:
        signature = signature_of(fn)
        numba = _load()
        if numba is None:
            raise RuntimeError(f"cannot compile {fn.__qualname__}: {_unavailable}")
        options: dict[str, Any] = {"nogil": True, "fastmath": False, "error_model": "numpy"}
        try:
            done = numba.njit(signature, cache=True, **options)(fn)
        except RuntimeError:  # no writable cache directory: compile in every process instead
            done = numba.njit(signature, cache=False, **options)(fn)
        _explain_type_errors(done, fn, signature)
        _compiled[fn] = done
    return done  # type: ignore[return-value]


def _explain_type_errors(dispatcher: Any, fn: Callable[..., Any], signature: str) -> None:
    """Make a call with other argument types say what happened, in one line: numba would name the
    types only. (Its dispatcher looks this method up on the instance; without it numba's own
    message is raised, still a TypeError and still without compiling.)"""
    name = fn.__qualname__

    def explain(*args: Any, **kwargs: Any) -> None:
        types = ", ".join(str(_numba.typeof(a)) for a in args)
        raise TypeError(
            f"kernel {name} is compiled for {signature} only, called with ({types}): "
            "pass those types (another specialisation would compile inside the loop)"
        )

    if hasattr(dispatcher, "_explain_matching_error"):
        dispatcher._explain_matching_error = explain


def select(fn: F, fast: bool) -> F:
    """Kernel ``fn`` as the core asks: :func:`compiled` if ``fast``, else the function itself."""
    return compiled(fn) if fast else fn


def kernels_of(module: ModuleType) -> Iterator[Callable[..., Any]]:
    """The kernels a module defines (functions marked by :func:`kernel`), in source order."""
    for value in vars(module).values():
        if callable(value) and hasattr(value, SIGNATURE_ATTRIBUTE) and value.__module__ == module.__name__:
            yield value


def compile_modules(names: tuple[str, ...]) -> list[tuple[str, float]]:
    """Compile (or load from the cache) every kernel of the modules ``names``; (name, seconds) each.

    Raises:
        RuntimeError: if numba is not :func:`available`.
        ImportError: if a module does not import.
    """
    if _load() is None:
        raise RuntimeError(f"cannot compile: {_unavailable}")
    timings: list[tuple[str, float]] = []
    for name in names:
        module = importlib.import_module(name)
        for fn in kernels_of(module):
            t0 = time.perf_counter()
            compiled(fn)
            timings.append((f"{name}.{fn.__name__}", time.perf_counter() - t0))
    return timings
