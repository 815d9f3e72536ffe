"""The ``hil`` command line: config errors, lockstep runs, SIGTERM and resume in real time."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.config import load_config
from hil.core.checkpoint import CheckpointStore
from hil.core.clock import MonotonicClock
from hil.core.rig import build_rig
from hil.core.session import RunOptions, Session

ROOT = Path(__file__).resolve().parents[2]
BEAM_SIM = ROOT / "deploy" / "beam-sim.toml"


def write_config(tmp_path: Path, extra: str = "", name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(
        f'[rig]\nid = "cli-test"\n\n[checkpoint]\ndirectory = "{tmp_path / "ckpt"}"\nevery_s = 0.5\n' + extra
    )
    return path


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[rig]\nid = 'x'\nperiod_s = 'fast'\n", "rig.period_s"),
        ("[rig]\nid = 'x'\n[learner]\nalpah = 1.0\n", "learner.alpah"),
        ("[rig]\nid = 'x'\n[learner]\nkind = 'srv-boxes'\ngamma = 1.5\n", "learner.gamma"),
        ("[rig]\nid = 'x'\n[backend.noise]\nposition_sigma_m = -1\n", "backend.noise.position_sigma_m"),
        ("[rig]\nperiod_s = 0.05\n", "rig.id"),
        ("[rig\nid = 'x'\n", ""),
    ],
)
def test_bad_config_is_one_line_naming_file_and_key_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["run", str(path), "--lockstep", "--ticks", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(path) in err
    assert key in err


def test_missing_config_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(tmp_path / "nope.toml"), "--lockstep", "--ticks", "5"]) == 2
    assert "nope.toml" in capsys.readouterr().err


def test_lockstep_run_writes_summary(tmp_path: Path) -> None:
    cfg = write_config(tmp_path)
    out = tmp_path / "out.json"
    rc = main(
        ["run", str(cfg), "--lockstep", "--seed", "1", "--ticks", "2000", "--quiet", "--summary", str(out)]
    )
    assert rc == 0
    s = json.loads(out.read_text())
    assert s["ticks"] == 2000 and s["seed"] == 1 and s["mode"] == "lockstep"
    assert s["checkpoint"]["last"] is not None
    assert Path(s["checkpoint"]["last"]).parent == tmp_path / "ckpt" / "lockstep-seed1"
    # A second lockstep run with the same seed starts fresh (reproducible) unless --resume.
    out2 = tmp_path / "out2.json"
    assert (
        main(
            [
                "run",
                str(cfg),
                "--lockstep",
                "--seed",
                "1",
                "--ticks",
                "2000",
                "--quiet",
                "--summary",
                str(out2),
            ]
        )
        == 0
    )
    s2 = json.loads(out2.read_text())
    assert s2["failures"] == s["failures"] and s2["checkpoint"]["resumed_from"] is None
    out3 = tmp_path / "out3.json"
    assert (
        main(
            [
                "run",
                str(cfg),
                "--lockstep",
                "--seed",
                "1",
                "--ticks",
                "10",
                "--resume",
                "--quiet",
                "--summary",
                str(out3),
            ]
        )
        == 0
    )
    assert json.loads(out3.read_text())["totals"]["ticks"] == 2010


def test_progress_off_a_terminal_is_plain_lines_with_the_mode_and_the_rate_of_the_last_seconds(
    tmp_path: Path,
) -> None:
    """stderr to a pipe: plain lines (no carriage returns), each with the control mode and a rate
    over the last few seconds: about 20 ticks/s on the 20 Hz beam from the first line on (a rate
    averaged since start-up said thousands)."""
    cfg = write_config(tmp_path, "\n[api]\nenabled = false\n\n[telemetry]\nenabled = false\n")
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "run", str(cfg), "--duration", "2", "--progress-every", "0.5"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60.0,
        # The fast core, as a user runs it: its kernels load when the rig is built, not in the first
        # tick (a first tick that compiled would show as ~2 ticks/s on the first line).
        env={**os.environ, "HIL_CORE": "fast"},
    )
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.endswith(" ticks/s")]
    assert len(lines) >= 3, proc.stderr  # at 0.5, 1 and 1.5 s (and the last one at the end)
    assert lines[0].split()[0] == "learning", lines
    for line in lines:
        assert 10.0 <= float(line.split()[-2]) <= 30.0, lines
    # The last line is the run's end: its tick count is the one the run stops with (40 at 50 ms
    # over 2 s, fewer where this shared machine stalled the loop past whole slots).
    done = re.search(r"after (\d+) ticks", proc.stderr)
    assert done is not None and lines[-1].split()[1] == done.group(1), (lines, proc.stderr)
    assert 30 <= int(done.group(1)) <= 40, proc.stderr


def test_fresh_archives_previous_checkpoints(tmp_path: Path) -> None:
    cfg = write_config(tmp_path)
    assert main(["run", str(cfg), "--lockstep", "--ticks", "50", "--quiet"]) == 0
    assert main(["run", str(cfg), "--lockstep", "--ticks", "50", "--quiet", "--fresh"]) == 0
    archived = list((tmp_path / "ckpt" / "lockstep-seed0" / "archive-1").glob("*.ckpt"))
    assert archived, "--fresh must keep what was learned, out of the way"


def _wait_for(predicate, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def test_sigterm_then_restart_resumes_saved_learner(tmp_path: Path) -> None:
    """Real time: SIGTERM stops cleanly (exit 0, summary, final checkpoint); a restart resumes it."""
    # Any free API port and no Zenoh listener: a taken port would stop the daemon (fail closed).
    cfg = write_config(tmp_path, "\n[api]\nport = 0\n\n[telemetry]\nenabled = false\n")
    ckpt_dir = tmp_path / "ckpt"
    summary = tmp_path / "summary.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "run", str(cfg), "--quiet", "--summary", str(summary)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # The first periodic checkpoint (every 0.5 s of loop time) proves the loop is running.
        _wait_for(
            lambda: bool(list(ckpt_dir.glob("*.ckpt"))) or proc.poll() is not None, 30.0, "a checkpoint"
        )
        assert proc.poll() is None, proc.communicate()
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10.0)
        stopped_in = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert stopped_in < 1.0 + 0.5  # one second, plus process teardown on a loaded CI machine
    s = json.loads(summary.read_text())
    assert s["stop_reason"] == "signal" and s["mode"] == "realtime" and s["ticks"] > 0
    final = CheckpointStore(ckpt_dir).load_latest()
    assert final is not None
    payload, info = final
    assert s["checkpoint"]["last"] == str(info.path)
    assert payload["progress"]["ticks"] == s["ticks"]

    # Restart (in-process, real time): the learner is exactly what was saved at SIGTERM.
    config = load_config(cfg)
    clock = MonotonicClock()
    session = Session(
        build_rig(config, clock=clock, seed=0), clock, RunOptions(max_ticks=1), checkpoint_dir=ckpt_dir
    )
    assert session.resume()
    restored = session.rig.learner.state_dict()
    for name, array in payload["learner"]["arrays"].items():
        np.testing.assert_array_equal(restored["arrays"][name], array)
    assert session.progress.ticks == s["ticks"]
    assert session.checkpoint_info["resumed_from"] == str(info.path)


def test_missing_hybrid_dataset_is_a_one_line_config_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "hybrid.toml"
    cfg.write_text('[rig]\nid = "h"\nkind = "gripper"\n[learner]\nkind = "hybrid"\ndataset = "nowhere.npz"\n')
    assert main(["run", str(cfg), "--lockstep", "--ticks", "5", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(cfg) in err and "learner" in err and "hil teach" in err


def refused_start(cfg: Path, *options: str) -> str:
    """``hil run cfg`` in a subprocess that must stop at start with exit 2 and one stderr line."""
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", str(cfg), "--quiet", "--duration", "5", *options],
        cwd=cfg.parent,
        capture_output=True,
        text=True,
        timeout=60.0,
    )
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_a_taken_api_port_stops_the_daemon_with_one_line_exit_2(tmp_path: Path) -> None:
    """Fail closed: a squatter on the API port would answer e-stops; the daemon must not run on."""
    import socket

    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        port = squatter.getsockname()[1]
        cfg = write_config(tmp_path, f"\n[api]\nenabled = true\nhost = '127.0.0.1'\nport = {port}\n"
                           "\n[telemetry]\nenabled = false\n")  # fmt: skip
        line = refused_start(cfg)
    assert "api.port" in line and str(port) in line, line
    assert "Address already in use" in line and "Errno" not in line, line  # the reason, plainly
    assert "[api] port" in line, line  # what a second daemon on this host changes
    assert not list((tmp_path / "ckpt").glob("*.ckpt"))  # the loop never ran


def test_a_summary_that_cannot_be_written_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # the lockstep run's checkpoints land here
    blocker = tmp_path / "file"
    blocker.write_text("x\n")
    code = main(["run", str(BEAM_SIM), "--lockstep", "--ticks", "20", "--quiet",
                 "--summary", str(blocker / "summary.json")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1
    assert [line for line in err.splitlines() if "summary not written" in line]
    assert "Traceback" not in err


def test_a_taken_zenoh_listen_endpoint_stops_the_daemon_with_one_line_exit_2(tmp_path: Path) -> None:
    import socket

    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        port = squatter.getsockname()[1]
        cfg = write_config(tmp_path, f'\n[telemetry]\nenabled = true\nmode = "peer"\n'
                           f'listen = ["tcp/127.0.0.1:{port}"]\n')  # fmt: skip
        line = refused_start(cfg, "--no-api")
    assert "telemetry.listen" in line and str(port) in line, line
    assert "[telemetry] listen" in line, line


def test_listen_problem_names_bad_endpoints() -> None:
    from hil.telemetry.zenoh_tools import listen_problem

    assert listen_problem("tcp/127.0.0.1:0") is None
    assert "not proto/host:port" in (listen_problem("tcp/127.0.0.1") or "")
    assert "cannot" in (listen_problem("tcp/203.0.113.7:7447") or "")  # not this host's address
    assert listen_problem("unixsock-stream/var/run/x") is None  # not checked here


def test_an_api_host_that_cannot_be_bound_stops_the_daemon_with_one_line_exit_2(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, "\n[api]\nenabled = true\nhost = '203.0.113.7'\nport = 0\n"
                       "\n[telemetry]\nenabled = false\n")  # fmt: skip
    line = refused_start(cfg)
    assert "api.port" in line and "203.0.113.7" in line, line


def test_plain_hil_prints_help_and_version_works(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    assert "usage: hil" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.startswith("hil ")
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "--version"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and proc.stdout.startswith("hil "), proc.stderr


def test_help_imports_no_library_of_a_subcommand() -> None:
    """hil --help stays quick (~0.1 s): filterpy (and scipy, about a second), numpy, Zenoh, rich and
    matplotlib load only when a sub-command that uses them runs; its own help loads its module."""
    heavy = ("filterpy", "numpy", "zenoh", "rich", "matplotlib", "hil.telemetry.monitor", "hil.experiments")
    code = (
        "import sys, hil.cli; hil.cli.build_parser().format_help(); "
        f"print([m for m in {heavy!r} if m in sys.modules])"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "[]", proc.stdout + proc.stderr
    code = (
        "import contextlib, io, sys, hil.cli\n"
        "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()) as out:\n"
        "    hil.cli.main(['monitor', '--help'])\n"
        "print('hil.telemetry.monitor' in sys.modules, '--connect' in out.getvalue())"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "True True", proc.stdout + proc.stderr


def test_hil_rules_reads_a_teach_rule_base_says_how_to_make_one_and_survives_a_closed_pipe(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.config import GARICConfig

    f = GARICConfig().fuzzy
    n_rules = len(f.slip_centres_mm_s) * len(f.force_centres_mN)
    w = np.zeros((n_rules, len(f.output_centres_V)))
    w[:, -1] = 1.0  # every rule: VVL
    np.savez(tmp_path / "rules.npz", w=w)
    assert main(["rules", str(tmp_path / "rules.npz")]) == 0
    out = capsys.readouterr().out
    assert "R1: if slip is Z and force is Z then voltage is VVL (1.00)" in out
    assert main(["rules", str(tmp_path / "none")]) == 1
    assert "hil teach CONFIG --out DIR" in capsys.readouterr().err
    # `hil rules ... | head -1`: the reader goes away after one line; no traceback, exit 0.
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "rules", str(tmp_path / "rules.npz")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stdout.readline().startswith(b"# ")
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and b"Traceback" not in err, err


def test_print_rules_ends_quietly_when_the_reader_has_gone(monkeypatch: pytest.MonkeyPatch) -> None:
    from hil.cli.rules import _print_rules
    from hil.config import GARICConfig
    from learners.fuzzy import NeurofuzzyNetwork

    f = GARICConfig().fuzzy
    net = NeurofuzzyNetwork(f.slip_centres_mm_s, f.force_centres_mN, f.output_centres_V)
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader (head) is gone before anything is written
    stream = open(write_end, "w", buffering=1)  # noqa: SIM115 - stands in for sys.stdout
    monkeypatch.setattr(sys, "stdout", stream)
    try:
        assert _print_rules(net, Path("x.npz"), "test", 0.05) == 0  # no BrokenPipeError escapes
    finally:
        monkeypatch.undo()
        with contextlib.suppress(OSError):
            stream.close()


def test_hil_kernels_compiles_every_kernel_and_never_fails_without_numba(tmp_path: Path) -> None:
    """make's install step: one line per kernel, exit 0; where numba cannot import (here: a numba
    that raises ImportError shadows the real one) it says so in one line and still exits 0."""
    from hil.core import numerics
    from learners import jit

    proc = subprocess.run(
        [sys.executable, "-m", "hil", "kernels"], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    count = sum(len(list(jit.kernels_of(__import__(m, fromlist=["_"])))) for m in numerics.KERNEL_MODULES)
    assert len(lines) == count + 1 and lines[-1].startswith(f"hil kernels: {count} kernels compiled")
    (tmp_path / "numba").mkdir()
    (tmp_path / "numba" / "__init__.py").write_text("raise ImportError('no numba here')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "kernels"], capture_output=True, text=True, timeout=120, env=env
    )
    assert proc.returncode == 0 and proc.stdout == ""
    assert proc.stderr == (
        "hil kernels: nothing compiled: numba is not installed (the kernels run interpreted)\n"
    )
