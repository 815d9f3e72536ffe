"""The analytic beam's sub-steps as one kernel (the fast core's; :mod:`learners.jit` compiles it).

The same operations in the same order as :meth:`sim_backends.beam.BeamSim.advance` (the reference,
interpreted): the motor's exact solution over each sub-step, the inelastic bumpers, the ball's
midpoint acceleration with the roughness kick, the inelastic end stops. A tick's ten 5 ms
sub-steps interpreted cost ~25 us on this project's VM (mostly Python's per-operation overhead);
compiled they cost well under a microsecond, plus the call.
"""

from __future__ import annotations

import math

import numpy as np

BALL_FACTOR = 5.0 / 7.0  # solid sphere rolling without slipping: m / (m + I/r^2)

# Indices into the parameter array the kernel reads (BeamSim keeps one, filled once).
P_TAU, P_K, P_G, P_END, P_BUMPER, P_DAMPING, P_ROUGHNESS = range(7)
N_PARAMS = 7


def advance_beam(s: np.ndarray, p: np.ndarray, walk: np.ndarray, i0: int, n: int, h: float, u: float) -> None:
    """Integrate ``n`` sub-steps of ``h`` s with voltage ``u`` held, updating ``s`` in place.

    Args:
        s: [x m, v m/s, th rad, w rad/s], the state, overwritten with the state after n * h.
        p: parameters by the ``P_*`` indices (tau s, K rad/s/V (the active gain), g m/s^2,
            end m, bumper rad, c 1/s, roughness m/s/sqrt(s)).
        walk: standard normal draws of the roughness random walk; ``walk[i0:i0 + n]`` are used.
    """
    tau = p[P_TAU]
    e = math.exp(-h / tau)
    w_ss = p[P_K] * u  # steady-state beam rate for this voltage, rad/s
    drift = w_ss * h
    relax = tau * (1.0 - e)
    k_gravity = BALL_FACTOR * p[P_G]
    end = p[P_END]
    bumper = p[P_BUMPER]
    c = p[P_DAMPING]
    kick = p[P_ROUGHNESS] * math.sqrt(h)
    x, v, th, w = s[0], s[1], s[2], s[3]
    for i in range(n):
        rough = walk[i0 + i]
        # Exact solution of th'' = (K u - th')/tau over h with u constant.
        w1 = w_ss + (w - w_ss) * e
        th1 = th + drift + (w - w_ss) * relax
        if th1 >= bumper:
            th1, w1 = bumper, 0.0  # inelastic bumper: the beam stops dead
        elif th1 <= -bumper:
            th1, w1 = -bumper, 0.0
        wm = 0.5 * (w + w1)
        a = BALL_FACTOR * x * wm * wm - k_gravity * math.sin(0.5 * (th + th1)) - c * v
        dv = a * h + kick * rough
        x += (v + 0.5 * dv) * h
        v += dv
        if x >= end:
            x = end
            if v > 0:
                v = 0.0  # inelastic end bumper
        elif x <= -end:
            x = -end
            if v < 0:
                v = 0.0
        th, w = th1, w1
    s[0] = x
    s[1] = v
    s[2] = th
    s[3] = w
