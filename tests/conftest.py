"""Shared fixtures: a leak check that fails any test leaving threads behind."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil.core import numerics  # reads HIL_CORE now: the test process keeps its core (fast by default)

# The `hil` processes the tests start run the reference core (the same kernels, interpreted) unless
# a test asks for the fast one (HIL_CORE=fast in its environment): each would otherwise spend
# ~0.6 s importing numba and loading its kernels, in ~140 processes, most of them short real-time
# runs, for runs that are the same bit for bit under either core (tests/hil/core/test_numerics.py,
# test_numerics_gripper.py and test_cpu_settings.py check that; the in-process tests build the
# fast core).
os.environ.setdefault(numerics.ENV, "reference")

ROOT = Path(__file__).resolve().parents[1]
BEAM_SIM = ROOT / "deploy" / "beam-sim.toml"


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    before = set(threading.enumerate())
    yield
    leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    for t in leaked:
        t.join(timeout=2.0)
    still = [t.name for t in leaked if t.is_alive()]
    assert not still, f"test left threads running: {still}"
