"""``hil identify RECORDING --config CONFIG --out PATH.toml``: a rig's model from a recording.

Reads the ticks of an MCAP recording (``hil run --record`` / ``hil experiment excite --record``, or
``hil record``), fits the rig's model (the beam's: :mod:`hil.experiments.identify.beam`; the
gripper's: :mod:`hil.experiments.identify.gripper`), and writes TOML sections that both the
simulated backend (``[backend.physics]``, ``[backend.noise]``; the beam's position offset as a
``[[backend.faults]]`` offset from t = 0) and the Kalman filter's own model (``[filter]``) take,
each value commented with its 95 % confidence half-width; ``--report`` writes the estimates, the
fit statistics and the open-loop error on the held-out end of the recording.

Bad input is one line and exit 2: not a recording, a recording of another rig kind, a recording
that does not excite what a parameter needs ("not identifiable: ..."), parameters that come out
non-physical. A truncated file is used as far as it is readable, and the output says how much.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.serial.protocol import SENSORS_PERIOD_S
from hil.common.files import write_json_atomic
from hil.config.tomlwrite import dump_toml
from hil.experiments.identify.beam import BeamFit, identify_beam
from hil.experiments.identify.can_log import read_ticks
from hil.experiments.identify.drive import Estimate
from hil.experiments.identify.gripper import GripperFit, identify_gripper
from hil.experiments.identify.recording import Recording, RecordingError

if TYPE_CHECKING:
    from hil.config import HilConfig

EXIT_OK, EXIT_USAGE = 0, 2

# What a parameter may be for the model to describe a rig at all (beyond this: refused).
PHYSICAL: dict[str, tuple[float, float]] = {
    "motor_gain_rad_s_per_V": (1e-3, 10.0),
    "tau_s": (2e-3, 5.0),
    "ball_gain_m_s2": (0.5, 20.0),
    "ball_damping_per_s": (0.0, 20.0),
    "position_sigma_m": (1e-6, 0.05),
    "end_m": (0.01, 1.0),
    # the gripper
    "speed_per_V_mm_s": (0.01, 1000.0),
    "stall_force_mN_per_V": (1.0, 1e5),
    "contact_stiffness_mN_per_mm": (1.0, 1e6),
    "can_diameter_mm": (1.0, 1000.0),
    "mu_static": (1e-3, 5.0),
    "mu_kinetic": (0.0, 5.0),
    "mu_per_mm_s": (0.0, 1.0),
    "force_sigma_mN": (0.0, 1000.0),
    "gap_sigma_mm": (0.0, 10.0),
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
        "--can-mass-g",
        type=float,
        metavar="G",
        help="gripper: the can's weighed mass, g (the friction is fitted relative to its weight; "
        "default: the config's [backend.physics] can_mass_g, else 30 g)",
    )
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
        "analytic beam or gripper on the identified physics and noise and [filter] the identified "
        "model (to learn on in lockstep)",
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


def gripper_sections(fit: GripperFit) -> tuple[dict[str, Any], list[str]]:
    """The gripper's TOML tables of ``fit`` and one comment line per value (its 95 % half-width).

    The command delay over the wire is reported, not written: the simulator applies a command when
    it is written, and a real link's latency is the link's."""
    p = fit.params
    physics = {
        name: p[name].value
        for name in (
            "speed_per_V_mm_s", "tau_s", "stall_force_mN_per_V", "contact_stiffness_mN_per_mm",
            "can_diameter_mm", "mu_static", "mu_kinetic", "mu_per_mm_s",
        )
    }  # fmt: skip
    physics["self_locking"] = False  # the model fitted is the back-drivable drive
    table: dict[str, Any] = {
        "backend": {
            "physics": physics,
            "noise": {"force_sigma_mN": p["force_sigma_mN"].value, "gap_sigma_mm": p["gap_sigma_mm"].value},
        },
        "filter": {"kind": "gripper-kalman", "force_sigma_mN": p["force_sigma_mN"].value},
    }
    notes = [f"# {name} = {e.value:.6g} +- {e.ci95:.2g} {e.unit} (95 %)" for name, e in p.items()]
    return table, notes


def write_sim_config(
    base: Path, out: Path, identified: dict[str, Any], rig: str, model: str = "beam"
) -> None:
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
    old_backend = table.get("backend", {})
    # A simulated base keeps its experimenter and start (the gripper's [backend.disturbance], ...).
    kept = {
        key: value
        for key, value in old_backend.items()
        if old_backend.get("kind") == "sim" and key in ("disturbance", "initial")
    }
    table["backend"] = {"kind": "sim", "model": model, **kept, **backend}
    old_filter = table.get("filter", {})
    new_filter = identified["filter"]
    if "kind" not in new_filter or old_filter.get("kind") == new_filter["kind"]:
        table["filter"] = {**old_filter, **new_filter}
    # else: the base's own filter stays (the identified values are in the --out file for it)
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
    mu_s, mu_k = params.get("mu_static"), params.get("mu_kinetic")
    if mu_s is not None and mu_k is not None and mu_k.value > mu_s.value:
        return f"mu_kinetic = {mu_k.value:.4g} exceeds mu_static = {mu_s.value:.4g}"
    return None


Fitter = Callable[
    [argparse.Namespace, "HilConfig"], tuple[Recording, "BeamFit | GripperFit", dict[str, Any], str]
]
"""A rig kind's identification: the recording, the fit, the tables written and a one-line summary."""


