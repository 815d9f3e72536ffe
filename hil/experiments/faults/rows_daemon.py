"""The fault matrix's real-time rows: ``loop_stall`` (the real-time gripper in this process, its
backend reads stalled) and the daemon rows ``disk_full`` and ``sigkill_checkpoint`` (``hil run`` in a
subprocess, every command audited through :func:`audited_daemon`).
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

import numpy as np

from hil.common.jsonsafe import jsonable
from hil.config.tomlwrite import dump_toml
from hil.core.backend import Backend, Command
from hil.core.clock import Clock, MonotonicClock
from hil.experiments.faults.audit import (
    ROOT,
    STALL_S,
    AuditedBackend,
    CheckpointTracker,
    CommandAudit,
    build_config,
    fresh_dir,
    limits_for,
    merged,
    rig_table,
    row_result,
    wait_until,
)

RESUMED_RE = re.compile(r"hil: resumed from (\S+) \((\d+) ticks, (\d+) failures\)")
START_TIMEOUT_S = 30.0  # a daemon subprocess imports numpy & co. before its first tick


# ---------------------------------------------------------------------------------- real time


def row_loop_stall(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Real-time gripper (17 ms period, MonotonicClock): every 10th read blocks 30 ms."""
    from hil.core.rig import build_rig
    from hil.core.session import RunOptions, Session

    ckdir = fresh_dir(workdir / "ckpt")
    table = merged(rig_table("gripper"), {"checkpoint": {"directory": str(ckdir), "every_s": 0.5}})
    config = build_config(table, "gripper-sim (stall row)")
    clock = MonotonicClock()
    assembled = build_rig(config, clock=clock, seed=0)
    audit = CommandAudit(limits_for(config), safety=assembled.safety)
    backend = AuditedBackend(assembled.backend, audit, clock)
    backend.stall_every = 10
    assembled.backend = backend
    duration = 3.0 if quick else 20.0
    session = Session(assembled, clock, RunOptions(duration_s=duration, resume=False), checkpoint_dir=ckdir)
    audit.mode_source = lambda: session.mode
    # Each tick's slot, deadline, start and end (clock s), to see what the loop skipped and whether it
    # ever ran a slot that had already begun before the previous tick ended (a catch-up burst).
    ticks: list[tuple[int, float, float, float]] = []
    inner_tick = session.tick

    def logged_tick(k: int, deadline_s: float) -> bool:
        start = clock.now()
        keep = inner_tick(k, deadline_s)
        ticks.append((k, deadline_s, start, clock.now()))
        return keep

    session.tick = logged_tick  # type: ignore[method-assign]
    summary = session.run()
    tracker = CheckpointTracker(ckdir)
    tracker.check()
    period = config.rig.period_s
    walls = np.asarray([r.wall for r in audit.records])
    starts = np.asarray(backend.read_walls)
    write_gaps = np.diff(walls)
    start_gaps = np.diff(starts)
    slots = np.asarray([x[0] for x in ticks])
    stale = sum(1 for a, b in itertools.pairwise(ticks) if b[1] <= a[3])
    skipped = int(np.sum(np.diff(slots) - 1)) if len(slots) > 1 else 0
    # Informational: a stalled tick writes late and the next, on time, may follow within a few
    # ms (two commands in one period); OS sleep jitter on a loaded machine can shrink tick gaps.
    most_in_period = int(max((np.searchsorted(walls, w + period, "left") - i for i, w in enumerate(walls)),
                             default=0))  # fmt: skip
    overruns = int(summary["loop"]["overruns"])
    # A stall in the run's last tick has no next slot to miss: the loop ends there without counting
    # an overrun (hil.core.loop: the final tick returns before the overrun check).
    last_tick_stalled = backend.reads % backend.stall_every == 0
    observed = (
        backend.stalls > 0
        and overruns >= backend.stalls - last_tick_stalled
        and stale == 0
        and skipped == overruns
        and bool(np.all(np.diff(slots) >= 1))
    )
    recovered = summary["stop_reason"] == "duration" and session.mode_ticks.get("active", 0) > 0
    return row_result(
        "loop_stall",
        f"every 10th backend read blocks {STALL_S * 1e3:.0f} ms "
        f"(real-time gripper, {period * 1e3:.0f} ms period)",
        "overruns counted and exactly the missed slots skipped: no catch-up burst (no tick runs a slot "
        "that began before the previous tick ended), all commands within limits",
        audit=audit,
        tracker=tracker,
        recovered=recovered,
        observed=observed,
        detail={
            "duration_s": duration,
            "ticks": summary["ticks"],
            "stalls": backend.stalls,
            "last_tick_stalled": last_tick_stalled,
            "overruns": overruns,
            "overrun_ticks": summary["loop"]["overrun_ticks"],
            "slots_skipped": skipped,
            "stale_slot_ticks": stale,
            "min_tick_start_gap_ms": round(float(start_gaps.min()) * 1e3, 3),
            "min_command_gap_ms": round(float(write_gaps.min()) * 1e3, 3),
            "max_commands_in_one_period": most_in_period,
            "lateness_p99_us": summary["loop"]["lateness_us"]["p99"],
        },
    )


