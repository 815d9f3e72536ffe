"""Load TOML rig configs into frozen dataclasses, with one-line errors that name the file and the key.

A config section is described by a frozen dataclass; :func:`build` turns a parsed TOML table into an
instance of it, or raises exactly one :class:`~hil.common.errors.ConfigError` for the first problem found::

    @dataclass(frozen=True)
    class Learner:
        alpha: float = field(default=0.1, metadata=field_range(0, 1, lo_open=True))
        mode: Literal["lms", "rls"] = "lms"

    @dataclass(frozen=True)
    class Rig:
        name: str
        learner: Learner = field(default_factory=Learner)

    rig = build(Rig, load_toml(path), file=path)
    # deploy/beam.toml: learner.alpha: must be in (0, 1], got 1.5

Supported field annotations: ``float`` (a TOML integer is accepted and converted), ``int``, ``bool``,
``str``, ``Literal[...]``, ``X | None``, ``tuple[X, ...]`` and fixed ``tuple[X, Y]`` (from arrays, nested
freely), nested frozen dataclasses (from tables), ``dict[str, X]`` / ``Mapping[str, X]`` (from tables
with free keys) and unions of dataclasses told apart by a ``kind: Literal[...]`` field.

A dataclass may define ``validate(self) -> None`` for cross-field checks; a ``ValueError("msg")`` or
``ValueError(("subkey", "msg"))`` raised from it (or from ``__post_init__``) becomes a ConfigError at
the dataclass's key path, with the subkey appended for the tuple form.

Mistakes in the dataclasses themselves (an unsupported annotation, a dataclass that is not frozen,
range metadata on a string field, ...) are programming errors, not config errors: they raise
``TypeError`` / ``ValueError`` the first time the type is built, whatever the config holds.

Why one module of ~680 lines: it is one compiler from annotations to converters; its public part is
the protocol and six functions of ``__all__``, and everything else is private to it.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import re
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar, Union, get_args, get_origin

from hil.common.errors import ConfigError

__all__ = ["KindExtension", "build", "check_schema", "choices", "extensible", "field_range", "load_toml"]

T = TypeVar("T")

# Metadata keys are namespaced so they cannot collide with metadata other tools put on the same field.
_RANGE = "hil.config.tomlconf.range"
_CHOICES = "hil.config.tomlconf.choices"
_NONFINITE = "hil.config.tomlconf.allow_nonfinite"
_EXTENSION = "hil.config.tomlconf.extension"

# Offending values are shown with repr, cut to this length so one bad array cannot flood the message.
_SHOW_MAX = 40
# TOML bare keys; anything else is shown quoted in a key path, as it would have to be written in TOML.
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


# --------------------------------------------------------------------------------------------------
# Public helpers
# --------------------------------------------------------------------------------------------------


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read and parse the TOML file at *path*.

    Raises:
        ConfigError: with an empty key, ``cannot read: ...`` if the file is missing or unreadable, or
            ``invalid TOML: ...`` (tomllib's message, which gives line and column) if it does not parse.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {_one_line(exc.strerror or str(exc))}") from exc
    try:
        # utf-8-sig: Windows editors like to prepend a BOM, which tomllib would report as a syntax error.
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"invalid TOML: not UTF-8 text (bad byte at offset {exc.start})") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "", f"invalid TOML: {_one_line(str(exc))}") from exc


def field_range(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    allow_nonfinite: bool = False,
) -> dict[str, Any]:
    """Return dataclass field metadata restricting a number to ``lo <= x <= hi`` (``<`` for open ends).

    Use as ``field(default=0.1, metadata=field_range(0, 1, lo_open=True))``; combine with other
    metadata by merging dicts. On a ``tuple``/``dict`` field the range applies to every number in it.
    Float fields reject NaN and infinities unless *allow_nonfinite* is true; the bounds still apply
    then, and NaN never satisfies a bound.

    Raises:
        TypeError: if a bound is not a number.
        ValueError: if a bound is NaN, an open end has no bound, or the range is empty.
    """
    for name, bound in (("lo", lo), ("hi", hi)):
        if bound is None:
            continue
        if isinstance(bound, bool) or not isinstance(bound, int | float):
            raise TypeError(f"field_range: {name} must be a number or None, got {bound!r}")
        if math.isnan(bound):
            raise ValueError(f"field_range: {name} must not be NaN")
    if lo_open and lo is None:
        raise ValueError("field_range: lo_open=True needs a lo bound")
    if hi_open and hi is None:
        raise ValueError("field_range: hi_open=True needs a hi bound")
    if lo is not None and hi is not None and (lo > hi or (lo == hi and (lo_open or hi_open))):
        raise ValueError(f"field_range: the range {_Range(lo, hi, lo_open, hi_open).describe()} is empty")
    meta: dict[str, Any] = {_RANGE: _Range(lo, hi, lo_open, hi_open)}
    if allow_nonfinite:
        meta[_NONFINITE] = True
    return meta


def choices(*values: str) -> dict[str, Any]:
    """Return dataclass field metadata restricting a string (or each string of a tuple) to *values*.

    An alternative to ``Literal[...]`` when the allowed values are computed, e.g. from a registry.

    Raises:
        ValueError: if no values are given.
        TypeError: if a value is not a string.
    """
    if not values:
        raise ValueError("choices() needs at least one value")
    for value in values:
        if not isinstance(value, str):
            raise TypeError(f"choices() takes strings, got {value!r}")
    return {_CHOICES: tuple(dict.fromkeys(values))}


class KindExtension(Protocol):
    """Kinds that a kind union accepts beyond its members (plugins, see :mod:`hil.config.plugins`)."""

    def names(self) -> list[str]:
        """The extra kinds, for the "known: ..." of an unknown kind (cheap: nothing is loaded)."""
        ...

    def config_for(self, kind: str) -> type | None:
        """The dataclass of ``kind``, or None if it has none; raises ValueError (one line) on failure."""
        ...


def extensible(extension: KindExtension) -> dict[str, Any]:
    """Field metadata: this kind-union field also accepts the kinds that ``extension`` provides.

    A table whose ``kind`` is none of the union's is built as ``extension.config_for(kind)``'s
    dataclass, with the same checks and one-line errors; the known kinds that an unknown one is
    told of include ``extension.names()``.
    """
    return {_EXTENSION: extension}


def check_schema(cls: type) -> None:
    """Check that every dataclass reachable from ``cls`` can be built from TOML.

    Raises:
        TypeError: for a dataclass that is not frozen or uses an unsupported annotation or metadata.
    """
    _check_schema(cls)


def build(cls: type[T], table: Mapping[str, Any], *, file: str | Path, key: str = "") -> T:
    """Build a *cls* instance from the parsed TOML *table*.

    *file* is only used in error messages; *key* is the dotted path of *table* inside the file
    (empty for the whole file) and prefixes every key path reported.

    Raises:
        ConfigError: one, for the first problem: an unknown or missing key, a value of the wrong type
            or out of range, or a ``ValueError`` from a dataclass's ``validate()``/``__post_init__``.
        TypeError: if *cls* (or a dataclass it contains) is not a frozen dataclass or uses an
            annotation or metadata this module does not support.
    """
    schema: type = cls  # functools.cache wants a Hashable, and mypy does not take type[T] for one
    _check_schema(schema)
    try:
        if not isinstance(table, Mapping):
            raise _Invalid(key, f"expected a table, got {_show(table)}")
        return typing.cast(T, _build_table(cls, table, key))
    except _Invalid as invalid:
        # `from None` when there is no cause: the internal _Invalid is not worth a traceback of its own.
        raise ConfigError(file, invalid.key, invalid.problem) from invalid.__cause__


# --------------------------------------------------------------------------------------------------
# Internals
# --------------------------------------------------------------------------------------------------


class _Invalid(Exception):
    """One config problem at a key path; :func:`build` adds the file name and raises ConfigError."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(key, problem)
        self.key = key
        self.problem = problem


