"""``[filter]``: the estimator and the model it assumes (its own, never a simulator's physics)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from hil.config.tomlconf import field_range

# The drift watch's keys (hil.core.drift), the same in every filter with a model. The thresholds
# are not numbers to tune but tail probabilities: each bound is the quantile of what a fitting
# model's window gives (chi-square for the NIS mean, normal for the bias), for its sample count.
DRIFT_WINDOW_S = 5.0
DRIFT_FALSE_ALARM = 1e-6
DRIFT_FITS_LEVEL = 0.01


def _check_drift(false_alarm: float, fits_level: float) -> None:
    """The ``model_fits`` bounds must lie below the ``model_drift`` ones (the hysteresis)."""
    if not fits_level > false_alarm:
        raise ValueError(
            (
                "drift_fits_level",
                f"must be larger than drift_false_alarm ({false_alarm:g}): the bounds for "
                f"model_fits lie below those for model_drift, got {fits_level:g}",
            )
        )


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
    position_offset_m: float = field(default=0.0, metadata=field_range(-0.1, 0.1))
    """What the position sensor reads with the ball at the centre, m (subtracted; ``hil identify``
    measures it at the end stops)."""
    angle_offset_rad: float = field(default=0.0, metadata=field_range(-0.2, 0.2))
    """What the angle sensor reads with the beam level, rad (subtracted)."""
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
    drift_window_s: float = field(default=DRIFT_WINDOW_S, metadata=field_range(1.0, 3600.0))
    """The drift watch's sliding window, s (``round(drift_window_s / period_s)`` ticks): the
    normalised innovation squared (NIS) mean and the bias of each measured channel over it."""
    drift_false_alarm: float = field(default=DRIFT_FALSE_ALARM, metadata=field_range(1e-12, 0.1))
    """Event ``model_drift`` when a window's NIS mean (or bias) is beyond what a fitting model's
    window exceeds with this probability (one window in 10^6: about one false alarm in two months
    of 5 s windows)."""
    drift_fits_level: float = field(default=DRIFT_FITS_LEVEL, metadata=field_range(1e-9, 0.5))
    """Event ``model_fits`` once both are back within what a fitting model's window exceeds with
    this probability (0.01: a model that fits again is told so within about one window)."""

    def validate(self) -> None:
        _check_drift(self.drift_false_alarm, self.drift_fits_level)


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
    drift_window_s: float = field(default=DRIFT_WINDOW_S, metadata=field_range(1.0, 3600.0))
    """The drift watch's sliding window, s (as :class:`KalmanConfig`'s)."""
    drift_false_alarm: float = field(default=DRIFT_FALSE_ALARM, metadata=field_range(1e-12, 0.1))
    """Tail probability of the ``model_drift`` bounds (as :class:`KalmanConfig`'s)."""
    drift_fits_level: float = field(default=DRIFT_FITS_LEVEL, metadata=field_range(1e-9, 0.5))
    """Tail probability of the ``model_fits`` bounds (as :class:`KalmanConfig`'s)."""

    def validate(self) -> None:
        _check_drift(self.drift_false_alarm, self.drift_fits_level)


FilterConfig = KalmanConfig | RawFilterConfig | GripperKalmanConfig
