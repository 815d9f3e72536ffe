"""``hil kernels``: compile the fast core's kernels now (or load them from numba's disk cache).

``make`` runs it after installing, so that the first ``hil run`` loads machine code in
milliseconds instead of compiling (about a minute on a small VM, once per machine and version).
It installs; it compares nothing: whether the two cores give the same runs is a test
(tests/hil/core/test_numerics*.py) and an experiment (``hil experiment core-equivalence``).
"""

from __future__ import annotations

import argparse
import sys
import time

from hil.cli.common import EXIT_ERROR, EXIT_OK


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command's options."""
    parser.add_argument("--quiet", action="store_true", help="one line at the end, none per kernel")


def run(args: argparse.Namespace) -> int:
    """Compile every kernel of :data:`hil.core.numerics.KERNEL_MODULES`; exit 0 when done, and
    when numba cannot compile here (the reference core runs the same kernels interpreted: said in
    one line); exit 1 if a kernel fails to compile (a defect: the message names it)."""
    from hil.core import numerics
    from learners import jit

    if not jit.available():
        reason = jit.unavailable_reason()
        print(f"hil kernels: nothing compiled: {reason} (the kernels run interpreted)", file=sys.stderr)
        return EXIT_OK
    t0 = time.perf_counter()
    done = 0
    for name in numerics.KERNEL_MODULES:
        try:
            timings = jit.compile_modules((name,))
        except Exception as exc:  # numba's compile errors are many classes: name the module, one line
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            print(f"hil kernels: {name} does not compile: {first}", file=sys.stderr)
            return EXIT_ERROR
        for kernel, seconds in timings:
            done += 1
            if not args.quiet:
                print(f"{kernel}: {seconds:.2f} s", flush=True)
    seconds = time.perf_counter() - t0
    print(f"hil kernels: {done} kernels compiled or loaded from numba's cache in {seconds:.1f} s")
    return EXIT_OK
