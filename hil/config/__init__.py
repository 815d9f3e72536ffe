"""Rig configuration: one TOML file per rig, loaded into frozen dataclasses.

This module holds ``[rig]``, the whole file (:class:`HilConfig`) and the loader; each section's
dataclasses live in a module of their own (``beam``, ``gripper``, ``bullet``, ``drivers``,
``replay`` for ``[backend]``; ``filter``, ``task``, ``learner``, ``safety``; ``service`` for the
daemon's own sections) and are re-exported here, so ``hil.config.KalmanConfig`` names them all.

Every section below is a table in the file (``[rig]``, ``[backend]``, ``[backend.physics]``, ...).
Every key has a default except ``rig.id``, so a config only says what differs; unknown keys, wrong
types and out-of-range values are refused with one line naming the file and the dotted key
(:class:`hil.common.errors.ConfigError`), and the CLI exits with code 2. ``deploy/beam-sim.toml`` is the
annotated example.
"""

from __future__ import annotations

import hashlib
import json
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
from hil.config.filter import FilterConfig as FilterConfig
from hil.config.filter import GripperKalmanConfig as GripperKalmanConfig
from hil.config.filter import KalmanConfig as KalmanConfig
from hil.config.filter import RawFilterConfig as RawFilterConfig
from hil.config.gripper import GripperSimConfig as GripperSimConfig
from hil.config.learner import MAX_BOXES as MAX_BOXES
from hil.config.learner import MAX_SEGMENTS as MAX_SEGMENTS
from hil.config.learner import ASEACEConfig as ASEACEConfig
from hil.config.learner import BoxesConfig as BoxesConfig
from hil.config.learner import FuzzyConfig as FuzzyConfig
from hil.config.learner import GARICConfig as GARICConfig
from hil.config.learner import HybridConfig as HybridConfig
from hil.config.learner import LearnerConfig as LearnerConfig
from hil.config.learner import SRVBoxesConfig as SRVBoxesConfig
from hil.config.plugins import PluginKinds, plugin_for
from hil.config.ports import SLOTS
from hil.config.replay import ReplayBackendConfig as ReplayBackendConfig
from hil.config.safety import GripperSafetyConfig as GripperSafetyConfig
from hil.config.safety import SafetyConfig as SafetyConfig
from hil.config.service import ApiConfig as ApiConfig
from hil.config.service import CheckpointConfig as CheckpointConfig
from hil.config.service import LifecycleConfig as LifecycleConfig
from hil.config.service import RealtimeConfig as RealtimeConfig
from hil.config.service import TelemetryConfig as TelemetryConfig
from hil.config.task import BeamTaskConfig as BeamTaskConfig
from hil.config.task import GripperRewards as GripperRewards
from hil.config.task import GripperTaskConfig as GripperTaskConfig
from hil.config.task import TaskConfig as TaskConfig
from hil.config.tomlconf import build, extensible, field_range, load_toml

_RIG_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")


@dataclass(frozen=True)
class RigConfig:
    """``[rig]``: identity and timing."""

    id: str
    kind: Literal["beam", "gripper"] = "beam"
    period_s: float = field(default=0.05, metadata=field_range(0.001, 10.0))
    """Loop period, s: 1 ms at least (a Python loop cannot keep a shorter one)."""
    description: str = ""
    port_slot: int | None = field(default=None, metadata=field_range(0, SLOTS - 1))
    """The rig's place on its host: the HTTP API defaults to 8080 + slot, a Zenoh peer listens on
    7447 + slot (docs/fleet.md). Unset: derived from the id (:func:`hil.config.ports.derived_slot`)."""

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
    if isinstance(backend, ReplayBackendConfig) and not Path(backend.recording).is_absolute():
        # As the DBC: a recording named next to its config is found from any working directory. Whether
        # it exists and holds ticks is the backend's to say (one line, exit 2), when the rig is built.
        config = replace(
            config, backend=replace(backend, recording=str(Path(path).parent / backend.recording))
        )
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
    | ReplayBackendConfig
)
SafetyConfigs = SafetyConfig | GripperSafetyConfig
