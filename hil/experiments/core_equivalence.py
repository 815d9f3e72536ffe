"""The fast core against the reference (hil/core/numerics.py): the same runs, seed by seed.

For each seed the rig of one config is built and run twice in this process, once per core, on
virtual time with the same limits; what must be equal: failures, the longest and the final run,
the control modes' tick counts and the safety trips; what must agree to ``tol``: every array of
the learner's state_dict and of the filter's. ``hil experiment core-equivalence`` prints the table
(docs/BENCHMARKS.md); tests/hil/core/test_numerics.py runs it at CI size.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.config import HilConfig
from hil.core import numerics
from hil.experiments.lockstep import run_lockstep

EQUAL_KEYS = ("ticks", "failures", "longest_run_ticks", "final_run_ticks", "filter_rejected")


@dataclass
class SeedComparison:
    """One seed's two runs: the summaries' counts, the largest state difference, the wall times (s)."""

    seed: int
    counts: dict[str, tuple[Any, Any]]  # key -> (reference, fast)
    learner_diff: float  # max |reference - fast| over the learner's state arrays
    filter_diff: float
    wall_s: tuple[float, float]
    mismatched: list[str] = field(default_factory=list)

    def ok(self, tol: float) -> bool:
        return not self.mismatched and self.learner_diff <= tol and self.filter_diff <= tol


def _arrays(state: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """Every numeric array (and number) in a nested state_dict, by dotted key."""
    out: dict[str, np.ndarray] = {}
    if isinstance(state, dict):
        for k, v in state.items():
            out.update(_arrays(v, f"{prefix}{k}."))
    elif isinstance(state, np.ndarray) and state.dtype.kind in "fiub":
        out[prefix.rstrip(".")] = state.astype(float)
    elif isinstance(state, (int, float)) and not isinstance(state, bool):
        out[prefix.rstrip(".")] = np.array(float(state))
    return out


def max_difference(a: Any, b: Any) -> float:
    """The largest absolute difference between two state_dicts' arrays (inf if their keys or
    shapes differ; equal NaNs count as equal)."""
    xa, xb = _arrays(a), _arrays(b)
    if xa.keys() != xb.keys():
        return float("inf")
    worst = 0.0
    for key, va in xa.items():
        vb = xb[key]
        if va.shape != vb.shape:
            return float("inf")
        same = (va == vb) | (np.isnan(va) & np.isnan(vb))  # equal infinities too
        if not same.all():
            d = np.abs(va[~same] - vb[~same])
            worst = max(worst, float(np.max(np.where(np.isnan(d), np.inf, d))))
    return worst


def _one(
    config: HilConfig, seed: int, core: str, limits: dict[str, Any]
) -> tuple[dict[str, Any], Any, Any, float]:
    with numerics.selected(core):
        t0 = time.perf_counter()
        session, summary = run_lockstep(config, seed=seed, **limits)
        wall = time.perf_counter() - t0
    rig = session.rig
    return summary, rig.learner.state_dict(), rig.filter.state_dict(), wall


def compare_seed(config: HilConfig, seed: int, **limits: Any) -> SeedComparison:
    """Run ``config`` at ``seed`` under both cores with the same ``limits`` (run_lockstep's)."""
    ref, ref_learner, ref_filter, ref_wall = _one(config, seed, "reference", limits)
    fast, fast_learner, fast_filter, fast_wall = _one(config, seed, "fast", limits)
    counts = {k: (ref.get(k), fast.get(k)) for k in EQUAL_KEYS}
    counts["mode_ticks"] = (ref["control_mode"]["ticks"], fast["control_mode"]["ticks"])
    counts["trips"] = (ref["safety"]["by_kind"], fast["safety"]["by_kind"])
    mismatched = [k for k, (a, b) in counts.items() if a != b]
    return SeedComparison(
        seed,
        counts,
        max_difference(ref_learner, fast_learner),
        max_difference(ref_filter, fast_filter),
        (ref_wall, fast_wall),
        mismatched,
    )
