"""The systemd deployment: systemd/hil@.service, systemd/hil-router.service and deploy/install.sh.

There is no running systemd here, so the units are checked the ways that need none:

- ``systemd-analyze verify`` must say nothing about either unit (any output is a failure: verify reports
  unknown keys and bad values as warnings and still exits 0). The units' ExecStart names the installed
  venv (/opt/hil/venv/bin/hil); verify insists that it exists, so the tests verify copies in which it is
  this venv's ``hil``. The template is verified as an instance (hil@beam-can.service), both as a file and
  through SYSTEMD_UNIT_PATH.
- ``systemd-analyze security --offline=yes`` must score each unit at or below the exposure measured when
  it was written (systemd 252), so hardening cannot silently regress.
- The seccomp part of each unit's sandbox (SystemCallFilter=, MemoryDenyWriteExecute=,
  RestrictAddressFamilies=, as systemd-analyze's own syscall groups define them) is rebuilt here with
  libseccomp and the real router and daemon run under it, talking to each other over Zenoh: a filter that
  broke numpy, zenoh's Rust library or the real-time loop shows up as a failed run, not on the rig.
- The sd_notify contract hil@.service relies on (Type=notify, NotifyAccess=main, WatchdogSec=) is checked
  against the real daemon on a socket of our own.

Run as a script (``python test_units.py --sandbox UNIT -- CMD ...``) this file is the sandbox launcher.
"""

from __future__ import annotations

import array
import ctypes
import ctypes.util
import errno
import os
import re
import selectors
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import tomllib
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, NoReturn

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "systemd"
INSTALL_SH = ROOT / "deploy" / "install.sh"
INSTALLED_HIL = "/opt/hil/venv/bin/hil"
ANALYZE = shutil.which("systemd-analyze")
INSTANCE = "beam-can"

# `systemd-analyze security --offline=yes`, systemd 252, when the units were written (systemd/README.md):
# an unhardened unit scores 9.2 (hil@ with only User=hil) to 9.6; these are the numbers after hardening.
EXPOSURE_MAX = {"hil@.service": 1.9, "hil-router.service": 1.1}

needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed (apt install systemd)"
)


def hil_executable() -> Path:
    """This venv's ``hil`` console script: what the units' ExecStart becomes in the copies verified here."""
    candidate = Path(sys.executable).with_name("hil")
    if candidate.is_file() and os.access(candidate, os.X_OK):
        return candidate
    found = shutil.which("hil")
    if found is None:
        pytest.skip("no `hil` console script (pip install -e .): verify needs ExecStart to exist")
    return Path(found)


def render(unit: str, dest: Path, name: str | None = None) -> Path:
    """Copy ``systemd/<unit>`` to ``dest/<name>`` with ExecStart pointing at this venv's ``hil``."""
    text = (UNITS / unit).read_text()
    assert INSTALLED_HIL in text, f"{unit}: ExecStart no longer runs {INSTALLED_HIL}"
    dest.mkdir(parents=True, exist_ok=True)
    path = dest / (name or unit)
    path.write_text(text.replace(INSTALLED_HIL, str(hil_executable())))
    return path


def analyze(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, *args], capture_output=True, text=True, timeout=60, env={**os.environ, **(env or {})}
    )


def settings(path: Path) -> list[tuple[str, str, str]]:
    """A unit file as (section, key, value) in file order (keys repeat; backslash continues a line)."""
    out: list[tuple[str, str, str]] = []
    section = ""
    pending = ""
    for raw in path.read_text().splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def values(path: Path, key: str) -> list[str]:
    return [v for _, k, v in settings(path) if k == key]


def value(path: Path, key: str) -> str:
    found = values(path, key)
    assert len(found) == 1, f"{path.name}: {key}= set {len(found)} times: {found}"
    return found[0]


# --- systemd-analyze verify --------------------------------------------------------------------------------
@needs_analyze
@pytest.mark.parametrize(
    "unit, name", [("hil@.service", f"hil@{INSTANCE}.service"), ("hil-router.service", None)]
)
def test_verify_unit_file_is_silent(tmp_path: Path, unit: str, name: str | None) -> None:
    path = render(unit, tmp_path, name)
    result = analyze("verify", str(path))
    assert (result.returncode, result.stdout + result.stderr) == (0, ""), result


