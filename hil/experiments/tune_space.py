"""``hil tune``'s search space: ``--param KEY=DIST`` specs, and configs with sampled values in them.

A spec names a config key by its dotted path (``learner.alpha``, ``filter.gate_sigma``,
``task.recovery_angle_deg``; a key of any section, as the TOML file would hold it) and a
distribution:

* ``uniform:LO:HI``: a float, uniform in [LO, HI];
* ``loguniform:LO:HI``: a float whose logarithm is uniform (0 < LO < HI), for rates and scales;
* ``int:LO:HI``: an integer in LO..HI, both included;
* ``choice:A,B,C``: one of the values, each read as an integer, a float, true/false or else a string
  (``choice:kalman,differencing`` for ``filter.kind``).

Nothing here imports Ray: the specs are parsed and checked against the config before Ray starts,
and :func:`hil.experiments.tune.search_space` turns them into Tune's domains.

A spec is checked by the project's own config loader (:func:`hil.config.config_from_dict`), so what
the config refuses the search refuses, with the config's own one-line message: every key with each
of its endpoints (each choice) alone, then all keys at their low ends together and at their high
ends together (the cross-field checks). Values between the endpoints are checked again when a
trial builds its config.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from hil.common.errors import ConfigError
from hil.config import HilConfig, config_from_dict

Distribution = Literal["uniform", "loguniform", "int", "choice"]
DISTRIBUTIONS: tuple[Distribution, ...] = ("uniform", "loguniform", "int", "choice")
MAX_CHOICES = 100  # a choice is a short list of settings, not a grid read from a file
MAX_PARAMS = 32

Scalar = bool | int | float | str


@dataclass(frozen=True)
class ParamSpec:
    """One ``--param``: the key's dotted path and its distribution.

    ``lo``/``hi`` bound ``uniform``, ``loguniform`` and ``int`` (both included); ``values`` are a
    ``choice``'s.
    """

    key: str
    dist: Distribution
    lo: float = 0.0
    hi: float = 0.0
    values: tuple[Scalar, ...] = ()

    def endpoints(self) -> tuple[Scalar, ...]:
        """The values a config must accept for the search to start: the bounds, or every choice."""
        if self.dist == "choice":
            return self.values
        if self.dist == "int":
            return (int(self.lo), int(self.hi))
        return (self.lo, self.hi)

    def describe(self) -> str:
        """The spec as it was written, e.g. ``learner.alpha=loguniform:0.1:10``."""
        if self.dist == "choice":
            return f"{self.key}=choice:{','.join(_show(v) for v in self.values)}"
        return f"{self.key}={self.dist}:{_show(self.endpoints()[0])}:{_show(self.endpoints()[1])}"


def _show(value: Scalar) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{what} must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {text!r}")
    return value


def _choice_value(text: str) -> Scalar:
    """A choice as TOML would read it: an integer, a float, a boolean, else the string itself."""
    for convert in (int, float):
        try:
            value = convert(text)
        except ValueError:
            continue
        if isinstance(value, float) and not math.isfinite(value):
            break  # "nan", "inf": a string here, which the config refuses if it wants a number
        return value
    return {"true": True, "false": False}.get(text, text)


def parse_param(text: str) -> ParamSpec:
    """Parse ``KEY=DIST:ARGS`` (see the module docstring).

    Raises:
        ValueError: one line, for a missing key or ``=``, an unknown distribution, bounds that are
            not finite numbers, empty (LO >= HI; LO > HI for ``int``) or, for ``loguniform``, not
            above 0, an ``int`` bound that is not an integer, an empty or over-long choice list.
    """
    if len(text) > 2000:
        raise ValueError("a --param spec is at most 2000 characters")
    key, sep, spec = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"expected KEY=DIST:ARGS (e.g. learner.alpha=loguniform:0.1:10), got {text!r}")
    parts = key.split(".")
    if len(parts) < 2 or not all(p.strip() for p in parts):
        raise ValueError(f"{key!r}: a key is SECTION.NAME (e.g. learner.alpha), dotted, without empty parts")
    dist, _, rest = spec.strip().partition(":")
    if dist not in DISTRIBUTIONS:
        raise ValueError(f"{key}: unknown distribution {dist!r} (known: {', '.join(DISTRIBUTIONS)})")
    if dist == "choice":
        tokens = [t.strip() for t in rest.split(",")]
        if not rest.strip() or not all(tokens):
            raise ValueError(f"{key}: choice needs values A,B,... without empty ones, got {rest!r}")
        if len(tokens) > MAX_CHOICES:
            raise ValueError(f"{key}: choice takes at most {MAX_CHOICES} values, got {len(tokens)}")
        # Duplicates go, keyed with their type: True == 1 in Python, but not as a config value.
        typed = {(type(v), v): v for v in (_choice_value(t) for t in tokens)}
        values = tuple(typed.values())
        return ParamSpec(key, "choice", values=values)
    bounds = rest.split(":")
    if len(bounds) != 2:
        raise ValueError(f"{key}: {dist} takes LO:HI, got {rest!r}")
    lo, hi = (_number(b.strip(), f"{key}: {dist}'s {n}") for b, n in zip(bounds, ("LO", "HI"), strict=True))
    if dist == "int":
        if lo != int(lo) or hi != int(hi):
            raise ValueError(f"{key}: int's bounds must be integers, got {rest!r}")
        if lo > hi:
            raise ValueError(f"{key}: int's LO {lo:g} is above its HI {hi:g}")
        return ParamSpec(key, "int", lo=int(lo), hi=int(hi))
    if not lo < hi:
        raise ValueError(f"{key}: {dist}'s LO must be below HI, got {lo:g} and {hi:g}")
    if dist == "loguniform" and not lo > 0:
        raise ValueError(f"{key}: loguniform's LO must be above 0, got {lo:g}")
    return ParamSpec(key, dist, lo=lo, hi=hi)


def parse_params(texts: list[str]) -> list[ParamSpec]:
    """Every ``--param``, in order.

    Raises:
        ValueError: as :func:`parse_param`; for none, more than :data:`MAX_PARAMS`, or a key twice.
    """
    if not texts:
        raise ValueError("at least one --param KEY=DIST:ARGS is needed")
    if len(texts) > MAX_PARAMS:
        raise ValueError(f"at most {MAX_PARAMS} --param")
    specs = [parse_param(t) for t in texts]
    seen: set[str] = set()
    for spec in specs:
        if spec.key in seen:
            raise ValueError(f"{spec.key}: given twice")
        seen.add(spec.key)
    return specs


def with_values(table: dict[str, Any], values: dict[str, Scalar]) -> dict[str, Any]:
    """A deep copy of the parsed TOML ``table`` with each dotted key set to its value.

    Tables on the way that the file leaves out are made (``[learner]`` may be absent: its
    defaults); a key whose parent is not a table is left for the loader to refuse.
    """
    out = copy.deepcopy(table)
    for key, value in values.items():
        *path, name = key.split(".")
        node = out
        for part in path:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                child = node[part] = {}  # e.g. a value where a table belongs: the loader names the key
            node = child
        node[name] = value
    return out


def anchored(table: dict[str, Any], source: Path) -> dict[str, Any]:
    """The table with its file-relative paths made as :func:`hil.config.load_config` makes them.

    A trial builds its config from the table (:func:`hil.config.config_from_dict`), which knows no
    file: a replay's ``recording`` or a CAN rig's ``dbc`` named next to the config must still be
    found from any working directory.
    """
    backend = table.get("backend")
    if not isinstance(backend, dict):
        return table
    out = dict(table, backend=dict(backend))
    for name in ("recording", "dbc"):
        value = backend.get(name)
        if isinstance(value, str) and not Path(value).is_absolute():
            out["backend"][name] = str(source.parent / value)
    return out


def build_config(table: dict[str, Any], values: dict[str, Scalar], source: Path) -> HilConfig:
    """The config of ``table`` with ``values`` set, built and validated by the config loader.

    Raises:
        ConfigError: the loader's one line (file and key) for a key or value it refuses.
    """
    return config_from_dict(anchored(with_values(table, values), source), source=str(source))


def check_specs(table: dict[str, Any], specs: list[ParamSpec], source: Path) -> None:
    """Refuse a search whose keys or endpoints the config refuses, before any trial runs.

    Raises:
        ConfigError: the config's own message, prefixed by the ``--param`` it came from.
    """
    trials: list[tuple[str, dict[str, Scalar]]] = []
    for spec in specs:
        trials += [(f"--param {spec.describe()}", {spec.key: v}) for v in spec.endpoints()]
    if len(specs) > 1:
        low = {s.key: s.endpoints()[0] for s in specs}
        high = {s.key: s.endpoints()[-1] for s in specs}
        trials += [("every --param at its low end", low), ("every --param at its high end", high)]
    for what, values in trials:
        try:
            build_config(table, values, source)
        except ConfigError as exc:
            raise ConfigError(exc.file, exc.key, f"{exc.problem} (from {what})") from exc
