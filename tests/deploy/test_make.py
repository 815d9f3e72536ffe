"""The Makefile's targets as a user meets them: ``make emulate`` stopped with Ctrl-C."""

from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
VENV = Path(sys.executable).parent.parent  # the venv running the tests has hil installed
TIMEOUT_S = 60.0


def read_until(proc: subprocess.Popen[bytes], text: bytearray, needle: bytes, timeout_s: float) -> None:
    """Read ``proc``'s stdout into ``text`` until ``needle`` shows up (bounded by ``timeout_s``)."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + timeout_s
    while needle not in text:
        remaining = deadline - time.monotonic()
        assert remaining > 0, f"no {needle!r} in {timeout_s} s:\n{text.decode(errors='replace')}"
        ready, _, _ = select.select([fd], [], [], min(remaining, 0.2))
        if ready:
            chunk = os.read(fd, 65536)
            assert chunk, f"make ended before {needle!r}:\n{text.decode(errors='replace')}"
            text += chunk


def _sigint_default() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
@pytest.mark.skipif(not (VENV / "bin" / "hil").exists(), reason="needs the hil script in the test venv")
def test_ctrl_c_stops_make_emulate_cleanly(tmp_path: Path) -> None:
    """SIGINT to make's process group (what Ctrl-C does): the daemon stops first (its summary line,
    stop reason "signal"), then the emulator; no traceback, no bus error, no shell noise."""
    shutil.copy(ROOT / "Makefile", tmp_path)
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    shutil.copytree(ROOT / "deploy", tmp_path / "deploy")
    stamp = tmp_path / "installed"
    stamp.touch()  # newer than pyproject.toml: make installs nothing, it uses the test venv
    proc = subprocess.Popen(
        ["make", "--no-print-directory", "emulate", f"VENV={VENV}", f"STAMP={stamp}",
         "ARGS=--no-api --no-telemetry --progress-every 0.2"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group, as a terminal's foreground job
        # A terminal's job gets SIGINT at its default; a runner started in the background (nohup ...
        # &) passes it on ignored, and make, the shell and their traps would then never see Ctrl-C.
        preexec_fn=_sigint_default,
    )  # fmt: skip
    text = bytearray()
    try:
        read_until(proc, text, b" ticks/s", TIMEOUT_S)  # the daemon runs over the wire
        os.killpg(proc.pid, signal.SIGINT)
        read_until(proc, text, b"hil emulate: stopped after", TIMEOUT_S)
        proc.wait(timeout=TIMEOUT_S)
        assert proc.stdout is not None
        text += proc.stdout.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
    out = text.decode(errors="replace")
    assert "Traceback" not in out, out
    assert "hil: beam-emulated: signal after" in out, out
    # The daemon was done before the emulator went: it never lost its bus.
    assert out.index("hil: beam-emulated: signal after") < out.index("hil emulate: stopped after"), out
    assert "bus error" not in out and "No such process" not in out, out
    assert proc.returncode != 0  # make says it was interrupted ("Interrupt", or killed by SIGINT)