@dataclasses.dataclass(frozen=True)
class _Range:
    lo: float | None
    hi: float | None
    lo_open: bool
    hi_open: bool

    def contains(self, x: float) -> bool:
        # Written as "not (ok)" so that NaN, for which every comparison is False, fails every bound.
        if self.lo is not None and not (x > self.lo if self.lo_open else x >= self.lo):
            return False
        return self.hi is None or (x < self.hi if self.hi_open else x <= self.hi)

    def describe(self) -> str:
        if self.lo is not None and self.hi is not None:
            left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
            return f"in {left}{self.lo!r}, {self.hi!r}{right}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo!r}"
        return f"{'<' if self.hi_open else '<='} {self.hi!r}"


# A converter takes the raw TOML value and its key path, and returns the Python value or raises _Invalid.
_Fn = Callable[[Any, str], Any]


@dataclasses.dataclass(frozen=True)
class _Conv:
    fn: _Fn
    noun: tuple[str, str]  # singular, plural: for messages like "expected an array of 2 numbers"


@dataclasses.dataclass
class _Ctx:
    """What compiling one field's annotation needs to know, and what it found out."""

    owner: str  # "Rig.gains", for TypeError messages
    rng: _Range | None
    choices: tuple[str, ...] | None
    allow_nonfinite: bool
    children: list[type]  # dataclasses referenced, checked eagerly by _check_schema
    default_kind: str | None = None  # for a kind union: the kind of the field's default, if any
    default_model: str | None = None  # ... and its model
    extension: KindExtension | None = None  # for a kind union: kinds beyond its members (plugins)
    used_range: bool = False
    used_choices: bool = False
    used_extension: bool = False


