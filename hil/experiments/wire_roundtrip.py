"""``hil bench wire-roundtrip``: command-to-sensor round trip over each transport, through the emulator.

The emulator runs in its own process with ``--echo``: its firmware answers every valid command with
one sensor frame at once (and sends no periodic ones), so the time from the host's send to that
frame's arrival is the wire's round trip through the whole firmware path: host encode + send, the
transport (pty line discipline, slcan ASCII, UDP multicast), the emulator's receive thread, CRC and
counter checks, the simulation step and sample, encode, and back. On a real rig the sensor period
adds up to one period (10 ms beam, 5 ms gripper) on top, uniformly.

``udp-multicast`` must run inside a network namespace with multicast on its loopback (the Makefile's
``bench-wire`` target does that with ``unshare -rn``): multicast datagrams must not leave the machine.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TRANSPORTS = ("slcan-pty", "udp-multicast", "serial-pty")
GROUP = "239.74.163.2"
WAIT_S = 20.0


def _emulator(config: str, transport: str, link: Path | None, ready: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "hil.cli", "emulate", config, "--transport", transport, "--echo"]
    if link is not None:
        cmd += ["--link", str(link)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=ready.open("wb"), stderr=subprocess.PIPE)


def _wait(predicate: Any, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.02)


def measure_can(bus: Any, n: int, timeout_s: float = 1.0) -> tuple[list[float], int]:
    """Round trips (us) of ``n`` BEAM_COMMAND frames answered by BEAM_SENSORS; and the lost count."""
    from drivers.can.codec import CanFrameCodec

    codec = CanFrameCodec.from_file(ROOT / "deploy" / "beam.dbc")
    sensors_id = codec.message("BEAM_SENSORS").frame_id
    times: list[float] = []
    lost = 0
    for _ in range(n):
        msg = codec.encode("BEAM_COMMAND", {"motor_voltage": 0.0, "enable": 0})
        t0 = time.perf_counter()
        bus.send(msg)
        deadline = t0 + timeout_s
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                lost += 1
                break
            reply = bus.recv(left)
            if reply is not None and reply.arbitration_id == sensors_id:
                times.append((time.perf_counter() - t0) * 1e6)
                break
    return times, lost


def measure_serial(path: str, n: int, timeout_s: float = 1.0) -> tuple[list[float], int]:
    """Round trips (us) of ``n`` COMMAND frames answered by SENSORS frames; and the lost count."""
    import serial

    from drivers.serial.protocol import CommandFrame, FrameDecoder, SensorsFrame, encode_frame

    decoder = FrameDecoder()
    times: list[float] = []
    lost = 0
    with serial.Serial(path, 115_200, timeout=0.05) as port:
        port.reset_input_buffer()
        for i in range(n):
            t0 = time.perf_counter()
            port.write(encode_frame(CommandFrame(i & 0xFF, 0.0, False)))
            got = False
            while time.perf_counter() - t0 < timeout_s and not got:
                data = port.read(max(1, port.in_waiting))
                got = any(isinstance(f, SensorsFrame) for f in decoder.feed(data))
            if got:
                times.append((time.perf_counter() - t0) * 1e6)
            else:
                lost += 1
    return times, lost


def run_transport(name: str, n: int) -> dict[str, Any]:
    """Start an echoing emulator on transport ``name``, measure ``n`` round trips, stop it."""
    import can

    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        link = Path(tmp) / "port"
        ready = Path(tmp) / "ready"
        ready.touch()
        if name == "serial-pty":
            emu = _emulator("deploy/gripper-sim.toml", "serial:pty", link, ready)
        elif name == "slcan-pty":
            emu = _emulator("deploy/beam-sim.toml", "can:slcan:pty", link, ready)
        else:
            emu = _emulator("deploy/beam-sim.toml", f"can:udp_multicast:{GROUP}", None, ready)
        try:
            _wait(
                lambda: (ready.exists() and ready.stat().st_size > 0) or emu.poll() is not None,
                "the emulator",
            )
            if emu.poll() is not None:
                raise RuntimeError(f"emulator exited: {emu.communicate()[1].decode().strip()}")
            if name == "serial-pty":
                times, lost = measure_serial(str(link), n)
            else:
                if name == "slcan-pty":
                    bus = can.Bus(interface="slcan", channel=str(link), bitrate=500_000, sleep_after_open=0)
                else:
                    bus = can.Bus(interface="udp_multicast", channel=GROUP)
                try:
                    measure_can(bus, 20)  # warm up: first frames pay for imports and buffers
                    times, lost = measure_can(bus, n)
                finally:
                    bus.shutdown()
        finally:
            emu.terminate()
            emu.communicate(timeout=WAIT_S)
    arr = np.asarray(times)
    return {
        "transport": name,
        "n": n,
        "lost": lost,
        "p50_us": round(float(np.percentile(arr, 50)), 1) if len(arr) else None,
        "p99_us": round(float(np.percentile(arr, 99)), 1) if len(arr) else None,
        "max_us": round(float(arr.max()), 1) if len(arr) else None,
        "mean_us": round(statistics.fmean(times), 1) if times else None,
    }


def cmd_wire_roundtrip(args: argparse.Namespace) -> int:
    from hil.common.files import write_json_atomic

    results = []
    for name in args.transport or TRANSPORTS:
        print(f"wire-roundtrip: {name}: {args.n} round trips ...", file=sys.stderr, flush=True)
        r = run_transport(name, args.n)
        results.append(r)
        print(
            f"  {name}: p50 {r['p50_us']} us, p99 {r['p99_us']} us, max {r['max_us']} us, lost {r['lost']}",
            file=sys.stderr,
        )
    if args.summary is not None:
        write_json_atomic(args.summary, {"benchmark": "wire-roundtrip", "results": results})
    return 0
