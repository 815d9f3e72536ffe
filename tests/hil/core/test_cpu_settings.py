"""One implementation, any machine: the same runs under CPU-feature settings that change numpy's,
OpenBLAS's and numba's code paths.

The kernels use scalar IEEE operations and libm only, so what numpy or OpenBLAS pick for this CPU
(AVX-512, AVX2 or SSE loops; a Haswell, Sandybridge or Katmai BLAS kernel) or what numba compiles
for (this CPU or a generic x86-64) must not change a run. Each setting runs in a process of its
own (the settings are read when numpy, OpenBLAS and numba start): both rigs, seeds 0-9 at CI size,
under both cores, each run reduced to a digest (hil.experiments.core_equivalence.run_digest), and
the kernel tests on hostile inputs. Every digest must be the same under every setting and core. A
kernel that depended on the CPU would fail here on any machine whose CPU offers more than one code
path (every x86-64 CI machine has at least SSE4.2 and AVX2 paths in numpy, and several OpenBLAS
kernels), not only on the machine where the default happens to differ.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
# The settings name x86-64 code paths (numpy's AVX targets, OpenBLAS's Intel kernels).
pytestmark = pytest.mark.skipif(
    platform.machine() not in ("x86_64", "AMD64"), reason="the CPU-feature settings are x86-64's"
)
BEAM_TICKS = 2500
GRIPPER_TICKS = 2000
SEEDS = range(10)
# The kernel-level tests (hostile inputs, oracles) rerun under each setting; the whole-rig runs
# among them are what the digests here already compare.
KERNEL_TESTS = (
    "tests/hil/core/test_numerics.py",
    "tests/hil/core/test_numerics_gripper.py",
    "tests/learners/test_garic_kernels.py",
    "tests/learners/test_sparse_traces.py",
)
NOT_RIG_RUNS = "not lockstep_run and not rig and not kernel_module_is_listed"

PROBE_AND_RUN = f"""
import ctypes, glob, json, os, sys
import numpy
from numpy.lib.introspect import opt_func_info
from hil.config import load_config
from hil.experiments.core_equivalence import compare_seed

def corename():
    names = []
    for pattern in ("numpy.libs/*openblas*", "scipy.libs/*openblas*"):
        for path in glob.glob(os.path.join(os.path.dirname(numpy.__path__[0]), pattern)):
            lib = ctypes.CDLL(path)
            for symbol in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                           "openblas_get_corename"):
                f = getattr(lib, symbol, None)
                if f is not None:
                    f.restype = ctypes.c_char_p
                    names.append(f().decode())
                    break
    return names

runs = {{}}
for config, ticks in (("deploy/beam-sim.toml", {BEAM_TICKS}), ("deploy/gripper-sim.toml", {GRIPPER_TICKS})):
    cfg = load_config(config)
    runs[config] = [list(compare_seed(cfg, seed, max_ticks=ticks).digests) for seed in {list(SEEDS)}]
