"""The executor seam (hil.experiments.executor) on a tiny beam-learning: the same per-seed results on
one process, two processes and a real local Ray; the results file appended seed by seed; a run
killed with SIGKILL resumed to the clean run's summary; a seed that raises recorded while the
others finish; bad executors refused in one line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.experiments import beam_learning
from hil.experiments.executor import SeamError, parse_executor, parse_seeds, read_results

ROOT = Path(__file__).resolve().parents[3]
CONFIG = ROOT / "deploy" / "beam-sim.toml"
SEEDS = "0-2"
# Small enough that a seed takes about a second: some seeds balance, some stop at max failures.
TINY = ["--stop-when-balanced", "300", "--max-failures", "15"]
TIMING = {"wall_s", "ticks_per_s"}


def untimed(value: Any) -> Any:
    """``value`` without its wall-clock fields (the only ones allowed to differ between runs)."""
    if isinstance(value, dict):
        return {k: untimed(v) for k, v in value.items() if k not in TIMING}
    if isinstance(value, list):
        return [untimed(v) for v in value]
    return value


def beam(tmp: Path, name: str, *extra: str) -> list[str]:
    return [
        "experiment", "beam-learning", "--config", str(CONFIG), "--seeds", SEEDS, *TINY, "--quiet",
        "--summary", str(tmp / f"{name}.json"), "--results", str(tmp / f"{name}.jsonl"), *extra,
    ]  # fmt: skip


def per_seed(results: Path) -> dict[str, Any]:
    read = read_results(results)
    assert read.note is None
    return {k: untimed(r["result"]) for k, r in read.records.items()}


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], dict[str, Any]]:
    """An uninterrupted run in this process: (summary, per-seed results), timing removed."""
    tmp = tmp_path_factory.mktemp("clean")
    assert main(beam(tmp, "bl", "--executor", "local:1")) == 0
    return untimed(json.loads((tmp / "bl.json").read_text())), per_seed(tmp / "bl.jsonl")


def test_the_same_seed_gives_the_same_result_on_every_executor(
    tmp_path: Path, clean: tuple[dict[str, Any], dict[str, Any]], local_ray: None
) -> None:
    summary, seeds = clean
    assert sorted(seeds, key=int) == ["0", "1", "2"]
    # The tiny run has seeds that balance and seeds that do not: the comparison covers both.
    assert {r["balanced"] for r in seeds.values()} == {True, False}
    for name, executor in (("two", "local:2"), ("ray", "ray:")):
        assert main(beam(tmp_path, name, "--executor", executor)) == 0
        assert per_seed(tmp_path / f"{name}.jsonl") == seeds, executor
        assert untimed(json.loads((tmp_path / f"{name}.json").read_text())) == summary, executor


def test_a_killed_run_resumes_only_the_missing_seeds_to_the_clean_summary(
    tmp_path: Path, clean: tuple[dict[str, Any], dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    results = tmp_path / "bl.jsonl"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", *beam(tmp_path, "bl", "--executor", "local:1")],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own group: the kill takes its workers too, and nothing else
    )
    try:
        deadline = time.monotonic() + 120.0
        while not _units_in(results):  # the results file grows seed by seed while the run goes on
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "no seed appeared in the results file within 120 s"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        if proc.stderr:
            proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    before = read_results(results)
    done = set(before.records)
    assert 1 <= len(done) < 3, done
    with results.open("ab") as f:  # what a kill in the middle of a write leaves
        f.write(b'{"unit": "2", "seed": 2, "wall_s": 1.0, "res')
    kept = results.read_bytes()[: before.good_bytes]
    capsys.readouterr()
    args = beam(tmp_path, "bl", "--executor", "local:1", "--resume")
    args.remove("--quiet")
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "dropped a torn last line" in err, err
    assert f"resuming: {len(done)} of 3 in {results}, {3 - len(done)} to run" in err, err
    after = results.read_bytes()
    assert after.startswith(kept)  # what was there stays, byte for byte
    lines = [json.loads(line) for line in after[len(kept) :].splitlines()]
    assert sorted(r["unit"] for r in lines) == sorted({"0", "1", "2"} - done)  # only the missing
    assert untimed(json.loads((tmp_path / "bl.json").read_text())) == clean[0]


def _units_in(results: Path) -> bool:
    try:
        return bool(read_results(results).records)
    except SeamError:  # the header is being written
        return False


def test_a_seed_that_raises_is_recorded_and_the_others_finish(
    tmp_path: Path, clean: tuple[dict[str, Any], dict[str, Any]], monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    real = beam_learning.run_seed

    def flaky(config: Any, seed: int, *args: Any) -> dict[str, Any]:
        if seed == 1:
            raise ValueError("injected fault\nsecond line not kept")
        return real(config, seed, *args)

    monkeypatch.setattr(beam_learning, "run_seed", flaky)
    args = beam(tmp_path, "bl", "--executor", "local:1")
    args.remove("--quiet")
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "seed 1 raised ValueError: injected fault; --resume reruns them" in err
    records = read_results(tmp_path / "bl.jsonl").records
    assert records["1"]["error"]["type"] == "ValueError"
    assert records["1"]["error"]["message"] == "injected fault"
    assert "flaky" in records["1"]["error"]["where"]
    assert {k: untimed(r["result"]) for k, r in records.items() if k != "1"} == {
        k: v for k, v in clean[1].items() if k != "1"
    }
    summary = json.loads((tmp_path / "bl.json").read_text())
    assert summary["seeds"] == [0, 2] and summary["errors"]["1"]["type"] == "ValueError"
    # Fixed, --resume runs the seed that raised (and only it) and the summary is the clean one.
    monkeypatch.setattr(beam_learning, "run_seed", real)
    assert main([*beam(tmp_path, "bl", "--executor", "local:1"), "--resume"]) == 0
    assert untimed(json.loads((tmp_path / "bl.json").read_text())) == clean[0]
    units = [json.loads(line).get("unit") for line in (tmp_path / "bl.jsonl").read_text().splitlines()]
    assert units.count("1") == 2 and units.count("0") == 1


def test_resume_refuses_another_runs_results(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "bl.jsonl"
    args = beam(tmp_path, "bl", "--executor", "local:1")
    args[args.index("--seeds") + 1] = "1"  # the count form: one seed, seed 0
    assert main(args) == 0
    before = results.read_bytes()
    capsys.readouterr()
    other = [*args, "--resume"]
    other[other.index("--max-failures") + 1] = "16"
    assert main(other) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another run's" in err[0] and "--resume" in err[0], err
    assert results.read_bytes() == before


def run_cli(tmp_path: Path, *args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def test_bad_executors_are_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # In a process of its own: in this one a Ray the tests share may be initialised, which the
    # command would use instead of connecting.
    t0 = time.monotonic()
    proc = run_cli(tmp_path, *beam(tmp_path, "bl", "--executor", "ray:127.0.0.1:1"))
    assert time.monotonic() - t0 < 60.0
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Ray cluster at 127.0.0.1:1" in lines[0], proc.stderr
    assert not (tmp_path / "bl.jsonl").exists()  # refused before any results file
    capsys.readouterr()
    for bad in ("bogus", "local:0", "local:x", "ray:has space"):  # refused as they are parsed
        code = main(beam(tmp_path, "bl", "--executor", bad))
        lines = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "--executor" in lines[0], (bad, lines)


def test_seed_and_executor_specs() -> None:
    assert parse_seeds("0-9") == list(range(10))
    assert parse_seeds("1,4,7") == [1, 4, 7]
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    assert parse_seeds("10", first_seed=10) == list(range(10, 20))  # make experiment's --seeds 10
    assert parse_seeds("3", bare="seed") == [3]
    for bad in ("", "-1", "3-1", "1,1", "a", "0-5000", "0"):
        with pytest.raises(SeamError, match="--seeds"):
            parse_seeds(bad)
    assert parse_executor(None, 2) == parse_executor("local", 2) == parse_executor("local:2", 7)
    assert parse_executor("ray:", 2).address is None and parse_executor("ray", 3).jobs == 3
    assert parse_executor("ray:auto", 2).address == "auto"
