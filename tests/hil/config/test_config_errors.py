"""Malformed rig configs through the real CLI: one line on stderr naming file and key, exit code 2.

The out-of-range cases are generated from the ``field_range`` metadata of every dataclass reachable
from the shipped configs (``deploy/*.toml``, plus a bullet gripper): for each ranged field one value
below ``lo``, one above ``hi`` (the bound itself for an open end), a non-finite one where floats must
be finite, and one of the wrong type. Each goes through ``hil.cli.main(["run", file])`` in-process
(a handful also through the ``hil`` console script as a subprocess). A hypothesis test feeds random
TOML-ish documents to the loader: they load, or fail with :class:`~hil.common.errors.ConfigError` whose
message is one line starting with the file name, never with another exception.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import subprocess
import tomllib
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from hil.cli import main
from hil.common.errors import ConfigError
from hil.config import HilConfig, config_from_dict, load_config, tomlconf

ROOT = Path(__file__).resolve().parents[3]
DEPLOY = ROOT / "deploy"
HIL = ROOT / ".venv" / "bin" / "hil"

# ---------------------------------------------------------------------- a TOML writer (inline tables)


def _toml_str(text: str) -> str:
    out = []
    for ch in text:
        code = ord(ch)
        if ch in '"\\':
            out.append("\\" + ch)
        elif code < 0x20 or code == 0x7F:
            out.append(f"\\u{code:04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_str(key)


def toml_value(value: Any) -> str:
    """``value`` as a TOML value (tables inline), for the documents these tests write."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_str(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML for {value!r}")


def toml_document(table: dict[str, Any]) -> str:
    return "".join(f"{_toml_key(k)} = {toml_value(v)}\n" for k, v in table.items())


# ---------------------------------------------------------------------- running the CLI


def run_cli(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    """``hil run path`` in-process; the exit code and the lines it wrote to stderr.

    The config must be invalid: it is loaded first, so that a valid one never starts a rig.
    """
    with pytest.raises(ConfigError):
        load_config(path)
    capsys.readouterr()
    code = main(["run", str(path)])
    captured = capsys.readouterr()
    assert captured.out == ""
    return code, captured.err.splitlines()


def assert_one_line(code: int, lines: list[str], path: Path, key: str, *problem: str) -> str:
    assert code == 2, lines
    assert len(lines) == 1, lines
    line = lines[0]
    where = f"hil: {path}: {key}: " if key else f"hil: {path}: "
    assert line.startswith(where), (line, where)
    for part in problem:
        assert part in line, (line, part)
    return line


def write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


BEAM_SIM = DEPLOY / "beam-sim.toml"


def beam_text(extra: str = "", *, drop: str | None = None) -> str:
    text = BEAM_SIM.read_text()
    if drop is not None:
        assert drop in text
        text = text.replace(drop, "")
    return text + extra


# ---------------------------------------------------------------------- hand-written cases


def test_bad_toml_syntax_names_file_line_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, '[rig]\nid = "x"\nperiod_s = = 0.05\n')
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, "", "invalid TOML", "line 3", "column")


@pytest.mark.parametrize(
    "text",
    [
        '[rig]\nid = "x"\n[rig]\nkind = "beam"\n',  # a table defined twice
        'rig = {id = "x"\n',  # unterminated inline table
        '[rig]\nid = """x\n',  # unterminated multi-line string
        "[rig\n",
        "\x00",
    ],
)
def test_other_syntax_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str
) -> None:
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, "", "invalid TOML")


def test_not_utf8_and_unreadable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[rig]\nid = "caf\xe9"\n')
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, "", "not UTF-8")
    missing = tmp_path / "missing.toml"
    code, lines = run_cli(missing, capsys)
    assert_one_line(code, lines, missing, "", "cannot read")
    code, lines = run_cli(tmp_path, capsys)  # a directory
    assert_one_line(code, lines, tmp_path, "", "cannot read")


def insert_after(text: str, header: str, line: str) -> str:
    """``text`` with ``line`` added as the first key of the table ``header`` (TOML forbids a second
    ``[header]``)."""
    pattern = re.compile(rf"^{re.escape(header)}[ \t]*(#.*)?$", re.MULTILINE)
    match = pattern.search(text)
    assert match is not None, header
    return text[: match.end()] + "\n" + line + text[match.end() :]


