"""Plugins found by entry point: a distribution installed with pip adds a backend, a learner and a
filter that a config selects by kind, with no edit to hil; hostile or broken plugins get one line.

``tests/plugin_dist/`` is the distribution; pip builds and installs it offline (no build isolation,
no index) into a folder that the runs put on ``PYTHONPATH`` / ``sys.path``.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from hil.common.errors import ConfigError, PluginError
from hil.config import config_from_dict
from hil.config.plugins import plugin_for
from hil.core.clock import VirtualClock
from hil.core.rig import build_rig

ROOT = Path(__file__).resolve().parents[1]
DIST = ROOT / "tests" / "plugin_dist"

PLUGIN_BEAM = {
    "rig": {"id": "plugin-beam"},
    "backend": {"kind": "linear-beam", "tau_s": 0.12},
    "learner": {"kind": "linear-gauss", "alpha": 0.05},
    "filter": {"kind": "smoothing", "weight": 0.6},
}


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """tests/plugin_dist built and installed by pip into a fresh target folder."""
    work = tmp_path_factory.mktemp("plugin")
    source = shutil.copytree(DIST, work / "src")  # pip's in-tree build leaves build/ and egg-info
    target = work / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--no-index", "--target", str(target), str(source)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (target / "hil_demo_plugin-0.1.0.dist-info" / "entry_points.txt").is_file()
    return target


@pytest.fixture
def on_path(installed: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.syspath_prepend(str(installed))
    importlib.invalidate_caches()
    return installed


def test_an_installed_plugin_backend_learner_and_filter_run_a_rig_from_a_config(
    installed: Path, tmp_path: Path
) -> None:
    """The daemon's own command line, in lockstep, on the three plugins of an installed distribution."""
    config = tmp_path / "plugin-beam.toml"
    config.write_text(
        textwrap.dedent(
            """
            [rig]
            id = "plugin-beam"
            [backend]
            kind = "linear-beam"
            tau_s = 0.12
            [learner]
            kind = "linear-gauss"
            [filter]
            kind = "smoothing"
            [checkpoint]
            directory = "ck"
            """
        )
    )
    summary = tmp_path / "summary.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(installed), str(ROOT)])}
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", str(config), "--lockstep", "--seed", "3", "--ticks", "3000",
         "--no-api", "--no-telemetry", "--quiet", "--summary", str(summary)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(summary.read_text())
    assert (result["backend"], result["learner"], result["filter"]) == (
        "linear-beam",
        "linear-gauss",
        "smoothing",
    )
    assert result["ticks"] == 3000
    assert result["failures"] > 0  # the untrained linear policy drops the ball: the rig is really run
    assert any((tmp_path / "ck").rglob("*.ckpt"))  # and the plugin learner's state is checkpointed


def test_the_plugin_learner_learns_in_lockstep(on_path: Path) -> None:
    """In process: the rig is assembled from the plugins and the learner's weights move."""
    from hil.experiments.lockstep import run_lockstep

    config = config_from_dict(PLUGIN_BEAM)
    assert plugin_for(config.backend) is not None and plugin_for(config.learner) is not None
    session, summary = run_lockstep(config, seed=0, max_ticks=2000)
    rig = session.rig
    assert type(rig.backend).__name__ == "LinearBeamSim" and type(rig.filter).__name__ == "SmoothingFilter"
    assert summary["ticks"] == 2000 and summary["failures"] > 0
    weights = rig.learner.parameters()
    assert np.any(weights["w"] != 0.0) and np.any(weights["v"] != 0.0)  # both started at zero


def test_an_unknown_kind_names_the_builtin_and_the_installed_kinds(on_path: Path) -> None:
    with pytest.raises(ConfigError) as caught:
        config_from_dict({"rig": {"id": "x"}, "backend": {"kind": "mybackend"}})
    message = str(caught.value)
    assert "\n" not in message
    assert "backend.kind: unknown kind 'mybackend'" in message
    assert "'sim'" in message and "'can'" in message and "installed: 'linear-beam'" in message


