"""Kill test: SIGKILL the running daemon at random moments, restart it each time.

Every start resumes from a valid checkpoint (it says so on stderr; the first start has none yet),
none reports a corrupt one, every checkpoint file left on disk verifies, and learning progress never
goes backwards. Each run is killed a random 0-0.6 s after it resumed, wherever it happens to be
(mid-tick, mid-checkpoint-write: a checkpoint is written every other tick here, every 0.1 s, so
the 0.6 s span six checkpoint cycles and the moment of the kill falls anywhere in the cycle, as a
longer span would; each run's start-up, ~1 s, is the rest of its time). CI runs
``HIL_KILL_TEST_N`` kills (default 10); the 50-kill acceptance run is ``HIL_KILL_TEST_N=50 pytest -s
tests/hil/test_kill.py``. The random delay is the experiment's variable, not a wait for something.
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from hil.core.checkpoint import read_checkpoint

ROOT = Path(__file__).resolve().parents[2]
RESUMED = re.compile(r"hil: resumed from (\S+) \((\d+) ticks, (\d+) failures\)")
START_TIMEOUT_S = 30.0


def test_sigkill_at_random_moments_never_loses_a_valid_checkpoint(tmp_path: Path) -> None:
    kills = int(os.environ.get("HIL_KILL_TEST_N", "10"))
    ckpt = tmp_path / "ckpt"
    text = (ROOT / "deploy" / "beam-sim.toml").read_text()
    text = text.replace('directory = "var/checkpoints/{rig_id}"', f'directory = "{ckpt}"')
    text = re.sub(r"every_s = [0-9.]+", "every_s = 0.1", text)  # a checkpoint every other tick
    cfg = tmp_path / "beam.toml"
    cfg.write_text(text)
    rng = random.Random(20261214)
    resumed_ticks: list[int] = []
    for i in range(kills):
        first = not any(ckpt.glob("*.ckpt"))
        proc = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", "run", str(cfg), "--quiet", "--no-api", "--no-telemetry"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        lines: list[str] = []
        running = threading.Event()

        def read(
            p: subprocess.Popen[str] = proc, out: list[str] = lines, ev: threading.Event = running
        ) -> None:
            assert p.stderr is not None
            for line in p.stderr:
                out.append(line)
                if RESUMED.search(line):
                    ev.set()
            ev.set()  # stderr closed: the process ended

        reader = threading.Thread(target=read)
        reader.start()
        if first:
            # Nothing to resume from yet: run until the first checkpoint is on disk.
            deadline = time.monotonic() + START_TIMEOUT_S
            while not any(ckpt.glob("*.ckpt")) and time.monotonic() < deadline and proc.poll() is None:
                running.wait(0.05)
        else:
            assert running.wait(START_TIMEOUT_S), f"start {i} never said it resumed"
        try:
            proc.wait(timeout=rng.uniform(0.0, 0.6))
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        reader.join(timeout=30)
        stderr = "".join(lines)
        assert "corrupt" not in stderr.lower() and "previous checkpoint" not in stderr, (i, stderr)
        m = RESUMED.search(stderr)
        if first:
            assert m is None, stderr
        else:
            assert m is not None, (i, stderr)
            resumed_ticks.append(int(m.group(2)))
        for path in ckpt.glob("*.ckpt"):
            read_checkpoint(path)  # raises CorruptCheckpointError on any bad file
    files = sorted(ckpt.glob("*.ckpt"))
    print(
        f"\nkill test: {kills} kills, {len(resumed_ticks)} starts resumed from a checkpoint, resumed "
        f"ticks {resumed_ticks[:3]}...{resumed_ticks[-3:]}, {len(files)} checkpoint files left, all valid"
    )
    assert len(resumed_ticks) == kills - 1
    assert resumed_ticks == sorted(resumed_ticks), resumed_ticks  # progress never went backwards
    assert resumed_ticks[-1] > resumed_ticks[0]
