"""Make the README's two pictures: the live dashboard and a ``hil plot`` figure of a recording.

    python deploy/screenshots.py            # or: make screenshots
    python deploy/screenshots.py --out DIR  # elsewhere than docs/img/

It runs ``hil run deploy/beam-sim.toml`` on the simulated backend in real time (fresh checkpoints in
a scratch directory; the API and the dashboard on 127.0.0.1 and a free port, Zenoh on another),
records the rig's telemetry with ``hil record`` meanwhile, latches and clears the e-stop over the
API once (so that the plots shade a span that was not active), takes a screenshot of the dashboard
in headless Chromium (``/usr/bin/chromium`` and ``chromedriver``, through selenium: the test
extra), then draws the recording with ``hil plot``. Both pictures are reduced to a palette of 128
colours so that each stays under 200 KB. Every wait is on a condition with a deadline.

Writes ``dashboard.png`` (from the dashboard) and ``plot.png`` (``hil plot``'s
``<rig>-telemetry.png``) into the output directory; exits 1 with a line saying what failed.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import tomli_w

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "deploy" / "beam-sim.toml"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
RECORD_S = 40.0
"""Rig time recorded and shown, s (the dashboard shows the last 20 s of it)."""
ESTOP_AT_S, ESTOP_FOR_S = 24.0, 3.0
"""When (since the first tick) the e-stop is latched, and for how long, s."""
WINDOW = (1400, 1000)
MAX_BYTES = 200_000


class Failed(Exception):
    """A step did not happen: the message says which."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(condition: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    """Poll ``condition`` until it is true; :class:`Failed` naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise Failed(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


class Lines:
    """The lines a subprocess writes to stderr, read by a thread (kept, and queued for waiting)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        self.all: list[str] = []
        self._queue: queue.Queue[str] = queue.Queue()
        self._stream = proc.stderr
        threading.Thread(target=self._read, name="stderr-reader", daemon=True).start()

    def _read(self) -> None:
        for line in self._stream:
            self.all.append(line)
            self._queue.put(line)

    def match(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The first line from now on that matches ``pattern``."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Failed(f"no line matching {pattern!r} within {timeout_s:g} s:\n{''.join(self.all)}")
            try:
                line = self._queue.get(timeout=remaining)
            except queue.Empty:
                continue
            found = re.search(pattern, line)
            if found:
                return found


@contextmanager
def started(command: list[str], cwd: Path) -> Iterator[subprocess.Popen[str]]:
    """``command`` running until the block ends (then SIGTERM, and SIGKILL after 10 s)."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH")))),
    }
    proc = subprocess.Popen(
        command, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def rig_config(work: Path, zenoh_port: int) -> Path:
    """deploy/beam-sim.toml with the API on a free port, Zenoh on ``zenoh_port``, checkpoints in ``work``."""
    config = tomllib.loads(CONFIG.read_text())
    config["api"] = {"host": "127.0.0.1", "port": 0}
    config["telemetry"] = {"listen": [f"tcp/127.0.0.1:{zenoh_port}"]}
    config["checkpoint"] = {**config.get("checkpoint", {}), "directory": str(work / "checkpoints")}
    path = work / "beam-sim.toml"
    path.write_text(tomli_w.dumps(config))
    return path


def post(url: str, token: str) -> dict[str, object]:
    request = urllib.request.Request(
        url, data=b"{}", method="POST", headers={"Authorization": f"Bearer {token}"}
    )
    with urllib.request.urlopen(request, timeout=5.0) as reply:
        return dict(json.loads(reply.read()))


def shrink(png: Path, out: Path) -> int:
    """``png`` reduced to a 128-colour palette, written to ``out``; its size in bytes."""
    from PIL import Image

    with Image.open(png) as image:
        image.convert("RGB").quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(out, optimize=True)
    return out.stat().st_size


def dashboard_screenshot(url: str, token: str, shot: Path) -> None:
    """Open the dashboard, e-stop and clear once, and save a screenshot once 20 s are on screen."""
    from selenium import webdriver
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--hide-scrollbars"):
        options.add_argument(arg)
    options.add_argument(f"--window-size={WINDOW[0]},{WINDOW[1]}")
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(str(CHROMEDRIVER)))
    try:
        driver.get(url)
        wait = WebDriverWait(driver, 15.0, poll_frequency=0.05)

        def text(element_id: str) -> str:
            return str(driver.find_element(By.ID, element_id).text.strip())

        wait.until(
            lambda d: text("ticks").isdigit() and text("mode").lower() == "active", "the page is not live"
        )
        started_s = time.monotonic()
        wait_for(lambda: time.monotonic() - started_s >= ESTOP_AT_S, ESTOP_AT_S + 5, "the e-stop's time")
        if not post(url + "estop", token).get("ok"):
            raise Failed("POST /estop was not applied")
        wait.until(lambda d: text("mode").lower() == "estop", "the page did not show the e-stop")
        wait_for(
            lambda: time.monotonic() - started_s >= ESTOP_AT_S + ESTOP_FOR_S, ESTOP_FOR_S + 5, "the clear"
        )
        if not post(url + "clear", token).get("ok"):
            raise Failed("POST /clear was not applied")
        wait.until(lambda d: text("mode").lower() == "active", "the page did not show active again")
        wait_for(lambda: time.monotonic() - started_s >= RECORD_S - 4, RECORD_S, "the screenshot's time")
        if not driver.save_screenshot(str(shot)):
            raise Failed("Chromium wrote no screenshot")
    finally:
        driver.quit()


