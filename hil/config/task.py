"""``[task]``: reinforcement and failure of the beam's balance and the gripper's grasp."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from hil.config.tomlconf import field_range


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
