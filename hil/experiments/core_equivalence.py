"""The fast core against the reference (hil/core/numerics.py): the same runs, seed by seed.

For each seed the rig of one config is built and run twice in this process, once per core, on
virtual time with the same limits; what must be equal: failures, the longest and the final run,
the control modes' tick counts and the safety trips, and every array of the learner's state_dict
and of the filter's. Each run also gets a digest (sha256 of those counts and the arrays' bytes):
the same digest under another process's CPU-feature settings (numpy's and OpenBLAS's code paths,
numba's target) means the same run there too (tests/hil/core/test_cpu_settings.py compares them).
``hil experiment core-equivalence`` prints the table (docs/BENCHMARKS.md);
tests/hil/core/test_numerics.py runs it at CI size.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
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
    digests: tuple[str, str] = ("", "")  # of the reference's and the fast run (see run_digest)

    def ok(self, tol: float) -> bool:
        same = tol > 0.0 or self.digests[0] == self.digests[1]
        return not self.mismatched and self.learner_diff <= tol and self.filter_diff <= tol and same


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


def run_digest(counts: dict[str, Any], learner: Any, filt: Any) -> str:
    """sha256 (hex) of a run: its counts (as JSON) and the bytes of every array of the learner's
    and the filter's state, by key; equal digests mean the same run bit for bit."""
    h = hashlib.sha256(json.dumps(counts, sort_keys=True, default=str).encode())
    for prefix, state in (("learner.", learner), ("filter.", filt)):
        for key, value in sorted(_arrays(state, prefix).items()):
            h.update(key.encode())
            h.update(np.ascontiguousarray(value, dtype=np.float64).tobytes())
    return h.hexdigest()


def _counts(summary: dict[str, Any]) -> dict[str, Any]:
    counts = {k: summary.get(k) for k in EQUAL_KEYS}
    counts["mode_ticks"] = summary["control_mode"]["ticks"]
    counts["trips"] = summary["safety"]["by_kind"]
    return counts


def _one(
    config: HilConfig, seed: int, core: str, limits: dict[str, Any]
) -> tuple[dict[str, Any], Any, Any, float]:
    with numerics.selected(core):
        t0 = time.perf_counter()
        session, summary = run_lockstep(config, seed=seed, **limits)
        wall = time.perf_counter() - t0
    rig = session.rig
    return _counts(summary), rig.learner.state_dict(), rig.filter.state_dict(), wall


def compare_seed(config: HilConfig, seed: int, **limits: Any) -> SeedComparison:
    """Run ``config`` at ``seed`` under both cores with the same ``limits`` (run_lockstep's)."""
    ref, ref_learner, ref_filter, ref_wall = _one(config, seed, "reference", limits)
    fast, fast_learner, fast_filter, fast_wall = _one(config, seed, "fast", limits)
    counts = {k: (ref[k], fast[k]) for k in ref}
    mismatched = [k for k, (a, b) in counts.items() if a != b]
    return SeedComparison(
        seed,
        counts,
        max_difference(ref_learner, fast_learner),
        max_difference(ref_filter, fast_filter),
        (ref_wall, fast_wall),
        mismatched,
        (run_digest(ref, ref_learner, ref_filter), run_digest(fast, fast_learner, fast_filter)),
    )


DEFAULT_CONFIGS = ("deploy/beam-sim.toml", "deploy/gripper-sim.toml")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options, for the CLI's ``experiment core-equivalence`` sub-parser."""
    parser.add_argument(
        "--config",
        type=Path,
        action="append",
        help="rig config (repeatable; default the analytic beam and gripper)",
    )
    parser.add_argument("--seeds", default="0-9", help="seeds, e.g. 0-9 or 1,4,7 (default 0-9)")
    limit = parser.add_mutually_exclusive_group()
    limit.add_argument("--ticks", type=int, metavar="N", help="each run's ticks (default: --duration 600)")
    limit.add_argument("--duration", type=float, default=600.0, metavar="S", help="each run's loop time, s")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the table here")
    parser.add_argument("--quiet", action="store_true", help="no line per seed")


def run(args: argparse.Namespace) -> int:
    """Compare the cores seed by seed; exit 0 if every run is the same, 1 if one differs.

    Raises:
        SeamError: for a bad ``--seeds``.
        ConfigError: for a config that does not load.
    """
    from hil.common.files import write_json_atomic
    from hil.config import load_config
    from hil.experiments.executor import parse_seeds

    seeds = parse_seeds(args.seeds, bare="seed")
    limits: dict[str, Any] = (
        {"max_ticks": args.ticks} if args.ticks is not None else {"duration_s": args.duration}
    )
    rows: list[dict[str, Any]] = []
    for path in args.config or [Path(p) for p in DEFAULT_CONFIGS]:
        config = load_config(path)
        for seed in seeds:
            c = compare_seed(config, seed, **limits)
            row = {
                "config": str(path),
                "seed": seed,
                "same": c.ok(0.0),
                "failures": list(c.counts["failures"]),
                "longest_run_ticks": list(c.counts["longest_run_ticks"]),
                "ticks": list(c.counts["ticks"]),
                "mismatched": c.mismatched,
                "learner_max_diff": c.learner_diff,
                "filter_max_diff": c.filter_diff,
                "digests": list(c.digests),
                "wall_s": [round(w, 3) for w in c.wall_s],
            }
            rows.append(row)
            if not args.quiet:
                print(
                    f"{path} seed {seed}: failures {c.counts['failures'][0]} / {c.counts['failures'][1]}, "
                    f"longest {c.counts['longest_run_ticks'][0]} / {c.counts['longest_run_ticks'][1]}, "
                    f"state diff {max(c.learner_diff, c.filter_diff):.1e}, "
                    f"wall {c.wall_s[0]:.1f} / {c.wall_s[1]:.1f} s (reference / fast)"
                    + ("" if c.ok(0.0) else f"  DIFFERENT: {', '.join(c.mismatched) or 'state'}"),
                    flush=True,
                )
    same = all(r["same"] for r in rows)
    print(f"core-equivalence: {sum(r['same'] for r in rows)}/{len(rows)} runs the same under both cores")
    if args.json is not None:
        write_json_atomic(args.json, {"limits": limits, "runs": rows, "all_same": same})
    return 0 if same else 1
