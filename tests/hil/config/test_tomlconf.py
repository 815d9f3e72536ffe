"""Tests for hil.config.tomlconf: TOML tables into frozen dataclasses, one-line ConfigErrors naming file and
key."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.common.errors import ConfigError
from hil.config.tomlconf import build, choices, field_range, load_toml

# --------------------------------------------------------------------------------------------------
# Schema used by most tests. Module level, because get_type_hints resolves names in module globals.
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Learner:
    alpha: float = field(default=0.1, metadata=field_range(0, 1, lo_open=True))
    beta: float = field(default=0.0, metadata=field_range(0))
    steps: int = field(default=10, metadata=field_range(1))
    adaptive: bool = False
    name: str = "lms"


@dataclass(frozen=True)
class Limits:
    lo: float
    hi: float

    def validate(self) -> None:
        if not self.lo < self.hi:
            raise ValueError(("hi", f"must be greater than lo ({self.lo})"))


@dataclass(frozen=True)
class Fault:
    start_s: float = field(metadata=field_range(0))
    duration_s: float = field(default=1.0, metadata=field_range(0, lo_open=True))
    channel: str = field(default="u", metadata=choices("u", "y"))


@dataclass(frozen=True)
class Step:
    kind: Literal["step"] = "step"
    amplitude: float = 1.0


@dataclass(frozen=True)
class Ramp:
    kind: Literal["ramp"]
    slope: float


@dataclass(frozen=True)
class Boxes:
    edges: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Rig:
    name: str
    backend: Literal["sim", "serial"] = "sim"
    rate_hz: float = field(default=100.0, metadata=field_range(0, lo_open=True))
    gains: tuple[float, ...] = ()
    origin: tuple[float, float] = (0.0, 0.0)
    channels: tuple[str, ...] = ("u",)
    seeds: tuple[int, ...] = ()
    offset: float | None = None
    trim: Optional[float] = None  # noqa: UP045 -- the typing.Optional spelling must work too
    learner: Learner = field(default_factory=Learner)
    limits: Limits | None = None
    faults: tuple[Fault, ...] = ()
    reference: Step | Ramp = field(default_factory=Step)
    scales: dict[str, float] = field(default_factory=dict)
    boxes: Boxes = field(default_factory=Boxes)

    def validate(self) -> None:
        if self.backend == "serial" and self.rate_hz > 1000:
            raise ValueError("a serial backend cannot run faster than 1000 Hz")


FULL = """
name = "beam-1"
backend = "serial"
rate_hz = 500
gains = [1, 2.5, -3]
origin = [0.5, 1]
channels = ["u", "y"]
seeds = [1, 2, 3]
offset = 0.25
trim = -1

[learner]
alpha = 0.5
steps = 20
adaptive = true
name = "rls"

[limits]
lo = -1
hi = 1

[[faults]]
start_s = 0
duration_s = 2

[[faults]]
start_s = 5.5
channel = "y"

[reference]
kind = "ramp"
slope = 2

[scales]
u = 1
y = 0.5

