"""State estimation from noisy sensor readings.

The beam's ball position (pressure strip, sigma 2 mm, 1 % outliers up to +-30 mm) and beam angle
(potentiometer, sigma 0.2 deg) are measured; the two velocities are not. Two estimators give the
4-vector [ball position m, ball velocity m/s, beam angle rad, beam rate rad/s]:

* :class:`BeamKalmanFilter` - a Kalman filter (filterpy's equations, in one kernel) on the beam's
  linearised model with the held motor voltage as control input, and innovation gating that
  rejects the outliers. The model,
  noise and geometry are the filter's own (``[filter]``, nominal values by default), never the
  simulated rig's physics: a real rig's motor and noise are only known approximately;
* :class:`DifferencingFilter` - seed 000's own estimator: "Both velocities are calculated by
  evaluating the differences of the positions at successive increments of time."

The gripper's slip (roller encoder, 0.5 mm/s counts) and force (strain gauge, 2 mN, 5 mN noise)
go to its controller as [slip mm/s, force mN], either as read (:class:`RawFilter`, seed 001's own
controller) or through :class:`GripperKalmanFilter`, a Kalman filter (filterpy's equations, in one
kernel) on force, force rate and slip with innovation gating.

Both Kalman filters' ticks are kernels (:mod:`hil.core.kalman_kernel`,
:mod:`hil.core.gripper_kalman_kernel`): interpreted by the reference core, compiled by the fast
one; filterpy's own ``KalmanFilter`` is the tests' oracle.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from hil.core import kalman_kernel as kk
from hil.core import numerics
from learners import jit

if TYPE_CHECKING:
    from collections.abc import Sequence

    from hil.config import GripperKalmanConfig, KalmanConfig
    from hil.core.backend import ChannelSpec, Reading

STATE_NAMES = ("ball_position_m", "ball_velocity_m_s", "beam_angle_rad", "beam_rate_rad_s")
BEAM_STATE_CHANNELS: tuple[tuple[str, str], ...] = (
    ("ball_position_m", "m"),
    ("ball_velocity_m_s", "m/s"),
    ("beam_angle_rad", "rad"),
    ("beam_rate_rad_s", "rad/s"),
)
"""(name, unit) of the beam's estimate, in ``State.x`` order (the names are :data:`STATE_NAMES`)."""
GRIPPER_STATE_CHANNELS: tuple[tuple[str, str], ...] = (("slip_mm_s", "mm/s"), ("force_mN", "mN"))
"""(name, unit) of the gripper's estimate handed to its controller, in ``State.x`` order."""

# What the innovation gate says of one measured component (the Kalman filters' kernels): taken into
# the update, rejected as an outlier, or taken after ``gate_max_rejects`` rejections in a row (a
# re-synchronisation). :class:`Innovation` reports that, or that there was no value to compare, or
# that the prediction left the region where the linear model holds (beyond an end stop or a
# bumper, or an end switch closed: an impact the model does not describe, whatever its fit).
GATE_USE, GATE_REJECT, GATE_RESYNC, GATE_MISSING, GATE_OUTSIDE = 0, 1, 2, 3, 4


class Innovation(NamedTuple):
    """One measured channel's innovation in one tick: the reading against the filter's one-step
    prediction of it, before the update (a NamedTuple: two are built every tick).

    For a filter whose model fits, ``value`` is zero-mean with variance ``variance`` (and
    ``value**2 / variance``, the normalised innovation squared, has mean 1); a model that no longer
    fits shows as larger normalised innovations or a bias (:mod:`hil.core.drift`).

    Attributes:
        value: measurement minus predicted measurement, z - H x_prior, in the channel's unit (NaN
            when the reading is missing).
        variance: its predicted variance S = H P_prior H' + R (this channel's diagonal entry), unit^2.
        status: ``GATE_USE`` (taken into the update), ``GATE_REJECT`` (gated as an outlier: not
            taken), ``GATE_RESYNC`` (taken after ``gate_max_rejects`` rejections in a row),
            ``GATE_MISSING`` (no reading) or ``GATE_OUTSIDE`` (the prediction is outside the region
            the linear model holds in, whatever the gate did).
    """

    value: float
    variance: float
    status: int


