"""Plugins: backends, learners, tasks and filters that other distributions install, found by entry point.

As python-can finds its interfaces in the ``can.interface`` group, hil looks in four groups, one per
config section whose ``kind`` selects an implementation:

=============  =================  ==========================================================
section        entry-point group  ``create`` is called as
=============  =================  ==========================================================
``[backend]``  ``hil.backends``   ``create(config, *, clock, seed, **options) -> Backend``
``[learner]``  ``hil.learners``   ``create(config, rng: numpy.random.Generator) -> Learner``
``[task]``     ``hil.tasks``      ``create(config, period_s) -> Task``
``[filter]``   ``hil.filters``    ``create(config, period_s) -> Filter``
=============  =================  ==========================================================

A distribution declares, in its ``pyproject.toml``::

    [project.entry-points."hil.backends"]
    linear-beam = "my_package.plugin:BACKEND"

where ``BACKEND`` is a :class:`Plugin`: the frozen dataclass of the section (its ``kind`` field a
``Literal`` holding the entry point's name), the factory, and the rig kinds it serves. A config then
says ``[backend] kind = "linear-beam"``; its keys are checked against the plugin's dataclass with
the same one-line errors as the built-in sections, and an unknown kind names the built-in and the
installed kinds. Nothing is imported until a config asks for the kind. docs/architecture.md
("Plugins") has a worked example; ``tests/plugin_dist/`` is a complete one.

A plugin runs inside the daemon with the daemon's rights: install only what you trust. Whatever it
raises while loading is reported as one line naming the entry point, never a traceback.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, get_args, get_origin

from hil.common.errors import HilError, PluginError
from hil.config.tomlconf import check_schema

__all__ = ["GROUPS", "RIG_KINDS", "Plugin", "PluginKinds", "create_from_plugin", "plugin_for"]

GROUPS: dict[str, str] = {
    "backend": "hil.backends",
    "learner": "hil.learners",
    "task": "hil.tasks",
    "filter": "hil.filters",
}
"""Config section -> entry-point group."""

RIG_KINDS = ("beam", "gripper")
"""The rig kinds a plugin may serve (``rig.kind``)."""


@dataclass(frozen=True)
class Plugin:
    """What an entry point of one of :data:`GROUPS` names.

    Attributes:
        config: the section's frozen dataclass; its ``kind: Literal[...]`` holds the entry point's name.
        create: the factory (its signature per group: see the module docstring).
        rigs: the rig kinds (``rig.kind``) it serves; a config of another rig kind is refused.
    """

    config: type
    create: Callable[..., Any]
    rigs: tuple[str, ...] = RIG_KINDS


# config class -> (section, kind, plugin), for every plugin loaded in this process
_LOADED: dict[type, tuple[str, str, Plugin]] = {}


def plugin_for(config: object) -> tuple[str, Plugin] | None:
    """``(kind, plugin)`` if ``config`` is a section a loaded plugin defined, else None."""
    entry = _LOADED.get(type(config))
    return None if entry is None else (entry[1], entry[2])


def create_from_plugin(cfg: Any, expected: type | None, *args: Any, **kwargs: Any) -> Any:
    """Call the factory of the plugin that defined section ``cfg`` with ``(cfg, *args, **kwargs)``.

    ``expected`` is the class the result must be an instance of (None: any object).

    Raises:
        PluginError: if ``cfg`` is no plugin's, or the factory raises anything but a HilError, or its
            result is not an ``expected``.
    """
    entry = _LOADED.get(type(cfg))
    if entry is None:
        raise PluginError(f"{type(cfg).__qualname__} is not the config of an installed plugin")
    section, kind, plugin = entry
    try:
        made = plugin.create(cfg, *args, **kwargs)
    except HilError:
        raise
    except Exception as exc:  # a plugin's bug is reported as one line, not a traceback
        raise PluginError(
            f"{section} plugin {kind!r} failed: {type(exc).__name__}: {_first_line(exc)}"
        ) from exc
    if expected is not None and not isinstance(made, expected):
        raise PluginError(
            f"{section} plugin {kind!r} made a {type(made).__name__}, not a {expected.__name__}"
        )
    return made


class PluginKinds:
    """The kinds that installed plugins add to one section (a ``tomlconf`` kind extension).

    Args:
        section: ``"backend"``, ``"learner"``, ``"task"`` or ``"filter"``.
    """

    def __init__(self, section: str) -> None:
        if section not in GROUPS:
            raise ValueError(f"no plugin group for section {section!r} (known: {', '.join(GROUPS)})")
        self.section = section
        self.group = GROUPS[section]

    def _entry_points(self) -> list[importlib.metadata.EntryPoint]:
        return list(importlib.metadata.entry_points(group=self.group))

    def names(self) -> list[str]:
        """The installed kinds (entry point names), without importing any plugin."""
        return sorted({ep.name for ep in self._entry_points()})

    def config_for(self, kind: str) -> type | None:
        """The config dataclass of the installed plugin ``kind``, loading it; None if none is installed.

        Raises:
            ValueError: one line, if the plugin cannot be loaded or is not a valid :class:`Plugin`.
        """
        found = [ep for ep in self._entry_points() if ep.name == kind]
        if not found:
            return None
        values = sorted({ep.value for ep in found})
        if len(values) > 1:
            raise ValueError(f"{self.group} plugin {kind!r} is installed twice ({', '.join(values)})")
        entry = found[0]
        where = f"{self.group} plugin {kind!r} ({entry.value})"
        try:
            plugin = entry.load()
        except Exception as exc:  # a plugin's import may raise anything: report it, never crash
            raise ValueError(f"{where} cannot be loaded: {type(exc).__name__}: {_first_line(exc)}") from exc
        _check_plugin(plugin, kind, where)
        _LOADED[plugin.config] = (self.section, kind, plugin)
        return plugin.config


def _check_plugin(plugin: Any, kind: str, where: str) -> None:
    """Refuse anything an entry point names that is not a usable :class:`Plugin` for ``kind``.

    Raises:
        ValueError: naming what is wrong.
    """
    if not isinstance(plugin, Plugin):
        raise ValueError(f"{where} is a {type(plugin).__name__}, not a hil.config.plugins.Plugin")
    cls = plugin.config
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"{where}: Plugin.config must be a dataclass, not {cls!r}")
    try:
        hints = typing.get_type_hints(cls)
    except Exception as exc:
        raise ValueError(f"{where}: cannot resolve {cls.__qualname__}'s annotations: {exc}") from exc
    kind_type = hints.get("kind")
    kinds = get_args(kind_type) if get_origin(kind_type) is Literal else ()
    if kind not in kinds:
        raise ValueError(f"{where}: {cls.__qualname__} needs a field kind: Literal[{kind!r}]")
    if not callable(plugin.create):
        raise ValueError(f"{where}: Plugin.create is not callable")
    unknown = [r for r in plugin.rigs if r not in RIG_KINDS]
    if not plugin.rigs or unknown:
        raise ValueError(f"{where}: Plugin.rigs must name rig kinds among {', '.join(RIG_KINDS)}")
    try:
        check_schema(cls)
    except TypeError as exc:
        raise ValueError(f"{where}: {_first_line(exc)}") from exc


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:200] if text else type(exc).__name__
