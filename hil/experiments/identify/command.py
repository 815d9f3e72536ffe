"""``hil identify RECORDING --config CONFIG --out PATH.toml``: a rig's model from a recording.

Reads the ticks of an MCAP recording (``hil run --record`` / ``hil experiment excite --record``, or
``hil record``), fits the rig's model (:mod:`hil.experiments.identify.beam`), and writes TOML
sections that both the simulated backend (``[backend.physics]``, ``[backend.noise]``, the position
offset as a ``[[backend.faults]]`` offset from t = 0) and the Kalman filter's own model
(``[filter]``) take, each value commented with its 95 % confidence half-width; ``--report`` writes
the estimates, the fit statistics and the open-loop error on the held-out end of the recording.

Bad input is one line and exit 2: not a recording, a recording of another rig kind, a recording
that does not excite what a parameter needs ("not identifiable: ..."), parameters that come out
non-physical. A truncated file is used as far as it is readable, and the output says how much.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from hil.common.files import write_json_atomic
from hil.config.tomlwrite import dump_toml
from hil.experiments.identify.beam import BeamFit, Estimate, identify_beam
from hil.experiments.identify.can_log import read_ticks
from hil.experiments.identify.recording import RecordingError

EXIT_OK, EXIT_USAGE = 0, 2

# What a parameter may be for the model to describe a rig at all (beyond this: refused).
PHYSICAL: dict[str, tuple[float, float]] = {
    "motor_gain_rad_s_per_V": (1e-3, 10.0),
    "tau_s": (2e-3, 5.0),
    "ball_gain_m_s2": (0.5, 20.0),
    "ball_damping_per_s": (0.0, 20.0),
    "position_sigma_m": (1e-6, 0.05),
    "end_m": (0.01, 1.0),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recording", type=Path, help="MCAP file with the rig's ticks, or a CAN log (.blf, .asc, ...)"
    )
    parser.add_argument(
        "--config", type=Path, required=True, help="the rig's config (its geometry, nominal model)"
    )
    parser.add_argument(
        "--out", type=Path, required=True, metavar="PATH.toml", help="the identified sections"
    )
    parser.add_argument("--rig", help="the rig id when the recording holds several")
    parser.add_argument(
        "--hold-out",
        type=float,
        default=30.0,
        metavar="S",
        help="leave the last S seconds out of the fit and measure the open-loop error there (default 30)",
    )
    parser.add_argument("--report", type=Path, metavar="PATH.json", help="estimates, fit and open-loop error")
    parser.add_argument(
        "--sim-out",
        type=Path,
        metavar="PATH.toml",
        help="also a whole config of the identified simulator: --config's rig with [backend] the "
        "analytic beam on the identified physics and noise and [filter] the identified model (to learn "
        "on in lockstep)",
    )


def sections(fit: BeamFit, voltage_max_V: float, end_m: float) -> tuple[dict[str, Any], list[str]]:
    """The TOML tables of ``fit`` and one comment line per value (its confidence half-width).

    The end stops are written only where the data show them elsewhere than ``end_m`` (the config's),
    beyond their interval: a task's failure line at the nominal end must stay reachable."""
    p = fit.params
    k, tau = p["motor_gain_rad_s_per_V"], p["tau_s"]
    g_eff, c = p["ball_gain_m_s2"], p["ball_damping_per_s"]
    g_equiv = g_eff.value / (5.0 / 7.0)  # the simulator's and the filter's ball model is (5/7) g
    offset = p["position_offset_m"]
    table: dict[str, Any] = {
        "backend": {
            "physics": {
                "tau_s": tau.value,
                "rate_at_full_rad_s": k.value * voltage_max_V,
                "g_m_s2": g_equiv,
                "ball_damping_per_s": c.value,
            },
            "noise": {
                "position_sigma_m": p["position_sigma_m"].value,
                "outlier_probability": min(max(p["outlier_probability"].value, 0.0), 1.0),
                "outlier_max_m": p["outlier_max_m"].value,
            },
            "faults": [
                {"kind": "offset", "sensor": "ball_position_m", "start_s": 0.0, "magnitude": offset.value}
            ],
        },
        "filter": {
            "model_motor_gain_rad_s_per_V": k.value,
            "model_tau_s": tau.value,
            "model_g_m_s2": g_equiv,
            "position_sigma_m": p["position_sigma_m"].value,
            "position_offset_m": offset.value,
        },
    }
    end = p["end_m"]
    if abs(end.value - end_m) > end.ci95:
        table["backend"]["physics"]["end_m"] = end.value
        table["filter"]["model_end_m"] = end.value
    angle = p.get("angle_offset_rad")
    if angle is not None and abs(angle.value) > angle.ci95:  # only an offset the data shows
        table["filter"]["angle_offset_rad"] = angle.value
    notes = [f"# {name} = {e.value:.6g} +- {e.ci95:.2g} {e.unit} (95 %)" for name, e in p.items()]
    return table, notes


def write_sim_config(base: Path, out: Path, identified: dict[str, Any], rig: str) -> None:
    """``base``'s config with the identified simulator as its backend and the identified model in
    its filter; its rig id gets ``-identified`` (checkpoints of its own). Checked by loading it.

    Raises:
        ConfigError: if the result does not load (it names the file).
    """
    import tomllib

    from hil.config import load_config

    with base.open("rb") as f:
        table = tomllib.load(f)
    table.setdefault("rig", {})
    table["rig"]["id"] = f"{table['rig'].get('id', rig)}-identified"
    backend = identified["backend"]
    table["backend"] = {"kind": "sim", "model": "beam", **backend}
    table["filter"] = {**table.get("filter", {}), **identified["filter"]}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        f"# The simulator hil identify made of {base} ({rig}): learn on it in lockstep.\n" + dump_toml(table)
    )
    load_config(out)