@dataclass(slots=True)
class State:
    """The filtered state of one tick.

    Attributes:
        t: time of the reading it was estimated from, s.
        x: estimates in ``STATE_NAMES`` order (SI units).
        variance: estimate variances (diagonal of the covariance), NaN where unknown.
        reading: the raw reading, for the task (contact switches) and safety (plausibility).
        rejected: measurement components rejected this tick (gated outliers or missing values).
        innovation: one :class:`Innovation` per entry of the filter's ``MEASURED_CHANNELS``; empty
            for a filter without a model (nothing is predicted) and on the tick that initialises one.
    """

    t: float
    x: np.ndarray
    variance: np.ndarray
    reading: Reading
    rejected: int = 0
    innovation: tuple[Innovation, ...] = ()


class Filter(abc.ABC):
    """Turns a reading (and the command held since the last one) into a :class:`State`."""

    @abc.abstractmethod
    def update(self, reading: Reading, command_V: float) -> State:
        """Estimate the state at ``reading.t``; ``command_V`` is the voltage held since the last tick."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget everything; the next reading initialises the estimate."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Filter state for a checkpoint (plain arrays and floats)."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict``."""

    #: outliers rejected since start (gated measurement components)
    rejected_total: int = 0

    #: (name, unit) of each entry of ``State.x``, in order (telemetry names its ``filtered`` by them)
    STATE_CHANNELS: tuple[tuple[str, str], ...] = ()

    #: (name, unit) of each measured channel whose innovation ``State.innovation`` reports, in its
    #: order; empty for a filter without a model (differencing, raw), which predicts nothing
    MEASURED_CHANNELS: tuple[tuple[str, str], ...] = ()

    def state_channels(self, sensors: Sequence[ChannelSpec]) -> tuple[tuple[str, str], ...]:
        """(name, unit) of each entry of the estimate ``State.x``, given the backend's ``sensors``."""
        return self.STATE_CHANNELS


def _matmul(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    """a b for square matrices as lists of rows, each sum in index order (no BLAS: its summation
    order and fused multiply-adds depend on the CPU, and the model feeds every tick)."""
    n = len(a)
    out = []
    for i in range(n):
        row = a[i]
        out_row = []
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += row[k] * b[k][j]
            out_row.append(acc)
        out.append(out_row)
    return out


def _expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small, well-scaled matrices),
    in plain floating-point operations in a fixed order: the same matrix on every machine."""
    n = a.shape[0]
    rows = [[float(v) for v in r] for r in a.tolist()]
    norm = max(math.fsum(abs(v) for v in r) for r in rows)
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    scale = 2.0**squarings
    rows = [[v / scale for v in r] for r in rows]
    result = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    term = [r[:] for r in result]
    for k in range(1, 20):
        term = [[v / k for v in r] for r in _matmul(term, rows)]
        result = [[result[i][j] + term[i][j] for j in range(n)] for i in range(n)]
    for _ in range(squarings):
        result = _matmul(result, result)
    return np.array(result)


def white_noise_q(dt_s: float, variance: float) -> np.ndarray:
    """The 2x2 process noise of a constant-rate model driven by white noise in its second
    derivative of ``variance`` (unit^2/s^4) over ``dt_s`` s: filterpy's ``Q_discrete_white_noise(2,
    dt, var)``, element by element ([[dt^4/4, dt^3/2], [dt^3/2, dt^2]] var)."""
    return np.array([[0.25 * dt_s**4, 0.5 * dt_s**3], [0.5 * dt_s**3, dt_s**2]]) * variance


def _inverse_2x2(s: np.ndarray) -> np.ndarray:
    """Inverse of a 2x2 matrix, or of a 1x1 one (when a single component is updated).

    Raises:
        numpy.linalg.LinAlgError: if the matrix is singular.
    """
    if s.shape == (1, 1):
        return np.array([[1.0 / s.item()]])
    (a, b), (c, d) = s.tolist()
    det = a * d - b * c
    if det == 0.0:
        raise np.linalg.LinAlgError("singular innovation covariance")
    return np.array([[d / det, -b / det], [-c / det, a / det]])


def beam_model(
    motor_gain_rad_s_per_V: float, tau_s: float, g_m_s2: float, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation (zero-order hold) of the beam linearised about the level beam.

    Continuous model (sin th ~ th, the small x th'^2 term dropped):
    x' = v, v' = -(5/7) g th, th' = w, w' = (K u - w) / tau.

    Args:
        motor_gain_rad_s_per_V: K, the steady-state beam rate per volt, rad/s per V.
        tau_s: the motor time constant tau, s (> 0).
        g_m_s2: gravity, m/s^2.
        dt_s: the period the held voltage lasts, s.

    Returns:
        (F, B): 4x4 state transition and 4x1 input matrix for voltage u in V over ``dt_s`` seconds.
    """
    a = np.zeros((5, 5))
    a[0, 1] = 1.0
    a[1, 2] = -(5.0 / 7.0) * g_m_s2
    a[2, 3] = 1.0
    a[3, 3] = -1.0 / tau_s
    a[3, 4] = motor_gain_rad_s_per_V / tau_s
    phi = _expm(a * dt_s)
    return phi[:4, :4].copy(), phi[:4, 4:5].copy()