@dataclasses.dataclass(frozen=True)
class _FieldPlan:
    name: str
    conv: _Conv
    required: bool


@dataclasses.dataclass(frozen=True)
class _Plan:
    fields: dict[str, _FieldPlan]  # in declaration order
    children: tuple[type, ...]


_NUMBER = ("number", "numbers")
_INTEGER = ("integer", "integers")
_BOOLEAN = ("boolean", "booleans")
_STRING = ("string", "strings")
_TABLE = ("table", "tables")
_ARRAY = ("array", "arrays")
_ITEM = ("item", "items")


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _SHOW_MAX else text[: _SHOW_MAX - 3] + "..."


def _child(path: str, name: object) -> str:
    name = str(name)
    segment = name if _BARE_KEY.fullmatch(name) else json.dumps(name, ensure_ascii=False)
    return f"{path}.{segment}" if path else segment


def _index(path: str, i: int) -> str:
    return f"{path}[{i}]"


def _is_array(value: Any) -> bool:
    # Tables built in code may use tuples; tomllib itself always gives lists.
    return isinstance(value, list | tuple)


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception as exc:  # NameError, mostly: a class defined inside a function
        raise TypeError(f"cannot resolve the annotations of {cls.__qualname__}: {exc}") from exc


def _default_attr(f: dataclasses.Field[Any], name: str) -> str | None:
    """Attribute ``name`` (``kind``, ``model``) of a field's default value, if it is a string."""
    if f.default is not dataclasses.MISSING:
        default = f.default
    elif f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    else:
        return None
    value = getattr(default, name, None)
    return value if isinstance(value, str) else None


@functools.cache
def _plan(cls: type) -> _Plan:
    """Compile *cls*'s fields into converters once; raises TypeError for an unsupported dataclass."""
    if not _is_dataclass_type(cls):
        raise TypeError(f"tomlconf can only build dataclasses, not {cls!r}")
    if not cls.__dataclass_params__.frozen:  # type: ignore[attr-defined]
        raise TypeError(f"{cls.__qualname__} must be a frozen dataclass: use @dataclass(frozen=True)")
    hints = _hints(cls)
    children: list[type] = []
    fields: dict[str, _FieldPlan] = {}
    for f in dataclasses.fields(cls):
        if not f.init:  # not settable through __init__, so not settable from TOML either
            continue
        meta = f.metadata
        ctx = _Ctx(
            owner=f"{cls.__qualname__}.{f.name}",
            rng=meta.get(_RANGE),
            choices=meta.get(_CHOICES),
            allow_nonfinite=bool(meta.get(_NONFINITE, False)),
            children=children,
            default_kind=_default_attr(f, "kind"),
            default_model=_default_attr(f, "model"),
            extension=meta.get(_EXTENSION),
        )
        conv = _compile(hints[f.name], ctx)
        if ctx.rng is not None and not ctx.used_range:
            raise TypeError(f"{ctx.owner}: field_range() metadata on a field that holds no numbers")
        if ctx.choices is not None and not ctx.used_choices:
            raise TypeError(f"{ctx.owner}: choices() metadata on a field that holds no strings")
        if ctx.extension is not None and not ctx.used_extension:
            raise TypeError(f"{ctx.owner}: extensible() metadata on a field that is no kind union")
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        fields[f.name] = _FieldPlan(f.name, conv, required)
    return _Plan(fields, tuple(children))


