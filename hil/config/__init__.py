"""Rig configuration: one TOML file per rig, loaded into frozen dataclasses.

Every section below is a table in the file (``[rig]``, ``[backend]``, ``[backend.physics]``, ...).
Every key has a default except ``rig.id``, so a config only says what differs; unknown keys, wrong
types and out-of-range values are refused with one line naming the file and the dotted key
(:class:`hil.common.errors.ConfigError`), and the CLI exits with code 2. ``deploy/beam-sim.toml`` is the
annotated example.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from hil.common.errors import ConfigError

# Re-exported: every rig's config types are reachable as hil.config.<Name>.
from hil.config.beam import BeamInitial as BeamInitial
from hil.config.beam import BeamNoise as BeamNoise
from hil.config.beam import BeamPhysics as BeamPhysics
from hil.config.beam import BeamSimConfig as BeamSimConfig
from hil.config.beam import SimBackendConfig as SimBackendConfig
from hil.config.bullet import BulletBeamConfig as BulletBeamConfig
from hil.config.bullet import BulletGripperConfig as BulletGripperConfig
from hil.config.drivers import CanBackendConfig as CanBackendConfig
from hil.config.drivers import SerialBackendConfig as SerialBackendConfig
from hil.config.fault import FaultConfig as FaultConfig
from hil.config.gripper import GripperSimConfig as GripperSimConfig
from hil.config.plugins import PluginKinds, plugin_for
from hil.config.tomlconf import build, extensible, field_range, load_toml

# -- filter ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KalmanConfig:
    """``[filter]``: the estimator. ``kind = "differencing"`` selects seed 000's finite differences.

    Everything here is the estimator's *belief* about the rig: the plant model, the sensor noise and
    the geometry it assumes. A real rig's motor constant, time constant and noise are only known
    approximately, so the filter never reads a simulated rig's ``[backend.physics]`` or
    ``[backend.noise]`` (the simulated truth, which a rig on a wire does not have); the defaults are
    the nominal rig's values.
    """

    kind: Literal["kalman", "differencing"] = "kalman"
    model_motor_gain_rad_s_per_V: float = field(default=0.2, metadata=field_range(1e-4, 1000.0))
    """Motor gain K of the assumed model th'' = (K u - th') / tau: steady-state beam rate per volt,
    rad/s per V (the nominal rig: 2 rad/s at 10 V)."""
    model_tau_s: float = field(default=0.1, metadata=field_range(0.001, 10.0))
    """Motor time constant tau of the assumed model, s."""
    model_g_m_s2: float = field(default=9.81, metadata=field_range(0.0, 100.0))
    """Gravity in the assumed ball model x'' = -(5/7) g th, m/s^2."""
    model_bumper_deg: float = field(default=20.0, metadata=field_range(1.0, 60.0))
    """Where the assumed beam bumpers are, deg: an estimate beyond them is projected back."""
    model_end_m: float = field(default=0.19, metadata=field_range(0.01, 1.0))
    """Where the ball is when an end-contact switch closes, m (the estimate is put there)."""
    position_sigma_m: float = field(default=0.002, metadata=field_range(1e-6, 1.0))
    """Measurement noise assumed for the ball position (R)."""
    angle_sigma_rad: float = field(default=math.radians(0.2), metadata=field_range(1e-7, 1.0))
    """Measurement noise assumed for the beam angle (R), rad."""
    ball_accel_sigma_m_s2: float = field(default=0.3, metadata=field_range(1e-6, 100.0))
    """Process noise: unmodelled ball acceleration (nonlinearity, roughness, bumps)."""
    beam_accel_sigma_rad_s2: float = field(default=3.0, metadata=field_range(1e-6, 1000.0))
    """Process noise: unmodelled beam acceleration (bumper impacts, motor load)."""
    gate_sigma: float = field(default=4.0, metadata=field_range(1.0, 100.0))
    """Innovations beyond this many standard deviations are rejected as outliers."""
    gate_max_rejects: int = field(default=4, metadata=field_range(0, 1000))
    """After this many consecutive rejections a measurement is accepted to re-synchronise."""


@dataclass(frozen=True)
class RawFilterConfig:
    """``[filter]`` with ``kind = "raw"``: sensor values as read, a missing value replaced by the
    last good one (the gripper: its controller uses slip and force as measured, as in seed 001)."""

    kind: Literal["raw"] = "raw"


@dataclass(frozen=True)
class GripperKalmanConfig:
    """``[filter]`` with ``kind = "gripper-kalman"``: the gripper's Kalman filter on force and slip
    (:class:`hil.core.filters.GripperKalmanFilter`). The sensor noise is the filter's belief, from the
    sensors' datasheet-level resolution (never the simulator's ``[backend.noise]``)."""

    kind: Literal["gripper-kalman"] = "gripper-kalman"
    force_sigma_mN: float = field(default=5.0, metadata=field_range(0.0, 1000.0))
    """Assumed white noise of the strain-gauge bridge, mN."""
    force_quantum_mN: float = field(default=2.0, metadata=field_range(0.0, 1000.0))
    """Assumed resolution of the force reading, mN (adds q^2/12 to the measurement variance)."""
    force_max_mN: float = field(default=2500.0, metadata=field_range(1.0, 1e6))
    """The force sensor's full scale, mN: the estimate stays within 0..force_max."""
    slip_sigma_mm_s: float = field(default=0.3, metadata=field_range(0.0, 100.0))
    """Assumed count jitter of the slip roller, mm/s."""
    slip_quantum_mm_s: float = field(default=0.5, metadata=field_range(0.0, 100.0))
    """Assumed resolution of the slip reading, mm/s."""
    force_accel_sigma_mN_s2: float = field(default=2.0e4, metadata=field_range(1.0, 1e9))
    """Process noise of the force, mN/s^2: in normal operation the drive's force rate changes by
    its full ~20 N/s over about a second; faster changes (a drop, the can put back, a squeeze
    from the open gripper) are steps, which the gate hands to the filter by re-centring."""
    slip_step_sigma_mm_s: float = field(default=20.0, metadata=field_range(0.01, 1000.0))
    """Process noise of the slip per tick, mm/s (a slip starts and stops within a tick)."""
    gate_sigma: float = field(default=5.0, metadata=field_range(1.0, 100.0))
    """Innovations beyond this many standard deviations are rejected ..."""
    gate_max_rejects: int = field(default=1, metadata=field_range(0, 1000))
    """... for at most this many consecutive ticks; then the filter re-centres on the reading."""


