"""The optional extras: a rig's daemon runs without pybullet and Gymnasium, and says which extra a
command that needs them comes with.

A venv without the extras would take minutes to build; instead each test runs hil in a fresh
interpreter whose import system refuses those packages (as if they were not installed).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BLOCKED = ("pybullet", "pybullet_data", "gymnasium", "selenium")

# Run as `python -c BLOCKER ARGS...`: installs the import blocker, runs hil's main with ARGS, then
# checks that nothing blocked was even looked for, and that the CAN and serial backends load too.
BLOCKER = f"""
import sys
BLOCKED = {BLOCKED!r}
tried = []

class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            tried.append(name)
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
        return None

sys.meta_path.insert(0, Blocker())
from hil.cli import main
code = main(sys.argv[1:])
if code == 0:
    from hil.core.backend import resolve_backend
    resolve_backend("can"), resolve_backend("serial"), resolve_backend("sim")
    assert not tried, f"looked for {{tried}}"
print("extras-check: exit", code, file=sys.stderr)
sys.stderr.flush()
import os
os._exit(code)  # as hil's entry point does once Zenoh is loaded
"""


def run_blocked(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``hil ARGS`` in a fresh interpreter where pybullet, Gymnasium and selenium cannot be imported."""
    return subprocess.run(
        [sys.executable, "-c", BLOCKER, *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )


def test_the_analytic_sim_and_the_wire_backends_run_without_pybullet_or_gymnasium(tmp_path: Path) -> None:
    proc = run_blocked(
        "run", str(ROOT / "deploy" / "beam-sim.toml"), "--lockstep", "--ticks", "100", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert "ticks after 100 ticks" in proc.stderr and "extras-check: exit 0" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr


def test_a_command_that_needs_an_extra_names_it_in_one_line(tmp_path: Path) -> None:
    proc = run_blocked("experiment", "snake-headlift", "--no-search", "--episodes", "1", cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("extras-check:")]
    assert len(lines) == 1, proc.stderr
    assert "needs pybullet" in lines[0] and "pip install 'hil[bullet]'" in lines[0], lines[0]
    proc = run_blocked(
        "run", str(ROOT / "deploy" / "beam-bullet.toml"), "--lockstep", "--ticks", "5", cwd=tmp_path
    )
    assert proc.returncode == 1, proc.stderr
    assert "hil[bullet]" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
