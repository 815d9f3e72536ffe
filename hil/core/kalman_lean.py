"""filterpy's KalmanFilter with the loop's hot path trimmed (used by :mod:`hil.core.filters`).

A module of its own so that importing :mod:`hil.core.filters` (the safety supervisor does, for
``State``) does not import filterpy and with it scipy, about a second: ``hil --help`` and the
drivers need neither.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

__all__ = ["LeanKalmanFilter", "Q_discrete_white_noise"]


class LeanKalmanFilter(KalmanFilter):
    """filterpy's KalmanFilter with its per-tick bookkeeping left out of ``predict`` and ``update``.

    The equations are filterpy's own (predict: x = F x + B u, P = F P F' + Q; update in Joseph
    form: K = P H' S^-1, x += K (z - H x), P = (I - K H) P (I - K H)' + K R K'), with the same
    results bit for bit (tested); what is skipped is what the loop never reads: the deep copy of
    z, the prior/posterior copies of x and P, the lazily reset likelihood, the argument
    reshaping, and ``alpha_sq`` (fading memory, always 1 here). Measured 4.8 -> 2.8 us (predict)
    and 10.9 -> 8.3 us (update) on this project's VM: about 7 % of a lockstep beam tick.
    Everything else (``update_sequential``, attributes, ``inv``) is filterpy's.
    """

    # filterpy ships no types: the two attributes this class assigns from themselves.
    x: np.ndarray
    P: np.ndarray

    def predict(
        self,
        u: np.ndarray | None = None,
        B: np.ndarray | None = None,
        F: np.ndarray | None = None,
        Q: np.ndarray | None = None,
    ) -> None:
        """x = F x + B u, P = F P F' + Q (filterpy's names; the matrices are the filter's own)."""
        if B is not None or F is not None or Q is not None:  # pragma: no cover - not used by hil
            super().predict(u=u, B=B, F=F, Q=Q)
            return
        dot = np.dot
        self.x = dot(self.F, self.x) if u is None else dot(self.F, self.x) + dot(self.B, u)
        self.P = dot(dot(self.F, self.P), self.F.T) + self.Q

    def update(self, z: np.ndarray, R: float | np.ndarray | None = None, H: np.ndarray | None = None) -> None:
        """Joseph-form update for a column ``z`` of ``dim_z`` values (H defaults to the filter's)."""
        if R is not None:  # pragma: no cover - not used by hil
            super().update(z, R=R, H=H)
            return
        dot = np.dot
        h = self.H if H is None else H
        x, p = self.x, self.P
        pht = dot(p, h.T)
        si = self.inv(dot(h, pht) + self.R)
        k = dot(pht, si)
        self.x = x + dot(k, z - dot(h, x))
        i_kh = self._I - dot(k, h)
        self.P = dot(dot(i_kh, p), i_kh.T) + dot(dot(k, self.R), k.T)
        self.K, self.SI = k, si