FilterConfig = KalmanConfig | RawFilterConfig | GripperKalmanConfig


# -- task ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BeamTaskConfig:
    """``[task]``: reinforcement, failure and recovery of the ball balancer (seed 000)."""

    kind: Literal["beam-balance"] = "beam-balance"
    fail_position_m: float = field(default=0.19, metadata=field_range(0.01, 1.0))
    """|x| >= fail_position_m (or an end-contact switch) is a failure: r = -1 (eq. 19)."""
    action_gain_V: float = field(default=10.0, metadata=field_range(0.0, 100.0))
    """The learner's action is multiplied by this gain to give the motor voltage (seed 000)."""
    recovery_angle_deg: float = field(default=3.0, metadata=field_range(0.0, 60.0))
    """After a failure the beam is tilted toward the opposite side, to this angle ..."""
    recovery_gain_V_per_rad: float = field(default=60.0, metadata=field_range(0.0, 1e5))
    """... by a proportional servo on the beam angle (V per rad of angle error) ..."""
    recovery_voltage_V: float = field(default=4.0, metadata=field_range(0.0, 100.0))
    """... whose command is limited to +-recovery_voltage_V ..."""
    recovery_exit_m: float = field(default=0.15, metadata=field_range(0.0, 1.0))
    """... until the ball is back inside |x| < recovery_exit_m; then the learner takes over."""
    recovery_timeout_s: float = field(default=10.0, metadata=field_range(0.1, 3600.0))
    """A recovery that takes longer is a fault (the ball is stuck): the rig goes to its safe state."""


@dataclass(frozen=True)
class GripperRewards:
    """Rewards and punishments of seed 001 Fig. 4 (the OCR of the figure is garbled; this is our
    reading: fixed parts and parts growing with the time t_s (s) spent in the state left, so that
    leaving a bad state quickly pays more and staying in it costs more).

    r = base + per_s * t_in_previous_state for each transition kind below.
    """

    ok_k: float = field(default=20.0, metadata=field_range(0.0, 1e6))
    """Staying in OK: R = k (2500 - F) / (2500 (1 + t_ok)), k = 20 (seed 001, section 5)."""
    into_ok_from_slipping: float = 5.0
    into_ok_from_crushing: float = 10.0
    into_ok_from_not_touching: float = 5.0
    into_slipping: float = -10.0
    into_crushing: float = -2.0
    into_not_touching: float = -10.0
    """Losing contact without a drop (fingers opened)."""
    drop: float = -50.0
    """The failure: the object was dropped (the paper's -inf arcs "should never occur"; a finite
    punishment keeps eq. (2) finite)."""