@functools.cache
def _check_schema(cls: type) -> None:
    """Compile every dataclass reachable from *cls*, so schema mistakes surface on the first build.

    Without this, an unsupported annotation in a nested section would only be reported by configs
    that happen to set that section.
    """
    seen: set[type] = set()
    todo = [cls]
    while todo:
        current = todo.pop()
        if current in seen:  # dataclasses may refer to each other (or themselves)
            continue
        seen.add(current)
        todo.extend(_plan(current).children)


def _compile(tp: Any, ctx: _Ctx) -> _Conv:
    """Return the converter for annotation *tp*; raises TypeError if *tp* is not supported."""
    if tp is float:
        ctx.used_range = True
        return _Conv(_float_fn(ctx.rng, ctx.allow_nonfinite), _NUMBER)
    if tp is int:
        ctx.used_range = True
        return _Conv(_int_fn(ctx.rng), _INTEGER)
    if tp is bool:
        return _Conv(_bool_fn, _BOOLEAN)
    if tp is str:
        ctx.used_choices = True
        return _Conv(_str_fn(ctx.choices), _STRING)
    if _is_dataclass_type(tp):
        ctx.children.append(tp)
        return _Conv(_dataclass_fn(tp), _TABLE)

    origin, args = get_origin(tp), get_args(tp)
    if origin is Literal:
        return _compile_literal(args, ctx)
    if origin is Union or origin is types.UnionType:
        members = [a for a in args if a is not type(None)]
        if len(members) == 1:
            # TOML has no null, so a key that is present always holds an X; None can only be a default.
            return _compile(members[0], ctx)
        if all(_is_dataclass_type(m) for m in members):
            return _compile_kind_union(members, ctx)
        raise TypeError(f"{ctx.owner}: unions other than X | None must be of dataclasses with a kind field")
    if origin is tuple:
        return _compile_tuple(tp, args, ctx)
    if origin is dict or origin is Mapping:
        if len(args) != 2 or args[0] is not str:
            raise TypeError(f"{ctx.owner}: tables need str keys: use dict[str, X], not {tp!r}")
        value = _compile(args[1], ctx)
        return _Conv(_table_of_fn(value, read_only=origin is Mapping), _TABLE)
    hint = " (use tuple[X, ...]: configs are immutable)" if tp is list or origin is list else ""
    raise TypeError(f"{ctx.owner}: unsupported annotation {tp!r}{hint}")


def _compile_literal(values: tuple[Any, ...], ctx: _Ctx) -> _Conv:
    for value in values:
        if not isinstance(value, str | int):  # bool is an int
            raise TypeError(f"{ctx.owner}: Literal values must be strings, integers or booleans")
    if ctx.choices is not None:
        ctx.used_choices = True
        values = tuple(v for v in values if v in ctx.choices)
    allowed = _allowed(values)

    def fn(value: Any, path: str) -> Any:
        # Compare types too: Literal[1] must not accept true, and 1 == True in Python.
        for v in values:
            if type(v) is type(value) and v == value:
                return v
        raise _Invalid(path, f"expected {allowed}, got {_show(value)}")

    noun = _STRING if all(isinstance(v, str) for v in values) else ("value", "values")
    return _Conv(fn, noun)


def _allowed(values: tuple[Any, ...]) -> str:
    listed = ", ".join(repr(v) for v in values)
    return f"one of {listed}" if len(values) != 1 else listed


def _literal_strings(cls: type, name: str) -> tuple[str, ...]:
    """The values of ``cls``'s field ``name`` if it is a ``Literal`` of strings, else ()."""
    if name not in {f.name for f in dataclasses.fields(cls)}:
        return ()
    tp = _hints(cls).get(name)
    values = get_args(tp) if get_origin(tp) is Literal else ()
    return values if values and all(isinstance(v, str) for v in values) else ()


