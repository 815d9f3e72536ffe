"""The gripper's task (seed 001): the finite MDP of Fig. 4, drop detection, and re-grasping.

States {not_touching, slipping, crushing, OK}, actions {grip, release}. "The states not_touching
and slipping are easily detected by the (absence of) output of the force sensor and output of the
slip sensor"; crushing is signalled by the operator's button (in simulation the simulator presses
it). The failure is a drop: "inferred to have occurred when the force signal falls to zero from a
positive value". Rewards are attached to transitions into OK, punishments to transitions into the
undesired states; both may grow with the time spent in the state left (see
:class:`~hil.config.GripperRewards` for our reading of the garbled figure). Staying in OK earns

    R_GRIP = R_RELEASE = k (2500 - F) / (2500 (1 + t_ok)),  k = 20      (seed 001, section 5)

The transition probabilities alpha = 0.85 (into the desired state) and beta = 0.12 (into an
undesired one) specify the MDP; a model-free learner never needs them, but they are kept in
:data:`TRANSITIONS` and used by :meth:`GripperGraspTask.expected_reward`.
"""

from __future__ import annotations

import math

import numpy as np

from hil.config import GripperTaskConfig
from hil.core.filters import State
from hil.core.tasks import Evaluation

NOT_TOUCHING, SLIPPING, CRUSHING, OK = "not_touching", "slipping", "crushing", "ok"
MDP_STATES = (NOT_TOUCHING, SLIPPING, CRUSHING, OK)
ACTIONS = ("grip", "release")
SLIP, FORCE = 0, 1  # indices in the filtered state and the reading
CRUSH_BUTTON = 4  # reading index of the crush button (sim_backends.gripper sensor order)
TIME_CAP_S = 5.0  # time factors stop growing here: one long hold must not dwarf every other reward


def transitions(alpha: float, beta: float) -> dict[tuple[str, str], dict[str, float]]:
    """Fig. 4 as (state, action) -> {next state: probability}, from the two parameters.

    Out-degree 2: the undesired branch gets 1 - alpha (~ beta); out-degree 3: the two undesired
    branches share 1 - (alpha + beta) and beta, so that every row sums to 1 (seed 001 section 5).
    """
    rest = 1.0 - alpha
    return {
        (NOT_TOUCHING, "grip"): {OK: alpha, SLIPPING: rest},
        (NOT_TOUCHING, "release"): {NOT_TOUCHING: 1.0},
        (SLIPPING, "grip"): {OK: alpha, CRUSHING: beta, SLIPPING: 1.0 - alpha - beta},
        (SLIPPING, "release"): {NOT_TOUCHING: alpha, SLIPPING: rest},
        (CRUSHING, "grip"): {CRUSHING: alpha, OK: rest},
        (CRUSHING, "release"): {OK: alpha, SLIPPING: 1.0 - alpha - beta, CRUSHING: beta},
        (OK, "grip"): {OK: alpha, CRUSHING: rest},
        (OK, "release"): {OK: alpha, SLIPPING: beta, NOT_TOUCHING: 1.0 - alpha - beta},
    }