[boxes]
edges = [[0, 1], [1, 2.5]]
"""


def write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def build_text(tmp_path: Path, text: str, cls: type = Rig) -> Any:
    """Write *text* to a file, load it and build *cls*, as the CLI does."""
    path = write(tmp_path, text)
    return build(cls, load_toml(path), file=path)


def error_of(tmp_path: Path, text: str, cls: type = Rig) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        build_text(tmp_path, text, cls)
    err = info.value
    assert "\n" not in str(err)
    return err


def where(tmp_path: Path, key: str, problem: str) -> str:
    return f"{tmp_path / 'rig.toml'}: {key}: {problem}"


# --------------------------------------------------------------------------------------------------
# load_toml
# --------------------------------------------------------------------------------------------------


def test_load_toml_returns_parsed_table(tmp_path: Path) -> None:
    path = write(tmp_path, 'name = "x"\n[learner]\nalpha = 0.5\n')
    assert load_toml(path) == {"name": "x", "learner": {"alpha": 0.5}}
    assert load_toml(str(path)) == load_toml(path)


def test_load_toml_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_toml(path)
    assert info.value.file == str(path)
    assert info.value.key == ""
    assert str(info.value).startswith(f"{path}: cannot read: ")
    assert "No such file" in str(info.value)
    assert isinstance(info.value.__cause__, FileNotFoundError)


def test_load_toml_directory_is_unreadable(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read: "):
        load_toml(tmp_path)


def test_load_toml_syntax_error_names_file_line_and_column(tmp_path: Path) -> None:
    path = write(tmp_path, 'name = "x"\n\nrate_hz = \n')
    with pytest.raises(ConfigError) as info:
        load_toml(path)
    message = str(info.value)
    assert message.startswith(f"{path}: invalid TOML: ")
    assert "line 3" in message
    assert "column" in message
    assert "\n" not in message
    assert isinstance(info.value.__cause__, tomllib.TOMLDecodeError)


def test_load_toml_duplicate_key_is_a_syntax_error(tmp_path: Path) -> None:
    path = write(tmp_path, "a = 1\na = 2\n")
    with pytest.raises(ConfigError, match=r"invalid TOML: .*line 2"):
        load_toml(path)


def test_load_toml_rejects_non_utf8(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes(b'name = "\xff"\n')
    with pytest.raises(ConfigError, match=r"invalid TOML: not UTF-8 text \(bad byte at offset 8\)"):
        load_toml(path)


def test_load_toml_tolerates_a_byte_order_mark(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes(b'\xef\xbb\xbfname = "x"\n')
    assert load_toml(path) == {"name": "x"}


# --------------------------------------------------------------------------------------------------
# Successful builds: values, Python types, defaults, frozenness
# --------------------------------------------------------------------------------------------------


def test_full_config_builds_with_the_right_values(tmp_path: Path) -> None:
    rig = build_text(tmp_path, FULL)
    assert rig == Rig(
        name="beam-1",
        backend="serial",
        rate_hz=500.0,
        gains=(1.0, 2.5, -3.0),
        origin=(0.5, 1.0),
        channels=("u", "y"),
        seeds=(1, 2, 3),
        offset=0.25,
        trim=-1.0,
        learner=Learner(alpha=0.5, steps=20, adaptive=True, name="rls"),
        limits=Limits(lo=-1.0, hi=1.0),
        faults=(Fault(start_s=0.0, duration_s=2.0), Fault(start_s=5.5, channel="y")),
        reference=Ramp(kind="ramp", slope=2.0),
        scales={"u": 1.0, "y": 0.5},
        boxes=Boxes(edges=((0.0, 1.0), (1.0, 2.5))),
    )


def test_full_config_has_the_right_python_types(tmp_path: Path) -> None:
    rig = build_text(tmp_path, FULL)
    # TOML integers written into float fields come out as float, not int.
    assert type(rig.rate_hz) is float
    assert [type(g) for g in rig.gains] == [float, float, float]
    assert type(rig.gains) is tuple
    assert type(rig.origin) is tuple and [type(x) for x in rig.origin] == [float, float]
    assert [type(s) for s in rig.seeds] == [int, int, int]
    assert type(rig.trim) is float
    assert type(rig.learner) is Learner
    assert type(rig.learner.steps) is int
    assert rig.learner.adaptive is True
    assert type(rig.limits.lo) is float
    assert type(rig.faults) is tuple and all(type(f) is Fault for f in rig.faults)
    assert type(rig.reference) is Ramp
    assert type(rig.scales) is dict and type(rig.scales["u"]) is float
    assert type(rig.boxes.edges) is tuple
    assert all(type(e) is tuple for e in rig.boxes.edges)
    assert type(rig.boxes.edges[0][0]) is float


def test_defaults_are_used_for_absent_keys_and_tables(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\n')
    assert rig == Rig(name="x")
    assert rig.learner == Learner()
    assert rig.limits is None
    assert rig.offset is None and rig.trim is None
    assert rig.faults == ()
    assert rig.reference == Step()
    assert rig.scales == {}
    assert rig.boxes == Boxes()


def test_default_factory_gives_fresh_objects(tmp_path: Path) -> None:
    a = build_text(tmp_path, 'name = "x"\n')
    b = build_text(tmp_path, 'name = "y"\n')
    assert a.scales is not b.scales


def test_partial_nested_table_keeps_the_other_defaults(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\n[learner]\nbeta = 2\n')
    assert rig.learner == Learner(beta=2.0)


def test_results_are_frozen(tmp_path: Path) -> None:
    rig = build_text(tmp_path, FULL)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.name = "other"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.learner.alpha = 0.9  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.faults[0].start_s = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.reference.slope = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        rig.gains[0] = 2.0  # tuples, not lists


def test_optional_field_takes_a_value_when_present(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\noffset = 3\n')
    assert rig.offset == 3.0 and type(rig.offset) is float


def test_optional_field_still_type_checks(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\noffset = "none"\n')
    assert str(err) == where(tmp_path, "offset", "expected a number, got 'none'")


def test_optional_nested_dataclass_when_present(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\nlimits = { lo = 0, hi = 2 }\n')
    assert rig.limits == Limits(0.0, 2.0)


def test_build_accepts_a_table_made_in_code(tmp_path: Path) -> None:
    rig = build(Rig, {"name": "x", "gains": (1, 2), "learner": {"alpha": 1}}, file="inline")
    assert rig.gains == (1.0, 2.0)
    assert rig.learner.alpha == 1.0


def test_key_prefix_is_prepended_to_reported_paths() -> None:
    assert build(Learner, {"alpha": 0.2}, file="f.toml", key="learner") == Learner(alpha=0.2)
    with pytest.raises(ConfigError) as info:
        build(Learner, {"alpah": 0.2}, file="f.toml", key="rig.learner")
    assert info.value.key == "rig.learner.alpah"
    assert str(info.value).startswith("f.toml: rig.learner.alpah: unknown key")


def test_root_that_is_not_a_table() -> None:
    with pytest.raises(ConfigError) as info:
        build(Learner, [1, 2], file="f.toml", key="learner")  # type: ignore[arg-type]
    assert str(info.value) == "f.toml: learner: expected a table, got [1, 2]"


# --------------------------------------------------------------------------------------------------
# Keys: unknown, missing
# --------------------------------------------------------------------------------------------------


def test_unknown_nested_key_lists_the_known_keys(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[learner]\nalpah = 0.5\n')
    assert err.key == "learner.alpah"
    assert err.problem.startswith("unknown key (known: alpha, beta, steps, adaptive, name)")
    assert "did you mean 'alpha'?" in err.problem
    assert err.file == str(tmp_path / "rig.toml")


def test_unknown_top_level_key(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nzzz = 1\n')
    assert err.key == "zzz"
    assert err.problem.startswith("unknown key (known: name, backend, rate_hz,")
    assert "did you mean" not in err.problem


def test_unknown_key_is_reported_before_the_missing_key_it_causes(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'nmae = "x"\n')
    assert err.key == "nmae"
    assert "did you mean 'name'?" in err.problem


def test_unknown_key_inside_an_array_of_tables(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[[faults]]\nstart_s = 0\n[[faults]]\nstart = 1\n')
    assert err.key == "faults[1].start"


def test_unusual_key_is_quoted_in_the_path(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[learner]\n"a b" = 1\n')
    assert err.key == 'learner."a b"'


def test_missing_required_top_level_key(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'backend = "sim"\n')
    assert str(err) == where(tmp_path, "name", "missing required key")


def test_missing_required_nested_key(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[limits]\nlo = 0\n')
    assert str(err) == where(tmp_path, "limits.hi", "missing required key")


def test_missing_required_key_in_array_element(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[[faults]]\nstart_s = 0\n[[faults]]\nduration_s = 1\n')
    assert str(err) == where(tmp_path, "faults[1].start_s", "missing required key")


# --------------------------------------------------------------------------------------------------
# Scalar types
# --------------------------------------------------------------------------------------------------


def test_number_field_rejects_a_string(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[learner]\nalpha = "fast"\n')
    assert str(err) == where(tmp_path, "learner.alpha", "expected a number, got 'fast'")


def test_float_field_accepts_an_integer(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\nrate_hz = 50\n')
    assert rig.rate_hz == 50.0 and type(rig.rate_hz) is float


@pytest.mark.parametrize("value", ["1.5", "2.0", "1e3"])
def test_int_field_rejects_a_float(tmp_path: Path, value: str) -> None:
    err = error_of(tmp_path, f'name = "x"\n[learner]\nsteps = {value}\n')
    assert str(err) == where(tmp_path, "learner.steps", f"expected an integer, got {float(value)!r}")


def test_int_field_rejects_a_string(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[learner]\nsteps = "3"\n')
    assert err.problem == "expected an integer, got '3'"


def test_bool_is_not_a_number(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nrate_hz = true\n')
    assert str(err) == where(tmp_path, "rate_hz", "expected a number, got True")


def test_bool_is_not_an_integer(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[learner]\nsteps = false\n')
    assert err.key == "learner.steps"
    assert err.problem == "expected an integer, got False"


@pytest.mark.parametrize(("value", "shown"), [('"yes"', "'yes'"), ("1", "1"), ("0.0", "0.0")])
def test_bool_field_takes_only_true_or_false(tmp_path: Path, value: str, shown: str) -> None:
    err = error_of(tmp_path, f'name = "x"\n[learner]\nadaptive = {value}\n')
    assert str(err) == where(tmp_path, "learner.adaptive", f"expected true or false, got {shown}")


def test_str_field_rejects_a_number(tmp_path: Path) -> None:
    err = error_of(tmp_path, "name = 3\n")
    assert str(err) == where(tmp_path, "name", "expected a string, got 3")


def test_datetime_is_not_a_number(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nrate_hz = 1979-05-27\n')
    assert err.key == "rate_hz"
    assert err.problem.startswith("expected a number, got datetime.date(")


def test_long_offending_value_is_truncated(tmp_path: Path) -> None:
    err = error_of(tmp_path, f'name = "x"\nrate_hz = "{"z" * 200}"\n')
    assert err.problem.startswith("expected a number, got 'zzz")
    assert err.problem.endswith("...")
    assert len(err.problem) <= len("expected a number, got ") + 40


def test_literal_rejects_other_strings_and_lists_the_allowed_values(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nbackend = "usb"\n')
    assert str(err) == where(tmp_path, "backend", "expected one of 'sim', 'serial', got 'usb'")


def test_literal_rejects_non_strings(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nbackend = 1\n')
    assert err.problem == "expected one of 'sim', 'serial', got 1"


@dataclass(frozen=True)
class Level:
    level: Literal[1, 2, 3] = 1


def test_integer_literal_accepts_only_integers(tmp_path: Path) -> None:
    built = build_text(tmp_path, "level = 2\n", Level)
    assert built.level == 2 and type(built.level) is int
    # 1 == True == 1.0 in Python; a config saying true or 1.0 is still not the integer 1.
    assert error_of(tmp_path, "level = true\n", Level).problem == "expected one of 1, 2, 3, got True"
    assert error_of(tmp_path, "level = 1.0\n", Level).problem == "expected one of 1, 2, 3, got 1.0"


def test_choices_metadata(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[[faults]]\nstart_s = 0\nchannel = "z"\n')
    assert str(err) == where(tmp_path, "faults[0].channel", "expected one of 'u', 'y', got 'z'")


# --------------------------------------------------------------------------------------------------
# Ranges and finiteness
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ranges:
    closed: float = field(default=0.5, metadata=field_range(0, 1))
    open_both: float = field(default=0.5, metadata=field_range(0, 1, lo_open=True, hi_open=True))
    half_open: float = field(default=0.5, metadata=field_range(0, 1, lo_open=True))
    at_least: float = field(default=0.0, metadata=field_range(0))
    above: float = field(default=1.0, metadata=field_range(0, lo_open=True))
    at_most: float = field(default=0.0, metadata=field_range(hi=10))
    below: float = field(default=0.0, metadata=field_range(hi=10.5, hi_open=True))
    count: int = field(default=1, metadata=field_range(1, 8))
    unbounded: float = 0.0
    anything: float = field(default=0.0, metadata=field_range(allow_nonfinite=True))
    positive_or_inf: float = field(default=1.0, metadata=field_range(0, lo_open=True, allow_nonfinite=True))
    weights: tuple[float, ...] = field(default=(), metadata=field_range(0, 1))


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("closed", "0"),
        ("closed", "1"),
        ("closed", "0.5"),
        ("open_both", "1e-9"),
        ("open_both", "0.999"),
        ("half_open", "1"),
        ("at_least", "0"),
        ("at_least", "1e300"),
        ("above", "1e-300"),
        ("at_most", "10"),
        ("at_most", "-1e9"),
        ("below", "10.499"),
        ("count", "1"),
        ("count", "8"),
        ("unbounded", "-1e300"),
    ],
)
def test_values_inside_the_range_are_accepted(tmp_path: Path, key: str, value: str) -> None:
    built = build_text(tmp_path, f"{key} = {value}\n", Ranges)
    assert getattr(built, key) == tomllib.loads(f"v = {value}")["v"]


def test_range_accepts_a_tuple_whose_elements_are_all_inside(tmp_path: Path) -> None:
    assert build_text(tmp_path, "weights = [0, 0.5, 1]\n", Ranges).weights == (0.0, 0.5, 1.0)


@pytest.mark.parametrize(
    ("key", "value", "problem"),
    [
        ("closed", "-0.1", "must be in [0, 1], got -0.1"),
        ("closed", "1.1", "must be in [0, 1], got 1.1"),
        ("open_both", "0", "must be in (0, 1), got 0"),
        ("open_both", "1", "must be in (0, 1), got 1"),
        ("half_open", "0", "must be in (0, 1], got 0"),
        ("half_open", "1.5", "must be in (0, 1], got 1.5"),
        ("at_least", "-1", "must be >= 0, got -1"),
        ("above", "0", "must be > 0, got 0"),
        ("at_most", "10.01", "must be <= 10, got 10.01"),
        ("below", "10.5", "must be < 10.5, got 10.5"),
        ("count", "0", "must be in [1, 8], got 0"),
        ("count", "9", "must be in [1, 8], got 9"),
    ],
)
def test_values_outside_the_range_are_rejected(tmp_path: Path, key: str, value: str, problem: str) -> None:
    err = error_of(tmp_path, f"{key} = {value}\n", Ranges)
    assert str(err) == where(tmp_path, key, problem)


def test_range_applies_to_each_element_of_a_tuple(tmp_path: Path) -> None:
    err = error_of(tmp_path, "weights = [0.5, 2]\n", Ranges)
    assert str(err) == where(tmp_path, "weights[1]", "must be in [0, 1], got 2")


def test_range_is_checked_in_nested_and_array_paths(tmp_path: Path) -> None:
    text = 'name = "x"\n[[faults]]\nstart_s = 0\n[[faults]]\nstart_s = 1\n[[faults]]\nstart_s = -1\n'
    err = error_of(tmp_path, text)
    assert str(err) == where(tmp_path, "faults[2].start_s", "must be >= 0, got -1")


@pytest.mark.parametrize("value", ["nan", "+nan", "inf", "-inf"])
def test_non_finite_floats_are_rejected_by_default(tmp_path: Path, value: str) -> None:
    err = error_of(tmp_path, f"unbounded = {value}\n", Ranges)
    assert err.key == "unbounded"
    assert err.problem.startswith("must be a finite number, got ")


def test_non_finite_is_rejected_even_when_inside_the_range(tmp_path: Path) -> None:
    err = error_of(tmp_path, "at_least = inf\n", Ranges)
    assert err.problem == "must be a finite number, got inf"


def test_non_finite_allowed_by_metadata(tmp_path: Path) -> None:
    assert math.isnan(build_text(tmp_path, "anything = nan\n", Ranges).anything)
    assert build_text(tmp_path, "anything = -inf\n", Ranges).anything == -math.inf
    assert build_text(tmp_path, "positive_or_inf = inf\n", Ranges).positive_or_inf == math.inf


def test_allowed_non_finite_still_obeys_the_bounds(tmp_path: Path) -> None:
    assert error_of(tmp_path, "positive_or_inf = -inf\n", Ranges).problem == "must be > 0, got -inf"
    assert error_of(tmp_path, "positive_or_inf = nan\n", Ranges).problem == "must be > 0, got nan"


@given(st.floats(min_value=0, max_value=1))
def test_any_float_in_a_closed_range_round_trips(x: float) -> None:
    assert build(Ranges, {"closed": x}, file="f").closed == x


@given(st.integers(min_value=-(2**63), max_value=2**63 - 1))
def test_any_toml_integer_is_accepted_as_a_float(n: int) -> None:
    built = build(Ranges, {"unbounded": n}, file="f")
    assert type(built.unbounded) is float and built.unbounded == float(n)


def test_field_range_rejects_bad_bounds() -> None:
    with pytest.raises(ValueError, match="empty"):
        field_range(1, 0)
    with pytest.raises(ValueError, match="empty"):
        field_range(1, 1, lo_open=True)
    with pytest.raises(ValueError, match="NaN"):
        field_range(math.nan)
    with pytest.raises(ValueError, match="lo_open"):
        field_range(hi=1, lo_open=True)
    with pytest.raises(TypeError):
        field_range("0")  # type: ignore[arg-type]
    assert field_range(1, 1)  # a single allowed value is a valid (if odd) range


def test_choices_rejects_bad_values() -> None:
    with pytest.raises(ValueError):
        choices()
    with pytest.raises(TypeError):
        choices("a", 1)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# Arrays, tables, dicts
# --------------------------------------------------------------------------------------------------


def test_scalar_where_array_expected(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\ngains = 1.0\n')
    assert str(err) == where(tmp_path, "gains", "expected an array of numbers, got 1.0")


def test_string_is_not_an_array_of_strings(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nchannels = "uy"\n')
    assert err.problem == "expected an array of strings, got 'uy'"


def test_bad_array_element_gets_an_index(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\ngains = [1, "x", 3]\n')
    assert str(err) == where(tmp_path, "gains[1]", "expected a number, got 'x'")


def test_int_array_rejects_a_float_element(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nseeds = [1, 2, 3.5]\n')
    assert str(err) == where(tmp_path, "seeds[2]", "expected an integer, got 3.5")


@pytest.mark.parametrize("value", ["[1]", "[1, 2, 3]", "[]", "3"])
def test_fixed_tuple_needs_exactly_n_items(tmp_path: Path, value: str) -> None:
    err = error_of(tmp_path, f'name = "x"\norigin = {value}\n')
    shown = repr(tomllib.loads(f"v = {value}")["v"])
    assert str(err) == where(tmp_path, "origin", f"expected an array of 2 numbers, got {shown}")


def test_nested_tuple_reports_inner_index(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[boxes]\nedges = [[0, 1], [2]]\n')
    assert str(err) == where(tmp_path, "boxes.edges[1]", "expected an array of 2 numbers, got [2]")


def test_nested_tuple_reports_innermost_index(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[boxes]\nedges = [[0, 1], [2, "b"]]\n')
    assert str(err) == where(tmp_path, "boxes.edges[1][1]", "expected a number, got 'b'")


def test_scalar_where_table_expected(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nlearner = 3\n')
    assert str(err) == where(tmp_path, "learner", "expected a table, got 3")


def test_single_table_where_array_of_tables_expected(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[faults]\nstart_s = 0\n')
    assert err.key == "faults"
    assert err.problem.startswith("expected an array of tables (write [[faults]] before each entry), got {")


def test_array_element_that_is_not_a_table(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nfaults = [{ start_s = 0 }, 1]\n')
    assert str(err) == where(tmp_path, "faults[1]", "expected a table, got 1")


def test_dict_of_floats(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\nscales = { a = 1, "b c" = 2.5 }\n')
    assert rig.scales == {"a": 1.0, "b c": 2.5}
    assert all(type(v) is float for v in rig.scales.values())


def test_dict_value_error_names_the_key(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[scales]\nu = 1\ny = "big"\n')
    assert str(err) == where(tmp_path, "scales.y", "expected a number, got 'big'")


def test_dict_key_with_a_dot_is_quoted(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[scales]\n"a.b" = true\n')
    assert err.key == 'scales."a.b"'


def test_dict_that_is_not_a_table(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nscales = [1, 2]\n')
    assert str(err) == where(tmp_path, "scales", "expected a table of numbers, got [1, 2]")


@dataclass(frozen=True)
class ReadOnly:
    table: Mapping[str, int] = field(default_factory=dict)


def test_mapping_annotation_gives_a_read_only_mapping() -> None:
    built = build(ReadOnly, {"table": {"a": 1}}, file="f")
    assert built.table == {"a": 1}
    with pytest.raises(TypeError):
        built.table["a"] = 2  # type: ignore[index]


# --------------------------------------------------------------------------------------------------
# Discriminated unions
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Profile:
    segments: tuple[Step | Ramp, ...]


def test_union_picks_the_member_by_kind(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\n[reference]\nkind = "step"\namplitude = 3\n')
    assert rig.reference == Step(amplitude=3.0)
    rig = build_text(tmp_path, 'name = "x"\n[reference]\nkind = "ramp"\nslope = -1\n')
    assert rig.reference == Ramp(kind="ramp", slope=-1.0)


def test_union_unknown_kind_lists_the_kinds(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[reference]\nkind = "sine"\n')
    assert str(err) == where(tmp_path, "reference.kind", "unknown kind 'sine' (known: 'step', 'ramp')")


def test_union_kind_of_wrong_type(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[reference]\nkind = 1\n')
    assert err.key == "reference.kind"
    assert err.problem == "unknown kind 1 (known: 'step', 'ramp')"


def test_union_missing_kind_takes_the_default_kind(tmp_path: Path) -> None:
    rig = build_text(tmp_path, 'name = "x"\n[reference]\namplitude = 3\n')
    assert rig.reference == Step(amplitude=3.0)
    err = error_of(tmp_path, 'name = "x"\n[reference]\nslope = 1\n')
    assert err.key == "reference.slope" and err.problem.startswith("unknown key")


def test_union_missing_kind_without_default(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        build(Profile, {"segments": [{"slope": 1.0}]}, file="f")
    err = info.value
    assert err.key == "segments[0].kind"
    assert err.problem == "missing required key (one of 'step', 'ramp')"


def test_union_member_checks_its_own_keys(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[reference]\nkind = "ramp"\nslope = 1\namplitude = 2\n')
    assert err.key == "reference.amplitude"
    assert err.problem.startswith("unknown key (known: kind, slope)")


def test_union_member_missing_key(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[reference]\nkind = "ramp"\n')
    assert str(err) == where(tmp_path, "reference.slope", "missing required key")


def test_union_that_is_not_a_table(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nreference = "step"\n')
    assert str(err) == where(tmp_path, "reference", "expected a table, got 'step'")


def test_array_of_union_tables(tmp_path: Path) -> None:
    text = '[[segments]]\nkind = "step"\n[[segments]]\nkind = "ramp"\nslope = 0.5\n'
    profile = build_text(tmp_path, text, Profile)
    assert profile.segments == (Step(), Ramp(kind="ramp", slope=0.5))
    err = error_of(tmp_path, text + '[[segments]]\nkind = "saw"\n', Profile)
    assert err.key == "segments[2].kind"


# --------------------------------------------------------------------------------------------------
# validate() and __post_init__ hooks
# --------------------------------------------------------------------------------------------------


def test_validate_tuple_form_appends_the_subkey(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\n[limits]\nlo = 2\nhi = 1\n')
    assert str(err) == where(tmp_path, "limits.hi", "must be greater than lo (2.0)")
    assert isinstance(err.__cause__, ValueError)


def test_validate_plain_form_uses_the_dataclass_path(tmp_path: Path) -> None:
    err = error_of(tmp_path, 'name = "x"\nbackend = "serial"\nrate_hz = 2000\n')
    assert str(err) == f"{tmp_path / 'rig.toml'}: a serial backend cannot run faster than 1000 Hz"
    assert err.key == ""


def test_validate_plain_form_with_key_prefix() -> None:
    with pytest.raises(ConfigError) as info:
        build(Rig, {"name": "x", "backend": "serial", "rate_hz": 5000}, file="f.toml", key="rig")
    assert str(info.value) == "f.toml: rig: a serial backend cannot run faster than 1000 Hz"


def test_validate_runs_for_each_array_element(tmp_path: Path) -> None:
    err = error_of(tmp_path, "[[bands]]\nlo = 0\nhi = 1\n[[bands]]\nlo = 3\nhi = 3\n", Bands)
    assert err.key == "bands[1].hi"


def test_validate_passing_builds_normally(tmp_path: Path) -> None:
    assert build_text(tmp_path, "[[bands]]\nlo = 0\nhi = 1\n", Bands) == Bands((Limits(0.0, 1.0),))


@dataclass(frozen=True)
class Bands:
    bands: tuple[Limits, ...] = ()


@dataclass(frozen=True)
class Chatty:
    a: float = 0.0
    b: float = 0.0

    def validate(self) -> None:
        if self.a > self.b:
            raise ValueError("a must not\n   exceed b,\n\tsee the manual")


@dataclass(frozen=True)
class PostInit:
    window: tuple[float, ...] = (0.0, 1.0)

    def __post_init__(self) -> None:
        if list(self.window) != sorted(self.window):
            raise ValueError(("window", "must be sorted"))


@dataclass(frozen=True)
class Buggy:
    a: float = 0.0

    def validate(self) -> None:
        raise KeyError("a bug, not a config problem")


def test_validate_message_is_collapsed_to_one_line(tmp_path: Path) -> None:
    err = error_of(tmp_path, "a = 2\nb = 1\n", Chatty)
    assert err.problem == "a must not exceed b, see the manual"


def test_post_init_value_error_is_a_config_error(tmp_path: Path) -> None:
    err = error_of(tmp_path, "window = [1, 0]\n", PostInit)
    assert str(err) == where(tmp_path, "window", "must be sorted")


def test_other_exceptions_from_validate_propagate() -> None:
    with pytest.raises(KeyError):
        build(Buggy, {}, file="f")


# --------------------------------------------------------------------------------------------------
# Schema mistakes are programming errors (TypeError), not ConfigErrors
# --------------------------------------------------------------------------------------------------


@dataclass
class NotFrozen:
    a: float = 0.0


@dataclass(frozen=True)
class HasList:
    a: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class RangeOnString:
    a: str = field(default="", metadata=field_range(0))


@dataclass(frozen=True)
class ChoicesOnNumber:
    a: float = field(default=0.0, metadata=choices("x"))


@dataclass(frozen=True)
class NoKind:
    x: float = 0.0


@dataclass(frozen=True)
class BadUnion:
    shape: Step | NoKind = field(default_factory=Step)


@dataclass(frozen=True)
class MixedUnion:
    a: int | str = 0


@dataclass(frozen=True)
class HidesABadSection:
    bad: HasList | None = None


@pytest.mark.parametrize(
    ("cls", "match"),
    [
        (NotFrozen, "frozen"),
        (HasList, "tuple"),
        (RangeOnString, "field_range"),
        (ChoicesOnNumber, "choices"),
        (BadUnion, "kind"),
        (MixedUnion, "union"),
        (HidesABadSection, "unsupported annotation"),
    ],
)
def test_schema_mistakes_raise_type_error(cls: type, match: str) -> None:
    # An empty table would be a fine config for all of these; the schema is what is wrong.
    with pytest.raises(TypeError, match=match):
        build(cls, {}, file="f")


def test_not_a_dataclass_raises_type_error() -> None:
    with pytest.raises(TypeError):
        build(dict, {}, file="f")


@dataclass(frozen=True)
class Node:
    value: int
    children: tuple[Node, ...] = ()


def test_self_referential_dataclass(tmp_path: Path) -> None:
    text = "value = 1\n[[children]]\nvalue = 2\n[[children.children]]\nvalue = 3\n"
    tree = build_text(tmp_path, text, Node)
    assert tree == Node(1, (Node(2, (Node(3),)),))
    err = error_of(tmp_path, text + '[[children.children]]\nvalue = "four"\n', Node)
    assert err.key == "children[0].children[1].value"


# --------------------------------------------------------------------------------------------------
# End to end
# --------------------------------------------------------------------------------------------------


def test_error_message_is_one_line_naming_file_and_key(tmp_path: Path) -> None:
    path = write(tmp_path, 'name = "x"\n[learner]\nalpha = "fast"\n', name="beam-sim.toml")
    with pytest.raises(ConfigError) as info:
        build(Rig, load_toml(path), file=path)
    assert str(info.value) == f"{path}: learner.alpha: expected a number, got 'fast'"
    assert (info.value.file, info.value.key, info.value.problem) == (
        str(path),
        "learner.alpha",
        "expected a number, got 'fast'",
    )