class _GatedKalman(Filter):
    """What the gated Kalman filters share: the checkpoint of their estimate and gate counters.

    The gate itself (GATE_USE within ``gate_sigma``; GATE_REJECT beyond it and for a missing
    value; GATE_RESYNC after ``gate_max_rejects`` rejections in a row: a real step, or a filter that
    lost track, which the filter takes instead of coasting forever) is in each filter's kernel.
    Subclasses set ``kind`` and ``dim`` and keep the estimate, the covariance, whether the filter
    is initialised and the two components' reject counters where their kernel reads them.
    """

    kind = ""
    dim = 0

    @abc.abstractmethod
    def _estimate(self) -> tuple[np.ndarray, np.ndarray, bool, list[int]]:
        """(x as a column, P, initialised, the consecutive rejects of the two components): copies."""

    @abc.abstractmethod
    def _restore(self, x: np.ndarray, p: np.ndarray, initialised: bool, consecutive: list[int]) -> None:
        """Put a checked estimate back where the kernel reads it."""

    def consecutive_rejects(self) -> list[int]:
        """How many ticks in a row the gate has rejected each measured component (0 after a take)."""
        return self._estimate()[3]

    def state_dict(self) -> dict[str, Any]:
        x, p, initialised, consecutive = self._estimate()
        return {
            "kind": self.kind,
            "initialised": initialised,
            "x": x,
            "P": p,
            "rejected_total": self.rejected_total,
            "consecutive_rejects": np.array(consecutive, dtype=np.int64),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict``.

        Raises:
            ValueError: for another filter's state, wrong shapes or non-finite values (a
                checkpoint file is input like any other).
        """
        if state.get("kind") != self.kind:
            raise ValueError(f"filter state is for {state.get('kind')!r}, not {self.kind!r}")
        n = self.dim
        x = np.array(state["x"], dtype=float).reshape(n, 1)
        p = np.array(state["P"], dtype=float).reshape(n, n)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(p))):
            raise ValueError(f"{self.kind} filter state holds non-finite values")
        consecutive = [
            int(v) for v in np.asarray(state.get("consecutive_rejects", (0, 0))).reshape(2).tolist()
        ]
        self._restore(x, p, bool(state["initialised"]), consecutive)
        self.rejected_total = int(state.get("rejected_total", 0))


class _Matrices:
    """The beam filter's model and estimate as views of the kernel's buffer, under filterpy's
    names (``x`` 4x1, ``P``, ``F``, ``Q`` 4x4, ``B`` 4x1, ``H`` 2x4, ``R`` 2x2): what
    :class:`_GatedKalman`'s checkpoint and the tests read as ``kf``."""

    __slots__ = ("B", "F", "H", "P", "Q", "R", "x")

    def __init__(self, buffer: np.ndarray) -> None:
        self.x = buffer[kk.B_X : kk.B_X + 4].reshape(4, 1)
        self.P = buffer[kk.B_P : kk.B_P + 16].reshape(4, 4)
        self.F = buffer[kk.B_F : kk.B_F + 16].reshape(4, 4)
        self.B = buffer[kk.B_B : kk.B_B + 4].reshape(4, 1)
        self.Q = buffer[kk.B_Q : kk.B_Q + 16].reshape(4, 4)
        self.H = buffer[kk.B_H : kk.B_H + 8].reshape(2, 4)
        self.R = buffer[kk.B_R : kk.B_R + 4].reshape(2, 2)