@pytest.mark.parametrize(
    ("header", "line", "key", "problem"),
    [
        (None, "[api]\nprot = 8080", "api.prot", "did you mean 'port'?"),
        ("[safety]", "voltage_limit = 10.0", "safety.voltage_limit", "did you mean 'voltage_limit_V'?"),
        (None, "[lifecycle]\nresume_after_fualt = 'auto'", "lifecycle.resume_after_fualt", "did you mean"),
        (None, "[rigg]\nid = 'x'", "rigg", "did you mean 'rig'?"),
        ("[backend.physics]", "end = 0.2", "backend.physics.end", "did you mean 'end_m'?"),
        ("[learner.boxes]", "segmnts = [1]", "learner.boxes.segmnts", "did you mean 'segments'?"),
        ("[rig]", '"we ird" = 1', 'rig."we ird"', "unknown key (known: "),
    ],
)
def test_unknown_keys_give_a_did_you_mean_hint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], header: str | None, line: str, key: str, problem: str
) -> None:
    text = beam_text(line + "\n") if header is None else insert_after(beam_text(), header, line)
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, key, "unknown key", problem)


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        ('[rig]\nkind = "beam"\n', "rig.id", "missing required key"),
        ("[backend]\nkind = 'sim'\n", "rig.id", "missing required key"),
        (
            '[rig]\nid = "x"\n[backend]\nkind = "can"\nsensors = [{name = "a", message = "M"}]\n',
            "backend.sensors[0].signal",
            "missing required key",
        ),
        (
            '[rig]\nid = "x"\n[[backend.faults]]\nsensor = "ball_position_m"\n',
            "backend.faults[0].kind",
            "missing required key",
        ),
    ],
)
def test_missing_required_keys(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str, problem: str
) -> None:
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, key, problem)


@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("mode", "is a field of the telemetry tick itself"),
        ("ball position", "is not a plain identifier"),
        ("2nd_angle", "is not a plain identifier"),
    ],
)
def test_a_can_sensor_needs_a_name_the_telemetry_tick_can_carry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, problem: str
) -> None:
    """Each reading is a field of the tick named by its sensor (docs/icd.md)."""
    sensor = f'{{name = "{name}", message = "M", signal = "s"}}'
    text = f'[rig]\nid = "x"\n[backend]\nkind = "can"\nsensors = [{sensor}]\n'
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, "backend.sensors", f"sensor name {name!r} {problem}")


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        ('[rig]\nid = "x"\n[backend]\nkind = "warp"\n', "backend.kind", "unknown kind 'warp'"),
        ('[rig]\nid = "x"\n[backend]\nkind = 3\n', "backend.kind", "unknown kind 3"),
        (
            '[rig]\nid = "x"\n[backend]\nkind = "sim"\nmodel = "snake"\n',
            "backend.model",
            "unknown model 'snake'",
        ),
        ('[rig]\nid = "x"\n[safety]\nkind = "crane"\n', "safety.kind", "unknown kind"),
        ('[rig]\nid = "x"\nkind = "crane"\n', "rig.kind", "expected one of"),
        ('[rig]\nid = "x"\n[learner]\nkind = "dqn"\n', "learner.kind", "unknown kind"),
    ],
)
def test_unknown_kinds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str, problem: str
) -> None:
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, key, problem)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('rig = "beam"\n', "rig"),
        ('safety = 3\n[rig]\nid = "x"\n', "safety"),
        ('backend = [1, 2]\n[rig]\nid = "x"\n', "backend"),
        ('api = true\n[rig]\nid = "x"\n', "api"),
        ('[rig]\nid = "x"\n[backend]\nkind = "sim"\nphysics = 1.0\n', "backend.physics"),
        ('[rig]\nid = "x"\n[backend]\nkind = "sim"\nfaults = {kind = "offset"}\n', "backend.faults"),
        (
            '[rig]\nid = "x"\nkind = "gripper"\n[backend]\nkind = "sim"\ndisturbance = "none"\n',
            "backend.disturbance",
        ),
    ],
)
def test_a_section_that_is_not_a_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str
) -> None:
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, key, "expected")


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        ('[rig]\nid = "x"\nperiod_s = "fast"\n', "rig.period_s", "expected a number, got 'fast'"),
        ("[rig]\nid = 7\n", "rig.id", "expected a string"),
        ('[rig]\nid = "x"\n[api]\nenabled = "yes"\n', "api.enabled", "expected true or false"),
        (
            '[rig]\nid = "x"\n[safety]\nimplausible_trip_ticks = 2.5\n',
            "safety.implausible_trip_ticks",
            "expected an integer",
        ),
        ('[rig]\nid = "x"\n[safety]\nslew_V_per_s = true\n', "safety.slew_V_per_s", "expected a number"),
        (
            '[rig]\nid = "x"\n[checkpoint]\nevery_s = 1979-05-27T07:32:00Z\n',
            "checkpoint.every_s",
            "expected a number",
        ),
        (
            '[rig]\nid = "x"\n[learner.boxes]\nsegments = [5, 6, "3", 2]\n',
            "learner.boxes.segments[2]",
            "expected an integer",
        ),
        ('[rig]\nid = "a/b"\n', "rig.id", "must be a non-empty name"),
        ('[rig]\nid = ".."\n', "rig.id", "must be a non-empty name"),
        ('[rig]\nid = "rig\\nforged log line"\n', "rig.id", "must be a non-empty name"),
        ('[rig]\nid = "rig\u202egpj"\n', "rig.id", "must be a non-empty name"),
        ('[rig]\nid = "' + "r" * 65 + '"\n', "rig.id", "at most 64"),
        ('[rig]\nid = "x"\nperiod_s = 1e-9\n', "rig.period_s", "must be in [0.001, 10.0]"),
        (
            '[rig]\nid = "x"\nkind = "gripper"\n[safety]\nkind = "beam"\n',
            "safety.kind",
            "not the 'gripper' rig's",
        ),
        (
            '[rig]\nid = "x"\nkind = "gripper"\n[filter]\nkind = "kalman"\n',
            "filter.kind",
            "a filter of the beam rig, not 'gripper'",
        ),
        (
            '[rig]\nid = "x"\n[filter]\nkind = "gripper-kalman"\n',
            "filter.kind",
            "a filter of the gripper rig, not 'beam'",
        ),
        (
            '[rig]\nid = "x"\n[filter]\ndrift_false_alarm = 0.01\ndrift_fits_level = 0.001\n',
            "filter.drift_fits_level",
            "must be larger than drift_false_alarm (0.01)",
        ),
        (
            '[rig]\nid = "x"\n[[backend.faults]]\nkind = "gain"\nmagnitude = 0.0\n',
            "backend.faults[0].magnitude",
            "multiplies the motor gain by it: must be > 0",
        ),
        (
            '[rig]\nid = "x"\n[[backend.faults]]\nkind = "gain"\nsensor = "beam_angle_rad"\n'
            "magnitude = 1.3\n",
            "backend.faults[0].sensor",
            "changes the motor, not a sensor",
        ),
        (
            '[rig]\nid = "x"\nkind = "gripper"\n[[backend.faults]]\nkind = "gain"\nmagnitude = 1.3\n',
            "backend.faults",
            "the gripper simulator has none",
        ),
    ],
)
def test_wrong_types_and_cross_field_checks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str, problem: str
) -> None:
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, key, problem)


