"""GARIC (Berenji & Khedkar) as used in seed 001, section 6: the gripper's reinforcement learner.

ASN (actor, 6.1): the neurofuzzy network of Fig. 3 (:class:`learners.fuzzy.NeurofuzzyNetwork`;
    another rig's, a :class:`~learners.fuzzy.FuzzyGrid` over its own state variables); its rule
    confidences w are the trainable weights; f(t) is its output voltage.
SAM (6.2): the applied action f'(t) ~ N(f(t), sigma(t)), sigma(t) = exp(-r_hat(t-1)) (the OCR:
    "a Gaussian random variable of mean f(t) and standard deviation e^-r(t-1)"), clipped to
    ``action_limits``. Its output s(t), "used as a learning factor for the ASN", is read as
    Berenji & Khedkar's normalised perturbation s(t) = (f'(t) - f(t)) / sigma(t) (the OCR of the
    formula is garbled, but shows f'(t) - f(t) over e^-r(t-1)), computed with the clipped f', the
    action the rig actually received.
AEN (critic, 6.3, Fig. 7): inputs x_1..x_3 = slip / 80 mm/s, force / 2500 mN, (voltage + 1.5) / 6.5
    (the paper: "normalised measurements of the slip rate, the applied force ... and the motor
    voltage"; the voltage is the action applied before the state was observed, which the learner
    remembers). The paper indexes i = 1, 2, 3 and j = 1..5, so there is no bias input by default
    (``aen_bias`` adds x_0 = 1; a FuzzyGrid's rig scales its own state variables, ``input_scales``).
        y_j(t) = sigmoid(sum_i a_ij x_i(t)),   v(t) = sum_i b_i x_i(t) + sum_j c_j y_j(t)
    Updates (seed 001 section 6.3), every quantity at t-1 evaluated with the weights before the
    update:
        a_ij(t) = a_ij(t-1) + beta2 r_hat(t) y_j(t-1) (1 - y_j(t-1)) sgn(c_j(t-1)) x_i(t-1)
        b_i(t)  = b_i(t-1)  + beta1 r_hat(t) x_i(t-1)
        c_j(t)  = c_j(t-1)  + beta1 r_hat(t) y_j(t-1)
    beta1 = 0.68, beta2 = 0.45; sgn(z) = 1 if z > 0 else 0 (the paper's own definition, kept).
Internal reinforcement, eq. (2), gamma = 0.47:
        r_hat(t) = 0                            in the start state,
                   r(t) - v(t-1)                in a failure state,
                   r(t) + gamma v(t) - v(t-1)   otherwise.
    (The OCR prints "r(t) - gamma v(t) - v(t-1)"; the minus is an OCR slip for the TD error of
    Berenji & Khedkar [24], which has +gamma v(t).) v(t-1) and v(t) are both computed with the
    current weights (Berenji & Khedkar's v[t, t] and v[t, t+1]). The start state is the first
    transition after construction or ``end_episode``.
ASN update, eq. (1): w_ij(n) = w_ij(n-1) + eta sum_{k=0..n} m^(n-k) r_hat(k) s(k) dv(k)/dw_ij.
    We implement its recursive (momentum) form
        dw(n) = eta r_hat(n) s(n) dv(n)/dw + m dw(n-1),   w <- clip(w + dw(n), 0, 1),
    which equals the discounted sum when each term's gradient is taken at its own step k, with
    eta = m = 0.75. ``asn_update`` selects the reading of dv/dw:

    * ``"aen-gradient"`` (default, eq. (1) as printed): dv/dw = (dv/df)(df/dw), the chain rule
      through the AEN (Berenji & Khedkar's eq. (29) dv/dp = (dv/df)(df/dp)). The ASN's weights
      reach v only through the action: the voltage is the AEN's third input, the one applied
      before the state it sees, so the action f'(n) chosen at step n enters the prediction of the
      state that follows, v(n+1), and dv/df = dv/dx_3 / 6.5 there in closed form,
          dv/dx_3 = b_3 + sum_j c_j y_j (1 - y_j) a_3j,
      with the weights before this step's AEN update (a clipped action has df'/df = 0 at the
      limit, kept as 1: the paper does not say, and the rig's clip is outside the network).
      Berenji & Khedkar estimated dv/df by a finite difference of successive v over successive
      f; the AEN here is differentiable in its voltage input, so no estimate is needed.
    * ``"reinforce"``: dv/dw ~ df/dw with r_hat s carrying the sign (if the perturbation s was
      followed by a positive internal reinforcement, move f towards f'), the update this project
      used before; kept selectable and measured beside the printed one.

    df/dw is the ASN's analytic CoS gradient at the step's state. The momentum dw is cleared by
    ``end_episode``.
Hybrid (section 7): :func:`overwrite_within` copies SLN weights that lie within 5 % of the ASN's.

The arithmetic of act and learn is two kernels, :func:`learners.garic_kernels.garic_act` and
:func:`~learners.garic_kernels.garic_learn`, for every configuration (a NeurofuzzyNetwork or a
FuzzyGrid ASN over any number of inputs, with or without the AEN's bias input): run interpreted by
the reference core and compiled (``fast=True``) by the fast core, with the same results bit for
bit on any CPU (one AEN pass gives learn's v(t) for eq. (2) and y(t) for dv/df). The class keeps
the episode's bookkeeping (start state, counters, the noise, the underflow flush of dw).
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np

import learners.garic_kernels as _kernels
from learners import jit
from learners.base import GaussianStream, Learner
from learners.base import flush_underflow as _flush_underflow
from learners.fuzzy import VOLTAGE_MAX, VOLTAGE_MIN, FuzzyGrid, NeurofuzzyNetwork, _observation

_FLUSH_EVERY = 128
ASN_UPDATES = ("aen-gradient", "reinforce")
AsnUpdate = Literal["aen-gradient", "reinforce"]
_CODE_ORDINARY, _CODE_FAILURE, _CODE_START = 0, 1, 2  # garic_learn's transition codes


def overwrite_within(asn_weights: np.ndarray, sln_weights: np.ndarray, tolerance: float = 0.05) -> int:
    """Section 7: ASN weights within ``tolerance`` of the SLN's take the SLN's value; returns how many.

    The paper: "if (w^SLN > 0.95 w^ASN) and (w^SLN < 1.05 w^ASN) then w^ASN <- w^SLN", for every
    pair of corresponding weights. Taken literally (as here), the band is relative to the ASN
    weight, so an ASN weight of 0 is never overwritten (nothing is within 5 % of 0) and neither is
    a negative one (the band is empty). Rule confidences are in [0, 1], so only the 0 case arises.
    ``asn_weights`` is changed in place.
    """
    if not tolerance >= 0.0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    sln = np.asarray(sln_weights, dtype=float)
    if sln.shape != asn_weights.shape:
        raise ValueError(f"SLN weights have shape {sln.shape}, ASN weights {asn_weights.shape}")
    mask = (sln > (1.0 - tolerance) * asn_weights) & (sln < (1.0 + tolerance) * asn_weights)
    np.copyto(asn_weights, sln, where=mask)
    return int(np.count_nonzero(mask))


class GARIC(Learner):
    """Seed 001's GARIC: neurofuzzy ASN, sigmoid-hidden-layer AEN, Gaussian SAM.

    Observations are 1-d float arrays whose first entries are the ASN's inputs (the gripper's:
    slip (mm/s) and force (mN)); the action is ``np.array([action])`` (the gripper's voltage).

    Args:
        asn: the Action Selection Network (a :class:`~learners.fuzzy.NeurofuzzyNetwork`, or a
            :class:`~learners.fuzzy.FuzzyGrid` over more inputs); its ``w`` is learned in place.
        rng: source of the SAM's Gaussian noise and of the AEN's initial weights.
        eta, momentum: eq. (1)'s learning and momentum constants (0.75, 0.75).
        beta1, beta2: the AEN's learning rates (0.68, 0.45).
        gamma: eq. (2)'s discount rate (0.47).
        action_limits: the SAM's f' is clipped to this range (the gripper's -1.5..+5 V), so that
            exploration stays inside the actuator range; hard limits stay with the rig's supervisor.
        sigma_min, sigma_max: bounds on the SAM's sigma (0 and inf are the paper).
        slip_scale, force_scale: the AEN divides slip and force by these (the sensor ranges).
        input_scales: the AEN's state inputs are the observation's first entries over these
            (default: slip_scale, force_scale).
        n_hidden: AEN hidden units (5).
        aen_bias: add a constant input x_0 = 1 to the AEN (the paper has none).
        aen_init: the AEN's weights start uniform in [-aen_init, aen_init].
        initial_voltage: the voltage input of the AEN before any action (and after end_episode).
        asn_update: eq. (1)'s dv/dw: ``"aen-gradient"`` (the chain rule through the AEN, as
            printed) or ``"reinforce"`` (df/dw, the sign from r_hat s); see the module docstring.
        fast: run act and learn compiled (the fast core; :mod:`hil.core.numerics` decides for
            the rig), else the same kernels interpreted: the same results either way.

    Raises:
        ValueError: for a parameter outside its range or an unknown ``asn_update``.
    """

    kind = "garic"
    version = 1
    structure: tuple[str, ...] = ("slip_centres", "force_centres", "output_centres")

    def __init__(
        self,
        asn: NeurofuzzyNetwork | FuzzyGrid,
        rng: np.random.Generator,
        *,
        eta: float = 0.75,
        momentum: float = 0.75,
        beta1: float = 0.68,
        beta2: float = 0.45,
        gamma: float = 0.47,
        action_limits: tuple[float, float] = (VOLTAGE_MIN, VOLTAGE_MAX),
        sigma_min: float = 0.0,
        sigma_max: float = math.inf,
        slip_scale: float = 80.0,
        force_scale: float = 2500.0,
        input_scales: tuple[float, ...] | None = None,
        n_hidden: int = 5,
        aen_bias: bool = False,
        aen_init: float = 0.1,
        initial_voltage: float = 0.0,
        asn_update: AsnUpdate = "aen-gradient",
        fast: bool = False,
    ) -> None:
        if asn_update not in ASN_UPDATES:
            raise ValueError(f"asn_update must be one of {', '.join(ASN_UPDATES)}, got {asn_update!r}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {momentum}")
        lo, hi = (float(v) for v in action_limits)
        if not lo < hi:
            raise ValueError(f"action_limits must be (low, high) with low < high, got {action_limits}")
        if not 0.0 <= sigma_min <= sigma_max:
            raise ValueError(f"need 0 <= sigma_min <= sigma_max, got {sigma_min}, {sigma_max}")
        if slip_scale <= 0.0 or force_scale <= 0.0:
            raise ValueError("slip_scale and force_scale must be positive")
        if n_hidden < 1:
            raise ValueError(f"n_hidden must be >= 1, got {n_hidden}")
        self.asn = asn
        self.rng = rng
        self.eta = float(eta)
        self.momentum = float(momentum)
        self.beta1 = float(beta1)
        self.beta2 = float(beta2)
        self.gamma = float(gamma)
        self.action_limits = (lo, hi)
        self.sigma_min = float(sigma_min)
        self.sigma_max = float(sigma_max)
        self.slip_scale = float(slip_scale)
        self.force_scale = float(force_scale)
        # The AEN's state inputs over these scales; the gripper's are slip and force (Fig. 7),
        # another rig (the beam, through a FuzzyGrid ASN) names its own.
        self.input_scales = (
            tuple(float(v) for v in input_scales) if input_scales else (self.slip_scale, self.force_scale)
        )
        if not all(v > 0.0 for v in self.input_scales):
            raise ValueError(f"input_scales must be positive, got {self.input_scales}")
        self.voltage_offset = -lo  # the action normalised to [0, 1]: (v + 1.5) / 6.5 on the gripper
        self.voltage_scale = hi - lo
        self.n_hidden = int(n_hidden)
        self.aen_bias = bool(aen_bias)
        self.aen_init = float(aen_init)
        self.initial_voltage = float(initial_voltage)
        self.asn_update: AsnUpdate = asn_update
        n_in = len(self.input_scales) + 1 + (1 if self.aen_bias else 0)
        # The structure that gives the weights their meaning, as the network describes itself.
        self.structure = tuple(k for k in asn.describe() if k.endswith("_centres"))
        k = self.aen_init
        a = rng.uniform(-k, k, size=(n_in, self.n_hidden))  # input -> hidden
        b = rng.uniform(-k, k, size=n_in)  # input -> output
        c = rng.uniform(-k, k, size=self.n_hidden)  # hidden -> output
        # One buffer for the kernels; a, b and c are views of it (writes, state_dict loads
        # included, go through).
        self._aen = np.concatenate((a.ravel(), b, c))
        self.a = self._aen[: a.size].reshape(a.shape)
        self.b = self._aen[a.size : a.size + n_in]
        self.c = self._aen[a.size + n_in :]
        self.dw = np.zeros_like(asn.w)  # eq. (1)'s momentum term dw(n-1)
        self.updates = 0
        self._gauss = GaussianStream(rng)  # the search noise, drawn in blocks
        self._last_voltage = self.initial_voltage
        self._r_hat = 0.0  # r_hat(t-1), sets the next sigma
        self._r_hat_shown = 0.0  # the latest r_hat, for stats()
        self._start = True  # the next transition is from the start state
        self._pending = False
        # The kernels' constants and step memory (learners.garic_kernels: layouts there).
        self._asn = asn.kernel_constants
        self._prm = _kernels.pack_garic(
            input_scales=self.input_scales,
            aen_bias=self.aen_bias,
            n_asn_inputs=int(self._asn[_kernels.A_N_INPUTS]),
            n_hidden=self.n_hidden,
            voltage_offset=self.voltage_offset,
            voltage_scale=self.voltage_scale,
            action_limits=self.action_limits,
            sigma_limits=(self.sigma_min, self.sigma_max),
            eta=self.eta,
            momentum=self.momentum,
            beta1=self.beta1,
            beta2=self.beta2,
            gamma=self.gamma,
            aen_gradient=self.asn_update == "aen-gradient",
        )
        self._st = _kernels.new_garic_state(self._prm, self._asn, self.initial_voltage)
        self._fast = bool(fast)
        self._act = jit.select(_kernels.garic_act, self._fast)
        self._learn = jit.select(_kernels.garic_learn, self._fast)

    # --- pieces (the kernels' helpers, interpreted: for inspection and tests) -----------------------

    def aen_inputs(self, slip: float, force: float, voltage: float) -> np.ndarray:
        """The AEN's normalised inputs x_1..x_3 (after x_0 = 1 if ``aen_bias``)."""
        return self.aen_inputs_vector(np.array((slip, force)), voltage)

    def aen_inputs_vector(self, x: np.ndarray, voltage: float) -> np.ndarray:
        """The AEN's inputs for an observation: each state variable over its scale, then the
        last applied action normalised to [0, 1] over the action range (and x_0 = 1 first if
        ``aen_bias``). For the gripper: slip / 80, force / 2500, (v + 1.5) / 6.5 (Fig. 7)."""
        z = np.empty(self.b.shape[0])
        _kernels.aen_inputs(_observation(x), float(voltage), self._prm, z, 0)
        return z

    def aen(self, z: np.ndarray) -> tuple[np.ndarray, float]:
        """(hidden outputs y, prediction v) of the AEN for inputs z (Fig. 7)."""
        y = np.empty(self.n_hidden)
        v = _kernels.aen_forward(_observation(z), 0, self._aen, self.b.size, self.n_hidden, y, 0)
        return y, v

    def sigma_for(self, r_hat: float) -> float:
        """The SAM's standard deviation exp(-r_hat), within [sigma_min, sigma_max]."""
        return _kernels.sam_sigma(float(r_hat), self.sigma_min, self.sigma_max)

    def dv_dvoltage(self, z: np.ndarray) -> float:
        """dv/df: the AEN prediction's derivative in its voltage input at inputs ``z``, per volt.

        v = b . z + c . y with y_j = sigmoid(sum_i a_ij z_i), and the voltage enters as the last
        input z_3 = (f + 1.5) / 6.5: dv/df = (b_3 + sum_j c_j y_j (1 - y_j) a_3j) / 6.5.
        """
        y = self.aen(z)[0]
        return _kernels.aen_dv_dvoltage(y, 0, self._aen, self.b.size, self.n_hidden, self.voltage_scale)

    def internal_reinforcement(self, r: float, v_prev: float, v_next: float, failure: bool) -> float:
        """Eq. (2) for a transition that is not from the start state."""
        return _kernels.internal_reinforcement(float(r), float(v_prev), float(v_next), failure, self.gamma)

    # --- Learner ------------------------------------------------------------------------------------

    def act(self, x: np.ndarray) -> np.ndarray:
        """The applied action f'(t) for observation ``x`` (kernel ``garic_act``).

        Raises:
            ValueError: if an ASN input is NaN or ``x`` is too short (the learner is unchanged,
                but the noise draw is spent).
        """
        noise = self._gauss()
        prm, asn, st, aen, w = self._prm, self._asn, self._st, self._aen, self.asn.w
        try:
            applied = self._act(x, prm, asn, st, aen, w, self._last_voltage, self._r_hat, noise)
        except (TypeError, AttributeError):  # not a writable float64 array: the kernels' type
            applied = self._act(_observation(x), prm, asn, st, aen, w, self._last_voltage, self._r_hat, noise)
        self._last_voltage = applied
        self._pending = True
        return np.array([applied])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        """Learn from the transition that followed the last act (kernel ``garic_learn``); nothing
        if no act is pending.

        Raises:
            ValueError: if ``x_next`` is too short.
        """
        if not self._pending:
            return
        self._pending = False
        code = _CODE_START if self._start else _CODE_FAILURE if failure else _CODE_ORDINARY
        self._start = False
        # The state that follows the action, as the AEN sees it: its voltage input is the action.
        prm, asn, st, aen, w, dw = self._prm, self._asn, self._st, self._aen, self.asn.w, self.dw
        r = float(reinforcement)
        try:
            r_hat = self._learn(x_next, prm, asn, st, aen, w, dw, self._last_voltage, r, code)
        except (TypeError, AttributeError):
            r_hat = self._learn(_observation(x_next), prm, asn, st, aen, w, dw, self._last_voltage, r, code)
        self.updates += 1
        if self.updates % _FLUSH_EVERY == 0:
            _flush_underflow(self.dw)
        self._r_hat_shown = r_hat
        if failure:
            self.end_episode()  # the next episode starts from the start state: sigma = exp(0)
        else:
            self._r_hat = r_hat  # r_hat(t-1) for the next action's sigma

    def end_episode(self) -> None:
        self.dw[:] = 0.0
        self._pending = False
        self._start = True
        self._r_hat = 0.0
        self._last_voltage = self.initial_voltage

    def overwrite_from(self, sln_weights: np.ndarray, tolerance: float = 0.05) -> int:
        """Section 7's hybrid step on this learner's ASN (call it from the thread running the learner)."""
        return overwrite_within(self.asn.w, sln_weights, tolerance)

    def parameters(self) -> dict[str, np.ndarray]:
        return {"w": self.asn.w, "a": self.a, "b": self.b, "c": self.c}

    def hyperparameters(self) -> dict[str, Any]:
        return {
            **self.asn.describe(),
            "n_hidden": self.n_hidden,
            "aen_bias": self.aen_bias,
            "eta": self.eta,
            "momentum": self.momentum,
            "beta1": self.beta1,
            "beta2": self.beta2,
            "gamma": self.gamma,
            "action_limits": self.action_limits,
            "sigma_min": self.sigma_min,
            "sigma_max": self.sigma_max,
            "slip_scale": self.slip_scale,
            "force_scale": self.force_scale,
            "aen_init": self.aen_init,
            "initial_voltage": self.initial_voltage,
            "asn_update": self.asn_update,
        }

    def stats(self) -> dict[str, float]:
        st = self._st
        return {
            "sigma": float(st[_kernels.S_SIGMA]),
            "r_hat": self._r_hat_shown,
            "v": float(st[_kernels.S_V]),
            "f": float(st[_kernels.S_F]),
            "action": float(st[_kernels.S_ACTION]),
            "updates": float(self.updates),
        }

    def _extra_state(self) -> dict[str, Any]:
        return {"updates": self.updates}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self.updates = int(extra.get("updates", 0))
        # The loaded confidences may be anything: the next learn visits every rule.
        _kernels.wake_rules(self._asn, self._st, int(self._prm[_kernels.P_O_WS]))
