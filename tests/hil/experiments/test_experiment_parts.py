"""The finished-parts store: a part is reused only when it was made with the same options and
the same code, and a hostile part file is run again, never trusted or fatal."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from hil.experiments.parts import load_part, parts_dir_for, save_part, source_digest


def test_parts_round_trip_and_refuse_other_options(tmp_path: Path) -> None:
    path = parts_dir_for(tmp_path / "run.json") / "seed3.json"
    assert path.parent.name == "run.json.parts"
    key = {"trials": 5, "variant": {"scale": (1.0, 2.0)}}
    save_part(path, key, {"drops": 4, "per_trial": [1, 2]})
    assert load_part(path, key, ("drops",)) == {"drops": 4, "per_trial": [1, 2]}  # tuples compare as lists
    assert load_part(path, {**key, "trials": 6}) is None
    assert load_part(path, key, ("missing",)) is None
    for hostile in ("", "{", "[]", '{"key": 1}', '{"key": {"trials": 5}, "result": [1]}', "\x00\xff"):
        path.write_text(hostile, errors="surrogateescape")
        assert load_part(path, key) is None
    assert load_part(tmp_path / "absent.json", key) is None


def test_a_part_made_by_other_code_is_not_reused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    module = tmp_path / "hil_part_probe.py"
    module.write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    before = source_digest("hil_part_probe", "hil.experiments.parts")
    assert before == source_digest("hil_part_probe", "hil.experiments.parts")
    module.write_text("X = 2\n")
    sys.modules.pop("hil_part_probe", None)
    after = source_digest("hil_part_probe", "hil.experiments.parts")
    assert after != before
    path = tmp_path / "p.json"
    save_part(path, {"code": before}, {"r": 1})
    assert load_part(path, {"code": after}) is None
    with pytest.raises(ImportError):
        source_digest("no_such_module_anywhere")
