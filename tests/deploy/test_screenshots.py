"""deploy/screenshots.py's parts that need no browser or daemon: the rig config it runs and the PNG
reduction (``make screenshots`` itself runs the daemon for 40 s and is not part of the suite)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

from hil.config import load_config

ROOT = Path(__file__).resolve().parents[2]


def screenshots() -> ModuleType:
    spec = importlib.util.spec_from_file_location("screenshots", ROOT / "deploy" / "screenshots.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_rig_config_is_beam_sim_with_a_free_api_port_and_scratch_checkpoints(tmp_path: Path) -> None:
    config = load_config(screenshots().rig_config(tmp_path, 7999))
    beam = load_config(ROOT / "deploy" / "beam-sim.toml")
    assert (config.api.host, config.api.port) == ("127.0.0.1", 0)
    assert config.telemetry.listen == ("tcp/127.0.0.1:7999",)
    assert config.checkpoint.path(config.rig.id) == tmp_path / "checkpoints"
    assert config.rig == beam.rig and config.learner == beam.learner and config.backend == beam.backend


def test_shrink_writes_a_palette_png(tmp_path: Path) -> None:
    image = pytest.importorskip("PIL.Image")
    source = tmp_path / "in.png"
    pixels = bytes((x * 7 + y * 3) % 256 for y in range(300) for x in range(400) for _ in range(3))
    image.frombytes("RGB", (400, 300), pixels).save(source)
    size = screenshots().shrink(source, tmp_path / "out.png")
    with image.open(tmp_path / "out.png") as out:
        assert out.mode == "P" and out.size == (400, 300)
    assert size == (tmp_path / "out.png").stat().st_size