def test_the_console_script_gives_one_line_and_exit_code_2(tmp_path: Path) -> None:
    """The installed ``hil`` script, in its own process: no traceback, one line, exit code 2."""
    cases = [
        (write(tmp_path, "[rig\n", "syntax.toml"), "", "invalid TOML"),
        (write(tmp_path, beam_text("[api]\nprot = 1\n"), "unknown.toml"), "api.prot", "did you mean 'port'?"),
        (
            write(
                tmp_path, beam_text().replace("voltage_limit_V = 10.0", "voltage_limit_V = 1e9"), "range.toml"
            ),
            "safety.voltage_limit_V",
            "must be in [0.0, 1000.0], got 1000000000.0",
        ),
    ]
    for path, key, problem in cases:
        proc = subprocess.run(
            [str(HIL), "run", str(path)],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
            check=False,
        )
        lines = proc.stderr.splitlines()
        assert_one_line(proc.returncode, lines, path, key, problem)
        assert proc.stdout == ""


def test_files_a_valid_config_names_are_checked_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Errors found after parsing (a missing dataset, an unreadable token) are one line and exit 2 too.

    The token error names the token file (not the config) and the key; the dataset error names the
    config and the section ``learner`` (not ``learner.dataset``).
    """
    text = (DEPLOY / "gripper-hybrid.toml").read_text()
    text = text.replace("var/teacher/dataset.npz", str(tmp_path / "no-dataset.npz"))
    path = write(tmp_path, text)
    load_config(path)  # valid as a config: the trouble is the file it names
    assert main(["run", str(path), "--lockstep"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert_one_line(2, lines, path, "learner", "no-dataset.npz")

    token = tmp_path / "no-token"
    path = write(tmp_path, f'[rig]\nid = "x"\n[telemetry]\ntoken_file = {toml_value(str(token))}\n', "t.toml")
    load_config(path)
    assert main(["run", str(path), "--lockstep"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert_one_line(2, lines, token, "telemetry.token_file", "cannot read the token")


# ---------------------------------------------------------------------- cases from field_range metadata


class RangeCase(NamedTuple):
    base: str  # which base config
    path: tuple[str | int, ...]  # where the value goes in the TOML table
    key: str  # the dotted key the error must name
    value: Any
    problem: str  # a part of the message
    origin: str  # Class.field, for the test id


def _bases() -> dict[str, dict[str, Any]]:
    bases = {p.stem: tomllib.loads(p.read_text()) for p in sorted(DEPLOY.glob("*.toml"))}
    bullet_gripper = copy.deepcopy(bases["gripper-sim"])
    bullet_gripper["backend"] = {"kind": "bullet", "model": "gripper"}
    bases["gripper-bullet"] = bullet_gripper
    # The ASE/ACE learner and scheduled faults, which no shipped config uses.
    ase = copy.deepcopy(bases["beam-sim"])
    ase["learner"] = {"kind": "ase-ace"}
    ase["backend"]["faults"] = [
        {"kind": "offset", "sensor": "ball_position_m", "start_s": 1.0, "duration_s": 2.0}
    ]
    bases["beam-ase-ace-faults"] = ase
    # The gripper's Kalman filter, which no shipped config selects by default.
    filtered = copy.deepcopy(bases["gripper-sim"])
    filtered["filter"] = {"kind": "gripper-kalman"}
    bases["gripper-sim-kalman"] = filtered
    return bases


def _dotted(path: tuple[str | int, ...]) -> str:
    out = ""
    for seg in path:
        out = f"{out}[{seg}]" if isinstance(seg, int) else (f"{out}.{seg}" if out else seg)
    return out


def _strip_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(members) == 1:
            return members[0]
    return tp


def _out_of_range(rng: Any, integer: bool) -> list[tuple[Any, str]]:
    """Values just outside ``rng``: ``(value, part of the message)``."""
    out: list[tuple[Any, str]] = []
    if rng.lo is not None:
        if rng.lo_open:
            out.append(
                (
                    int(rng.lo) if integer and float(rng.lo).is_integer() else rng.lo,
                    f"must be {rng.describe()}, got ",
                )
            )
        elif integer:
            out.append((int(rng.lo) - 1, f"must be {rng.describe()}, got "))
        else:
            out.append((math.nextafter(float(rng.lo), -math.inf), f"must be {rng.describe()}, got "))
    if rng.hi is not None:
        if rng.hi_open:
            out.append(
                (
                    int(rng.hi) if integer and float(rng.hi).is_integer() else rng.hi,
                    f"must be {rng.describe()}, got ",
                )
            )
        elif integer:
            out.append((int(rng.hi) + 1, f"must be {rng.describe()}, got "))
        else:
            out.append((math.nextafter(float(rng.hi), math.inf), f"must be {rng.describe()}, got "))
    return out


def _field_cases(base: str, obj: Any, path: tuple[str | int, ...]) -> Iterator[RangeCase]:
    """Bad-value cases for every ranged field of config ``obj`` (and the dataclasses inside it)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        here = (*path, f.name)
        if dataclasses.is_dataclass(value):
            yield from _field_cases(base, value, here)
            continue
        if isinstance(value, tuple) and value and all(dataclasses.is_dataclass(v) for v in value):
            for i, item in enumerate(value):  # array items the base config itself holds
                yield from _field_cases(base, item, (*here, i))
            continue
        rng = f.metadata.get(tomlconf._RANGE)
        if rng is None:
            continue
        tp = _strip_optional(hints[f.name])
        origin = f"{type(obj).__qualname__}.{f.name}"
        key = _dotted(here)
        if tp in (int, float):
            integer = tp is int
            for bad, problem in _out_of_range(rng, integer):
                yield RangeCase(base, here, key, bad, problem, origin)
            yield RangeCase(base, here, key, "12", "expected", origin)
            if not integer and not f.metadata.get(tomlconf._NONFINITE):
                yield RangeCase(base, here, key, math.nan, "must be a finite number", origin)
        elif typing.get_origin(tp) is tuple:
            # A range on a tuple applies to each element: spoil the first one.
            item = typing.get_args(tp)[0]
            good = list(value) if value else [rng.lo if rng.lo is not None else rng.hi] * 2
            for bad, problem in _out_of_range(rng, item is int):
                yield RangeCase(base, here, key + "[0]", [bad, *good[1:]], problem, origin)
            yield RangeCase(base, here, key, "12", "expected an array", origin)
        else:
            raise AssertionError(f"{origin}: a range on {tp!r}: extend this test")