class BeamKalmanFilter(_GatedKalman):
    """Linear Kalman filter for the beam, gating outliers on the innovation.

    A measurement component whose innovation exceeds ``gate_sigma`` standard deviations of its
    innovation covariance is rejected for this tick (the ball "jumped" on the strip). After
    ``gate_max_rejects`` consecutive rejections of the same component it is accepted anyway, so a
    real step (or a filter that has lost track) re-synchronises instead of coasting forever.
    Known constraints are projected after each update: the beam cannot move into a bumper it rests
    on, and the ball cannot move into an end it touches.

    The tick is :func:`hil.core.kalman_kernel.beam_kalman_tick` (filterpy's predict and Joseph-form
    update, the gate and the projection), interpreted by the reference core and compiled by the
    fast one; filterpy itself is the tests' oracle.

    Args:
        config: the assumed model (motor gain, time constant, g, bumpers, end stops), the assumed
            noise and the gating parameters.
        period_s: the loop period, s.
    """

    kind = "kalman"
    STATE_CHANNELS = BEAM_STATE_CHANNELS
    MEASURED_CHANNELS = (("ball_position_m", "m"), ("beam_angle_rad", "rad"))
    dim = 4
    kf: _Matrices  # the buffer's views under filterpy's names
    _initialised: bool

    def __init__(self, config: KalmanConfig, period_s: float) -> None:
        self.config = config
        self.period_s = period_s
        b = np.zeros(kk.B_SIZE)
        kf = _Matrices(b)
        kf.F[:, :], kf.B[:, :] = beam_model(
            config.model_motor_gain_rad_s_per_V, config.model_tau_s, config.model_g_m_s2, period_s
        )
        kf.H[:, :] = ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0))  # the kernel takes H as this selection
        kf.R[0, 0], kf.R[1, 1] = config.position_sigma_m**2, config.angle_sigma_rad**2
        kf.Q[0:2, 0:2] = white_noise_q(period_s, config.ball_accel_sigma_m_s2**2)
        kf.Q[2:4, 2:4] = white_noise_q(period_s, config.beam_accel_sigma_rad_s2**2)
        self._gate2 = config.gate_sigma**2
        self._bumper = math.radians(config.model_bumper_deg)
        self._end = config.model_end_m
        b[kk.B_GATE2], b[kk.B_BUMPER], b[kk.B_END] = self._gate2, self._bumper, self._end
        ib = np.zeros(kk.I_SIZE, dtype=np.int64)
        ib[kk.I_MAX_REJECTS] = config.gate_max_rejects
        self._b, self._ib, self._out = b, ib, np.zeros(kk.O_SIZE)
        self.kf = kf
        self._kernel = jit.select(kk.beam_kalman_tick, numerics.fast())
        self.reset()

    def reset(self) -> None:
        self._initialised = False
        self._ib[kk.I_CONSEC0], self._ib[kk.I_CONSEC1] = 0, 0
        self.rejected_total = 0

    def _estimate(self) -> tuple[np.ndarray, np.ndarray, bool, list[int]]:
        b = self._b
        consecutive = self._ib[kk.I_CONSEC0 : kk.I_CONSEC1 + 1].tolist()
        return (
            b[kk.B_X : kk.B_X + 4].reshape(4, 1).copy(),
            b[kk.B_P : kk.B_P + 16].reshape(4, 4).copy(),
            self._initialised,
            consecutive,
        )

    def _restore(self, x: np.ndarray, p: np.ndarray, initialised: bool, consecutive: list[int]) -> None:
        self.kf.x[:, :] = x
        self.kf.P[:, :] = p
        self._initialised = initialised
        self._ib[kk.I_CONSEC0], self._ib[kk.I_CONSEC1] = consecutive

    def _initialise(self, pos: float, ang: float) -> None:
        """The estimate from a first reading (offsets removed): positions as read (0 where
        missing), velocities 0; variances a few times the sensors' (the velocities' wide)."""
        c = self.config
        kf = self.kf
        kf.x[:, 0] = (pos if math.isfinite(pos) else 0.0, 0.0, ang if math.isfinite(ang) else 0.0, 0.0)
        kf.P[:, :] = np.diag([c.position_sigma_m**2 * 4, 0.25, c.angle_sigma_rad**2 * 4, 1.0])
        self._initialised = True

    def update(self, reading: Reading, command_V: float) -> State:
        values = reading.values.tolist()  # Python floats: scalar numpy indexing costs ~0.1 us each
        z0 = values[0] - self.config.position_offset_m  # the sensors' offsets ([filter], hil identify)
        z1 = values[1] - self.config.angle_offset_rad
        switches = len(values) > 3
        right = switches and values[3] > 0.5
        left = switches and values[2] > 0.5
        predicted = self._initialised
        if not predicted:
            self._initialise(z0, z1)
        out = self._out
        # float(): the kernel is compiled for a float voltage (an int or a numpy scalar is refused).
        contact = 1 if right else -1 if left else 0
        if self._kernel(self._b, self._ib, out, float(command_V), z0, z1, contact, predicted) < 0:
            raise np.linalg.LinAlgError("singular innovation covariance")
        nu0, s0, nu1, s1, x0, x2, g0, g1, e0, e1, e2, e3, v0, v1, v2, v3 = out.tolist()
        gate0, gate1 = int(g0), int(g1)
        x, variance = np.array((e0, e1, e2, e3)), np.array((v0, v1, v2, v3))
        rejected = (gate0 == GATE_REJECT) + (gate1 == GATE_REJECT)
        self.rejected_total += rejected
        innovation: tuple[Innovation, ...] = ()  # the initialising tick predicted nothing
        if predicted:
            # The linear model knows no end stops or bumpers: a prior beyond them (the ball hit an
            # end between two samples, the beam rests on a bumper) or a closed end switch is an
            # impact, not a measure of the model's fit.
            innovation = (
                _innovation(nu0, s0, gate0, right or left or abs(x0) >= self._end),
                _innovation(nu1, s1, gate1, abs(x2) >= self._bumper),
            )
        return State(reading.t, x, variance, reading, rejected, innovation)