@dataclass(frozen=True)
class GripperTaskConfig:
    """``[task]`` of the gripper (seed 001): the MDP of Fig. 4, drop detection and recovery."""

    kind: Literal["gripper-grasp"] = "gripper-grasp"
    touch_force_mN: float = field(default=30.0, metadata=field_range(0.0, 2500.0))
    """Force above this means the fingers touch the object (not_touching below it)."""
    slip_mm_s: float = field(default=1.0, metadata=field_range(0.0, 80.0))
    """Slip rate above this is the slipping state."""
    gripped_force_mN: float = field(default=400.0, metadata=field_range(0.0, 2500.0))
    """A drop is inferred when the force falls below drop_force_mN after having exceeded this."""
    drop_force_mN: float = field(default=250.0, metadata=field_range(0.0, 2500.0))
    """... 250 mN sits above the sensor-failure offset, so the learner hears of every drop. Seed 001
    infers a drop when "the force signal falls to zero from a positive value": 30 mN (the touch
    threshold, 6 sigma of the strain gauge's noise) is that reading, and with an offset the learner
    then never hears of a drop (``deploy/gripper-sim-rubber.toml``)."""
    alpha: float = field(default=0.85, metadata=field_range(0.0, 1.0))
    """Transition probability into the desired state (seed 001: 0.85); used for expected rewards."""
    beta: float = field(default=0.12, metadata=field_range(0.0, 1.0))
    """Transition probability into an undesired state (seed 001: 0.12)."""
    rewards: GripperRewards = field(default_factory=GripperRewards)
    reward_scale: float = field(default=0.02, metadata=field_range(0.0, 1e6, lo_open=True))
    """Every reward is multiplied by this. 1 is the figure's own numbers; but GARIC's eq. (1) step
    is eta r_hat s df/dw on confidences in [0, 1], and rewards of tens saturate the rule base within
    a second (measured: drops then grow from interaction to interaction). 0.02 maps the largest
    (the drop, -50) to -1, the scale of Berenji and Khedkar's failure signal."""
    action_gain_V: float = field(default=1.0, metadata=field_range(0.0, 100.0))
    """command = action_offset_V + action_gain_V * action (GARIC's action is already in volts)."""
    action_offset_V: float = field(default=0.0, metadata=field_range(-100.0, 100.0))
    reopen_voltage_V: float = field(default=-1.5, metadata=field_range(-100.0, 0.0))
    """After a drop the fingers are opened at this voltage ..."""
    reopen_s: float = field(default=1.0, metadata=field_range(0.0, 60.0))
    """... for this long, while the experimenter puts the object back; then control resumes."""


TaskConfig = BeamTaskConfig | GripperTaskConfig


# -- learners --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoxesConfig:
    """The boxes hidden layer: equal-length segments of each filtered state variable's range."""

    ranges: tuple[tuple[float, float], ...] = (
        (-0.19, 0.19),  # ball position, m
        (-0.3, 0.3),  # ball velocity, m/s
        (-0.105, 0.105),  # beam angle, rad (+-6 deg)
        (-1.0, 1.0),  # beam rate, rad/s
    )
    segments: tuple[int, ...] = (5, 6, 3, 2)  # seed 000: 5 x 6 x 3 x 2 = 180 boxes

    def validate(self) -> None:
        if len(self.ranges) != len(self.segments):
            raise ValueError(("segments", f"{len(self.segments)} counts for {len(self.ranges)} ranges"))
        for i, (lo, hi) in enumerate(self.ranges):
            if not hi > lo:
                raise ValueError((f"ranges[{i}]", f"empty range ({lo}, {hi})"))
        for i, n in enumerate(self.segments):
            if not 1 <= n <= MAX_SEGMENTS:
                raise ValueError((f"segments[{i}]", f"must be 1 to {MAX_SEGMENTS}, got {n}"))
        boxes = math.prod(self.segments)
        if boxes > MAX_BOXES:
            raise ValueError(("segments", f"make {boxes} boxes; at most {MAX_BOXES} fit a learner's tables"))


MAX_SEGMENTS = 1000
"""Most segments of one state variable in a boxes layer."""
MAX_BOXES = 1_000_000
"""Most boxes in all (their product): each box holds a weight per output and critic."""