def _read(args: argparse.Namespace, config: HilConfig, needs: str, kind: str) -> Recording:
    """The recording (by its extension: an MCAP recording, or a CAN log decoded through the
    config's CAN backend), refused (one line) when it is of another rig kind than the config's."""
    rec = read_ticks(args.recording, config, args.rig)
    if needs not in rec.sensors:
        raise RecordingError(
            f"{args.recording}: a recording of another rig kind "
            f"(sensors {', '.join(rec.sensors)}), not a {kind}"
        )
    if rec.note:
        print(f"hil identify: {args.recording}: {rec.note}", file=sys.stderr)
    if len(rec.t):
        # Time from the first tick: a recording's clock may be the epoch (~1.7e9 s), where a float
        # resolves only ~0.2 us and the fits' alignment of 5 ms sub-steps to samples would fail.
        rec.t = rec.t - rec.t[0]
    return rec


def _hold_out(args: argparse.Namespace, rec: Recording) -> float:
    return float(args.hold_out) if rec.t[-1] - rec.t[0] > 2 * args.hold_out else 0.0


def _fit_beam(args: argparse.Namespace, config: HilConfig) -> tuple[Recording, BeamFit, dict[str, Any], str]:
    from hil.config import KalmanConfig

    rec = _read(args, config, "ball_position_m", "beam")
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
        hold_out_s=_hold_out(args, rec),
    )
    problem = non_physical(fit.params)
    if problem is not None:
        raise RecordingError(f"non-physical fit: {problem}; nothing written")
    voltage_max = getattr(physics, "voltage_max_V", 10.0)
    table, notes = sections(fit, voltage_max, getattr(physics, "end_m", model.model_end_m))
    held = fit.fit.get("held_out")
    tail = ""
    if held:
        tail = (
            f"; open loop on the held-out {held['seconds']:.0f} s: angle "
            f"{held['angle_rms_rad'] * 1e3:.2f} mrad, ball {held['ball_rms_m'] * 1e3:.2f} mm RMS"
        )
    p = fit.params
    summary = (
        f"K {p['motor_gain_rad_s_per_V'].value:.4f} rad/s/V, "
        f"tau {p['tau_s'].value * 1e3:.1f} ms, position offset {p['position_offset_m'].value * 1e3:.2f} mm, "
        f"noise {p['position_sigma_m'].value * 1e3:.2f} mm{tail}"
    )
    return rec, fit, {"table": table, "notes": notes, "into": "any beam's"}, summary