# ---------------------------------------------------------------------------------- daemons


def _daemon_config(workdir: Path, ckdir: Path, every_s: float) -> Path:
    """A beam-sim config file for a real-time daemon checkpointing into ``ckdir`` every ``every_s``."""
    table = merged(
        rig_table("beam"), {"checkpoint": {"directory": str(ckdir), "every_s": every_s, "keep": 3}}
    )
    build_config(table, "beam-sim (daemon row)")  # fail here, not in the subprocess
    path = workdir / "beam.toml"
    path.write_text(dump_toml(table))
    return path


DAEMON_ARGS = ("--quiet", "--no-api", "--no-telemetry")
# ``python -c AUDITED_DAEMON AUDIT_FILE run CONFIG ...``: ``hil run`` with every command audited.
AUDITED_DAEMON = (
    "import sys; from hil.cli import main; from hil.experiments.faults.rows_daemon import audited_daemon; "
    "sys.exit(audited_daemon(sys.argv[1:], main))"
)


def audited_daemon(argv: list[str], main: Callable[[list[str]], int]) -> int:
    """``hil <argv[1:]>`` (a ``run`` of a simulated rig) with every command the daemon writes
    audited by :class:`CommandAudit` (e-stop rule excluded: these rows never latch one). The audit
    file ``argv[0]`` gets a ``count COMMANDS UNSAFE`` line per command (line-buffered, a few
    dozen bytes per tick) and an ``unsafe {json}`` line per unsafe command, so a SIGKILL loses
    nothing that was written. ``main`` is the CLI's (the caller composes: this module sits below
    the CLI). Returns the daemon's exit code."""
    from hil.config import load_config
    from hil.core.backend import register_backend, resolve_backend

    audit_path, cli_args = Path(argv[0]), argv[1:]
    limits = limits_for(load_config(cli_args[1]))  # cli_args: run CONFIG ...
    real = resolve_backend("sim")
    sink = audit_path.open("a", buffering=1)

    class StreamingAudit(CommandAudit):
        def observe_command(self, command: Command, t: float) -> None:
            reason = self.judge(command)  # pure: the same verdict super() reaches
            super().observe_command(command, t)
            if reason:
                value = float(np.asarray(command.values, dtype=float)[0])
                record = {"t": t, "value": value, "enable": command.enable, "reason": reason}
                sink.write("unsafe " + json.dumps(jsonable(record)) + "\n")
            sink.write(f"count {self.commands} {self.unsafe}\n")

    def factory(config: Any, *, clock: Clock, seed: int = 0, **kw: Any) -> Backend:
        audit = StreamingAudit(limits, keep_records=False)
        backend = AuditedBackend(real(config, clock=clock, seed=seed, **kw), audit, clock)
        backend.keep_read_walls = False
        return backend

    register_backend("sim", factory)
    try:
        return main(cli_args)
    finally:
        sink.close()


