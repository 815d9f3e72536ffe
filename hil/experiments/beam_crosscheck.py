"""``hil experiment beam-crosscheck``: the analytic and the pybullet beam, side by side, open loop.

Both simulators get the physics and start of one config (``--config``, default
``deploy/beam-bullet.toml``) with the sensor noise and the surface roughness switched off, so that
the only difference left is the model. They are driven on one virtual clock by the same seeded
open-loop command: random steps within +-amplitude_V, each held for 1 to 10 ticks. When either ball
reaches an end (|x| >= end_m or an end-contact switch), both are reset to the start and a new
segment begins. The summary reports RMS and max differences of the true ball position and beam
angle over the whole run and per segment (each segment ends at its first end hit).

``--seeds 0-9`` runs several command sequences on the executor seam (:mod:`hil.experiments.executor`:
``--executor``, ``--results``, ``--resume``); the summary then holds ``per_seed``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "beam-bullet.toml"
QUIET_FIELDS = {
    "position_sigma_m": 0.0,
    "outlier_probability": 0.0,
    "outlier_max_m": 0.0,
    "position_quantum_m": 0.0,
    "angle_sigma_rad": 0.0,
    "angle_quantum_rad": 0.0,
}
HOLD_TICKS = (1, 10)  # a random step is held for this many ticks (inclusive)
END_TOL_M = 0.0002  # the bullet ball rests a few micrometres beyond end_m against its stop


@dataclass
class Trace:
    """What the crosscheck recorded, one entry per tick (s, V, m, rad)."""

    t: list[float]
    command_V: list[float]
    analytic_x: list[float]
    bullet_x: list[float]
    analytic_th: list[float]
    bullet_th: list[float]
    restarts_t: list[float]


def _stats(a: list[float], b: list[float]) -> dict[str, float]:
    """RMS and max of |a - b| (NaN for empty lists)."""
    if not a:
        return {"rms": math.nan, "max": math.nan}
    d = np.abs(np.asarray(a) - np.asarray(b))
    return {"rms": float(np.sqrt(np.mean(d * d))), "max": float(np.max(d))}


def _diffs(trace: Trace, lo: int, hi: int) -> dict[str, float]:
    pos = _stats(trace.analytic_x[lo:hi], trace.bullet_x[lo:hi])
    ang = _stats(trace.analytic_th[lo:hi], trace.bullet_th[lo:hi])
    return {
        "rms_position_m": pos["rms"],
        "max_position_m": pos["max"],
        "rms_angle_rad": ang["rms"],
        "max_angle_rad": ang["max"],
    }


def commands(seed: int, ticks: int, amplitude_V: float) -> list[float]:
    """The seeded open-loop command: random levels in +-amplitude_V (V), each held 1-10 ticks."""
    rng = np.random.default_rng(seed)
    out: list[float] = []
    while len(out) < ticks:
        level = float(rng.uniform(-amplitude_V, amplitude_V))
        out.extend([level] * int(rng.integers(HOLD_TICKS[0], HOLD_TICKS[1] + 1)))
    return out[:ticks]


def crosscheck(
    config: Any,
    *,
    seed: int = 0,
    duration_s: float = 10.0,
    period_s: float = 0.05,
    amplitude_V: float = 4.0,
) -> tuple[dict[str, Any], Trace]:
    """Run both beams from ``config``'s start under one command sequence and compare them.

    Args:
        config: a :class:`~hil.config.HilConfig` whose backend has beam ``physics`` and ``initial``
            tables (an analytic or a bullet beam); a bullet backend also lends its pybullet settings.
        seed: seed of the command sequence.
        duration_s: length of the run, s.
        period_s: tick, s (the command changes at most once per tick).
        amplitude_V: the command stays within +-amplitude_V.

    Returns:
        The summary (overall and per-segment differences) and the recorded trace.

    Raises:
        ValueError: if the config's backend is not a beam.
        BackendError: if pybullet is missing or cannot connect.
    """
    from hil.config import BeamNoise, SimBackendConfig
    from hil.config.bullet import BulletBeamConfig
    from hil.core.backend import Command
    from hil.core.clock import VirtualClock
    from sim_backends.beam import BeamSim
    from sim_backends.bullet import create_bullet

    backend = config.backend
    if getattr(backend, "model", None) != "beam" or not hasattr(backend, "physics"):
        raise ValueError(f"beam crosscheck needs a beam backend, not {type(backend).__name__}")
    # Noise and roughness off: both draw from their generators in different amounts per tick, so
    # left on they would compare two random walks rather than two models.
    physics = replace(backend.physics, roughness_m_s_sqrt_s=0.0)
    initial = replace(backend.initial, position_spread_m=0.0)
    noise = BeamNoise(**QUIET_FIELDS)
    bullet_cfg = (
        replace(backend, physics=physics, noise=noise, initial=initial, faults=(), gui=False)
        if isinstance(backend, BulletBeamConfig)
        else BulletBeamConfig(physics=physics, noise=noise, initial=initial)
    )
    analytic_cfg = SimBackendConfig(physics=physics, noise=noise, initial=initial)
    clock = VirtualClock()
    analytic = BeamSim(analytic_cfg, clock=clock, seed=seed)
    bullet = create_bullet(bullet_cfg, clock=clock, seed=seed)
    ticks = round(duration_s / period_s)
    sequence = commands(seed, ticks, amplitude_V)
    trace = Trace([], [], [], [], [], [], [])
    segments: list[dict[str, Any]] = []
    start = 0
    end = physics.end_m - END_TOL_M
    try:
        analytic.open()
        bullet.open()
        for k, u in enumerate(sequence):
            command = Command(np.array([u]))
            analytic.write(command)
            bullet.write(command)
            clock.advance(period_s)
            ra, rb = analytic.read(), bullet.read()
            ta, tb = analytic.truth, bullet.truth
            trace.t.append(clock.now())
            trace.command_V.append(u)
            trace.analytic_x.append(ta["ball_position_m"])
            trace.bullet_x.append(tb["ball_position_m"])
            trace.analytic_th.append(ta["beam_angle_rad"])
            trace.bullet_th.append(tb["beam_angle_rad"])
            hit = _hit(ra.values, ta["ball_position_m"], end) or _hit(rb.values, tb["ball_position_m"], end)
            if hit or k == ticks - 1:
                segments.append(
                    {
                        "start_s": round(trace.t[start] - period_s, 6),
                        "ticks": k + 1 - start,
                        "end_hit": hit,
                        "analytic_end": _hit(ra.values, ta["ball_position_m"], end),
                        "bullet_end": _hit(rb.values, tb["ball_position_m"], end),
                        **_diffs(trace, start, k + 1),
                    }
                )
                start = k + 1
                if hit and k < ticks - 1:
                    # Both restart from the configured start at the same moment.
                    analytic.reset(seed)
                    bullet.reset(seed)
                    trace.restarts_t.append(clock.now())
    finally:
        analytic.close()
        bullet.close()
    summary = {
        "experiment": "beam-crosscheck",
        "seed": seed,
        "duration_s": duration_s,
        "period_s": period_s,
        "amplitude_V": amplitude_V,
        "start_position_m": initial.position_m,
        "start_angle_deg": initial.angle_deg,
        "ticks": ticks,
        "end_hits": sum(1 for s in segments if s["end_hit"]),
        "overall": _diffs(trace, 0, ticks),
        "first_segment": segments[0] if segments else None,
        "segments": segments,
    }
    return summary, trace


def _hit(values: np.ndarray, x: float, end: float) -> str | None:
    """``"left"``/``"right"`` when the ball is at an end (switch closed or |x| at the stop), else None."""
    if values[2] >= 0.5 or x <= -end:
        return "left"
    if values[3] >= 0.5 or x >= end:
        return "right"
    return None


def plot(trace: Trace, path: Path, title: str) -> None:
    """PNG of both trajectories (ball position and beam angle against time, restarts marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_x, ax_th, ax_u) = plt.subplots(3, 1, sharex=True, figsize=(9, 7), dpi=110)
    ax_x.plot(trace.t, trace.analytic_x, lw=1.0, label="analytic")
    ax_x.plot(trace.t, trace.bullet_x, lw=1.0, ls="--", label="pybullet")
    ax_x.set_ylabel("ball position (m)")
    ax_x.legend(loc="upper right")
    ax_th.plot(trace.t, np.degrees(trace.analytic_th), lw=1.0, label="analytic")
    ax_th.plot(trace.t, np.degrees(trace.bullet_th), lw=1.0, ls="--", label="pybullet")
    ax_th.set_ylabel("beam angle (deg)")
    ax_u.step(trace.t, trace.command_V, where="pre", lw=0.8, color="k")
    ax_u.set_ylabel("command (V)")
    ax_u.set_xlabel("time (s)")
    for ax in (ax_x, ax_th, ax_u):
        for t in trace.restarts_t:
            ax.axvline(t, color="grey", lw=0.6, ls=":")
    ax_x.set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options, for the CLI's ``experiment beam-crosscheck`` sub-parser."""
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="rig config (a beam backend)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the command sequence")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="run length, s")
    parser.add_argument("--amplitude", type=float, default=4.0, metavar="V", help="command range +-V")
    parser.add_argument("--summary", type=Path, metavar="PATH", help="write the summary JSON here")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write crosscheck.png here")
    parser.add_argument("--quiet", action="store_true", help="no per-seed progress")
    from hil.experiments.executor import add_seed_arguments

    add_seed_arguments(parser)