@dataclass(frozen=True)
class SRVBoxesConfig:
    """``[learner]`` with ``kind = "srv-boxes"``: SRV over boxes in an actor-critic (seed 000)."""

    kind: Literal["srv-boxes"] = "srv-boxes"
    boxes: BoxesConfig = field(default_factory=BoxesConfig)
    alpha: float = field(default=1.0, metadata=field_range(0.0, 1e6))
    """Actor learning rate; the seed gives none. Chosen on the tuning seeds 0-9 only (seeds 10-19
    are held out): 1.0 needed the fewest failures on the nominal rig (median 114, against 148 at
    0.5 and 298 at 0.2), and again on the mismatched rig (146.5, against 184 and 364.5)."""
    beta: float = field(default=0.5, metadata=field_range(0.0, 1e6))
    gamma: float = field(default=0.95, metadata=field_range(0.0, 1.0, lo_open=True, hi_open=True))
    lambda_actor: float = field(default=0.9, metadata=field_range(0.0, 1.0, hi_open=True))
    lambda_critic: float = field(default=0.8, metadata=field_range(0.0, 1.0, hi_open=True))
    sigma_scale: float = field(default=1.0, metadata=field_range(0.0, 100.0))
    sigma_min: float = field(default=0.0, metadata=field_range(0.0, 100.0))
    sigma_max: float = field(default=math.inf, metadata=field_range(0.0, allow_nonfinite=True))
    mean_limit: float = field(default=math.inf, metadata=field_range(0.0, allow_nonfinite=True))


@dataclass(frozen=True)
class ASEACEConfig:
    """``[learner]`` with ``kind = "ase-ace"``: Barto, Sutton & Anderson (1983), two actions."""

    kind: Literal["ase-ace"] = "ase-ace"
    boxes: BoxesConfig = field(default_factory=BoxesConfig)
    alpha: float = field(default=1000.0, metadata=field_range(0.0, 1e9))
    beta: float = field(default=0.5, metadata=field_range(0.0, 1e6))
    delta: float = field(default=0.9, metadata=field_range(0.0, 1.0, hi_open=True))
    gamma: float = field(default=0.95, metadata=field_range(0.0, 1.0, lo_open=True, hi_open=True))
    lambda_: float = field(default=0.8, metadata=field_range(0.0, 1.0, hi_open=True))
    noise_sigma: float = field(default=0.01, metadata=field_range(0.0, 100.0))
    action_magnitude: float = field(default=0.3, metadata=field_range(0.0, 100.0))
    """The two actions are +-action_magnitude (times the task's action gain)."""


@dataclass(frozen=True)
class FuzzyConfig:
    """The neurofuzzy network of seed 001 Fig. 3 (memberships in the sensors' units)."""

    slip_centres_mm_s: tuple[float, ...] = (0.0, 5.0, 15.0, 35.0, 80.0)  # Z, VS, S, M, L
    force_centres_mN: tuple[float, ...] = (0.0, 500.0, 1200.0, 2500.0)  # Z, S, M, L
    output_centres_V: tuple[float, ...] = (-1.5, 0.0, 0.7, 1.5, 2.7, 3.9, 4.5, 5.0)  # NVS..VVL
    output_width_V: float = field(default=1.2, metadata=field_range(0.01, 100.0))

    def validate(self) -> None:
        for name in ("slip_centres_mm_s", "force_centres_mN", "output_centres_V"):
            values = getattr(self, name)
            if list(values) != sorted(values) or len(set(values)) != len(values):
                raise ValueError((name, "must be strictly increasing"))
        if len(self.slip_centres_mm_s) != 5:
            raise ValueError(("slip_centres_mm_s", "seed 001 has 5 slip terms (Z, VS, S, M, L)"))
        if len(self.force_centres_mN) != 4:
            raise ValueError(("force_centres_mN", "seed 001 has 4 force terms (Z, S, M, L)"))
        if len(self.output_centres_V) != 8:
            raise ValueError(("output_centres_V", "seed 001 has 8 output terms (NVS ... VVL)"))


@dataclass(frozen=True)
class GARICConfig:
    """``[learner]`` with ``kind = "garic"``: seed 001 section 6 (ASN, AEN, SAM)."""

    kind: Literal["garic"] = "garic"
    fuzzy: FuzzyConfig = field(default_factory=FuzzyConfig)
    eta: float = field(default=0.75, metadata=field_range(0.0, 100.0))
    """ASN learning rate of eq. (1)."""
    momentum: float = field(default=0.75, metadata=field_range(0.0, 1.0, hi_open=True))
    beta1: float = field(default=0.68, metadata=field_range(0.0, 100.0))
    beta2: float = field(default=0.45, metadata=field_range(0.0, 100.0))
    gamma: float = field(default=0.47, metadata=field_range(0.0, 1.0, lo_open=True, hi_open=True))
    initial_rules: str = ""
    """Path of a rule-base (``hil teach`` output, .npz) to seed the ASN with; empty: random
    confidences."""
    inputs: tuple[tuple[float, ...], ...] = ()
    """Another rig than the gripper: the term centres of each state variable (a grid of rules over
    all of them, e.g. the beam's 5 x 6 x 3 x 2); empty: the gripper's slip x force of ``fuzzy``."""
    outputs: tuple[float, ...] = ()
    """With ``inputs``: the output term centres, in action units (the task's gain makes volts)."""
    input_scales: tuple[float, ...] = ()
    """With ``inputs``: the AEN divides each state variable by these."""
    action_limits: tuple[float, float] = (-1.5, 5.0)
    """The SAM keeps the action inside these (the gripper's -1.5 .. +5 V)."""
    asn_update: Literal["aen-gradient", "reinforce"] = "aen-gradient"
    """Eq. (1)'s dv/dw: "aen-gradient" is the chain rule through the AEN as printed (dv/df from the
    critic's voltage input times df/dw); "reinforce" is df/dw with the sign from r_hat s."""


