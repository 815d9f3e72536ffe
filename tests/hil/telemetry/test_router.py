"""``hil router`` and ``deploy/zenoh-router.json5``: the config it builds, and a real router process."""

from __future__ import annotations

import argparse
import json
import os
import re
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import free_port

from hil.telemetry import router

ROOT = Path(__file__).resolve().parents[3]
DEPLOY = ROOT / "deploy" / "zenoh-router.json5"


def get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    router.add_arguments(parser)
    return parser.parse_args(argv)


def client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def test_deploy_config_is_accepted_by_zenoh() -> None:
    conf = zenoh.Config.from_file(str(DEPLOY))
    assert get(conf, "mode") == "router"
    assert get(conf, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert get(conf, "scouting/multicast/enabled") is False
    assert zenoh.Config.from_json5(DEPLOY.read_text()) is not None


def test_deploy_config_tls_block_parses_once_uncommented() -> None:
    """The commented TLS section is valid config: uncomment it the way the file says and parse it."""
    lines = DEPLOY.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == "// transport: {")
    end = next(i for i, line in enumerate(lines) if line.strip() == "// (end of the TLS block)")
    block = [re.sub(r"^(\s*)// ?", r"\1", line) for line in lines[start:end]]
    text = "\n".join([*lines[:start], *block, *lines[end:]]).replace(
        '"tcp/0.0.0.0:7447"', '"tls/0.0.0.0:7447"'
    )
    conf = zenoh.Config.from_json5(text)
    tls = get(conf, "transport/link/tls")
    assert tls["root_ca_certificate"].endswith("ca.pem")
    assert tls["listen_certificate"].endswith("router.pem")
    assert tls["listen_private_key"].endswith("router-key.pem")
    assert tls["enable_mtls"] is True
    assert get(conf, "listen/endpoints") == ["tls/0.0.0.0:7447"]


def test_defaults_are_loopback_router_without_multicast() -> None:
    conf = router.build_config()
    assert get(conf, "mode") == "router"
    assert router.listen_endpoints(conf) == [router.DEFAULT_LISTEN] == ["tcp/127.0.0.1:7447"]
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(router.build_config(scout=True), "scouting/multicast/enabled") is True


def test_listen_replaces_the_config_file_endpoints() -> None:
    conf = router.build_config(["tcp/127.0.0.1:17000", "tcp/127.0.0.1:17001"], DEPLOY)
    assert router.listen_endpoints(conf) == ["tcp/127.0.0.1:17000", "tcp/127.0.0.1:17001"]
    assert get(conf, "scouting/multicast/enabled") is False
    assert router.listen_endpoints(router.build_config(config_file=DEPLOY)) == ["tcp/0.0.0.0:7447"]


def test_what_a_file_leaves_unset_gets_our_defaults(tmp_path: Path) -> None:
    path = tmp_path / "bare.json5"
    path.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:17002"] } }')
    conf = router.build_config(config_file=path)
    assert get(conf, "scouting/multicast/enabled") is False and get(conf, "mode") == "router"
    assert router.listen_endpoints(conf) == ["tcp/127.0.0.1:17002"]
    # A file that sets no endpoints gets loopback, not zenoh's every-interface default.
    path.write_text("{ scouting: { multicast: { enabled: true } } }")
    conf = router.build_config(config_file=path)
    assert router.listen_endpoints(conf) == [router.DEFAULT_LISTEN]
    assert get(conf, "scouting/multicast/enabled") is True


@pytest.mark.parametrize(
    ("argv_of", "message"),
    [
        (lambda tmp: ["--listen", "nonsense"], "Endpoints must be of the form"),
        (lambda tmp: ["--config", str(tmp / "missing.json5")], "no such file"),
        (lambda tmp: ["--config", str(tmp / "peer.json5")], 'mode: expected "router"'),
        (lambda tmp: ["--config", str(tmp / "broken.json5")], "broken.json5"),
    ],
)
def test_bad_usage_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv_of: Any, message: str
) -> None:
    (tmp_path / "peer.json5").write_text('{ mode: "peer" }')
    (tmp_path / "broken.json5").write_text("{ mode: ")
    assert router.run(parse(argv_of(tmp_path))) == router.EXIT_USAGE
    assert message in capsys.readouterr().err


def test_port_in_use_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    occupant = zenoh.open(router.build_config([endpoint]))
    try:
        assert router.run(parse(["--listen", endpoint])) == router.EXIT_ERROR
    finally:
        occupant.close()
    assert "Address already in use" in capsys.readouterr().err


def wait_for_line(proc: subprocess.Popen[bytes], prefix: str, timeout_s: float) -> str:
    """The first stdout line of ``proc`` starting with ``prefix``, waiting at most ``timeout_s`` (s).

    Raises:
        AssertionError: no such line in time, or stdout closed first.
    """
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    os.set_blocking(fd, False)
    deadline = time.monotonic() + timeout_s
    buffer = b""
    with selectors.DefaultSelector() as selector:
        selector.register(fd, selectors.EVENT_READ)
        while (remaining := deadline - time.monotonic()) > 0:
            if not selector.select(remaining):
                continue
            chunk = os.read(fd, 65536)
            assert chunk, f"stdout closed before a line starting {prefix!r}; got {buffer!r}"
            buffer += chunk
            for line in buffer.decode().splitlines(keepends=True):
                if line.startswith(prefix) and line.endswith("\n"):
                    return line
    raise AssertionError(f"no line starting {prefix!r} within {timeout_s} s; got {buffer!r}")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_router_process_serves_clients_until_signalled(signum: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.telemetry.router", "--listen", endpoint],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        line = wait_for_line(proc, "hil router: listening on ", 10.0)
        assert endpoint in line
        session = zenoh.open(client_config(endpoint))
        try:
            assert len(session.info.routers_zid()) == 1
        finally:
            session.close()
        proc.send_signal(signum)
        assert proc.wait(timeout=10) == 0
        assert proc.stderr is not None and b"hil router: stopped" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
