"""``hil bench``'s "realtime_ratio" section: why a tick costs more in real time than in lockstep.

Two measurements (docs/BENCHMARKS.md, "Real time vs lockstep"):

1. **Micro**: one fixed small piece of work, timed (``time.perf_counter_ns``) three ways, a few
   hundred samples each: in a tight loop (``tight``, what lockstep sees: caches, branch predictors
   and the CPU clock warm); once per period after ``time.sleep`` to an absolute deadline
   (``sleep``, the loop without a real-time policy); once per period after sleeping to
   ``spin_us`` before the deadline and spinning on ``time.monotonic`` to it (``sleep_spin``, the
   hil loop's wait). The works: ``arith``, a fixed ~0.5 us of Python float arithmetic, and
   ``kalman``, the beam filter's predict + update (:func:`hil.core.kalman_kernel.beam_kalman_tick`
   interpreted, the reference core's tick: 4 states, 2 measurements). The two works
   alternate from one period to the next, so each wakes from the same sleep.
2. **Stages**: from the real-time loop runs and the lockstep runs of the same rig config in the
   same ``hil bench`` run, real-time p50 / lockstep p50 per stage of ``loop.stages_us`` (and of
   the whole tick's compute), for the ``hil`` (SCHED_OTHER) and ``hil_fifo`` variants.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hil.experiments.table_cells import cell

MODES = ("tight", "sleep", "sleep_spin")


def _arith_work() -> Callable[[], float]:
    """~0.5 us of interpreted float arithmetic (a tight loop here): a fixed 2-state alpha-beta
    filter update, twice."""

    def work() -> float:
        x, v = 0.01, -0.02
        for z in (0.011, 0.013):
            r = z - (x + 0.05 * v)
            x = x + 0.05 * v + 0.85 * r
            v = v + 0.005 * r / 0.05
        return x + v

    return work


def _kalman_work() -> Callable[[], float]:
    """One predict + update of the beam's Kalman filter, its kernel interpreted (the reference
    core's tick), from the same state every time."""
    from hil.config import KalmanConfig
    from hil.core import kalman_kernel as kk
    from hil.core.filters import BeamKalmanFilter

    filt = BeamKalmanFilter(KalmanConfig(), 0.05)
    b0, ib0 = filt._b.copy(), filt._ib.copy()
    b0[kk.B_P : kk.B_P + 16] = (np.eye(4) * 1e-2).ravel()
    b, ib, out = b0.copy(), ib0.copy(), np.zeros(kk.O_SIZE)

    def work() -> float:
        b[:] = b0  # the same numbers every time: a fixed piece of work
        ib[:] = ib0
        kk.beam_kalman_tick(b, ib, out, 0.5, 0.01, 0.002, 0, True)
        return float(out[kk.O_X])

    return work


WORKS: dict[str, Callable[[], Callable[[], float]]] = {"arith": _arith_work, "kalman": _kalman_work}


def _summary(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples)
    return {
        "n": len(samples),
        "p50_us": round(float(np.percentile(a, 50)), 2),
        "p99_us": round(float(np.percentile(a, 99)), 2),
        "max_us": round(float(a.max()), 2),
    }


def run_micro(n: int = 300, period_ms: float = 17.0, spin_us: float = 400.0) -> dict[str, Any]:
    """The micro-measurement: ``n`` samples of each work in each mode (see the module doc).

    Takes about ``2 * len(WORKS) * n * period_ms`` ms (the two waiting modes).

    Raises:
        ValueError: if n < 1, period_ms <= 0 or spin_us is not in [0, period).
    """
    if n < 1 or period_ms <= 0.0 or not 0.0 <= spin_us < period_ms * 1e3:
        raise ValueError(f"bad micro bench settings n={n}, period_ms={period_ms}, spin_us={spin_us}")
    works = {name: make() for name, make in WORKS.items()}
    names = list(works)
    for w in works.values():  # import, allocate, first-call costs out of the way
        for _ in range(100):
            w()
    samples: dict[str, dict[str, list[float]]] = {m: {w: [] for w in names} for m in MODES}
    clock = time.perf_counter_ns
    for name, w in works.items():
        out = samples["tight"][name]
        for _ in range(n):
            t0 = clock()
            w()
            out.append((clock() - t0) / 1e3)
    period = period_ms / 1e3
    spin = spin_us / 1e6
    for mode in ("sleep", "sleep_spin"):
        deadline = time.monotonic() + period
        for k in range(n * len(names)):
            name = names[k % len(names)]
            if mode == "sleep":
                delay = deadline - time.monotonic()
                if delay > 0.0:
                    time.sleep(delay)
            else:
                delay = deadline - spin - time.monotonic()
                if delay > 0.0:
                    time.sleep(delay)
                while time.monotonic() < deadline:
                    pass
            t0 = clock()
            works[name]()
            samples[mode][name].append((clock() - t0) / 1e3)
            deadline += period
    result: dict[str, Any] = {"period_ms": period_ms, "spin_us": spin_us, "works": {}}
    for name in names:
        row = {mode: _summary(samples[mode][name]) for mode in MODES}
        tight = row["tight"]["p50_us"]
        row["ratio_p50"] = {m: round(row[m]["p50_us"] / tight, 1) for m in ("sleep", "sleep_spin")}
        result["works"][name] = row
    return result


