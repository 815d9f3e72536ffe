"""What every command of the command line shares: exit codes and argument types."""

from __future__ import annotations

import argparse

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CONFIG = 2

#: Modules that come with an optional extra of the distribution, not with the daemon's dependencies.
EXTRA_OF_MODULE = {"pybullet": "bullet", "pybullet_data": "bullet", "gymnasium": "gym"}


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value
