"""The daemon and the rig emulator in separate processes, over the real wire.

(a) slcan on a pseudo-terminal, (b) python-can's udp_multicast on an IPv4 group inside a network
namespace this test creates, (c) the gripper's serial ICD on a pseudo-terminal. In each: the loop
closes over the wire (the emulator counts the daemon's valid commands, the daemon counts sensor
frames), silence from the rig makes the daemon send the safe command within 3 ticks (timed by the
emulator, on the monotonic clock both processes share) and puts its mode into fault, and control
resumes when the rig talks again. Bad CRCs and repeated counters are rejected and counted; the
serial port is pulled out and comes back, and the daemon reconnects.

These run in real time (a few seconds each): the wire is the subject. They wait on files and
process exits with bounded timeouts, never on fixed sleeps.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from support import wait_for

ROOT = Path(__file__).resolve().parents[2]
HIL = [sys.executable, "-m", "hil.cli"]
START_TIMEOUT_S = 20.0
RUN_TIMEOUT_S = 60.0


def daemon_config(tmp_path: Path, base: str, replacements: dict[str, str]) -> Path:
    text = (ROOT / "deploy" / base).read_text()
    for old, new in replacements.items():
        assert old in text, f"{base} no longer has {old!r}"
        text = text.replace(old, new)
    text = text.replace('dbc = "beam.dbc"', f'dbc = "{ROOT / "deploy" / "beam.dbc"}"')
    text = re.sub(r"^token_file = .*$", "", text, flags=re.M)  # no /etc/hil here: commands are not tested
    if "[lifecycle]" not in text:
        # Control resumes by itself once the rig talks again (the production default waits
        # for an operator's clear; see tests/hil/core/test_control_mode.py).
        text += '\n[lifecycle]\nresume_after_fault = "auto"\n'
    text += "\n[api]\nenabled = false\n"
    cfg = tmp_path / base
    cfg.write_text(text)
    return cfg


def checkpoint_dir(tmp_path: Path, text: str) -> dict[str, str]:
    return {text: f'directory = "{tmp_path / "checkpoints"}"'}


def run_pair(
    emulate: list[str], run: list[str], link: Path, tmp_path: Path, env: dict[str, str] | None = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Start the emulator, wait for its port, run the daemon to its end, stop the emulator."""
    emu_summary = tmp_path / "emulator.json"
    run_summary = tmp_path / "run.json"
    emu = subprocess.Popen(
        [*HIL, "emulate", *emulate, "--summary", str(emu_summary)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        wait_for(lambda: link.exists() or emu.poll() is not None, START_TIMEOUT_S, "the emulator's port")
        assert emu.poll() is None, emu.communicate()[1].decode()
        daemon = subprocess.run(
            [*HIL, "run", *run, "--quiet", "--summary", str(run_summary)],
            cwd=ROOT,
            capture_output=True,
            timeout=RUN_TIMEOUT_S,
            env=env,
        )
        assert daemon.returncode == 0, daemon.stderr.decode()
    finally:
        if emu.poll() is None:
            emu.send_signal(signal.SIGTERM)
        _, err = emu.communicate(timeout=RUN_TIMEOUT_S)
    assert emu.returncode == 0, err.decode()
    return json.loads(emu_summary.read_text()), json.loads(run_summary.read_text())


def assert_silence_handled(emu: dict[str, Any], run: dict[str, Any], period_s: float) -> None:
    """Silence -> safe command within 3 ticks, mode fault, then control resumes."""
    (silence,) = [s for s in emu["silences"] if s["kind"] == "silence"]
    assert silence["safe_after_s"] is not None, emu
    # The emulator timed it from the start of the silence (its last frame) to the daemon's first
    # safe command arriving: within 3 ticks (plus the wire's few milliseconds).
    assert silence["safe_after_s"] <= 3 * period_s + 0.01, silence
    assert silence["resumed_after_s"] is not None and silence["resumed_after_s"] < 1.0, silence
    modes = [c["mode"] for c in run["control_mode"]["changes"]]
    assert "fault" in modes, run["control_mode"]
    assert modes[-1] == "active", run["control_mode"]
    first_fault = next(c for c in run["control_mode"]["changes"] if c["mode"] == "fault")
    assert first_fault["frame_age_s"] is None or first_fault["frame_age_s"] <= 3 * period_s


def assert_loop_closed(emu: dict[str, Any], run: dict[str, Any], watchdog_trips: int = 0) -> None:
    assert emu["commands_enabled"] > 20, emu
    # The daemon answers every sensor frame in time, so the rig's watchdog only fires when the
    # host really is gone (the unplugged serial port).
    assert emu["watchdog_trips"] == watchdog_trips, emu
    stats = run["backend_stats"]
    assert stats["frames_rx"] > 100, stats


# -- (a) slcan on a pty ------------------------------------------------------------------------------
def test_beam_over_slcan_pty(tmp_path: Path) -> None:
    link = tmp_path / "beam-slcan"
    cfg = daemon_config(
        tmp_path,
        "beam-emulated.toml",
        {
            'channel = "var/emulator/beam-slcan"': f'channel = "{link}"',
            **checkpoint_dir(tmp_path, 'directory = "var/checkpoints/{rig_id}"'),
        },
    )
    emu, run = run_pair(
        [
            "deploy/beam-sim.toml",
            "--transport",
            "can:slcan:pty",
            "--link",
            str(link),
            "--fault",
            "silence:start=1.5,duration=1.0",
            "--fault",
            "corrupt_crc:start=3.0,duration=0.5,p=0.3",
            "--fault",
            "repeat_counter:start=3.0,duration=0.5,p=0.3",
        ],
        [str(cfg), "--duration", "5", "--fresh"],
        link,
        tmp_path,
    )
    assert_loop_closed(emu, run)
    assert_silence_handled(emu, run, 0.05)
    stats = run["backend_stats"]
    assert emu["frames_corrupted"] > 0 and emu["frames_repeated"] > 0, emu
    # Every corrupted frame was rejected by its CRC, every repeated one by its counter.
    assert stats["rejected_crc"] == emu["frames_corrupted"], (stats, emu)
    assert stats["rejected_counter"] == emu["frames_repeated"], (stats, emu)


# -- (b) udp_multicast in a network namespace ------------------------------------------------------
def _netns_available() -> str | None:
    unshare, ip = shutil.which("unshare"), shutil.which("ip")
    if unshare is None or ip is None:
        return "needs unshare(1) and ip(8) (util-linux, iproute2)"
    probe = subprocess.run([unshare, "-rn", ip, "link", "set", "lo", "up"], capture_output=True, timeout=10)
    if probe.returncode != 0:
        return f"cannot create a network namespace here: {probe.stderr.decode().strip()}"
    return None


def test_beam_over_udp_multicast_in_netns(tmp_path: Path) -> None:
    reason = _netns_available()
    if reason is not None:
        pytest.skip(reason)
    group = "239.74.163.2"
    cfg = daemon_config(
        tmp_path,
        "beam-emulated.toml",
        {
            'interface = "slcan"': 'interface = "udp_multicast"',
            'channel = "var/emulator/beam-slcan"': f'channel = "{group}"',
            'bus_options = { sleep_after_open = "0" }': "",
            **checkpoint_dir(tmp_path, 'directory = "var/checkpoints/{rig_id}"'),
        },
    )
    ready = tmp_path / "emulator-ready"
    emu_summary, run_summary = tmp_path / "emulator.json", tmp_path / "run.json"
    hil = " ".join(HIL)
    # Everything below runs inside a fresh network namespace: its own loopback with multicast on and
    # a route for the group, so not one datagram leaves it.
    script = f"""
set -e
ip link set lo up
ip link set lo multicast on
ip route add 224.0.0.0/4 dev lo
{hil} emulate deploy/beam-sim.toml --transport can:udp_multicast:{group} \
    --fault silence:start=1.5,duration=1.0 --summary {emu_summary} > {ready} &
emu=$!
for i in $(seq 1 500); do [ -s {ready} ] && break; sleep 0.02; done
{hil} run {cfg} --duration 5 --fresh --quiet --summary {run_summary}
kill -TERM $emu
wait $emu
"""
    done = subprocess.run(
        ["unshare", "-rn", "sh", "-c", script], cwd=ROOT, capture_output=True, timeout=RUN_TIMEOUT_S
    )
    assert done.returncode == 0, done.stderr.decode()
    emu, run = json.loads(emu_summary.read_text()), json.loads(run_summary.read_text())
    assert_loop_closed(emu, run)
    assert_silence_handled(emu, run, 0.05)


# -- (c) the gripper's serial ICD on a pty ---------------------------------------------------------
def test_gripper_over_serial_pty_with_unplug(tmp_path: Path) -> None:
    link = tmp_path / "gripper-serial"
    cfg = daemon_config(
        tmp_path,
        "gripper-serial.toml",
        {
            'port = "/dev/hil-gripper"': f'port = "{link}"',
            **checkpoint_dir(tmp_path, 'directory = "/var/lib/hil/checkpoints/{rig_id}"'),
        },
    )
    emu, run = run_pair(
        [
            "deploy/gripper-sim.toml",
            "--transport",
            "serial:pty",
            "--link",
            str(link),
            "--fault",
            "silence:start=1.0,duration=0.6",
            "--fault",
            "unplug:start=2.5,duration=0.6",
            "--fault",
            "corrupt_crc:start=4.0,duration=0.3,p=0.3",
        ],
        [str(cfg), "--duration", "5.5", "--fresh"],
        link,
        tmp_path,
    )
    assert_loop_closed(emu, run, watchdog_trips=1)
    assert_silence_handled(emu, run, 0.017)
    stats = run["backend_stats"]
    assert stats["reconnects"] >= 1, stats
    (unplug,) = [s for s in emu["silences"] if s["kind"] == "unplug"]
    assert unplug["resumed_after_s"] is not None and unplug["resumed_after_s"] < 2.5, unplug
    assert stats["rejected_crc"] == emu["frames_corrupted"] > 0, (stats, emu)


def test_emulator_rejects_a_rig_that_does_not_fit_the_transport(tmp_path: Path) -> None:
    out = subprocess.run(
        [*HIL, "emulate", "deploy/gripper-sim.toml", "--transport", "can:slcan:pty", "--duration", "1"],
        cwd=ROOT,
        capture_output=True,
        timeout=RUN_TIMEOUT_S,
        env={**os.environ},
    )
    assert out.returncode == 2
    assert "rig.kind" in out.stderr.decode() and "serial" in out.stderr.decode()