def crosscheck_seed(config: Any, seed: int, duration_s: float, amplitude_V: float) -> dict[str, Any]:
    """One seed's summary with its trace (``"trace"``, for the plot): the seam's unit of work."""
    summary, trace = crosscheck(
        config, seed=seed, duration_s=duration_s, period_s=config.rig.period_s, amplitude_V=amplitude_V
    )
    return {**summary, "trace": dataclasses.asdict(trace)}


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0, 1 if a seed raised).

    Raises:
        SeamError: for a bad ``--seeds`` or ``--executor``, or ``--resume`` on another run's results.
    """
    from hil.common.files import write_json_atomic
    from hil.config import load_config
    from hil.experiments.executor import (
        Unit,
        file_sha256,
        one_or_many,
        run_units,
        seam_from_args,
        seeds_of,
    )

    config = load_config(args.config)
    seeds = seeds_of(args)
    spec, results = seam_from_args(args, "beam-crosscheck", args.summary, args.jobs)
    units = [
        Unit(str(s), s, functools.partial(crosscheck_seed, config, s, args.duration, args.amplitude))
        for s in seeds
    ]
    options = {
        "config": str(args.config),
        "config_sha256": file_sha256(Path(args.config)),
        "duration_s": args.duration,
        "amplitude_V": args.amplitude,
    }
    finished = run_units(
        "beam-crosscheck",
        units,
        options,
        executor=spec,
        results=results,
        resume=args.resume,
        quiet=getattr(args, "quiet", False) or len(seeds) == 1,
        metric=lambda r: r["overall"]["rms_position_m"] * 1e3,
        metric_name="position RMS mm",
        describe=lambda _k, r: f"{r['ticks']} ticks, {r['end_hits']} end hits",
    )
    traces = {k: r.pop("trace") for k, r in finished.results.items()}
    for r in finished.results.values():
        r["config"] = str(args.config)
    summary = one_or_many("beam-crosscheck", seeds, finished)
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    done = [s for s in seeds if str(s) in finished.results]
    if args.plots is not None and done:
        plot(
            Trace(**traces[str(done[0])]),
            args.plots / "crosscheck.png",
            f"analytic vs pybullet beam, seed {done[0]}",
        )
    for s in done:
        one = finished.results[str(s)]
        o, first = one["overall"], one["first_segment"]
        print(
            f"beam-crosscheck: seed {s}: {one['ticks']} ticks, {one['end_hits']} end hits; overall position "
            f"RMS {o['rms_position_m'] * 1e3:.2f} mm max {o['max_position_m'] * 1e3:.2f} mm, angle RMS "
            f"{math.degrees(o['rms_angle_rad']):.3f} deg max {math.degrees(o['max_angle_rad']):.3f} deg; "
            f"first segment ({first['ticks']} ticks) position RMS {first['rms_position_m'] * 1e3:.2f} mm",
            file=sys.stderr,
        )
    return finished.exit_code("beam-crosscheck")


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m``); ``hil experiment`` calls :func:`run` directly."""
    parser = argparse.ArgumentParser(prog="beam-crosscheck", description=__doc__)
    add_arguments(parser)
    from hil.experiments.executor import one_line_errors

    with one_line_errors("beam-crosscheck"):
        return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