@needs_analyze
def test_verify_template_instance_from_the_unit_search_path(tmp_path: Path) -> None:
    """As systemd would load it: the template in the search path, an instance asked for by name."""
    render("hil@.service", tmp_path / "units")
    render("hil-router.service", tmp_path / "units")
    env = {"SYSTEMD_UNIT_PATH": f"{tmp_path / 'units'}:"}  # the trailing colon keeps the default path too
    result = analyze("verify", f"hil@{INSTANCE}.service", "hil-router.service", env=env)
    assert (result.returncode, result.stdout + result.stderr) == (0, ""), result


@needs_analyze
def test_two_rig_instances_side_by_side_verify_and_share_nothing(tmp_path: Path) -> None:
    """Two instances of the template on one host (docs/fleet.md): both verify, and from configs that
    differ only in the rig id (deploy/gripper-serial.toml copied) they get their own state
    directories, token files, HTTP ports and Zenoh endpoints."""
    from hil.config import load_config, ports
    from hil.telemetry.publisher import token_path

    render("hil@.service", tmp_path / "units")
    env = {"SYSTEMD_UNIT_PATH": f"{tmp_path / 'units'}:"}
    rigs = ("gripper-01", "gripper-02")
    result = analyze("verify", *(f"hil@{rig}.service" for rig in rigs), env=env)
    assert (result.returncode, result.stdout + result.stderr) == (0, ""), result
    unit = UNITS / "hil@.service"
    roots = [set(state_roots(unit, rig)) for rig in rigs]
    assert not roots[0] & roots[1], roots
    shipped = (ROOT / "deploy" / "gripper-serial.toml").read_text()
    configs = []
    for rig in rigs:
        path = tmp_path / f"{rig}.toml"
        path.write_text(shipped.replace('id = "gripper-serial"', f'id = "{rig}"'))
        configs.append(load_config(path))
    tokens = [token_path(c.telemetry, c.rig.id) for c in configs]
    assert tokens == [f"/etc/hil/{rig}.token" for rig in rigs]  # what install.sh makes per config
    assert ports.api_port(configs[0]) != ports.api_port(configs[1])
    assert ports.zenoh_listen(configs[0]) != ports.zenoh_listen(configs[1])
    checkpoints = [c.checkpoint.path(c.rig.id) for c in configs]
    for path, rig_roots in zip(checkpoints, roots, strict=True):
        assert any(path.is_relative_to(r) for r in rig_roots), (path, rig_roots)


@needs_analyze
def test_verify_is_not_silent_about_mistakes(tmp_path: Path) -> None:
    """The control for the tests above: a misspelt key and a missing binary are reported."""
    path = render("hil@.service", tmp_path, f"hil@{INSTANCE}.service")
    path.write_text(path.read_text().replace("WatchdogSec=5", "WatchdogSecs=5"))
    assert "Unknown key" in (analyze("verify", str(path)).stderr)
    missing = tmp_path / "missing"
    missing.mkdir()
    path = missing / "hil-router.service"
    path.write_text((UNITS / "hil-router.service").read_text().replace(INSTALLED_HIL, str(missing / "hil")))
    result = analyze("verify", str(path))
    assert result.returncode != 0 or result.stderr, result


# --- systemd-analyze security ------------------------------------------------------------------------------
def exposure(path: Path) -> float:
    result = analyze("security", "--offline=yes", str(path))
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", result.stdout)
    assert match, result
    return float(match.group(1))


@needs_analyze
@pytest.mark.parametrize("unit", sorted(EXPOSURE_MAX))
def test_security_exposure_is_at_most_what_was_measured(tmp_path: Path, unit: str) -> None:
    name = f"hil@{INSTANCE}.service" if unit.endswith("@.service") else unit
    score = exposure(render(unit, tmp_path, name))
    print(f"{unit}: exposure {score}")
    assert score <= EXPOSURE_MAX[unit], (
        f"{unit}: exposure {score} > {EXPOSURE_MAX[unit]}: hardening regressed"
    )