def _compile_kind_union(members: list[Any], ctx: _Ctx) -> _Conv:
    """A union of dataclasses told apart by their ``kind`` and, where several share a kind, by
    their ``model`` (``[backend] kind = "sim"`` with ``model = "beam"`` or ``"gripper"``)."""
    by_kind: dict[str, dict[str | None, type]] = {}
    for cls in members:
        ctx.children.append(cls)
        kinds = _literal_strings(cls, "kind")
        if not kinds:
            raise TypeError(
                f"{ctx.owner}: union member {cls.__qualname__} needs a field kind: Literal['...'] "
                "so that a table can say which member it is"
            )
        models: tuple[str | None, ...] = _literal_strings(cls, "model") or (None,)
        for kind in kinds:
            for model in models:
                if model in by_kind.setdefault(kind, {}):
                    raise TypeError(f"{ctx.owner}: kind {kind!r} is claimed by more than one union member")
                by_kind[kind][model] = cls
    builtin = ", ".join(repr(k) for k in by_kind)
    default_kind = ctx.default_kind
    default_model = ctx.default_model
    extension = ctx.extension
    ctx.used_extension = True

    def allowed() -> str:
        if extension is None:
            return builtin
        extra = [repr(k) for k in extension.names() if k not in by_kind]
        return builtin + (f"; installed: {', '.join(extra)}" if extra else "")

    def fn(value: Any, path: str) -> Any:
        if not isinstance(value, Mapping):
            raise _Invalid(path, f"expected a table, got {_show(value)}")
        kind_path = _child(path, "kind")
        # A table that leaves out kind means the kind of the field's default (when it has one).
        kind = value.get("kind", default_kind)
        if kind is None:
            raise _Invalid(kind_path, f"missing required key (one of {allowed()})")
        by_model = by_kind.get(kind) if isinstance(kind, str) else None
        if by_model is None:
            # A built-in kind is never looked up among plugins: a plugin cannot replace one.
            if extension is not None and isinstance(kind, str):
                try:
                    plugin_cls = extension.config_for(kind)
                except ValueError as exc:
                    raise _Invalid(kind_path, _one_line(str(exc))) from None
                if plugin_cls is not None:
                    return _build_table(plugin_cls, value, path)
            raise _Invalid(kind_path, f"unknown kind {_show(kind)} (known: {allowed()})")
        if len(by_model) == 1:
            return _build_table(next(iter(by_model.values())), value, path)
        model = value.get("model", default_model if kind == default_kind else None)
        known_models = ", ".join(repr(m) for m in by_model)
        if model is None:
            raise _Invalid(_child(path, "model"), f"missing required key (one of {known_models})")
        cls = by_model.get(model) if isinstance(model, str) else None
        if cls is None:
            raise _Invalid(_child(path, "model"), f"unknown model {_show(model)} (known: {known_models})")
        return _build_table(cls, value, path)

    return _Conv(fn, _TABLE)


def _compile_tuple(tp: Any, args: tuple[Any, ...], ctx: _Ctx) -> _Conv:
    if len(args) == 2 and args[1] is Ellipsis:
        item = _compile(args[0], ctx)
        return _Conv(_array_fn(item), _ARRAY)
    if not args or Ellipsis in args:
        raise TypeError(f"{ctx.owner}: unsupported annotation {tp!r}: use tuple[X, ...] or tuple[X, Y]")
    items = [_compile(a, ctx) for a in args]
    nouns = {c.noun for c in items}
    noun = nouns.pop() if len(nouns) == 1 else _ITEM
    n = len(items)
    expected = f"expected an array of {n} {noun[0] if n == 1 else noun[1]}"

    def fn(value: Any, path: str) -> tuple[Any, ...]:
        if not _is_array(value) or len(value) != n:
            raise _Invalid(path, f"{expected}, got {_show(value)}")
        return tuple(c.fn(v, _index(path, i)) for i, (c, v) in enumerate(zip(items, value, strict=True)))

    return _Conv(fn, _ARRAY)


def _array_fn(item: _Conv) -> _Fn:
    expected = f"expected an array of {item.noun[1]}"

    def fn(value: Any, path: str) -> tuple[Any, ...]:
        if not _is_array(value):
            hint = ""
            if item.noun is _TABLE and isinstance(value, Mapping) and path and "[" not in path:
                # The classic slip: [faults] (one table) where [[faults]] (an array of tables) was meant.
                hint = f" (write [[{path}]] before each entry)"
            raise _Invalid(path, f"{expected}{hint}, got {_show(value)}")
        return tuple(item.fn(v, _index(path, i)) for i, v in enumerate(value))

    return fn


