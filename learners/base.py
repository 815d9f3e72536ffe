"""The learner contract (docs/architecture.md "Contracts").

A learner maps an observation vector to an action and learns on-line from the reinforcement that
followed. It never sees the backend, the clock or the config file: everything it needs arrives as
numpy arrays and floats, and its randomness comes from an injected ``numpy.random.Generator``.
Only numpy is imported here, so ``learners/`` stays usable on its own.

Per tick the loop calls, in this order::

    a_n = learner.act(x_n)                       # choose (and remember) the action for x_n
    learner.learn(r_{n+1}, x_{n+1}, failure)     # the reinforcement that followed, and the next state

``failure=True`` ends the episode (traces are cleared; the next ``act`` starts afresh).
``interrupt()`` drops the pending transition without learning from it, for when something other
than the learner drove the rig (a recovery manoeuvre, a safety hold).
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

StateDict = dict[str, Any]

NOISE_BLOCK = 4096


class GaussianStream:
    """Standard normal draws from ``rng``, taken in blocks of :data:`NOISE_BLOCK`: one numpy call
    per few thousand ticks instead of one per tick (the k-th draw is element k % 4096 of block
    k // 4096, so a twin Generator reproduces the sequence)."""

    __slots__ = ("_block", "_i", "rng")

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._block: list[float] = []
        self._i = NOISE_BLOCK

    def __call__(self) -> float:
        if self._i >= NOISE_BLOCK:
            self._block = self.rng.standard_normal(NOISE_BLOCK).tolist()
            self._i = 0
        g = self._block[self._i]
        self._i += 1
        return g


UNDERFLOW = 1e-150
"""Trace entries below this are set to zero: they could never change a weight measurably, and
decaying them further would reach subnormal floats, whose arithmetic is ~100 times slower."""


def _plain(value: Any) -> Any:
    """Tuples (of numbers) become arrays: a state_dict holds arrays and scalars only."""
    if isinstance(value, tuple):
        return np.array(value)
    return value


def _show(value: Any) -> str:
    return repr(np.asarray(value).tolist()) if value is not None else "nothing"


def flush_underflow(*traces: np.ndarray) -> None:
    """Zero the entries of each array whose magnitude is below :data:`UNDERFLOW`, in place."""
    for trace in traces:
        trace[np.abs(trace) < UNDERFLOW] = 0.0


class LearnerStateError(ValueError):
    """A state_dict does not fit this learner (kind, version or shapes differ).

    ``learners/`` imports only numpy, so this is a ValueError here; ``hil`` re-raises it as
    :class:`hil.common.errors.LearnerStateError`.
    """


class Learner(abc.ABC):
    """An on-line learner: ``act``, ``learn``, and a versioned ``state_dict``."""

    #: registry name of the learner (``"srv-boxes"``), stored in every state_dict.
    kind: str = ""
    #: version of the state_dict layout; bump it when the layout changes.
    version: int = 1
    #: hyper-parameters that give the learned arrays their meaning; a state learned with other
    #: values is refused on load (learning rates may change between runs, these may not).
    structure: tuple[str, ...] = ()

    @abc.abstractmethod
    def act(self, x: np.ndarray) -> np.ndarray:
        """The action for observation ``x`` (a 1-d float array); remembered for ``learn``."""

    @abc.abstractmethod
    def learn(self, reinforcement: float, x_next: np.ndarray, failure: bool) -> None:
        """Learn from the reinforcement that followed the last action and the state it led to."""

    def interrupt(self) -> None:
        """Forget the pending transition without learning from it (default: end the episode)."""
        self.end_episode()

    @abc.abstractmethod
    def end_episode(self) -> None:
        """Clear eligibility traces and the remembered previous prediction."""

    @abc.abstractmethod
    def parameters(self) -> dict[str, np.ndarray]:
        """The learned arrays by name (views, not copies)."""

    @abc.abstractmethod
    def hyperparameters(self) -> dict[str, Any]:
        """The hyper-parameters that shaped learning (plain floats, ints, strings, tuples)."""

    def close(self) -> None:
        """Release anything running in the background (idempotent; default: nothing)."""
        return None

    def stats(self) -> dict[str, float]:
        """A few numbers worth showing while learning (override to add more)."""
        return {}

    def state_dict(self) -> StateDict:
        """Everything learned, as plain numpy arrays and Python scalars (copies)."""
        return {
            "kind": self.kind,
            "version": self.version,
            "hyper": {k: _plain(v) for k, v in self.hyperparameters().items()},
            "arrays": {k: np.array(v, copy=True) for k, v in self.parameters().items()},
            "extra": self._extra_state(),
        }

    def load_state_dict(self, state: StateDict) -> None:
        """Restore what ``state_dict`` returned.

        Raises:
            LearnerStateError: if the kind, version or an array's shape does not match.
        """
        if state.get("kind") != self.kind:
            raise LearnerStateError(f"state is for learner {state.get('kind')!r}, not {self.kind!r}")
        if state.get("version") != self.version:
            raise LearnerStateError(
                f"{self.kind} state version {state.get('version')!r} is not the supported {self.version}"
            )
        own = self.parameters()
        arrays = state.get("arrays", {})
        if set(arrays) != set(own):
            raise LearnerStateError(f"{self.kind} state has arrays {sorted(arrays)}, expected {sorted(own)}")
        hyper = state.get("hyper", {})
        mine = self.hyperparameters()
        for key in self.structure:
            # Same shapes are not enough: 6x5 boxes have as many weights as 5x6 boxes, meaning others.
            if key not in hyper or not np.array_equal(np.asarray(hyper[key]), np.asarray(mine[key])):
                raise LearnerStateError(
                    f"{self.kind} state was learned with {key}={_show(hyper.get(key))}, "
                    f"this learner has {key}={_show(mine[key])}"
                )
        values = {name: np.asarray(arrays[name]) for name in own}
        for name, target in own.items():  # check everything before changing anything
            if values[name].shape != target.shape:
                raise LearnerStateError(
                    f"{self.kind} array {name!r} has shape {values[name].shape}, expected {target.shape}"
                )
        for name, target in own.items():
            target[...] = values[name]
        self._load_extra_state(state.get("extra", {}))
        self.end_episode()

    def _extra_state(self) -> dict[str, Any]:
        """Scalar state beyond the arrays (counters); override with ``_load_extra_state``."""
        return {}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        return None