probe = {{
    "numpy_exp": opt_func_info(func_name="^exp$", signature="float64")["exp"]["dd"]["current"],
    "openblas": corename(),
    "numba_cpu": __import__("numba").config.CPU_NAME or "host",
}}
json.dump({{"probe": probe, "runs": runs}}, sys.stdout)
"""


def _numpy_dispatch() -> list[str]:
    from numpy._core._multiarray_umath import __cpu_dispatch__  # type: ignore[attr-defined]

    return list(__cpu_dispatch__)


def settings() -> dict[str, dict[str, str]]:
    """Environment settings that move numpy, OpenBLAS and numba off this CPU's default code paths.

    numpy only accepts disabling features it dispatches to, so the lists come from its own build:
    its AVX-512 targets, then its AVX2 ones too (its baseline, SSE4.2 on x86-64, remains)."""
    dispatch = _numpy_dispatch()
    avx512 = [f for f in dispatch if f.startswith("AVX512") or f == "X86_V4"]
    avx2 = [f for f in dispatch if f in ("X86_V3", "AVX2", "FMA3", "AVX", "F16C")] + avx512
    return {
        "default": {},
        "numpy-avx2-openblas-haswell": {
            "NPY_DISABLE_CPU_FEATURES": " ".join(avx512),
            "OPENBLAS_CORETYPE": "Haswell",
        },
        "numpy-sse42-openblas-sandybridge": {
            "NPY_DISABLE_CPU_FEATURES": " ".join(avx2),
            "OPENBLAS_CORETYPE": "Sandybridge",
        },
        "openblas-prescott-numba-generic": {"OPENBLAS_CORETYPE": "Prescott", "NUMBA_CPU_NAME": "generic"},
    }


def _env(extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE")}
    env.pop("NUMBA_CPU_NAME", None)
    env.pop("HIL_CORE", None)  # each run selects its core itself (compare_seed runs both)
    return {**env, **extra, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}


def _in_pairs(
    commands: dict[str, tuple[list[str], dict[str, str]]],
) -> dict[str, subprocess.CompletedProcess[str]]:
    """Run the commands two at a time (this project's CI machines have two cores)."""
    done: dict[str, subprocess.CompletedProcess[str]] = {}
    names = list(commands)
    for i in range(0, len(names), 2):
        running = {}
        for name in names[i : i + 2]:
            args, env = commands[name]
            running[name] = subprocess.Popen(
                args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        for name, proc in running.items():
            out, err = proc.communicate(timeout=900)
            done[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    return done


@pytest.fixture(scope="module")
def results() -> Iterator[dict[str, dict[str, object]]]:
    commands = {name: ([sys.executable, "-c", PROBE_AND_RUN], _env(env)) for name, env in settings().items()}
    done = _in_pairs(commands)
    out = {}
    for name, proc in done.items():
        assert proc.returncode == 0, f"{name}: {proc.stderr[-3000:]}"
        out[name] = json.loads(proc.stdout)
    yield out


def test_the_settings_change_numpys_and_openblass_code_paths(results: dict[str, dict[str, object]]) -> None:
    """Each setting took effect: numpy's float64 exp loop and OpenBLAS's kernel differ between
    them (numpy always has its SSE4.2 baseline and an AVX2 target on x86-64 machines with AVX2)."""
    probes = {name: r["probe"] for name, r in results.items()}
    print(json.dumps(probes, indent=1))
    assert len({p["numpy_exp"] for p in probes.values()}) >= 2, probes  # type: ignore[index]
    assert len({tuple(p["openblas"]) for p in probes.values()}) >= 3, probes  # type: ignore[index]
    assert probes["openblas-prescott-numba-generic"]["numba_cpu"] == "generic"  # type: ignore[index]


def test_both_cores_give_the_same_runs_under_every_setting(results: dict[str, dict[str, object]]) -> None:
    for name, r in results.items():
        for config, digests in r["runs"].items():  # type: ignore[attr-defined]
            for seed, (reference, fast) in enumerate(digests):
                assert reference == fast, f"{name}: {config} seed {seed}: the cores part ways"


def test_every_setting_gives_the_same_runs(results: dict[str, dict[str, object]]) -> None:
    default = results["default"]["runs"]
    for name, r in results.items():
        for config, digests in r["runs"].items():  # type: ignore[attr-defined]
            for seed, pair in enumerate(digests):
                assert pair == default[config][seed], f"{name}: {config} seed {seed} is another run"  # type: ignore[index]


def test_the_kernel_tests_pass_under_every_setting() -> None:
    """The kernels on hostile inputs (compiled against interpreted, bit for bit; against their
    oracles to 1e-12) under each setting but the default (the suite itself runs that one)."""
    tests = [t for t in KERNEL_TESTS if (ROOT / t).exists()]
    pytest_args = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "no:cacheprovider",
        "-x",
        "-k",
        NOT_RIG_RUNS,
        *tests,
    ]
    commands = {name: (pytest_args, _env(env)) for name, env in settings().items() if name != "default"}
    for name, proc in _in_pairs(commands).items():
        assert proc.returncode == 0, f"{name}:\n{proc.stdout[-4000:]}"
