"""Default ports (hil.config.ports): each rig its own, explicit ones as written, shipped configs apart."""

from __future__ import annotations

import itertools
import zlib
from pathlib import Path

import pytest

from hil.common.errors import ConfigError
from hil.config import load_config, ports

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = sorted((ROOT / "deploy").glob("*.toml"))


def write(tmp: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp / name
    path.write_text(text)
    return path


def test_every_pair_of_shipped_configs_can_run_side_by_side() -> None:
    """Two daemons started with any two shipped configs on one host: no HTTP port or Zenoh endpoint twice,
    and no rig's HTTP port is another's Zenoh port."""
    loaded = {p.name: load_config(p) for p in SHIPPED}
    taken: dict[int, str] = {}
    for name, config in loaded.items():
        listen = [int(e.rsplit(":", 1)[1]) for e in ports.zenoh_listen(config)]
        for port in (ports.api_port(config), *listen):
            assert port not in taken, f"{name} and {taken[port]} both use port {port}"
            taken[port] = name
    assert len(loaded) >= 10


def test_the_quick_start_rig_keeps_8080_and_7447() -> None:
    config = load_config(ROOT / "deploy" / "beam-sim.toml")
    assert (ports.api_port(config), ports.zenoh_listen(config)) == (8080, ("tcp/127.0.0.1:7447",))


def test_derived_slot_is_the_documented_function_and_never_slot_0() -> None:
    for rig in ("gripper-01", "beam-sim", "x", "a" * 64):
        assert ports.derived_slot(rig) == 1 + zlib.crc32(rig.encode()) % 599
    slots = {ports.derived_slot(f"rig-{i}") for i in range(5000)}
    assert min(slots) == 1 and max(slots) == ports.SLOTS - 1  # the whole range, and 0 stays free
    # The ranges are disjoint: the highest Zenoh port is below the lowest HTTP port.
    assert ports.ZENOH_BASE + ports.SLOTS - 1 < ports.HTTP_BASE


@pytest.mark.parametrize(
    ("extra", "http", "listen", "origin"),
    [
        ("", None, None, "derived from rig id 'r1'"),
        ("port_slot = 7\n", 8087, ("tcp/127.0.0.1:7454",), "from rig.port_slot = 7"),
        (
            "[api]\nport = 9999\n[telemetry]\nlisten = ['tcp/127.0.0.1:7000']\n",
            9999,
            ("tcp/127.0.0.1:7000",),
            "set by api.port",
        ),
        ("[api]\nport = 0\n[telemetry]\nlisten = []\n", 0, (), "set by api.port"),
        ("[telemetry]\nmode = 'client'\n", None, (), "derived from rig id 'r1'"),
    ],
)
def test_explicit_ports_stay_explicit(
    tmp_path: Path, extra: str, http: int | None, listen: tuple[str, ...] | None, origin: str
) -> None:
    config = load_config(write(tmp_path, '[rig]\nid = "r1"\n' + extra))
    slot = ports.derived_slot("r1")
    assert ports.api_port(config) == (8080 + slot if http is None else http)
    assert ports.zenoh_listen(config) == ((f"tcp/127.0.0.1:{7447 + slot}",) if listen is None else listen)
    assert ports.origin(config, "api.port").startswith(origin)


def test_slots_of_a_sixteen_rig_host_never_clash(tmp_path: Path) -> None:
    configs = [load_config(write(tmp_path, f'[rig]\nid = "g{i:02}"\nport_slot = {i}\n', f"g{i}.toml"))
               for i in range(1, 17)]  # fmt: skip
    used = [ports.api_port(c) for c in configs] + [p for c in configs for p in ports.zenoh_listen(c)]
    assert len(set(used)) == len(used) == 32
    for a, b in itertools.combinations(configs, 2):
        assert ports.api_port(a) != ports.api_port(b)


@pytest.mark.parametrize("slot", ["-1", "600", "'a'"])
def test_a_slot_out_of_range_is_a_config_error(tmp_path: Path, slot: str) -> None:
    with pytest.raises(ConfigError, match=r"rig\.port_slot"):
        load_config(write(tmp_path, f'[rig]\nid = "r1"\nport_slot = {slot}\n'))