@dataclass(frozen=True)
class HybridConfig(GARICConfig):
    """``[learner]`` with ``kind = "hybrid"``: GARIC plus the background SLN of seed 001 section 7."""

    kind: Literal["hybrid"] = "hybrid"  # type: ignore[assignment]
    dataset: str = ""
    """Labelled dataset (.npz from ``hil teach``) the SLN starts from."""
    keep_ok_s: float = field(default=3.0, metadata=field_range(0.0, 3600.0))
    """When the object has been held in OK this long, the last keep_ok_s of samples join the set."""
    overwrite_tolerance: float = field(default=0.05, metadata=field_range(0.0, 1.0))
    retrain_lr: float = field(default=0.5, metadata=field_range(0.0, 100.0))
    retrain_momentum: float = field(default=0.5, metadata=field_range(0.0, 1.0, hi_open=True))
    retrain_max_epochs: int = field(default=50, metadata=field_range(1, 100000))


LearnerConfig = SRVBoxesConfig | ASEACEConfig | GARICConfig | HybridConfig


# -- safety, checkpoints, rig ----------------------------------------------------------------------


@dataclass(frozen=True)
class SafetyConfig:
    """``[safety]``: the supervisor's limits (the last word before the wire)."""

    kind: Literal["beam"] = "beam"
    voltage_limit_V: float = field(default=10.0, metadata=field_range(0.0, 1000.0))
    """Commands are clamped to +-voltage_limit_V."""
    slew_V_per_s: float = field(default=400.0, metadata=field_range(0.0, 1e6, lo_open=True))
    """Largest change of the command per second (400 V/s = 20 V per 50 ms tick)."""
    bumper_deg: float = field(default=20.0, metadata=field_range(1.0, 60.0))
    """Where the rig's beam bumpers are, deg, as measured on the rig (the supervisor's own
    knowledge: it never reads a simulated rig's ``[backend.physics]``)."""
    bumper_margin_deg: float = field(default=0.5, metadata=field_range(0.0, 10.0))
    """Within this of a bumper, no command may push the beam further into it."""
    stale_after_s: float = field(default=0.15, metadata=field_range(0.0, 60.0, lo_open=True))
    """Sensor data older than this gives the safe command."""
    angle_plausible_deg: float = field(default=25.0, metadata=field_range(0.0, 180.0))
    """An angle reading beyond this (past the bumpers) is implausible: safe command."""
    position_plausible_m: float = field(default=0.25, metadata=field_range(0.0, 10.0))
    """A position reading beyond this (off the strip) is implausible: safe command."""
    implausible_trip_ticks: int = field(default=3, metadata=field_range(1, 10000))
    """Consecutive ticks of missing or implausible data before the supervisor trips (a single
    dropped sample is bridged by the filter)."""

    def validate(self) -> None:
        if not self.bumper_margin_deg < self.bumper_deg:
            raise ValueError(
                (
                    "bumper_margin_deg",
                    f"must be less than bumper_deg ({self.bumper_deg}), got {self.bumper_margin_deg}",
                )
            )


@dataclass(frozen=True)
class GripperSafetyConfig:
    """``[safety]`` with ``kind = "gripper"``: limits of the two-finger gripper."""

    kind: Literal["gripper"] = "gripper"
    voltage_min_V: float = field(default=-1.5, metadata=field_range(-100.0, 0.0))
    voltage_max_V: float = field(default=5.0, metadata=field_range(0.0, 100.0))
    slew_V_per_s: float = field(default=600.0, metadata=field_range(0.0, 1e6, lo_open=True))
    """Largest change per second (600 V/s = 10.2 V per 17 ms tick: the full range in one tick)."""
    force_limit_mN: float = field(default=2400.0, metadata=field_range(0.0, 1e5))
    """At or above this measured force, no command may close the fingers further."""
    stale_after_s: float = field(default=0.06, metadata=field_range(0.0, 60.0, lo_open=True))
    implausible_trip_ticks: int = field(default=3, metadata=field_range(1, 10000))


