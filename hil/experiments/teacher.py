"""The scripted teacher of seed 001 section 4: the keyboard operator, played by a program.

"Six keys were designated to define coarse applied motor voltages; 0, 1.5, 2.7, 3.9 and 5 V ...
Another two keys allowed fine adjustment - increasing or decreasing the applied voltage by
increments of 0.1 V. The 'teacher' employed his judgement and observation of the current object
status (e.g. gripped satisfactorily, crushed, slipping) to increase/decrease the applied voltage
via the keyboard so that the gripper grasped the object correctly." The teacher tried to achieve
"fast, stable gripping with minimum finger force, and without allowing the object to fall".

:class:`KeyboardTeacher` presses the same keys from what it sees on the two sensors, with a
human's reaction delay. It fits the learner contract (it never learns), so the very loop that runs
a learner records its demonstrations; :func:`record_dataset` keeps the trials that went well, as the
paper's teacher did, and concatenates them into the labelled dataset.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from learners.base import Learner

COARSE_KEYS_V = (0.0, 1.5, 2.7, 3.9, 5.0)
FINE_STEP_V = 0.1


@dataclass(frozen=True)
class TeacherPolicy:
    """What the operator aims for (mN, mm/s) and how fast they react (ticks of 17 ms).

    ``kind = "band"``: a fixed hold band, "minimum finger force" for the heaviest can (70 g: 687 mN
    of friction needed at mu = 0.5 on two pads) with a little margin, never easing off.

    ``kind = "minimum-force"``: the operator looks for the *minimum* force that holds the can: they
    ease off with the fine key until the slip readout shows incipient slip, then hold ``margin_mN``
    above the force that held it. The margin comes from the instruments, not from any failure: on
    the rubber pads the slip sensor's first count (0.5 mm/s) is a creep at about 1 % overload, so
    the force at the first count is the holding force to within 1 %; the operator steps back up two
    fine-key presses (0.2 V, 100 mN at the drive's 500 mN/V stall).
    """

    kind: str = "band"
    touch_mN: float = 30.0
    hold_low_mN: float = 800.0
    hold_high_mN: float = 1100.0
    slip_mm_s: float = 1.0
    # minimum-force only
    margin_mN: float = 100.0
    start_target_mN: float = 750.0  # the 1.5 V key's stall force: where an operator starts
    release_above: float = 0.5  # force this fraction above the target: let go of the keys (0 V)
    squeeze_below: float = 0.4  # force this fraction below the target: the 2.7 V key
    fast_slip_mm_s: float = 5.0  # past the friction peak: the 3.9 V key, else 2.7 V
    ease_every_ticks: int = 90  # one fine-key press down per ~1.5 s without slip
    stall_mN_per_V: float = 500.0  # what the operator learned the keys give on this drive
    reaction_ticks: int = 4  # ~70 ms: a practised operator watching the readouts


TEACHER_KINDS = ("band", "minimum-force")


class KeyboardTeacher(Learner):
    """A scripted operator on the coarse and fine voltage keys (never learns).

    ``band``: 3.9 V to close onto the object and whenever it slips, 2.7 V to squeeze while the force
    is below the hold band, the -0.1 V fine key inside the band (down to the 1.5 V key), and no key
    (0 V) above it.

    ``minimum-force``: from what the operator saw ``reaction_ticks`` ago: not touching -> 3.9 V
    (close onto the can); slipping -> 2.7 V, or 3.9 V for a fast slip, and the target becomes the
    force that stopped the slip plus the margin; force far above the target -> 0 V (no key: the
    back-drivable drive opens); below it -> 2.7 V; in between -> the voltage whose stall force is
    the target, and every ``ease_every_ticks`` without slip one fine-key press (0.1 V) lower,
    looking for the minimum.
    The operator keeps off 5 V: with the reaction delay it crushes the can.
    """

    kind = "teacher"
    # The operator's state, set by end_episode()
    _voltage: float
    _target: float
    _quiet: int
    _slipping: bool

    def __init__(self, policy: TeacherPolicy | None = None) -> None:
        self.policy = policy or TeacherPolicy()
        if self.policy.kind not in TEACHER_KINDS:
            raise ValueError(f"teacher kind must be one of {TEACHER_KINDS}, got {self.policy.kind!r}")
        self._seen: deque[tuple[float, float]] = deque(maxlen=self.policy.reaction_ticks + 1)
        self.end_episode()

    def act(self, x: np.ndarray) -> np.ndarray:
        p = self.policy
        self._seen.append((float(x[0]), float(x[1])))
        slip, force = self._seen[0]  # what the operator has taken in by now
        if p.kind == "band":
            return self._band(slip, force)
        self._quiet += 1
        if force < p.touch_mN:
            v = COARSE_KEYS_V[3]  # not touching yet: close firmly
        elif slip > 0.0:
            # Incipient slip (one count is enough): squeeze, and remember what this load needs.
            v = COARSE_KEYS_V[3] if slip > p.fast_slip_mm_s else COARSE_KEYS_V[2]
            # The load needed at least the force at which it slipped; once the slip stops the
            # force that stopped it (plus the margin) becomes the target (see below).
            self._target = max(self._target, force + p.margin_mN) if self._slipping else force + p.margin_mN
            self._slipping = True
            self._quiet = 0
        elif self._slipping:
            # The slip has just stopped: what holds now is the force that stopped it.
            self._slipping = False
            self._target = max(self._target, force + p.margin_mN)
            v = self._target / p.stall_mN_per_V
        elif force > self._target * (1.0 + p.release_above):
            v = COARSE_KEYS_V[0]  # far more than the load needs: let go of the keys
        elif force < self._target * (1.0 - p.squeeze_below):
            v = COARSE_KEYS_V[2]
        else:
            if self._quiet >= p.ease_every_ticks:  # held quietly for a while: try a little less
                self._target -= FINE_STEP_V * p.stall_mN_per_V
                self._quiet = 0
            v = self._target / p.stall_mN_per_V
        self._voltage = round(min(max(v, 0.0), COARSE_KEYS_V[3]), 1)
        return np.array([self._voltage])

    def _band(self, slip: float, force: float) -> np.ndarray:
        p = self.policy
        if slip > p.slip_mm_s or force < p.touch_mN:
            v = COARSE_KEYS_V[3]  # slipping, or not yet touching: close firmly
        elif force < p.hold_low_mN:
            v = COARSE_KEYS_V[2]  # touching but light: squeeze
        elif force < p.hold_high_mN:
            # In the band: ease off with the fine key, down to the 1.5 V key.
            v = max(COARSE_KEYS_V[1], self._voltage - FINE_STEP_V)
        else:
            v = COARSE_KEYS_V[0]  # too hard: let go of the keys
        self._voltage = round(v, 1)
        return np.array([self._voltage])

    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        return None

    def end_episode(self) -> None:
        self._seen.clear()
        self._voltage = 0.0
        self._target = self.policy.start_target_mN
        self._quiet = 0
        self._slipping = False

    def parameters(self) -> dict[str, np.ndarray]:
        return {}

    def hyperparameters(self) -> dict[str, Any]:
        return dict(self.policy.__dict__)


@dataclass
class Dataset:
    """Labelled samples: inputs (N, 2) [slip mm/s, force mN], targets (N,) V."""

    inputs: np.ndarray
    targets: np.ndarray
    trials_run: int
    trials_kept: int

    def save(self, path: Any) -> None:
        np.savez(path, inputs=self.inputs, targets=self.targets)


def record_dataset(
    config: Any,
    *,
    seed: int,
    trials: int = 15,
    trial_s: float = 9.3,
    max_trials: int = 60,
    policy: TeacherPolicy | None = None,
) -> Dataset:
    """Run the teacher on fresh simulated trials until ``trials`` went well; concatenate those.

    A trial starts with the gripper open around the can and lasts ``trial_s`` (15 trials of 9.3 s
    at 17 ms are ~8200 samples, the paper's dataset size). Trials with a drop or a crush are not
    kept, as the paper's teacher kept only the trials where "good manual control" was achieved.

    Raises:
        RuntimeError: if fewer than ``trials`` good trials came out of ``max_trials``.
    """
    from hil.experiments.lockstep import run_lockstep

    inputs: list[np.ndarray] = []
    targets: list[np.ndarray] = []
    kept = 0
    run = 0
    while kept < trials:
        if run >= max_trials:
            raise RuntimeError(f"the teacher kept only {kept} of {run} trials")
        trial_cfg = replace(
            config,
            backend=replace(
                config.backend, disturbance=replace(config.backend.disturbance, seed=seed * 1000 + run)
            ),
        )
        session, _ = run_lockstep(
            trial_cfg,
            seed=seed,
            rig_seed=seed * 1000 + run,
            learner=KeyboardTeacher(policy),
            duration_s=trial_s,
            record_trace=True,
        )
        run += 1
        dropped = max(session.trace_column("truth.dropped"), default=0.0)
        crushed = max(session.trace_column("truth.crushing"), default=0.0)
        if dropped > 0.5 or crushed > 0.5:
            continue
        x = np.column_stack([session.trace_column("est.0"), session.trace_column("est.1")])
        inputs.append(x)
        targets.append(np.array(session.trace_column("command_V")))
        kept += 1
    return Dataset(np.concatenate(inputs), np.concatenate(targets), run, kept)