def _table_of_fn(item: _Conv, *, read_only: bool) -> _Fn:
    expected = f"expected a table of {item.noun[1]}"

    def fn(value: Any, path: str) -> Any:
        if not isinstance(value, Mapping):
            raise _Invalid(path, f"{expected}, got {_show(value)}")
        out = {k: item.fn(v, _child(path, k)) for k, v in value.items()}
        return types.MappingProxyType(out) if read_only else out

    return fn


def _dataclass_fn(cls: type) -> _Fn:
    # The plan of cls is looked up at call time, not now, so that self-referential dataclasses compile.
    def fn(value: Any, path: str) -> Any:
        if not isinstance(value, Mapping):
            raise _Invalid(path, f"expected a table, got {_show(value)}")
        return _build_table(cls, value, path)

    return fn


def _check_range(rng: _Range | None, x: float, raw: Any, path: str) -> None:
    if rng is not None and not rng.contains(x):
        raise _Invalid(path, f"must be {rng.describe()}, got {_show(raw)}")


def _float_fn(rng: _Range | None, allow_nonfinite: bool) -> _Fn:
    def fn(value: Any, path: str) -> float:
        # bool is an int subclass, but `true` where a number belongs is a slip, not 1.0.
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _Invalid(path, f"expected a number, got {_show(value)}")
        try:
            x = float(value)
        except OverflowError:  # an int beyond float range; tomllib cannot produce one, code can
            x = math.inf if value > 0 else -math.inf
        if not allow_nonfinite and not math.isfinite(x):
            raise _Invalid(path, f"must be a finite number, got {_show(value)}")
        _check_range(rng, x, value, path)
        return x

    return fn


def _int_fn(rng: _Range | None) -> _Fn:
    def fn(value: Any, path: str) -> int:
        # A float, even 2.0, is refused: a count written as 2.5 is a mistake worth reporting.
        if isinstance(value, bool) or not isinstance(value, int):
            raise _Invalid(path, f"expected an integer, got {_show(value)}")
        _check_range(rng, value, value, path)
        return int(value)

    return fn


def _bool_fn(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise _Invalid(path, f"expected true or false, got {_show(value)}")
    return value


def _str_fn(allowed: tuple[str, ...] | None) -> _Fn:
    def fn(value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise _Invalid(path, f"expected a string, got {_show(value)}")
        if allowed is not None and value not in allowed:
            raise _Invalid(path, f"expected {_allowed(allowed)}, got {_show(value)}")
        return value

    return fn


def _unknown_key(name: object, known: list[str]) -> str:
    if not known:
        return "unknown key (this table takes no keys)"
    problem = f"unknown key (known: {', '.join(known)})"
    close = difflib.get_close_matches(str(name), known, n=1)
    return f"{problem}; did you mean {close[0]!r}?" if close else problem


def _build_table(cls: type, table: Mapping[Any, Any], path: str) -> Any:
    """Build *cls* from *table* found at *path*; raises _Invalid for the first problem."""
    plan = _plan(cls)
    # Unknown keys first: a misspelt key usually also leaves a required key missing, and the
    # misspelling is the more useful thing to report.
    for name in table:
        if name not in plan.fields:
            raise _Invalid(_child(path, name), _unknown_key(name, list(plan.fields)))
    kwargs: dict[str, Any] = {}
    for name, fp in plan.fields.items():
        if name in table:
            kwargs[name] = fp.conv.fn(table[name], _child(path, name))
        elif fp.required:
            raise _Invalid(_child(path, name), "missing required key")
        # else leave it out, so the dataclass applies its own default or default_factory
    try:
        obj = cls(**kwargs)
        validate = None if "validate" in plan.fields else getattr(obj, "validate", None)
        if callable(validate):
            validate()
    except ValueError as exc:
        raise _from_value_error(exc, path) from exc
    return obj


def _from_value_error(exc: ValueError, path: str) -> _Invalid:
    arg = exc.args[0] if len(exc.args) == 1 else None
    if isinstance(arg, tuple) and len(arg) == 2 and isinstance(arg[0], str):
        subkey, message = arg
        if not subkey:
            key = path
        elif not path:
            key = subkey
        else:
            key = path + subkey if subkey.startswith("[") else f"{path}.{subkey}"
    else:
        key, message = path, str(exc)
    return _Invalid(key, _one_line(str(message)) or "invalid value")