@dataclass(frozen=True)
class LifecycleConfig:
    """``[lifecycle]``: how the daemon's mode moves (inactive -> active -> fault | estop -> active)."""

    resume_after_fault: Literal["clear", "auto"] = "clear"
    """After a fault (link down, stale or implausible data, the rig's own fault state): ``clear``
    keeps the safe command until an operator clears it (HTTP ``POST /clear``, Zenoh ``cmd/clear``),
    even once the trouble is gone; ``auto`` resumes control by itself as soon as it is. An e-stop
    always needs a clear."""
    status_every_s: float = field(default=5.0, metadata=field_range(0.1, 3600.0))
    """How often the loop sends systemd a ``STATUS=`` line (under systemd only), s."""


@dataclass(frozen=True)
class ApiConfig:
    """``[api]``: the HTTP API and dashboard (aiohttp). Loopback by default: who may reach the rig's
    e-stop over the network is the site's decision (a reverse proxy, or ``host = "0.0.0.0"``)."""

    enabled: bool = True
    """Serve in real-time runs (``hil run --no-api`` turns it off; lockstep runs never serve)."""
    host: str = "127.0.0.1"
    port: int = field(default=8080, metadata=field_range(0, 65535))
    """TCP port (0: any free port, printed at start)."""
    allowed_hosts: tuple[str, ...] = ()
    """Host names (beyond IP literals and ``localhost``) the dashboard's WebSocket accepts in the
    ``Host`` header, e.g. the name a reverse proxy serves it under. A name not listed is refused:
    that is what stops DNS rebinding."""


@dataclass(frozen=True)
class TelemetryConfig:
    """``[telemetry]``: the Zenoh session the daemon publishes on (docs/icd.md "Telemetry over Zenoh").

    The default is a peer listening on loopback only, so ``hil monitor --connect tcp/127.0.0.1:7447``
    on the same machine sees the rig and nothing is exposed to the network; a site points its rigs
    at its routers with ``mode = "client"`` and ``connect = ["tcp/router:7447"]``.
    """

    enabled: bool = True
    """Publish in real-time runs (``hil run --no-telemetry`` turns it off; lockstep runs only publish
    with ``--telemetry``)."""
    mode: Literal["peer", "client"] = "peer"
    connect: tuple[str, ...] = ()
    """Zenoh endpoints to connect to (``tcp/10.0.0.2:7447``): routers, or peers."""
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Endpoints to listen on (peers only): others connect here."""
    multicast_scouting: bool = False
    """Zenoh's multicast discovery; off so that a daemon never sprays a lab network uninvited."""
    tls: dict[str, str] = field(default_factory=dict)
    """Passed through to Zenoh's ``transport/link/tls/<key>`` (``root_ca_certificate``,
    ``connect_certificate``, ``connect_private_key``, ``enable_mtls``, ...) for ``tls/`` endpoints."""
    queue_size: int = field(default=4096, metadata=field_range(16, 10_000_000))
    """Ticks of telemetry queued for the publisher thread; beyond it ticks are dropped and counted."""
    token_file: str | None = None
    """File with the token remote commands must carry (mode 0600); without it commands are refused."""


@dataclass(frozen=True)
class CheckpointConfig:
    """``[checkpoint]``: where and how often learned state is saved."""

    directory: str = "var/checkpoints/{rig_id}"
    """Relative paths are taken from the current directory; ``{rig_id}`` is replaced."""
    every_s: float = field(default=60.0, metadata=field_range(0.0, 1e9, lo_open=True))
    """Loop time between periodic checkpoints (virtual time in lockstep)."""
    keep: int = field(default=3, metadata=field_range(1, 1000))

    def path(self, rig_id: str) -> Path:
        return Path(self.directory.replace("{rig_id}", rig_id))