def stage_ratios(loops: dict[str, Any], lockstep: dict[str, Any], rigs: dict[int, str]) -> dict[str, Any]:
    """Real-time p50 / lockstep p50 per stage, for each loop period whose rig ran in lockstep too.

    ``loops`` is ``hil bench``'s loops section, ``lockstep`` its lockstep section (rows with
    ``config`` and ``stages_us``), ``rigs`` the period -> config map of the loop runs.
    """
    by_config = {r.get("config"): r for r in lockstep.values() if isinstance(r, dict) and "stages_us" in r}
    out: dict[str, Any] = {}
    for key, row in loops.items():
        period = int(key.removesuffix("ms"))
        lock = by_config.get(rigs.get(period))
        if lock is None:
            continue
        entry: dict[str, Any] = {"config": rigs[period], "lockstep_us": {}, "stages": {}}
        stages = {**lock["stages_us"], "tick": lock["compute_us"]}
        for stage, h in stages.items():
            entry["lockstep_us"][stage] = h["p50"]
            cells: dict[str, Any] = {}
            for variant in ("hil", "hil_fifo"):
                real = row[variant]["compute_us"] if stage == "tick" else row[variant]["stages_us"].get(stage)
                if real is None:
                    continue
                cells[variant] = {
                    "realtime_p50_us": real["p50"],
                    "ratio": round(real["p50"] / h["p50"], 1) if h["p50"] else None,
                }
            entry["stages"][stage] = cells
        out[key] = entry
    return out


def format_markdown(section: dict[str, Any]) -> list[str]:
    """The micro table and the per-stage ratio table."""
    lines: list[str] = []
    micro = section.get("micro")
    if micro:
        lines += [
            f"Fixed work, once per {cell(micro['period_ms'])} ms after a sleep vs in a tight loop "
            f"(sleep-then-spin: the last {cell(micro['spin_us'])} us spun):",
            "",
            "| work | tight p50 us | p99 | after sleep p50 us | p99 | after sleep+spin p50 us | p99 | "
            "sleep / tight | sleep+spin / tight |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for name, r in micro["works"].items():
            cells = [name]
            for mode in MODES:
                cells += [cell(r[mode]["p50_us"]), cell(r[mode]["p99_us"])]
            cells += [f"{r['ratio_p50']['sleep']}x", f"{r['ratio_p50']['sleep_spin']}x"]
            lines.append("| " + " | ".join(cells) + " |")
    stages = section.get("stages")
    if stages:
        lines += [
            "",
            "| loop | stage | lockstep p50 us | real time (hil) p50 us | ratio | "
            "real time (hil_fifo) p50 us | ratio |",
            "|---|---|---:|---:|---:|---:|---:|",
        ]
        for key, entry in stages.items():
            for stage, cells in entry["stages"].items():
                row = [key, f"**{stage}**" if stage == "tick" else stage, cell(entry["lockstep_us"][stage])]
                for variant in ("hil", "hil_fifo"):
                    c = cells.get(variant)
                    row += [cell(c["realtime_p50_us"]), f"{c['ratio']}x"] if c else ["-", "-"]
                lines.append("| " + " | ".join(row) + " |")
    elif "stages_skipped" in section:
        lines += ["", f"(per-stage ratios: {section['stages_skipped']})"]
    return lines