def make(out: Path) -> list[Path]:
    """Both pictures into ``out``; the files written."""
    for tool in (CHROMIUM, CHROMEDRIVER):
        if not tool.exists():
            raise Failed(f"{tool} is missing (apt install chromium chromium-driver)")
    out.mkdir(parents=True, exist_ok=True)
    python = sys.executable
    with tempfile.TemporaryDirectory(prefix="hil-screenshots-") as tmp:
        work = Path(tmp)
        zenoh_port = free_port()
        token = secrets.token_urlsafe(24)
        token_file = work / "token"
        token_file.touch(mode=0o600)
        token_file.write_text(token + "\n")
        config = rig_config(work, zenoh_port)
        mcap = work / "run.mcap"
        daemon_cmd = [
            python,
            "-m",
            "hil",
            "run",
            str(config),
            "--fresh",
            "--quiet",
            "--token-file",
            str(token_file),
        ]
        with started(daemon_cmd, work) as daemon:
            lines = Lines(daemon)
            url = lines.match(r"dashboard and API on (http://\S+/)", 30.0).group(1)
            record_cmd = [
                python, "-m", "hil.telemetry.record", "--connect", f"tcp/127.0.0.1:{zenoh_port}",
                "--out", str(mcap), "--duration", str(RECORD_S), "--progress", "0",
            ]  # fmt: skip
            with started(record_cmd, work) as recorder:
                dashboard_screenshot(url, token, work / "dashboard.png")
                try:
                    recorder.wait(RECORD_S + 20)
                except subprocess.TimeoutExpired as exc:
                    raise Failed("hil record did not stop at its --duration") from exc
                if recorder.returncode != 0:
                    raise Failed(f"hil record exited {recorder.returncode}")
        if not mcap.exists():
            raise Failed(f"hil record wrote no {mcap.name}")
        plots = work / "plots"
        plotted = subprocess.run(
            [python, "-m", "hil", "plot", str(mcap), "--out", str(plots)],
            cwd=work, capture_output=True, text=True, timeout=120, check=False,
            env={**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"},
        )  # fmt: skip
        figure = plots / "beam-sim-telemetry.png"
        if plotted.returncode != 0 or not figure.exists():
            raise Failed(f"hil plot exited {plotted.returncode}: {plotted.stderr.strip()}")
        written = []
        for source, name in ((work / "dashboard.png", "dashboard.png"), (figure, "plot.png")):
            size = shrink(source, out / name)
            if size > MAX_BYTES:
                raise Failed(f"{out / name} is {size} bytes (more than {MAX_BYTES})")
            written.append(out / name)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out", type=Path, default=ROOT / "docs" / "img", help="where the PNGs go (docs/img)"
    )
    args = parser.parse_args(argv)
    try:
        written = make(args.out)
    except Failed as exc:
        print(f"screenshots: {exc}", file=sys.stderr)
        return 1
    for path in written:
        print(f"{path} ({path.stat().st_size // 1000} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