@dataclass(frozen=True)
class RealtimeConfig:
    """``[realtime]``: how punctual the loop is on real time (ignored in lockstep).

    The loop sleeps with the OS timer until ``spin_us`` before each deadline and then spins on the
    clock, because the timer's wake-up jitter (50-500 us on a VM) is what sets lateness otherwise.
    The scheduling, affinity and memory locking apply to the loop's thread only (the telemetry,
    HTTP and learner threads are started before and stay SCHED_OTHER); each is tried and, where the
    process is not permitted, one warning says so and the loop runs without it.
    """

    spin_us: float = field(default=400.0, metadata=field_range(0.0, 100_000.0))
    """Sleep until this long before each deadline, then busy-wait (0: sleep only), us."""
    spin_needs_realtime: bool = True
    """Spin only when the loop's thread runs SCHED_FIFO/SCHED_RR (from ``sched_fifo_priority`` or
    the systemd unit). Under the normal scheduler a spinning thread spends its fair share and is
    then preempted for a whole time slice: measured on a loaded 2-core VM at 17 ms, lateness p99
    4.1 ms spinning vs 2.3 ms sleeping."""
    sched_fifo_priority: int = field(default=0, metadata=field_range(0, 99))
    """SCHED_FIFO priority of the loop thread (0: leave the scheduling alone; under systemd the unit
    sets it for the whole process instead)."""
    cpu_affinity: tuple[int, ...] = ()
    """CPUs the loop thread may run on (empty: any)."""
    mlockall: bool = False
    """Lock all current and future memory (no page faults in the loop); needs CAP_IPC_LOCK or a
    large enough RLIMIT_MEMLOCK."""
    gc_freeze: bool = True
    """After start-up, move every object to the permanent generation (gc.freeze) and stop
    automatic collection; young generations are collected in the slack after a tick instead."""
    gc_slack_us: float = field(default=3000.0, metadata=field_range(0.0, 1e7))
    """Collect garbage only when at least this much time is left before the next deadline, us."""
    gil_switch_us: float = field(default=200.0, metadata=field_range(0.0, 100_000.0))
    """Python's GIL switch interval while the loop runs (0: leave the default 5000 us): how long
    the loop's thread can wait for another thread to hand over the interpreter, us."""


_RIG_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")


@dataclass(frozen=True)
class RigConfig:
    """``[rig]``: identity and timing."""

    id: str
    kind: Literal["beam", "gripper"] = "beam"
    period_s: float = field(default=0.05, metadata=field_range(0.001, 10.0))
    """Loop period, s: 1 ms at least (a Python loop cannot keep a shorter one)."""
    description: str = ""

    def validate(self) -> None:
        # The id names checkpoint directories and Zenoh keys: letters, digits, '-' and '_' only, so
        # that it can never be a path (".."), a key wildcard, a newline or a bidirectional override.
        if not _RIG_ID_RE.fullmatch(self.id):
            raise ValueError(
                (
                    "id",
                    "must be a non-empty name of at most 64 letters, digits, '-' or '_' "
                    f"starting with a letter or digit: {self.id!r}",
                )
            )


