"""hil.config.tomlwrite: what it writes, tomllib reads back as the same table."""

from __future__ import annotations

import math
import tomllib

import pytest

from hil.config.tomlwrite import dump_toml, toml_value


def test_round_trip_of_a_rig_config_shaped_table() -> None:
    table = {
        "rig": {"id": 'b "quoted"', "period_s": 0.017},
        "backend": {
            "kind": "sim",
            "physics": {"self_locking": False, "gap_max_mm": 80},
            "faults": [{"kind": "offset", "sensor": "force_mN", "magnitude": 200.0}, {"kind": "frame_loss"}],
        },
        "realtime": {"cpu_affinity": [0, 1], "spin_us": 400.0},
    }
    assert tomllib.loads(dump_toml(table)) == table


def test_special_floats_and_refusals() -> None:
    text = f"a = {toml_value(math.inf)}\nb = {toml_value(-math.inf)}\nc = {toml_value(math.nan)}"
    back = tomllib.loads(text)
    assert back["a"] == math.inf and back["b"] == -math.inf and math.isnan(back["c"])
    with pytest.raises(TypeError):
        toml_value(object())


def test_the_cases_the_hand_writer_got_wrong_round_trip() -> None:
    """Control characters, keys that need quotes, a table inside an array of tables."""
    table = {
        "text": {"bell": "a\x07b", "tab and nul": "x\ty\x00z", "quote": 'say "hi"\\'},
        "key with space": {"dotted.key": 1},
        "rows": [{"fault": {"kind": "offset", "magnitude": 1.5}}, {"fault": {"kind": "stuck"}}],
    }
    assert tomllib.loads(dump_toml(table)) == table
    assert toml_value("a  b") == '"a  b"' and toml_value([1, "x"]) == '[1, "x"]'


def test_a_lone_surrogate_is_refused_not_written() -> None:
    with pytest.raises(TypeError, match="surrogate"):
        dump_toml({"rig": {"id": "\ud800"}})
