"""Example hil plugins, one per file: each module defines its config dataclass and its factory, and
this module names the three :class:`hil.config.plugins.Plugin` objects the entry points point at."""

from __future__ import annotations

from hil.config.plugins import Plugin
from hil_demo_plugin.backend import LinearBeamConfig, LinearBeamSim
from hil_demo_plugin.filter import SmoothingConfig, SmoothingFilter
from hil_demo_plugin.learner import LinearGaussConfig, make_learner

BACKEND = Plugin(config=LinearBeamConfig, create=LinearBeamSim, rigs=("beam",))
LEARNER = Plugin(config=LinearGaussConfig, create=make_learner)
FILTER = Plugin(config=SmoothingConfig, create=SmoothingFilter, rigs=("beam",))