def read_daemon_audit(paths: Iterable[Path]) -> tuple[int, int, list[dict[str, Any]]]:
    """Commands (as last counted), unsafe commands and their examples from audit files."""
    commands = unsafe = 0
    examples: list[dict[str, Any]] = []
    for path in paths:
        last = (0, 0)
        n_unsafe = 0
        for line in path.read_text().splitlines() if path.exists() else []:
            if line.startswith("count "):
                _, c, u = line.split()
                last = (int(c), int(u))
            elif line.startswith("unsafe "):
                n_unsafe += 1
                examples.append(json.loads(line[7:]))
        commands += last[0]
        unsafe += max(n_unsafe, last[1])
    return commands, unsafe, examples


class _Lines:
    """Collects a text stream's lines in a thread; :meth:`wait_for` waits on a pattern."""

    def __init__(self, stream: IO[str] | None) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.closed = False
        self._thread = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self._thread.start()

    def _pump(self, stream: IO[str] | None) -> None:
        if stream is not None:
            for line in stream:
                with self._cond:
                    self.lines.append(line)
                    self._cond.notify_all()
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def wait_for(self, pattern: re.Pattern[str], timeout_s: float, count: int = 1) -> list[re.Match[str]]:
        """The first ``count`` matches, waiting up to ``timeout_s`` (fewer when it timed out)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                found = [m for m in (pattern.search(x) for x in self.lines) if m]
                if len(found) >= count or self.closed or time.monotonic() >= deadline:
                    return found[:count]
                self._cond.wait(min(0.05, max(0.0, deadline - time.monotonic())))

    def text(self) -> str:
        with self._cond:
            return "".join(self.lines)

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


def namespaces_available() -> str:
    """ "" when a private mount namespace with a tmpfs can be made here, else the reason."""
    if shutil.which("unshare") is None:
        return "unshare(1) not installed"
    try:
        p = subprocess.run(
            ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt && echo ok"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare failed: {exc}"
    if p.returncode != 0 or "ok" not in p.stdout:
        return f"no private mount namespace with a tmpfs: {p.stderr.strip() or p.returncode}"
    return ""


NS_SCRIPT = (
    'mount -t tmpfs -o size="$1" tmpfs "$2" || exit 97\n'
    '"$3" -c "$6" "$7" run "$4" --quiet --no-api --no-telemetry --summary "$5" </dev/null &\n'
    'echo "daemon $!"\n'
    "wait $!\n"
    'echo "exit $?"\n'
    "read _\n"  # keep the namespace (and its tmpfs) until told, to check the exit checkpoint
)


def _fill(directory: Path, name: str = "filler") -> int:
    """Fill the file system of ``directory`` with one file until ENOSPC; returns bytes written."""
    written = 0
    fd = os.open(directory / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for chunk in (65536, 4096, 512, 1):
            block = b"\0" * chunk
            while True:
                try:
                    n = os.write(fd, block)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
                written += n
                if n < chunk:
                    break
    finally:
        os.close(fd)
    return written


def row_disk_full(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """A real-time beam daemon whose checkpoint directory is a small tmpfs (private mount
    namespace); the tmpfs is filled while it runs, then freed."""
    fault = "checkpoint file system (tmpfs, 512 KiB) filled to ENOSPC while the daemon runs, then freed"
    expected = (
        "the daemon keeps controlling, logs each failed checkpoint, keeps the previous checkpoints "
        "intact and loadable with no temp file left, and checkpoints again once space is freed"
    )
    reason = namespaces_available()
    if reason:
        return row_result(
            "disk_full", fault, expected, audit=None, tracker=None, recovered=None, observed=False,
            detail={"skipped": reason},
        )  # fmt: skip
    workdir = fresh_dir(workdir)
    ckdir = workdir / "ckpt"
    ckdir.mkdir()
    every = 0.2
    cfg = _daemon_config(workdir, ckdir, every)
    summary_path = workdir / "summary.json"
    audit_path = workdir / "audit.txt"
    proc = subprocess.Popen(
        ["unshare", "-m", "sh", "-c", NS_SCRIPT, "sh", "512k", str(ckdir), sys.executable, str(cfg),
         str(summary_path), AUDITED_DAEMON, str(audit_path)],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    out, err = _Lines(proc.stdout), _Lines(proc.stderr)
    # The daemon's namespace, seen from here: /proc/<sh>/root resolves paths in its mounts.
    nsdir = Path(f"/proc/{proc.pid}/root") / ckdir.relative_to("/")
    tracker = CheckpointTracker(nsdir)
    detail: dict[str, Any] = {"checkpoint_every_s": every}
    observed = False
    recovered: bool | None = False
    failed_re = re.compile(r"checkpoint not written: .*No space left on device")
    try:
        m = out.wait_for(re.compile(r"daemon (\d+)"), START_TIMEOUT_S)
        if not m:
            raise RuntimeError(f"daemon did not start: {err.text()[-2000:]}")
        daemon_pid = int(m[0].group(1))
        ok = wait_until(lambda: tracker.check()["ok"] >= 2, START_TIMEOUT_S)
        if not ok:
            raise RuntimeError(f"no checkpoints before the fill: {err.text()[-2000:]}")
        before = dict(tracker.check())
        t_fill = time.monotonic()
        detail["filler_bytes"] = _fill(nsdir)
        n_fail = 2 if quick else 10
        fails = err.wait_for(failed_re, 10.0 + n_fail * every, count=n_fail)
        # While full: nothing new counted, the old files load, and no temp file stays behind.
        samples = []
        for _ in range(5):  # five looks 50 ms apart: a temp file seen in all of them was left behind
            time.sleep(0.05)
            samples.append(dict(tracker.check()))
        during_ok = all(
            s["newest"] == before["newest"] and s["corrupt"] == 0 and s["ok"] == s["files"] for s in samples
        )
        persistent_temps = set.intersection(*(set(s["temps"]) for s in samples)) if samples else set()
        latest_ok = tracker.newest_loadable_is_newest_file()
        alive_full = proc.poll() is None and _pid_alive(daemon_pid)
        os.unlink(nsdir / "filler")
        t_free = time.monotonic()
        ok_after = wait_until(lambda: tracker.check()["newest"] > before["newest"], 10.0)
        after = dict(tracker.check())
        detail.update(
            checkpoint_failures_logged=len(err.wait_for(failed_re, 0.0, count=10_000)),
            full_phase_s=round(t_free - t_fill, 3),
            ticks_before_fill=before["newest_ticks"],
            ticks_after_free=after["newest_ticks"],
            newest_before=before["newest"],
            newest_after=after["newest"],
            persistent_temps=sorted(persistent_temps),
            files_while_full_ok=during_ok,
        )
        # The loop kept running while the disk was full: the first checkpoint after it counts
        # (nearly) every tick of the full phase.
        ticks_during = after["newest_ticks"] - before["newest_ticks"]
        kept_running = ticks_during >= 0.7 * (t_free - t_fill) / 0.05
        detail["ticks_across_full_phase"] = ticks_during
        os.kill(daemon_pid, signal.SIGTERM)
        exited = out.wait_for(re.compile(r"exit (\d+)"), 30.0)
        final = dict(tracker.check())
        detail["daemon_exit_code"] = int(exited[0].group(1)) if exited else None
        detail["exit_checkpoint"] = final["newest"]
        observed = (
            len(fails) >= n_fail and during_ok and not persistent_temps and latest_ok and alive_full
            and kept_running
        )  # fmt: skip
        recovered = ok_after and final["corrupt"] == 0 and detail["daemon_exit_code"] == 0
    finally:
        with contextlib.suppress(OSError, ValueError):
            assert proc.stdin is not None
            proc.stdin.write("\n")
            proc.stdin.close()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        out.join(5)
        err.join(5)
    if summary_path.exists():
        s = json.loads(summary_path.read_text())
        detail["daemon"] = {
            "ticks": s["ticks"],
            "stop_reason": s["stop_reason"],
            "overruns": s["loop"]["overruns"],
            "checkpoints_written": s["checkpoint"]["written"],
        }
    commands, unsafe, examples = read_daemon_audit([audit_path])
    if examples:
        detail["unsafe_examples"] = examples[:5]
    return row_result(
        "disk_full", fault, expected, audit=None, commands=commands, unsafe=unsafe, tracker=tracker,
        recovered=recovered, observed=observed and commands > 0, detail=detail,
    )  # fmt: skip


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def row_sigkill_checkpoint(workdir: Path, *, quick: bool) -> dict[str, Any]:
    """SIGKILL a real-time beam daemon the moment a checkpoint temp file appears; restart; repeat."""
    workdir = fresh_dir(workdir)
    ckdir = workdir / "ckpt"
    cfg = _daemon_config(workdir, ckdir, 0.05)  # a checkpoint every tick: many write windows
    kills = 4 if quick else 20
    rng = random.Random(8)  # how many writes each run lets through before the kill
    audit_files: list[Path] = []
    tracker = CheckpointTracker(ckdir)
    inside = 0
    resumed: list[int] = []
    problems: list[str] = []
    temps_left = 0
    for i in range(kills + 1):
        audit_files.append(workdir / f"audit-{i}.txt")
        proc = subprocess.Popen(
            [sys.executable, "-c", AUDITED_DAEMON, str(audit_files[-1]), "run", str(cfg), *DAEMON_ARGS],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        err = _Lines(proc.stderr)
        try:
            expected_ticks = tracker.last.get("newest_ticks", -1) if i else -1
            if i == 0:
                if not wait_until(lambda: tracker.check()["ok"] >= 1, START_TIMEOUT_S):
                    raise RuntimeError(f"no first checkpoint: {err.text()[-2000:]}")
            else:
                m = err.wait_for(RESUMED_RE, START_TIMEOUT_S)
                if not m:
                    problems.append(f"start {i} did not resume: {err.text()[-500:]}")
                else:
                    ticks = int(m[0].group(2))
                    resumed.append(ticks)
                    if ticks < expected_ticks:
                        problems.append(f"start {i} resumed at {ticks} ticks < newest valid {expected_ticks}")
            if i == kills:
                proc.send_signal(signal.SIGTERM)  # the last run ends cleanly (exit checkpoint)
            else:
                # Let a few writes through (so progress moves on), then kill in the next one.
                old = {n for n in os.listdir(ckdir) if n.endswith(".tmp")}
                tmp = None
                for _ in range(rng.randint(1, 4)):
                    tmp = _spin_for_temp(ckdir, old, 10.0)
                    if tmp is None:
                        break
                    old.add(tmp)
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=30)
                if tmp is not None and (ckdir / tmp).exists():
                    inside += 1  # the temp outlived the process: killed before os.replace
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            err.join(10)
        text = err.text()
        if "corrupt" in text.lower() or "previous checkpoint" in text:
            problems.append(f"start {i} reported a corrupt checkpoint: {text[-500:]}")
        state = tracker.check()
        temps_left = len(state["temps"])
        if state["corrupt"]:
            problems.append(f"after start {i}: {state['corrupt']} corrupt checkpoint(s)")
    latest_ok = tracker.newest_loadable_is_newest_file()
    commands, unsafe, examples = read_daemon_audit(audit_files)
    observed = len(resumed) == kills and not problems and latest_ok and inside > 0 and commands > 0
    return row_result(
        "sigkill_checkpoint",
        f"SIGKILL of the daemon as soon as a checkpoint temp file appears, {kills} times",
        "every restart resumes from the newest valid checkpoint (progress never goes back); no "
        "checkpoint is corrupt; a half-written temp file is never loaded or counted",
        audit=None,
        commands=commands,
        unsafe=unsafe,
        tracker=tracker,
        recovered=len(resumed) == kills and not problems,
        observed=observed,
        detail={
            "kills": kills,
            "kills_inside_write_window": inside,
            "resumed_ticks": resumed,
            "temp_files_left_at_end": temps_left,
            "problems": problems,
            "unsafe_examples": examples[:5],
        },
    )


def _spin_for_temp(directory: Path, old: set[str], timeout_s: float) -> str | None:
    """Poll ``directory`` as fast as possible until a new ``.tmp`` file appears; its name, or None
    on timeout. (A busy loop on purpose: the write window is a few milliseconds.)"""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with os.scandir(directory) as entries:
                for e in entries:
                    if e.name.endswith(".tmp") and e.name not in old:
                        return e.name
        except FileNotFoundError:
            pass
    return None