def range_cases() -> list[RangeCase]:
    seen: set[tuple[str, str, str]] = set()
    cases: list[RangeCase] = []
    for name, table in _bases().items():
        config = config_from_dict(table)
        for case in _field_cases(name, config, ()):
            # One case per field, key and bad value: the same dataclass is in several bases.
            ident = (case.origin, case.key, repr(case.value))
            if ident not in seen:
                seen.add(ident)
                cases.append(case)
    return cases


RANGE_CASES = range_cases()


def _set(table: dict[str, Any], path: tuple[str | int, ...], value: Any) -> dict[str, Any]:
    out = copy.deepcopy(table)
    node: Any = out
    for seg in path[:-1]:
        node = node[seg] if isinstance(seg, int) else node.setdefault(seg, {})
    node[path[-1]] = value
    return out


def test_every_ranged_field_has_cases() -> None:
    """Every dataclass of the four config modules with field_range metadata is reached."""
    from hil import config
    from hil.config import bullet as config_bullet
    from hil.config import drivers as config_drivers
    from hil.config import gripper as config_gripper

    ranged = set()
    for module in (config, config_gripper, config_drivers, config_bullet):
        for obj in vars(module).values():
            if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == module.__name__:
                for f in dataclasses.fields(obj):
                    if tomlconf._RANGE in f.metadata:
                        ranged.add(f"{obj.__qualname__}.{f.name}")
    covered = {c.origin for c in RANGE_CASES}
    assert ranged - covered == set(), "ranged fields no shipped config reaches: add a base"
    assert len(RANGE_CASES) > 3 * len(ranged)


