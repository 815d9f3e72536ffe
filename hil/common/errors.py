"""The one error tree of hil.

Every error that hil raises on purpose derives from :class:`HilError`, so a caller that wants to
handle "anything hil refused to do" catches one class::

    HilError
    ├── ConfigError            a rig config file is unreadable or invalid (names file and key)
    ├── BackendError           a backend could not be opened, read or written
    │   └── UnknownBackendError  no backend is registered under the configured name
    ├── CheckpointError        a checkpoint could not be written or read
    │   └── CorruptCheckpointError  a checkpoint file failed its checksum or could not be decoded
    ├── LearnerStateError      a learner state_dict does not fit the learner (version, shapes, kind)
    ├── RecordingError         an MCAP recording to plot or replay is missing, not MCAP, or has no
    │                          hil channels (no ticks of the rig, ticks of another rig kind)
    └── SeamError              an experiment's --seeds/--executor refused, its executor cannot start,
                               or its --results file is another run's (hil.experiments.executor)

The CLI maps :class:`ConfigError`, :class:`RecordingError` and :class:`SeamError` to exit code 2
and prints their one-line message.
"""

from __future__ import annotations

from pathlib import Path


class HilError(Exception):
    """Base of every error hil raises on purpose."""


class ConfigError(HilError):
    """A rig config is invalid.

    The message is one line naming the file and the dotted key, e.g.
    ``deploy/beam-sim.toml: learner.alpha: expected a number, got 'fast'``.
    """

    def __init__(self, file: str | Path, key: str, problem: str) -> None:
        self.file = str(file)
        self.key = key
        self.problem = problem
        where = f"{self.file}: {key}: " if key else f"{self.file}: "
        super().__init__(where + problem)


class BackendError(HilError):
    """A backend failed to open, read or write."""


class UnknownBackendError(BackendError):
    """No backend is registered under the requested name."""


class CheckpointError(HilError):
    """A checkpoint could not be written or read."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint file failed its checksum or could not be decoded."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: corrupt checkpoint: {reason}")


class LearnerStateError(HilError):
    """A learner ``state_dict`` does not match the learner it is loaded into."""


class RecordingError(HilError):
    """The recording to plot or replay is missing, not MCAP, or holds no ``hil/...`` channels (for
    a replay: no ticks of the rig, or ticks of another rig kind than the config's)."""


class PluginError(HilError):
    """An installed plugin's factory failed or returned something that breaks its contract."""


class SeamError(HilError):
    """An experiment's seeds cannot run as asked: a bad ``--seeds`` or ``--executor``, an executor
    that cannot start (Ray missing or unreachable), or a ``--results`` file of another run. The
    message is one line."""