def test_a_plugin_section_is_checked_like_a_builtin_one(on_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"backend\.tau_s: must be in \[0\.001, 10\.0\], got -1\.0"):
        config_from_dict({**PLUGIN_BEAM, "backend": {"kind": "linear-beam", "tau_s": -1.0}})
    with pytest.raises(ConfigError, match=r"learner\.alhpa: unknown key"):
        config_from_dict({**PLUGIN_BEAM, "learner": {"kind": "linear-gauss", "alhpa": 1.0}})
    with pytest.raises(
        ConfigError, match=r"backend\.kind: plugin 'linear-beam' serves the beam rig, not 'gripper'"
    ):
        config_from_dict({**PLUGIN_BEAM, "rig": {"id": "g", "kind": "gripper"}})


def write_dist(site: Path, name: str, entry_points: str, modules: dict[str, str]) -> None:
    """An installed distribution as pip leaves it: a dist-info folder and the modules beside it."""
    info = site / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))
    for module, source in modules.items():
        (site / f"{module}.py").write_text(textwrap.dedent(source))


BROKEN = """
    from dataclasses import dataclass
    from typing import Literal
    from hil.config.plugins import Plugin

    @dataclass(frozen=True)
    class Cfg:
        kind: Literal["crashes"] = "crashes"

    def create(config, **kwargs):
        raise RuntimeError("the plugin's own bug")

    @dataclass(frozen=True)
    class Unfrozen:
        kind: Literal["unfrozen"] = "unfrozen"

    @dataclass(frozen=True)
    class Other:
        kind: Literal["other"] = "other"

    @dataclass(frozen=True)
    class Wrong:
        kind: Literal["wrong-object"] = "wrong-object"

    def make_list(config, **kwargs):
        return []

    CRASHES = Plugin(config=Cfg, create=create, rigs=("beam",))
    MISNAMED = Plugin(config=Other, create=create)
    WRONG_OBJECT = Plugin(config=Wrong, create=make_list)
    NOT_A_PLUGIN = object()
    SHADOW = Plugin(config=Other, create=create)
"""


@pytest.fixture
def broken_site(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    write_dist(
        tmp_path,
        "broken_plugins",
        """
        [hil.backends]
        crashes = broken_plugins:CRASHES
        misnamed = broken_plugins:MISNAMED
        not-a-plugin = broken_plugins:NOT_A_PLUGIN
        import-fails = no_such_module_anywhere:X
        wrong-object = broken_plugins:WRONG_OBJECT
        sim = broken_plugins:SHADOW
        """,
        {"broken_plugins": BROKEN},
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    return tmp_path


@pytest.mark.parametrize(
    ("kind", "expected"),
    [
        ("import-fails", r"hil\.backends plugin 'import-fails' \(no_such_module_anywhere:X\) cannot be "
                         r"loaded: ModuleNotFoundError"),
        ("not-a-plugin", r"is a object, not a hil\.config\.plugins\.Plugin"),
        ("misnamed", r"Other needs a field kind: Literal\['misnamed'\]"),
    ],
)  # fmt: skip
def test_a_broken_plugin_is_one_config_line(broken_site: Path, kind: str, expected: str) -> None:
    with pytest.raises(ConfigError, match=expected) as caught:
        config_from_dict({"rig": {"id": "x"}, "backend": {"kind": kind}})
    assert "\n" not in str(caught.value)


def test_a_plugin_factory_that_fails_or_breaks_the_contract_is_one_plugin_error(broken_site: Path) -> None:
    for kind, expected in [
        ("crashes", "backend plugin 'crashes' failed: RuntimeError: the plugin's own bug"),
        ("wrong-object", "plugin 'wrong-object' made a list, not a Backend"),
    ]:
        config = config_from_dict({"rig": {"id": "x"}, "backend": {"kind": kind}})
        with pytest.raises(PluginError, match=expected):
            build_rig(config, clock=VirtualClock(), seed=0)


def test_a_plugin_cannot_replace_a_builtin_kind(broken_site: Path) -> None:
    config = config_from_dict({"rig": {"id": "x"}, "backend": {"kind": "sim"}})
    assert plugin_for(config.backend) is None
    assert type(build_rig(config, clock=VirtualClock(), seed=0).backend).__name__ == "BeamSim"