def non_physical(params: dict[str, Estimate]) -> str | None:
    for name, (lo, hi) in PHYSICAL.items():
        e = params.get(name)
        if e is not None and not (lo <= e.value <= hi and math.isfinite(e.value)):
            return f"{name} = {e.value:.4g} {e.unit} is outside [{lo:g}, {hi:g}]"
    return None


def run(args: argparse.Namespace) -> int:
    from hil.config import KalmanConfig, load_config

    config = load_config(args.config)
    if config.rig.kind != "beam":
        print(
            f"hil identify: rig kind {config.rig.kind!r}: only the beam's model is identified so far",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        # By extension: an MCAP recording, or a CAN log decoded through the config's CAN backend.
        rec = read_ticks(args.recording, config, args.rig)
        if "ball_position_m" not in rec.sensors:
            raise RecordingError(
                f"{args.recording}: a recording of another rig kind "
                f"(sensors {', '.join(rec.sensors)}), not a beam"
            )
        if rec.note:
            print(f"hil identify: {args.recording}: {rec.note}", file=sys.stderr)
        model = config.filter if isinstance(config.filter, KalmanConfig) else KalmanConfig()
        physics = getattr(config.backend, "physics", None)
        bumper_deg = getattr(physics, "bumper_deg", model.model_bumper_deg)
        fit = identify_beam(
            rec,
            bumper_rad=math.radians(bumper_deg),
            k0=model.model_motor_gain_rad_s_per_V,
            tau0=model.model_tau_s,
            g=model.model_g_m_s2,
            period_s=config.rig.period_s,
            hold_out_s=args.hold_out if rec.t[-1] - rec.t[0] > 2 * args.hold_out else 0.0,
        )
    except RecordingError as exc:
        print(f"hil identify: {exc}", file=sys.stderr)
        return EXIT_USAGE
    problem = non_physical(fit.params)
    if problem is not None:
        print(f"hil identify: non-physical fit: {problem}; nothing written", file=sys.stderr)
        return EXIT_USAGE
    voltage_max = getattr(physics, "voltage_max_V", 10.0)
    table, notes = sections(fit, voltage_max, getattr(physics, "end_m", model.model_end_m))
    span = rec.t[-1] - rec.t[0]
    header = [
        f"# hil identify {args.recording} (rig {rec.rig}, {len(rec)} ticks over {span:.1f} s"
        + (f"; {rec.note}" if rec.note else "")
        + ")",
        "# Estimates with 95 % confidence half-widths:",
        *notes,
        "# Merge into a rig config: [backend.*] into a simulated rig's, [filter] into any beam's.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(header) + dump_toml(table))
    if args.sim_out is not None:
        write_sim_config(args.config, args.sim_out, table, rec.rig)
    report = {
        "recording": str(args.recording),
        "rig": rec.rig,
        "note": rec.note,
        "params": {k: e.to_dict() for k, e in fit.params.items()},
        "fit": fit.fit,
    }
    if args.report is not None:
        write_json_atomic(args.report, report)
    held = fit.fit.get("held_out")
    tail = ""
    if held:
        tail = (
            f"; open loop on the held-out {held['seconds']:.0f} s: angle "
            f"{held['angle_rms_rad'] * 1e3:.2f} mrad, ball {held['ball_rms_m'] * 1e3:.2f} mm RMS"
        )
    p = fit.params
    print(
        f"hil identify: K {p['motor_gain_rad_s_per_V'].value:.4f} rad/s/V, "
        f"tau {p['tau_s'].value * 1e3:.1f} ms, position offset {p['position_offset_m'].value * 1e3:.2f} mm, "
        f"noise {p['position_sigma_m'].value * 1e3:.2f} mm{tail}; wrote {args.out}",
        file=sys.stderr,
    )
    return EXIT_OK