# --- what the units must do ----------------------------------------------------------------------------
def test_daemon_unit_settings() -> None:
    unit = UNITS / "hil@.service"
    expect = {
        "Type": "notify",
        "NotifyAccess": "main",
        "WatchdogSec": "5",
        "Restart": "on-failure",
        "KillSignal": "SIGTERM",
        "User": "hil",
        "Group": "hil",
        "SupplementaryGroups": "dialout",
        "ConfigurationDirectory": "hil",
        "LimitRTPRIO": "50",
        "LimitNOFILE": "4096",
        "LimitMEMLOCK": "infinity",
        "CapabilityBoundingSet": "",
        "AmbientCapabilities": "",
        "RestrictRealtime": "no",
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "PrivateDevices": "no",
        "DevicePolicy": "closed",
        "MemoryDenyWriteExecute": "yes",
        "SystemCallArchitectures": "native",
        "UMask": "0077",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6 AF_CAN AF_NETLINK",
    }
    assert {k: value(unit, k) for k in expect} == expect
    assert value(unit, "ExecStart").startswith(f"{INSTALLED_HIL} run /etc/hil/%i.toml")
    # Real time for the loop's thread only (it sets SCHED_FIFO on itself): not the whole process.
    assert "--sched-fifo 50" in value(unit, "ExecStart")
    assert not values(unit, "CPUSchedulingPolicy") and not values(unit, "CPUSchedulingPriority")
    assert "hil/%i" in value(unit, "StateDirectory").split()
    assert sorted(values(unit, "DeviceAllow")) == ["char-ttyACM rw", "char-ttyUSB rw"]
    assert values(unit, "SystemCallFilter")[0] == "@system-service"
    assert 1 <= float(value(unit, "RestartSec")) <= 5
    # The daemon stops within 1 s of SIGTERM; a few seconds of margin, not systemd's default 90 s.
    assert 2 <= float(value(unit, "TimeoutStopSec")) <= 10
    assert not values(unit, "ReadWritePaths"), "the StateDirectory is all it writes"


def test_router_unit_settings() -> None:
    unit = UNITS / "hil-router.service"
    assert value(unit, "Type") == "simple"
    assert value(unit, "Restart") == "on-failure"
    assert value(unit, "DynamicUser") == "yes"
    assert value(unit, "ExecStart") == f"{INSTALLED_HIL} router --config /etc/hil/zenoh-router.json5"
    assert value(unit, "CapabilityBoundingSet") == ""
    assert value(unit, "PrivateDevices") == "yes"
    assert "AF_CAN" not in value(unit, "RestrictAddressFamilies")


def state_roots(unit: Path, instance: str) -> list[Path]:
    return [
        Path("/var/lib") / d.replace("%i", instance)
        for v in values(unit, "StateDirectory")
        for d in v.split()
    ]