class DifferencingFilter(Filter):
    """Seed 000's estimator: positions as read, velocities by finite differences over one period."""

    STATE_CHANNELS = BEAM_STATE_CHANNELS

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.reset()

    def reset(self) -> None:
        self._prev: tuple[float, float] | None = None
        self.rejected_total = 0

    def update(self, reading: Reading, command_V: float) -> State:
        pos, ang = float(reading.values[0]), float(reading.values[1])
        rejected = 0
        prev = (pos, ang) if self._prev is None else self._prev
        # A missing value keeps the previous one (a differencing controller has nothing better).
        if not math.isfinite(pos):
            pos, rejected = prev[0], rejected + 1
        if not math.isfinite(ang):
            ang, rejected = prev[1], rejected + 1
        dt = self.period_s
        x = np.array((pos, (pos - prev[0]) / dt, ang, (ang - prev[1]) / dt))
        self._prev = (pos, ang)
        self.rejected_total += rejected
        return State(reading.t, x, np.full(4, math.nan), reading, rejected)

    def state_dict(self) -> dict[str, Any]:
        prev = self._prev if self._prev is not None else (math.nan, math.nan)
        return {"kind": "differencing", "prev": np.array(prev), "rejected_total": self.rejected_total}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("kind") != "differencing":
            raise ValueError(f"filter state is for {state.get('kind')!r}, not 'differencing'")
        prev = np.asarray(state["prev"], dtype=float)
        self._prev = None if not np.all(np.isfinite(prev)) else (float(prev[0]), float(prev[1]))
        self.rejected_total = int(state.get("rejected_total", 0))