class GripperGraspTask:
    """Reinforcement, failure (drop) and re-grasp recovery for the gripper.

    Args:
        config: thresholds, rewards, the action-to-voltage map and the recovery.
        period_s: the loop period, s (time in a state is counted in ticks).
    """

    def __init__(self, config: GripperTaskConfig, period_s: float) -> None:
        self.config = config
        self.period_s = period_s
        self.transitions = transitions(config.alpha, config.beta)
        self.reset()

    def reset(self) -> None:
        """Back to the start state (power-up)."""
        self.mdp_state = NOT_TOUCHING
        self.time_in_state_s = 0.0
        self._gripped = False
        self._reopen_until: float | None = None
        self.drops = 0

    # -- the task contract -----------------------------------------------------------------------
    @property
    def recovering(self) -> bool:
        return self._reopen_until is not None

    def classify(self, state: State) -> str:
        """The MDP state of a filtered state (crush button first: it overrides the sensors)."""
        values = state.reading.values
        if len(values) > CRUSH_BUTTON and values[CRUSH_BUTTON] > 0.5:
            return CRUSHING
        x = state.x
        if not x[FORCE] > self.config.touch_force_mN:
            return NOT_TOUCHING
        if x[SLIP] > self.config.slip_mm_s:
            return SLIPPING
        return OK

    def evaluate(self, state: State, command_V: float = 0.0) -> Evaluation:
        """The reward for the transition into ``state``; a drop is the failure."""
        c = self.config
        force = float(state.x[FORCE])
        new = self.classify(state)
        if force >= c.gripped_force_mN:
            self._gripped = True
        if self._gripped and not force >= c.drop_force_mN:
            self._gripped = False
            self.drops += 1
            self._enter(NOT_TOUCHING)
            return Evaluation(c.rewards.drop * c.reward_scale, True, "drop")
        reward = self.reward(self.mdp_state, new, self.time_in_state_s, force) * c.reward_scale
        if new == self.mdp_state:
            self.time_in_state_s += self.period_s
        else:
            self._enter(new)
        return Evaluation(reward, False)

    def reward(self, previous: str, new: str, t_previous_s: float, force_mN: float) -> float:
        """Fig. 4's reward for moving from ``previous`` (held ``t_previous_s``) into ``new``."""
        r = self.config.rewards
        t = min(t_previous_s, TIME_CAP_S)
        if new == OK:
            if previous == OK:
                return r.ok_k * (2500.0 - force_mN) / (2500.0 * (1.0 + t))
            base = {
                SLIPPING: r.into_ok_from_slipping,
                CRUSHING: r.into_ok_from_crushing,
                NOT_TOUCHING: r.into_ok_from_not_touching,
            }[previous]
            return base * (1.0 + t)  # the longer the trouble lasted, the more its end is worth
        base = {SLIPPING: r.into_slipping, CRUSHING: r.into_crushing, NOT_TOUCHING: r.into_not_touching}[new]
        if new == previous:
            # Staying in an undesired state: a punishment per tick that grows with its duration.
            return 0.1 * base * (1.0 + t)
        return base

    def expected_reward(self, state: str, action: str, t_s: float = 0.0, force_mN: float = 1000.0) -> float:
        """Expected reward of ``action`` in ``state`` under Fig. 4's transition probabilities."""
        return sum(
            p * self.reward(state, nxt, t_s, force_mN) for nxt, p in self.transitions[(state, action)].items()
        )

    def _enter(self, new: str) -> None:
        self.mdp_state = new
        self.time_in_state_s = 0.0

    def begin_recovery(self, evaluation: Evaluation, t: float) -> None:
        """After a drop: open the fingers for ``reopen_s`` while the object is put back."""
        self._reopen_until = t + self.config.reopen_s

    def abort_recovery(self) -> None:
        self._reopen_until = None

    def recovery_command(self, state: State) -> float | None:
        """The opening voltage while re-grasping is prepared, None when control resumes."""
        if self._reopen_until is None:
            return None
        if state.t >= self._reopen_until - 1e-9:
            self._reopen_until = None
            self._enter(NOT_TOUCHING)
            return None
        return self.config.reopen_voltage_V

    def command_from_action(self, action: np.ndarray) -> float:
        """Volts for a learner's action."""
        return self.config.action_offset_V + self.config.action_gain_V * float(action[0])

    def observation(self, state: State) -> np.ndarray:
        """What the learner sees: [slip mm/s, force mN]."""
        return state.x

    @staticmethod
    def action_name(command_V: float) -> str:
        """The MDP action a voltage stands for: closing (grip) or not (release)."""
        return "grip" if command_V > 0.0 and math.isfinite(command_V) else "release"
