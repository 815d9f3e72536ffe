"""``[learner]``: the learners of the three papers and their hyper-parameters."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from hil.config.tomlconf import field_range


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