class GripperKalmanFilter(_GatedKalman):
    """Kalman filter for the gripper's force and slip readings, with innovation gating.

    State [force mN, force rate mN/s, slip mm/s]; the force follows a constant-rate model driven by
    white noise in its second derivative (the drive and the can change the force at up to about
    20 N/s, and a drop ends it within milliseconds), the slip a random walk (a slip starts and
    stops within a tick). Each reading's noise is its sensor's: Gaussian noise plus the
    quantisation's q^2/12. The estimate handed to the controller is [slip, force] as the raw
    readings are, with the physical bounds (force in 0..force_max, slip >= 0) projected.

    Gating rejects a component whose innovation exceeds ``gate_sigma`` standard deviations for at
    most ``gate_max_rejects`` consecutive ticks; then the reading is accepted and the filter is
    re-centred on it (a real step: a drop, the can put back, or a sensor that has started to read
    high). A filter cannot tell a constant offset from a real force and does not try: after a step
    it follows the reading, offset included.

    Every tick, the initialising one included, is :func:`hil.core.gripper_kalman_kernel.gripper_kalman_step`,
    compiled or interpreted as the core selected when the filter is built asks
    (:func:`hil.core.numerics.fast`); the state lives in its array.

    Args:
        config: the assumed sensor noise, process noise and gating.
        period_s: the loop period, s.
    """

    kind = "gripper-kalman"
    STATE_CHANNELS = GRIPPER_STATE_CHANNELS
    MEASURED_CHANNELS = GRIPPER_STATE_CHANNELS
    dim = 3

    def __init__(self, config: GripperKalmanConfig, period_s: float) -> None:
        from hil.core import gripper_kalman_kernel as gk
        from learners import jit

        self.config = config
        self.period_s = period_s
        self._prm = gk.pack_parameters(
            dt=period_s,
            r_slip=config.slip_sigma_mm_s**2 + config.slip_quantum_mm_s**2 / 12.0,
            r_force=config.force_sigma_mN**2 + config.force_quantum_mN**2 / 12.0,
            force_accel_var=config.force_accel_sigma_mN_s2**2,
            slip_step_var=config.slip_step_sigma_mm_s**2,
            gate2=config.gate_sigma**2,
            max_rejects=config.gate_max_rejects,
            force_max=config.force_max_mN,
            p_rate=(config.force_accel_sigma_mN_s2 * period_s) ** 2,
        )
        self._st = np.zeros(gk.S_SIZE)
        self._io = np.zeros(gk.IO_SIZE)
        self._kernel = jit.select(gk.gripper_kalman_step, numerics.fast())
        self.reset()

    def reset(self) -> None:
        self._st[:] = 0.0  # not initialised: the next reading centres the estimate
        self.rejected_total = 0

    def update(self, reading: Reading, command_V: float) -> State:
        """Estimate [slip, force] at ``reading.t`` (``command_V`` is not used: the model has no input).

        Raises:
            numpy.linalg.LinAlgError: if the innovation covariance is singular (the state is kept).
        """
        values = reading.values
        io = self._io
        io[0] = values[0]  # gripper_kalman_kernel.IO_SLIP, IO_FORCE
        io[1] = values[1]
        self._kernel(self._st, self._prm, io)
        (_, _, predicted, gate_slip, gate_force, nu_slip, s_slip, nu_force, s_force, x_force, rejected,
         est_slip, est_force, var_slip, var_force, singular) = io.tolist()  # fmt: skip
        if singular:
            raise np.linalg.LinAlgError("singular innovation covariance")
        innovation: tuple[Innovation, ...] = ()  # the initialising tick predicted nothing
        if predicted:
            innovation = (
                _innovation(nu_slip, s_slip, int(gate_slip), False),
                # A force predicted outside its range is a contact lost (a drop), which no rate
                # model holds.
                _innovation(
                    nu_force, s_force, int(gate_force), not 0.0 <= x_force <= self.config.force_max_mN
                ),
            )
        n_rejected = int(rejected)
        self.rejected_total += n_rejected
        estimate = np.array((est_slip, est_force))
        variance = np.array((var_slip, var_force))
        return State(reading.t, estimate, variance, reading, n_rejected, innovation)

    def _estimate(self) -> tuple[np.ndarray, np.ndarray, bool, list[int]]:
        from hil.core import gripper_kalman_kernel as gk

        st = self._st
        x = st[gk.S_X : gk.S_X + 3].reshape(3, 1).copy()
        p = st[gk.S_P : gk.S_P + 9].reshape(3, 3).copy()
        return x, p, bool(st[gk.S_INIT]), [int(st.item(gk.S_C0)), int(st.item(gk.S_C1))]

    def _restore(self, x: np.ndarray, p: np.ndarray, initialised: bool, consecutive: list[int]) -> None:
        from hil.core import gripper_kalman_kernel as gk

        st = self._st
        st[gk.S_X : gk.S_X + 3] = x.ravel()
        st[gk.S_P : gk.S_P + 9] = p.ravel()
        st[gk.S_C0], st[gk.S_C1] = consecutive
        st[gk.S_INIT] = 1.0 if initialised else 0.0