@dataclass(frozen=True)
class HilConfig:
    """A whole rig config file."""

    rig: RigConfig
    # The four sections whose kind picks an implementation also take the kinds of installed plugins.
    backend: BackendConfig = field(
        default_factory=SimBackendConfig, metadata=extensible(PluginKinds("backend"))
    )
    filter: FilterConfig = field(default_factory=KalmanConfig, metadata=extensible(PluginKinds("filter")))
    task: TaskConfig = field(default_factory=BeamTaskConfig, metadata=extensible(PluginKinds("task")))
    learner: LearnerConfig = field(
        default_factory=SRVBoxesConfig, metadata=extensible(PluginKinds("learner"))
    )
    safety: SafetyConfigs = field(default_factory=SafetyConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    lifecycle: LifecycleConfig = field(default_factory=LifecycleConfig)
    api: ApiConfig = field(default_factory=ApiConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)

    def validate(self) -> None:
        rig = self.rig.kind
        for section in ("backend", "learner", "task", "filter"):
            found = plugin_for(getattr(self, section))
            if found is not None and rig not in found[1].rigs:
                kind, plugin = found
                served = ", ".join(plugin.rigs)
                raise ValueError((f"{section}.kind", f"plugin {kind!r} serves the {served} rig, not {rig!r}"))
        model = getattr(self.backend, "model", rig)
        if model != rig:
            raise ValueError(("backend.model", f"is {model!r} but rig.kind is {rig!r}"))
        if plugin_for(self.task) is None:
            task_rig = "beam" if isinstance(self.task, BeamTaskConfig) else "gripper"
            if task_rig != rig:
                raise ValueError(
                    ("task.kind", f"is {self.task.kind!r}, a task of the {task_rig} rig, not {rig!r}")
                )
        filter_rig = "gripper" if isinstance(self.filter, (RawFilterConfig, GripperKalmanConfig)) else "beam"
        if plugin_for(self.filter) is None and filter_rig != rig:
            raise ValueError(
                ("filter.kind", f"is {self.filter.kind!r}, a filter of the {filter_rig} rig, not {rig!r}")
            )
        safety_rig = "beam" if isinstance(self.safety, SafetyConfig) else "gripper"
        if safety_rig != rig:
            raise ValueError(("safety.kind", f"is {self.safety.kind!r}, not the {rig!r} rig's"))
        # Cross-checks against a simulated rig's physics (a real rig's limits are its own).
        physics: object = getattr(self.backend, "physics", None)
        if (
            isinstance(self.safety, SafetyConfig)
            and hasattr(physics, "voltage_max_V")
            and self.safety.voltage_limit_V > physics.voltage_max_V
        ):
            raise ValueError(
                (
                    "safety.voltage_limit_V",
                    f"{self.safety.voltage_limit_V!r} V is above the amplifier's "
                    f"backend.physics.voltage_max_V ({physics.voltage_max_V!r} V)",
                )
            )
        if (
            isinstance(self.task, BeamTaskConfig)
            and hasattr(physics, "end_m")
            and self.task.fail_position_m > physics.end_m
        ):
            raise ValueError(
                (
                    "task.fail_position_m",
                    f"{self.task.fail_position_m!r} m is beyond the end stops "
                    f"(backend.physics.end_m = {physics.end_m!r} m): the ball could never reach it",
                )
            )

    def digest(self) -> str:
        """Short SHA-256 of the effective configuration (what telemetry and checkpoints quote)."""
        blob = json.dumps(asdict(self), sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


# Sections a rig kind fills in when the file leaves them (or their kind) out: a gripper config
# need not repeat `kind = "gripper"` in every table.
RIG_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    "beam": {"rig": {"period_s": 0.05}},
    "gripper": {
        "rig": {"period_s": 0.017},
        "backend": {"kind": "sim", "model": "gripper"},
        "filter": {"kind": "raw"},
        "task": {"kind": "gripper-grasp"},
        "learner": {"kind": "garic"},
        "safety": {"kind": "gripper"},
    },
}


def _with_rig_defaults(table: dict[str, Any]) -> dict[str, Any]:
    rig = table.get("rig")
    kind = rig.get("kind", "beam") if isinstance(rig, dict) else "beam"
    defaults = RIG_DEFAULTS.get(kind) if isinstance(kind, str) else None
    if not defaults:
        return table
    merged = dict(table)
    for section, keys in defaults.items():
        current = merged.get(section, {})
        if not isinstance(current, dict):
            continue  # let the builder report the wrong type
        if section != "rig" and "kind" in current:
            if section == "backend" and current.get("kind") == "sim" and "model" not in current:
                merged[section] = {"model": keys.get("model"), **current}
            continue
        merged[section] = {**keys, **current}
    return merged


def _refuse_moved_keys(table: dict[str, Any], file: str | Path) -> None:
    """Refuse keys that used to exist, saying where their values live now.

    A rig on a wire once carried its model in ``[backend.physics]``; the estimator's belief is now
    ``[filter]`` and the supervisor's geometry ``[safety]``, so that no component can mistake a
    simulator's truth for knowledge of a real rig.

    Raises:
        ConfigError: naming the file and ``backend.physics``.
    """
    backend = table.get("backend")
    if isinstance(backend, dict) and backend.get("kind") in ("can", "serial") and "physics" in backend:
        raise ConfigError(
            file,
            "backend.physics",
            "a rig on a wire has no simulated physics: the model the estimator assumes is "
            "[filter] model_* (and position_sigma_m, angle_sigma_rad), the bumpers the supervisor "
            "guards are [safety] bumper_deg",
        )


def load_config(path: str | Path) -> HilConfig:
    """Load and validate a rig config file.

    Raises:
        ConfigError: naming the file and the key, for any unreadable file, TOML syntax error,
            unknown key, wrong type or out-of-range value.
    """
    table = load_toml(Path(path))
    _refuse_moved_keys(table, path)
    config = build(HilConfig, _with_rig_defaults(table), file=path)
    backend = config.backend
    if isinstance(backend, CanBackendConfig) and not Path(backend.dbc).is_absolute():
        # A DBC next to its config is found wherever the daemon is started from.
        dbc = Path(path).parent / backend.dbc
        config = replace(config, backend=replace(backend, dbc=str(dbc)))
    backend = config.backend
    if isinstance(backend, CanBackendConfig) and not Path(backend.dbc).is_file():
        raise ConfigError(str(path), "backend.dbc", f"no DBC file at {backend.dbc}")
    return config


def config_from_dict(table: dict[str, Any], *, source: str = "<dict>") -> HilConfig:
    """Build a config from an already-parsed table (tests, experiments).

    Raises:
        ConfigError: as :func:`load_config`, naming ``source`` as the file.
    """
    _refuse_moved_keys(table, source)
    return build(HilConfig, _with_rig_defaults(table), file=source)


BackendConfig = (
    SimBackendConfig
    | GripperSimConfig
    | CanBackendConfig
    | SerialBackendConfig
    | BulletBeamConfig
    | BulletGripperConfig
)
SafetyConfigs = SafetyConfig | GripperSafetyConfig