@pytest.mark.parametrize("case", RANGE_CASES, ids=lambda c: f"{c.origin}:{c.key}={c.value!r}"[:90])
def test_out_of_range_and_wrong_type_values(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: RangeCase
) -> None:
    table = _set(_bases()[case.base], case.path, case.value)
    path = write(tmp_path, toml_document(table))
    # The writer wrote what was meant (NaN aside, which equals nothing).
    written: Any = tomllib.loads(path.read_text())
    for seg in case.path:
        written = written[seg]
    assert written == case.value or (isinstance(case.value, float) and math.isnan(case.value))
    code, lines = run_cli(path, capsys)
    assert_one_line(code, lines, path, case.key, case.problem)


# ---------------------------------------------------------------------- random documents

KNOWN_SECTIONS = [f.name for f in dataclasses.fields(HilConfig)]


def _reachable(cls: type) -> set[type]:
    seen: set[type] = set()
    todo = [cls]
    while todo:
        current = todo.pop()
        if current not in seen:
            seen.add(current)
            todo.extend(tomlconf._plan(current).children)
    return seen


KNOWN_KEYS = sorted({f.name for cls in _reachable(HilConfig) for f in dataclasses.fields(cls)})
"""Every key name the schema knows: random documents built from them get past the unknown-key check."""
KINDS = [
    "beam",
    "gripper",
    "sim",
    "can",
    "serial",
    "bullet",
    "kalman",
    "raw",
    "differencing",
    "srv-boxes",
    "garic",
    "ase-ace",
    "beam-balance",
    "gripper-grasp",
    "warp",
    "",
]

scalars = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(),
    st.sampled_from([0, 1, -1, 0.05, 1e9, -1e-9]),
    st.text(st.characters(blacklist_categories=("Cs",)), max_size=8),
    st.sampled_from(KINDS),
)
keys = st.one_of(
    st.sampled_from(KNOWN_KEYS), st.text(st.characters(blacklist_categories=("Cs",)), max_size=6)
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(keys, inner, max_size=4)),
    max_leaves=12,
)
section = st.one_of(st.dictionaries(keys, values, max_size=6), values)
documents = st.one_of(
    # Known sections (each present or not) with random contents: past the top-level key check ...
    st.fixed_dictionaries({}, optional=dict.fromkeys(KNOWN_SECTIONS, section)),
    # ... and anything at all at the top level.
    st.dictionaries(keys, section, max_size=6),
)


@settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=300,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(doc=documents, rig_id=st.one_of(st.none(), st.just("x")))
def test_random_documents_load_or_give_one_config_error(
    tmp_path: Path, doc: dict[str, Any], rig_id: str | None
) -> None:
    if rig_id is not None and isinstance(doc.get("rig"), dict):
        doc["rig"].setdefault("id", rig_id)
    path = write(tmp_path, toml_document(doc))
    check_loads_or_one_config_error(path)


def check_loads_or_one_config_error(path: Path) -> None:
    """Load ``path``: success, or a ConfigError whose message is one line naming the file."""
    try:
        load_config(path)
    except ConfigError as exc:
        message = str(exc)
        assert "\n" not in message and "\r" not in message, message
        assert message.startswith(f"{path}: ")
        assert exc.file == str(path)
        # Coarse outcome classes for --hypothesis-show-statistics: what failed, how deep in the file.
        problem = re.sub(
            r"[ ;(,].*", "", exc.problem.replace("must be", "must-be").replace("expected ", "expected-")
        )
        event(f"error: {problem} at key depth {exc.key.count('.') + exc.key.count('[') + bool(exc.key)}")
    else:
        event("loaded")


def _paths(node: Any, prefix: tuple[str | int, ...] = ()) -> list[tuple[str | int, ...]]:
    """Every key path inside a parsed TOML table (tables and array items included)."""
    out: list[tuple[str | int, ...]] = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        out.append((*prefix, k))
        out.extend(_paths(v, (*prefix, k)))
    return out


BASES = _bases()


@settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=300,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data(), base=st.sampled_from(sorted(BASES)))
def test_mutated_shipped_configs_load_or_give_one_config_error(
    tmp_path: Path, data: st.DataObject, base: str
) -> None:
    """A shipped config with a few values replaced, keys added or removed: deep in the schema."""
    table = copy.deepcopy(BASES[base])
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        paths = _paths(table)
        where = data.draw(st.sampled_from(paths), label="path")
        parent: Any = table
        for seg in where[:-1]:
            parent = parent[seg]
        action = data.draw(st.sampled_from(["replace", "replace", "add", "delete"]), label="action")
        if action == "replace":
            parent[where[-1]] = data.draw(values, label="value")
        elif action == "add" and isinstance(parent, dict):
            parent[data.draw(keys, label="key")] = data.draw(values, label="value")
        elif isinstance(parent, dict):
            del parent[where[-1]]
    path = write(tmp_path, toml_document(table))
    check_loads_or_one_config_error(path)


@settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=200,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    text=st.one_of(
        st.text(max_size=80),
        st.lists(
            st.sampled_from(
                [
                    "[rig]",
                    "[[backend.faults]]",
                    "id = ",
                    '"x"',
                    "=",
                    "[",
                    "]",
                    "{",
                    "}",
                    "\n",
                    "1",
                    "1e999",
                    "nan",
                    "'",
                    '"""',
                    "#",
                    ",",
                    "kind",
                    ".",
                ]
            ),
            max_size=20,
        ).map("".join),
    )
)
def test_random_text_loads_or_gives_one_config_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    check_loads_or_one_config_error(path)


@pytest.mark.parametrize(
    ("edit", "key", "problem"),
    [
        (
            ("voltage_limit_V = 10.0", "voltage_limit_V = 12.0"),
            "safety.voltage_limit_V",
            "above the amplifier",
        ),
        (
            ("fail_position_m = 0.19 ", "fail_position_m = 0.5 "),
            "task.fail_position_m",
            "beyond the end stops",
        ),
        (
            ("segments = [5, 6, 3, 2]", "segments = [1000, 1000, 1000, 2]"),
            "learner.boxes.segments",
            "at most",
        ),
        (
            ("segments = [5, 6, 3, 2]", "segments = [100000, 6, 3, 2]"),
            "learner.boxes.segments[0]",
            "1 to 1000",
        ),
    ],
    ids=["voltage-above-physics", "failure-beyond-end-stops", "absurd-box-count", "absurd-segments"],
)
def test_cross_checks_between_keys_are_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit: tuple[str, str], key: str, problem: str
) -> None:
    assert edit[0] in beam_text()
    path = write(tmp_path, beam_text().replace(*edit))
    code, lines = run_cli(path, capsys)
    assert code == 2
    assert_one_line(2, lines, path, key, problem)


def test_a_missing_dbc_file_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = (DEPLOY / "beam-can.toml").read_text().replace('dbc = "beam.dbc"', 'dbc = "no-such.dbc"')
    path = write(tmp_path, text)
    code, lines = run_cli(path, capsys)
    assert code == 2
    assert_one_line(2, lines, path, "backend.dbc", "no DBC file")