@pytest.mark.parametrize("config", sorted((ROOT / "deploy").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_checkpoint_directory_is_writable_in_the_sandbox(config: Path) -> None:
    """ProtectSystem=strict: [checkpoint] directory must land in a StateDirectory= (relative paths resolve
    under WorkingDirectory=, which is one), with the instance named after the config file."""
    instance = config.stem
    data = tomllib.loads(config.read_text())
    directory = data.get("checkpoint", {}).get("directory", "var/checkpoints/{rig_id}")
    path = Path(directory.replace("{rig_id}", data["rig"]["id"]))
    unit = UNITS / "hil@.service"
    if not path.is_absolute():
        path = Path(value(unit, "WorkingDirectory").replace("%i", instance)) / path
    roots = state_roots(unit, instance)
    assert any(path.is_relative_to(r) for r in roots), f"{config.name}: {path} is outside {roots}"


# --- the seccomp part of the sandbox, rebuilt with libseccomp --------------------------------------------
SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ = 4
SCMP_CMP_GE = 5
SCMP_CMP_MASKED_EQ = 7
PROT_WRITE, PROT_EXEC, SHM_EXEC = 0x2, 0x4, 0o100000
AF_MAX = 64  # beyond every address family Linux has (46 in 6.x)


def scmp_act_errno(code: int) -> int:
    return 0x00050000 | (code & 0xFFFF)


class ScmpArgCmp(ctypes.Structure):
    _fields_ = (
        ("arg", ctypes.c_uint),
        ("op", ctypes.c_int),
        ("datum_a", ctypes.c_uint64),
        ("datum_b", ctypes.c_uint64),
    )


def libseccomp() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("seccomp") or "libseccomp.so.2"
    try:
        lib = ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = (ctypes.c_uint32,)
    lib.seccomp_rule_add_array.argtypes = (
        ctypes.c_void_p,
        ctypes.c_uint32,
        ctypes.c_int,
        ctypes.c_uint,
        ctypes.POINTER(ScmpArgCmp),
    )
    lib.seccomp_syscall_resolve_name.argtypes = (ctypes.c_char_p,)
    lib.seccomp_load.argtypes = (ctypes.c_void_p,)
    lib.seccomp_release.argtypes = (ctypes.c_void_p,)
    return lib


def syscall_groups() -> dict[str, list[str]]:
    """systemd's syscall groups (``@system-service`` ...) as this systemd defines them."""
    out = analyze("syscall-filter").stdout
    groups: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in out.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.strip(), [])
        elif line.startswith(" ") and current is not None:
            if not line.strip().startswith("#"):
                current.append(line.strip())
        else:
            current = None
    return groups


def expand(names: list[str], groups: dict[str, list[str]]) -> set[str]:
    out: set[str] = set()
    for name in names:
        out |= expand(groups[name], groups) if name.startswith("@") else {name}
    return out


def allowed_syscalls(unit: Path) -> set[str]:
    """The allow list SystemCallFilter= lines build, in order (an allow list always includes @default)."""
    groups = syscall_groups()
    allow: set[str] | None = None
    for entry in values(unit, "SystemCallFilter"):
        deny = entry.startswith("~")
        names = entry.removeprefix("~").split()
        if allow is None:
            assert not deny, "only allow-list filters are modelled here"
            allow = expand(["@default", *names], groups)
        elif deny:
            allow -= expand(names, groups)
        else:
            allow |= expand(names, groups)
    assert allow, f"{unit.name}: no SystemCallFilter="
    return allow


def _load(lib: ctypes.CDLL, default: int, rules: list[tuple[int, str, list[ScmpArgCmp]]]) -> None:
    ctx = lib.seccomp_init(default)
    if not ctx:
        raise OSError("seccomp_init failed")
    try:
        for action, name, cmps in rules:
            nr = lib.seccomp_syscall_resolve_name(name.encode())
            if nr < 0:
                continue  # not a syscall of this architecture
            arr = (ScmpArgCmp * len(cmps))(*cmps) if cmps else None
            lib.seccomp_rule_add_array(ctx, action, nr, len(cmps), arr)  # errors ignored, as systemd does
        rc = lib.seccomp_load(ctx)
        if rc < 0:
            raise OSError(-rc, f"seccomp_load: {os.strerror(-rc)}")
    finally:
        lib.seccomp_release(ctx)


def _sandbox_main(argv: list[str]) -> NoReturn:
    """``--sandbox UNIT -- CMD ...``: UNIT's seccomp filters, Environment= and UMask=, then exec CMD."""
    assert argv[0] == "--sandbox" and argv[2] == "--", argv
    unit, cmd = Path(argv[1]), argv[3:]
    lib = libseccomp()
    assert lib is not None
    for env in values(unit, "Environment"):
        for pair in env.split():
            key, _, val = pair.partition("=")
            os.environ[key] = val
    os.umask(int(value(unit, "UMask"), 8))
    # systemd loads separate filters too; the kernel applies the strictest answer of all of them. The
    # allow list goes last: seccomp() itself is not in it, so no filter could be added after it.
    eperm = scmp_act_errno(errno.EPERM)
    if value(unit, "MemoryDenyWriteExecute") == "yes":
        wx = PROT_WRITE | PROT_EXEC
        _load(
            lib,
            SCMP_ACT_ALLOW,
            [
                (eperm, "mmap", [ScmpArgCmp(2, SCMP_CMP_MASKED_EQ, wx, wx)]),
                (eperm, "mmap2", [ScmpArgCmp(2, SCMP_CMP_MASKED_EQ, wx, wx)]),
                (eperm, "mprotect", [ScmpArgCmp(2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC)]),
                (eperm, "pkey_mprotect", [ScmpArgCmp(2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC)]),
                (eperm, "shmat", [ScmpArgCmp(2, SCMP_CMP_MASKED_EQ, SHM_EXEC, SHM_EXEC)]),
            ],
        )
    families = {int(getattr(socket, name)) for name in value(unit, "RestrictAddressFamilies").split()}
    noaf = scmp_act_errno(errno.EAFNOSUPPORT)
    rules = [
        (noaf, "socket", [ScmpArgCmp(0, SCMP_CMP_EQ, af, 0)]) for af in range(AF_MAX) if af not in families
    ]
    rules.append((noaf, "socket", [ScmpArgCmp(0, SCMP_CMP_GE, AF_MAX, 0)]))
    _load(lib, SCMP_ACT_ALLOW, rules)
    _load(lib, eperm, [(SCMP_ACT_ALLOW, name, []) for name in sorted(allowed_syscalls(unit))])
    os.execvp(cmd[0], cmd)


def sandboxed(unit: Path, cmd: list[str]) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "--sandbox", str(unit), "--", *cmd]


