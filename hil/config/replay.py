"""Configuration of the replay backend (``[backend] kind = "replay"``): a recording played back.

A replay plays the sensor readings of an MCAP recording (``hil record``, ``hil replay run --out``)
tick by tick through the filter, the task, the safety supervisor and the learner, open loop: the
commands are computed and logged, never applied to anything::

    [rig]
    id = "beam-replay"
    kind = "beam"                # must be the recording's rig kind

    [backend]
    kind = "replay"
    recording = "beam.mcap"      # relative to this config file
    rig = "beam-sim"             # only needed when the recording holds ticks of several rigs

The other sections are the rig's own (the daemon's config, or the filter, task or safety settings
to try on the recorded readings). ``docs/architecture.md`` ("Replay") describes what is reproduced.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

_RIG_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")  # as [rig] id: a Zenoh key chunk


@dataclass(frozen=True)
class ReplayBackendConfig:
    """``[backend]`` with ``kind = "replay"``: an MCAP recording's readings, played in lockstep."""

    kind: Literal["replay"] = "replay"
    recording: str = ""
    """The MCAP file whose ticks are played; a relative path is taken relative to the config file."""
    rig: str | None = None
    """The rig id (``hil/<rig>/telemetry``) whose ticks are played; None: the recording's only rig."""

    def validate(self) -> None:
        if not self.recording:
            raise ValueError(("recording", "missing: the MCAP recording to replay (hil record --out FILE)"))
        if self.rig is not None and not _RIG_ID_RE.fullmatch(self.rig):
            raise ValueError(("rig", f"must be a rig id (letters, digits, '-' and '_'), got {self.rig!r}"))


__all__ = ["ReplayBackendConfig"]
