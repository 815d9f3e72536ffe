"""Analytic ball-on-beam rig (seed 000, Fig. 9; parameters in docs/icd.md "The rigs").

Physics, integrated with fixed sub-steps of at most ``substep_s``:

* motor (first order in beam rate, docs/icd.md): th'' = (K u - th') / tau, K = rate_at_full / u_max,
  solved exactly over each sub-step because u is held constant (zero-order hold);
* beam bumpers at +-bumper_rad, inelastic: the beam stops dead and stays while pushed into them;
* ball rolling without slipping (solid sphere, hence 5/7): x'' = (5/7)(x th'^2 - g sin th) - c x',
  with the acceleration at the sub-step midpoint held over the sub-step, plus a small velocity
  random walk for the beam's surface irregularities (so the ball never rests perfectly still);
* end bumpers at +-end_m, inelastic: the ball stops there (end-contact switch closes);
* a ``gain`` fault multiplies K by its magnitude while it is active (a motor or amplifier changed
  during the run), from the first integration that starts inside it.

Sensors (what the firmware would report): pressure-strip ball position with Gaussian noise, a
fraction of outliers uniformly spread over +-outlier_max_m (the ball jumps), quantised to the ADC
step; potentiometer beam angle with Gaussian noise, quantised; the two end-contact switches. The
velocities are not measured, as on the paper's rig.

Both are :mod:`sim_backends.beam_kernel`'s, the one implementation: run interpreted by the
reference core and compiled by the fast core (:mod:`hil.core.numerics`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

import sim_backends.beam_kernel as beam_kernel
from hil.common.errors import BackendError
from hil.core import numerics
from hil.core.backend import Command, Fault, Reading, SimulatedBackend
from learners import jit
from sim_backends.beam_sensors import BeamSensorModel, beam_spec
from sim_backends.faults import FaultInjector

if TYPE_CHECKING:
    from hil.config import BeamSimConfig
    from hil.core.clock import Clock

BALL_FACTOR = beam_kernel.BALL_FACTOR  # solid sphere rolling without slipping: m / (m + I/r^2)

SENSOR_NAMES = ("ball_position_m", "beam_angle_rad", "left_contact", "right_contact")
POSITION, ANGLE, LEFT, RIGHT = range(4)


class BeamSim(BeamSensorModel, SimulatedBackend):
    """The ball-on-beam rig as an analytic model behind the backend contract.

    Args:
        config: physical, sensor and initial-state parameters.
        clock: the loop's clock; the physics is advanced to ``clock.now()`` on every read and write.
        seed: seed of the sensor-noise and initial-state generator.
    """

    # The true state (reset() sets it): ball position m and velocity m/s, beam angle rad and rate rad/s.
    _x: float
    _v: float
    _th: float
    _w: float

    def __init__(self, config: BeamSimConfig, *, clock: Clock, seed: int = 0) -> None:
        self.config = config
        self._clock = clock
        p = config.physics
        self._k = p.rate_at_full_rad_s / p.voltage_max_V  # rad/s per V, steady-state beam rate gain
        self._tau = p.tau_s
        self._g = p.g_m_s2
        self._end = p.end_m
        self._bumper = math.radians(p.bumper_deg)
        self._umax = p.voltage_max_V
        self.spec = beam_spec(p, self._bumper)
        self._opened = False
        self._injector = FaultInjector(self.spec, np.random.default_rng(seed))
        self._gain_faults: list[Fault] = []  # the motor's: the injector handles the sensors' faults
        # The kernel's state and parameters live in two small arrays for the call (the sensors'
        # parameters are filled by _sensor_setup, the physics' here).
        self._sensor_setup()
        kp = self._kp
        kp[beam_kernel.P_TAU], kp[beam_kernel.P_K], kp[beam_kernel.P_G] = self._tau, self._k, self._g
        kp[beam_kernel.P_BUMPER], kp[beam_kernel.P_DAMPING] = self._bumper, p.ball_damping_per_s
        kp[beam_kernel.P_ROUGHNESS] = p.roughness_m_s_sqrt_s
        self._kernel = jit.select(beam_kernel.advance_beam, numerics.fast())
        self._ks = np.zeros(4)
        self._no_sample = np.zeros(4)
        self.reset(seed)

    # -- contract ------------------------------------------------------------------------------
    def open(self) -> None:
        self._opened = True
        self._t = self._clock.now()

    def close(self) -> None:
        if self._opened:
            self.safe()
        self._opened = False

    def safe(self) -> None:
        self._sync()
        self._u = 0.0

    def read(self) -> Reading:
        """The sensors at the clock's time: the sub-steps up to now and the sample in one kernel call.

        Raises:
            BackendError: before ``open``.
        """
        if not self._opened:
            raise BackendError("beam sim: read() before open()")
        dt = self._clock.now() - self._t
        n, h = self._substeps(dt) if dt > 0 else (0, 0.0)
        values = np.empty(4)
        self._run_kernel(n, h, values)
        if dt > 0:
            self._t += dt
        return self._injector.reading(self._t, values)

    def _run_kernel(self, n: int, h: float, sample: np.ndarray | None) -> None:
        """``n`` sub-steps of ``h`` s by the kernel, then the sensors sampled into ``sample`` (None:
        no sample), drawing the random numbers in a fixed order: the sub-steps' roughness first,
        then the sample's row of the sensors' block (refilled when used up)."""
        s = self._ks
        s[0], s[1], s[2], s[3] = self._x, self._v, self._th, self._w
        self._kp[beam_kernel.P_K] = self._motor_gain() if self._gain_faults else self._k
        walk, i0 = self._roughness_block(n)
        draw = -1 if sample is None else self._next_draw()
        out = self._no_sample if sample is None else sample
        self._kernel(s, self._kp, walk, i0, n, h, self._u, self._noise_array, draw, out)
        self._x, self._v, self._th, self._w = s.tolist()

    def _substeps(self, dt_s: float) -> tuple[int, float]:
        """The equal sub-steps of ``dt_s`` > 0 seconds, each at most ``substep_s``: (count, length s)."""
        n = max(1, math.ceil(dt_s / self.config.physics.substep_s - 1e-9))
        return n, dt_s / n

    def write(self, command: Command) -> None:
        if not self._opened:
            raise BackendError("beam sim: write() before open()")
        self._sync()  # the previous command acted until this very moment (zero-order hold)
        u = float(command.values[0]) if command.enable else 0.0
        if not math.isfinite(u):
            # Firmware would reject such a frame; keep the previous voltage and say so.
            raise BackendError(f"beam sim: non-finite motor voltage {u!r}")
        self._u = min(max(u, -self._umax), self._umax)  # the amplifier saturates

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        init = self.config.initial
        x0 = init.position_m
        if init.position_spread_m > 0:
            x0 += float(self._rng.uniform(-init.position_spread_m, init.position_spread_m))
        self._x = min(max(x0, -self._end), self._end)
        self._v = init.velocity_m_s
        self._th = math.radians(init.angle_deg)
        self._w = 0.0
        self._u = 0.0
        self._t = self._clock.now()
        self._injector.rng = self._rng  # frame loss and noise bursts draw from the sim's generator
        self._injector.reset(self._t)
        self._refill()

    def inject(self, fault: Fault) -> None:
        if fault.kind == "gain":
            if fault.sensor is not None or not fault.magnitude > 0.0:
                raise ValueError(f"a gain fault needs no sensor and a magnitude > 0, got {fault}")
            self._gain_faults.append(fault)
            return
        self._injector.inject(fault)

    def _motor_gain(self) -> float:
        """K now, rad/s per V: the rig's, times every active gain fault's magnitude."""
        k = self._k
        for f in self._gain_faults:
            if f.active(self._t):
                k *= f.magnitude
        return k

    @property
    def truth(self) -> dict[str, float]:
        return {
            "t": self._t,
            "ball_position_m": self._x,
            "ball_velocity_m_s": self._v,
            "beam_angle_rad": self._th,
            "beam_rate_rad_s": self._w,
            "motor_voltage_V": self._u,
        }

    # -- physics -------------------------------------------------------------------------------
    def _sync(self) -> None:
        dt = self._clock.now() - self._t
        if dt > 0:
            self.advance(dt)

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` seconds with the held voltage, in equal sub-steps <= ``substep_s``
        (:func:`sim_backends.beam_kernel.advance_beam`)."""
        if dt_s <= 0:
            return
        n, h = self._substeps(dt_s)
        self._run_kernel(n, h, None)
        self._t += dt_s

    def _true_position_angle(self) -> tuple[float, float]:
        return self._x, self._th