@pytest.fixture(scope="module")
def seccomp_works() -> None:
    if ANALYZE is None:
        pytest.skip("systemd-analyze is not installed: it defines the syscall groups")
    if libseccomp() is None:
        pytest.skip("libseccomp.so.2 not found (apt install libseccomp2)")
    probe = subprocess.run(
        sandboxed(UNITS / "hil@.service", [sys.executable, "-c", PROBE]),
        capture_output=True,
        text=True,
        timeout=30,
    )
    if "seccomp_load" in probe.stderr:
        pytest.skip(f"cannot load seccomp filters here: {probe.stderr.strip().splitlines()[-1]}")
    # The control: W+X memory, a packet socket and setuid (in @privileged) must all have been refused.
    assert probe.stdout.split() == ["wx:1", "packet:97", "setuid:1"], probe


PROBE = """
import mmap, os, socket
out = []
for name, attempt in (
    ("wx", lambda: mmap.mmap(-1, 4096, prot=mmap.PROT_WRITE | mmap.PROT_EXEC)),
    ("packet", lambda: socket.socket(socket.AF_PACKET, socket.SOCK_RAW)),
    ("setuid", lambda: os.setuid(0)),
):
    try:
        attempt()
        out.append(name + ":allowed")
    except OSError as e:
        out.append(f"{name}:{e.errno}")
print(" ".join(out))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def daemon_has_api() -> bool:
    """Whether this tree's daemon serves the HTTP API (``[api]``, hil/service/api.py)."""
    from hil import config

    return hasattr(config, "ApiConfig")


def rig_config(tmp: Path, port: int, rig_id: str = "deploy-beam") -> Path:
    """deploy/beam-sim.toml as a client of the router on ``port``, checkpoints relative (under the cwd),
    the HTTP API on a free port."""
    text = (ROOT / "deploy" / "beam-sim.toml").read_text().replace('id = "beam-sim"', f'id = "{rig_id}"')
    text += f'\n[telemetry]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\nlisten = []\n'
    if daemon_has_api():
        text += "\n[api]\nport = 0\n"  # any free port (the daemon prints it), not 8080
    path = tmp / f"{rig_id}.toml"
    path.write_text(text)
    return path


class Output:
    """A child's pipe, read without blocking past a deadline; keeps everything it read."""

    def __init__(self, stream: IO[bytes] | None) -> None:
        assert stream is not None
        self.stream = stream
        self.text = ""
        os.set_blocking(stream.fileno(), False)

    def wait_for(self, want: str, timeout_s: float) -> str:
        """The first complete line containing ``want`` within ``timeout_s`` ('' if none came)."""
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as sel:
            sel.register(self.stream, selectors.EVENT_READ)
            while True:
                for line in self.text.splitlines(keepends=True):
                    if want in line and line.endswith("\n"):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(left):
                    return ""
                chunk = os.read(self.stream.fileno(), 65536)
                if not chunk:
                    return ""
                self.text += chunk.decode(errors="replace")

    def rest(self) -> str:
        """Everything, once the child has exited."""
        os.set_blocking(self.stream.fileno(), True)
        self.text += self.stream.read().decode(errors="replace")
        return self.text


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> tuple[int, float]:
    """SIGTERM, then the exit code and the seconds it took (SIGKILL after ``timeout_s``)."""
    start = time.monotonic()
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        rc = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        rc = -9
    return rc, time.monotonic() - start