def _fit_gripper(
    args: argparse.Namespace, config: HilConfig
) -> tuple[Recording, GripperFit, dict[str, Any], str]:
    from hil.config.gripper import GripperNoise, GripperPhysics

    rec = _read(args, config, "force_mN", "gripper")
    physics = getattr(config.backend, "physics", None)
    # The nominal model (start values, and the reference the open-loop test compares with) is the
    # shipped one; the rig's geometry (gap range, can, gravity) is the config's where it has it.
    nominal = GripperPhysics()
    geometry = physics if isinstance(physics, GripperPhysics) else nominal
    noise = getattr(config.backend, "noise", None)
    noise = noise if isinstance(noise, GripperNoise) else GripperNoise()
    mass_g = args.can_mass_g if args.can_mass_g is not None else geometry.can_mass_g
    if not (math.isfinite(mass_g) and 0.0 < mass_g <= 10000.0):
        raise RecordingError(f"--can-mass-g {mass_g!r}: a can's mass in (0, 10000] g is needed")
    fit = identify_gripper(
        rec,
        mass_g=mass_g,
        g_m_s2=geometry.g_m_s2,
        # A rig on the serial ICD samples its slip every SENSORS frame; a simulator at each tick.
        sample_s=SENSORS_PERIOD_S if config.backend.kind == "serial" else None,
        slip_max_mm_s=noise.slip_max_mm_s,
        nominal=nominal,
        gap_max_mm=geometry.gap_max_mm,
        force_max_mN=noise.force_max_mN,
        period_s=config.rig.period_s,
        quanta=(noise.gap_quantum_mm, noise.force_quantum_mN),
        hold_out_s=_hold_out(args, rec),
    )
    problem = non_physical(fit.params)
    if problem is not None:
        raise RecordingError(f"non-physical fit: {problem}; nothing written")
    table, notes = gripper_sections(fit)
    notes.append(
        f"# (friction relative to the can's weight: {mass_g:g} g, given by --can-mass-g or the config)"
    )
    held = fit.fit.get("held_out")
    tail = ""
    if held and held["gap_free_rms_mm"] is not None and held["force_contact_rms_mN"] is not None:
        tail = (
            f"; open loop on the held-out {held['seconds']:.0f} s: gap {held['gap_free_rms_mm']:.3f} mm, "
            f"force {held['force_contact_rms_mN']:.1f} mN RMS"
        )
    p = fit.params
    summary = (
        f"{p['stall_force_mN_per_V'].value:.1f} mN/V, K_v {p['speed_per_V_mm_s'].value:.3f} mm/s/V, "
        f"tau {p['tau_s'].value * 1e3:.1f} ms, mu_s {p['mu_static'].value:.3f}, "
        f"mu_k {p['mu_kinetic'].value:.3f}, mu_v {p['mu_per_mm_s'].value:.4f} per mm/s{tail}"
    )
    return rec, fit, {"table": table, "notes": notes, "into": "any gripper's"}, summary


def run(args: argparse.Namespace) -> int:
    from hil.config import load_config

    config = load_config(args.config)
    fitters: dict[str, Fitter] = {"beam": _fit_beam, "gripper": _fit_gripper}
    fitter = fitters.get(config.rig.kind)
    if fitter is None:
        print(
            f"hil identify: rig kind {config.rig.kind!r}: only {' and '.join(fitters)} models are identified",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        rec, fit, written, summary = fitter(args, config)
    except RecordingError as exc:
        print(f"hil identify: {exc}", file=sys.stderr)
        return EXIT_USAGE
    table = written["table"]
    span = rec.t[-1] - rec.t[0]
    header = [
        f"# hil identify {args.recording} (rig {rec.rig}, {len(rec)} ticks over {span:.1f} s"
        + (f"; {rec.note}" if rec.note else "")
        + ")",
        "# Estimates with 95 % confidence half-widths:",
        *written["notes"],
        f"# Merge into a rig config: [backend.*] into a simulated rig's, [filter] into {written['into']}.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(header) + dump_toml(table))
    if args.sim_out is not None:
        write_sim_config(args.config, args.sim_out, table, rec.rig, config.rig.kind)
    report = {
        "recording": str(args.recording),
        "rig": rec.rig,
        "note": rec.note,
        "params": {k: e.to_dict() for k, e in fit.params.items()},
        "fit": fit.fit,
    }
    if args.report is not None:
        write_json_atomic(args.report, report)
    print(f"hil identify: {summary}; wrote {args.out}", file=sys.stderr)
    return EXIT_OK
