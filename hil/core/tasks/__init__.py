"""Tasks: map the filtered state to the paper's reinforcement and failure, and own the recovery."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Evaluation:
    """What the task makes of one state.

    Attributes:
        reinforcement: the paper's r for the transition into this state.
        failure: True when this state ends the episode.
        cause: why it failed (``"left_end"``, ``"right_end"``), empty otherwise.
    """

    reinforcement: float
    failure: bool
    cause: str = ""


BALANCED = Evaluation(0.0, False)