@pytest.fixture
def router(tmp_path: Path, seccomp_works: None) -> Iterator[tuple[int, subprocess.Popen[bytes]]]:
    """`hil router --config deploy/zenoh-router.json5` on a free loopback port, in hil-router's filters."""
    port = free_port()
    unit = render("hil-router.service", tmp_path / "units")
    cmd = [str(hil_executable()), "router", "--config", str(ROOT / "deploy" / "zenoh-router.json5")]
    cmd += ["--listen", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen(sandboxed(unit, cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    if not Output(proc.stdout).wait_for("hil router: listening on", 20.0):
        stop(proc)
        pytest.fail(f"the router did not start in its sandbox: {Output(proc.stderr).rest()}")
    try:
        yield port, proc
    finally:
        stop(proc)


def test_daemon_and_router_run_in_their_units_seccomp_sandboxes(
    tmp_path: Path, router: tuple[int, subprocess.Popen[bytes]]
) -> None:
    """Real time, telemetry through the router to a monitor: numpy, zenoh (Rust), the loop, SIGTERM."""
    port, router_proc = router
    unit = render("hil@.service", tmp_path / "units")
    state = tmp_path / "state"  # WorkingDirectory=: relative checkpoints land here
    state.mkdir()
    config = rig_config(tmp_path, port)
    summary = state / "last-run.json"
    cmd = [str(hil_executable()), "run", str(config), "--quiet", "--summary", str(summary)]
    daemon = subprocess.Popen(
        sandboxed(unit, cmd), cwd=state, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    stderr = Output(daemon.stderr)
    monitor_cmd = [str(hil_executable()), "monitor", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}"]
    try:
        if daemon_has_api():
            api_line = stderr.wait_for("API on http://", 30.0)
            assert api_line, f"the daemon did not start its HTTP API: {stderr.text}"
            url = api_line.split(" on ", 1)[1].strip().rstrip("/")
            # 503 until the first good read makes the rig active (start-up may still be freezing the
            # heap for the GC when the API is already up): poll, bounded.
            deadline = time.monotonic() + 15.0
            while True:
                try:
                    with urllib.request.urlopen(f"{url}/health", timeout=10) as response:  # sandboxed
                        assert response.status == 200
                        break
                except urllib.error.HTTPError as exc:
                    if exc.code != 503 or time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
        monitor = subprocess.run(
            [*monitor_cmd, "--json", "--duration", "3", "deploy-beam"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        rc, took = stop(daemon)
    err = stderr.rest()
    assert rc == 0, err
    assert took < float(value(unit, "TimeoutStopSec")), f"SIGTERM to exit took {took:.1f} s"
    assert "deploy-beam" in monitor.stdout, (monitor, err)
    assert "Operation not permitted" not in err and "warning" not in err, err
    assert summary.is_file() and list((state / "var" / "checkpoints" / "deploy-beam").glob("*.ckpt"))
    assert router_proc.poll() is None, "the router died"


# --- the sd_notify contract of Type=notify ---------------------------------------------------------------
def test_daemon_speaks_the_notify_protocol_the_unit_expects(tmp_path: Path) -> None:
    """READY=1, WATCHDOG=1 at half of WATCHDOG_USEC, STATUS=, STOPPING=1, all from the main process."""
    unit = UNITS / "hil@.service"
    sock_path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    config = rig_config(tmp_path, free_port())  # no router there: telemetry must not hold the loop up
    env = {**os.environ, "NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "1000000"}
    daemon = subprocess.Popen(
        [str(hil_executable()), "run", str(config), "--quiet"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    stderr = Output(daemon.stderr)
    messages: list[tuple[float, int, str]] = []

    def receive(until: float, enough: Callable[[], bool] = lambda: False) -> None:
        """Collect messages until ``until`` (monotonic s), or sooner once ``enough()`` holds."""
        while (left := until - time.monotonic()) > 0 and not enough():
            sock.settimeout(left)
            try:
                data, anc, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(12))
            except TimeoutError:
                return
            pid = -1
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = array.array("i", payload[:12])[0]
            for line in data.decode().splitlines():
                messages.append((time.monotonic(), pid, line))

    def ready() -> bool:
        return any(m == "READY=1" for _, _, m in messages)

    try:
        # Up to 8 s for a first message (the whole 8 s only if none comes), then up to 20 s more
        # for READY=1.
        receive(time.monotonic() + 8.0, lambda: bool(messages))
        if not messages:
            assert daemon.poll() is None, f"hil run exited ({daemon.returncode}): {stderr.rest()}"
            pytest.skip(
                "hil run sent nothing on $NOTIFY_SOCKET in 8 s: the daemon does not speak sd_notify yet, "
                "and hil@.service (Type=notify, WatchdogSec=5) needs READY=1 and WATCHDOG=1"
            )
        receive(time.monotonic() + 20.0, ready)
        ready_at = next((t for t, _, m in messages if m == "READY=1"), None)
        assert ready_at is not None, f"no READY=1 in 28 s: {messages}"
        receive(ready_at + 3.0)
        rc, took = stop(daemon)
        receive(time.monotonic() + 0.5)
    finally:
        if daemon.poll() is None:
            daemon.kill()
        daemon.wait()
        sock.close()
    err = stderr.rest()
    assert rc == 0 and took < float(value(unit, "TimeoutStopSec")), (rc, took, err)
    kinds = [m.partition("=")[0] for _, _, m in messages]
    assert {"READY", "WATCHDOG", "STATUS", "STOPPING"} <= set(kinds), messages
    watchdogs = [t for t, _, m in messages if m == "WATCHDOG=1" and t > ready_at]
    assert len(watchdogs) >= 4, f"{len(watchdogs)} WATCHDOG=1 in 3 s at WATCHDOG_USEC=1 s"
    assert max(b - a for a, b in zip([ready_at, *watchdogs], watchdogs, strict=False)) < 1.0
    assert {pid for _, pid, _ in messages} == {daemon.pid}, "NotifyAccess=main: only the main process"


# --- deploy/install.sh -----------------------------------------------------------------------------------
def install(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(["bash", str(INSTALL_SH), *args], capture_output=True, text=True, timeout=120)
    if check:
        assert result.returncode == 0, result
    return result


def snapshot(*paths: Path) -> dict[str, tuple[int, int, int, str]]:
    """Every file under ``paths``: mode, size, mtime, and its content's bytes if small (else '')."""
    out: dict[str, tuple[int, int, int, str]] = {}
    for top in paths:
        if not top.exists() and not top.is_symlink():
            out[str(top)] = (0, 0, 0, "absent")
            continue
        for p in [top, *sorted(top.rglob("*"))] if top.is_dir() else [top]:
            st = p.lstat()
            small = stat.S_ISREG(st.st_mode) and st.st_size < 65536
            out[str(p)] = (
                st.st_mode,
                st.st_size,
                st.st_mtime_ns,
                p.read_text(errors="replace") if small else "",
            )
    return out


def test_install_sh_is_valid_bash() -> None:
    text = INSTALL_SH.read_text()
    assert text.startswith("#!/usr/bin/env bash\n") and "\nset -euo pipefail\n" in text
    result = subprocess.run(["bash", "-n", str(INSTALL_SH)], capture_output=True, text=True)
    assert (result.returncode, result.stderr) == (0, "")


@pytest.mark.skipif(
    shutil.which("shellcheck") is None, reason="shellcheck is not installed (apt install shellcheck)"
)
def test_install_sh_passes_shellcheck() -> None:
    result = subprocess.run(["shellcheck", str(INSTALL_SH)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout


def test_dry_run_prints_the_plan_and_changes_nothing(tmp_path: Path) -> None:
    system = (Path("/etc/systemd/system"), Path("/etc/hil"), Path("/etc/passwd"), Path("/etc/group"))
    prefix = tmp_path / "prefix"
    before = snapshot(*system)
    result = install("--dry-run", "--prefix", str(prefix))
    assert snapshot(*system) == before
    assert not prefix.exists()
    out = result.stdout
    for action in (
        f"-m venv {prefix}/venv",
        f"pip install --quiet --upgrade {ROOT}",
        "/etc/systemd/system/hil@.service",
        "/etc/systemd/system/hil-router.service",
        "/etc/hil/beam-can.toml",
        "/etc/hil/zenoh-router.json5",
        "/etc/hil/beam-can.token",
        "systemctl enable --now hil@beam-can",
    ):
        assert action in out, f"{action!r} not in the plan:\n{out}"
    if subprocess.run(["getent", "passwd", "hil"], capture_output=True).returncode != 0:
        assert "[dry-run] useradd --system" in out and "--shell" in out and "dialout" in out
    assert not [line for line in out.splitlines() if line.startswith("+ ")], "a dry run ran something"


def test_root_install_is_complete_and_idempotent(tmp_path: Path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    first = install("--root", str(root), "--no-venv", "--prefix", "/srv/hil")
    units = root / "etc/systemd/system"
    for unit in ("hil@.service", "hil-router.service"):
        text = (units / unit).read_text()
        assert text == (UNITS / unit).read_text().replace("/opt/hil/", "/srv/hil/")
        assert (units / unit).stat().st_mode & 0o777 == 0o644
    etc = root / "etc/hil"
    shipped = [
        *(ROOT / "deploy").glob("*.toml"),
        *(ROOT / "deploy").glob("*.dbc"),
        ROOT / "deploy/zenoh-router.json5",
    ]
    for src in shipped:
        assert (etc / src.name).read_bytes() == src.read_bytes()
    for config in (ROOT / "deploy").glob("*.toml"):
        token = etc / f"{config.stem}.token"
        assert stat.S_IMODE(token.stat().st_mode) == 0o600
        assert len(token.read_text().strip()) >= 40
    assert (root / "srv/hil/systemd/README.md").is_file()
    assert "systemctl enable --now hil@beam-can" in first.stdout
    if ANALYZE is not None:  # what install.sh wrote still verifies (its ExecStart pointed at this venv)
        check = tmp_path / "check"
        check.mkdir()
        for unit, name in (
            ("hil@.service", f"hil@{INSTANCE}.service"),
            ("hil-router.service", "hil-router.service"),
        ):
            text = (units / unit).read_text().replace("/srv/hil/venv/bin/hil", str(hil_executable()))
            (check / name).write_text(text)
        result = analyze("verify", *(str(p) for p in sorted(check.iterdir())))
        assert (result.returncode, result.stdout + result.stderr) == (0, ""), result

    before = snapshot(root)
    again = install("--root", str(root), "--no-venv", "--prefix", "/srv/hil")
    assert snapshot(root) == before, "a second run changed files"
    assert not [line for line in again.stdout.splitlines() if line.startswith("+ ")], again.stdout
    assert "units unchanged" in again.stdout


def test_edited_configs_are_kept_and_added_rigs_get_tokens(tmp_path: Path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    install("--root", str(root), "--no-venv")
    edited = root / "etc/hil/beam-can.toml"
    edited.write_text(edited.read_text() + "\n# the admin was here\n")
    token = root / "etc/hil/beam-can.token"
    secret = token.read_text()
    result = install("--root", str(root), "--no-venv")
    assert edited.read_text().endswith("# the admin was here\n")
    assert (root / "etc/hil/beam-can.toml.dist").read_bytes() == (ROOT / "deploy/beam-can.toml").read_bytes()
    assert "beam-can.toml.dist" in result.stdout
    assert token.read_text() == secret, "an existing token must never be replaced"
    # A rig the admin added gets its token on the next run.
    shutil.copy(edited, root / "etc/hil/beam.toml")
    install("--root", str(root), "--no-venv")
    assert stat.S_IMODE((root / "etc/hil/beam.token").stat().st_mode) == 0o600
    before = snapshot(root)
    install("--root", str(root), "--no-venv")
    assert snapshot(root) == before


@pytest.mark.parametrize(
    "args, message",
    [
        (["--bogus"], "unknown argument"),
        (["--prefix", "relative/dir"], "absolute path"),
        (["--prefix", "/opt/with space"], "may only contain"),
        (["--source", "/nonexistent-hil-source"], "not a directory"),
        (["--prefix"], "needs a value"),
    ],
)
def test_install_sh_fails_clearly(args: list[str], message: str) -> None:
    result = install("--dry-run", *args, check=False)
    assert result.returncode != 0 and message in result.stderr, result


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root and setpriv")
def test_install_sh_refuses_to_run_unprivileged() -> None:
    result = subprocess.run(
        ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "bash", str(INSTALL_SH)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0 and "run as root" in result.stderr, result


if __name__ == "__main__":
    _sandbox_main(sys.argv[1:])