def _innovation(value: float, variance: float, gate: int, outside: bool) -> Innovation:
    """The :class:`Innovation` of a gated component: a missing reading is told from an outlier, and
    a prediction ``outside`` the model's region from both."""
    if not math.isfinite(value):  # no reading (NaN), or one no prediction is compared with
        return Innovation(value, variance, GATE_MISSING)
    return Innovation(value, variance, GATE_OUTSIDE if outside else gate)


class RawFilter(Filter):
    """Sensor values as read (the first ``n`` channels); a missing value is replaced by the last
    good one and counted as rejected. Seed 001's controller works on the raw slip and force."""

    def __init__(self, n: int = 2) -> None:
        self.n = n
        self._unknown = np.full(n, math.nan)
        self.reset()

    def state_channels(self, sensors: Sequence[ChannelSpec]) -> tuple[tuple[str, str], ...]:
        """The first ``n`` sensors' names and units: the estimate is those readings."""
        return tuple((c.name, c.unit) for c in sensors[: self.n])

    def reset(self) -> None:
        self._last = np.zeros(self.n)
        self.rejected_total = 0

    def update(self, reading: Reading, command_V: float) -> State:
        values = reading.values[: self.n].tolist()
        rejected = 0
        for i, value in enumerate(values):
            if not math.isfinite(value):
                values[i] = float(self._last[i])
                rejected += 1
        x = np.array(values, dtype=float)
        self._last = x
        self.rejected_total += rejected
        # The NaN variance (nothing is estimated) is a copy, not a fill: cheaper, every tick.
        return State(reading.t, x, self._unknown.copy(), reading, rejected)

    def state_dict(self) -> dict[str, Any]:
        return {"kind": "raw", "last": self._last.copy(), "rejected_total": self.rejected_total}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("kind") != "raw":
            raise ValueError(f"filter state is for {state.get('kind')!r}, not 'raw'")
        self._last = np.array(state["last"], dtype=float).reshape(self.n)
        self.rejected_total = int(state.get("rejected_total", 0))
