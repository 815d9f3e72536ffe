"""``hil tune``: the --param parser, refusals before any trial, and a real search on a local Ray
(2 CPUs) with ASHA over the simulated beam in lockstep.

The search runs the command in this process, on the Ray the experiment tests share
(tests/hil/experiments/conftest.py): starting one costs ~5 s and stopping it ~2 s, more than the
search's trials themselves. How the command starts and stops a Ray of its own is checked on its
own, with a stand-in for Ray (test_the_command_stops_only_a_ray_it_started).

The search is CI-sized: 4 trials of ``learner.alpha=loguniform:0.01:10`` on seeds 0-1, 1,000
ticks balanced or 120 failures per seed, one trial at a time (``--concurrency 1``) so that ASHA's
stops, which depend on the order results arrive, are deterministic as well as the trials' results.
With search seed 0 the samples are alpha 0.81, 0.064, 0.013 and 0.011: 0.81 balances both seeds
(119 and 94 failures), the small rates neither (they do not move the actor far enough in 120
failures), so ASHA, which has trial 0's result at its first rung, stops trials 1 and 2 there.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.config import load_config
from hil.config.tomlconf import load_toml
from hil.experiments import tune as tune_command
from hil.experiments.tune import median_score, run_seed
from hil.experiments.tune_space import ParamSpec, check_specs, parse_param, parse_params, with_values

ROOT = Path(__file__).resolve().parents[3]
BEAM = ROOT / "deploy" / "beam-sim.toml"
MAX_FAILURES = 120


# --------------------------------------------------------------------------------------------------
# The parameter specs (no Ray)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("learner.alpha=loguniform:0.1:10", ParamSpec("learner.alpha", "loguniform", 0.1, 10.0)),
        ("learner.gamma=uniform:0.8:0.99", ParamSpec("learner.gamma", "uniform", 0.8, 0.99)),
        ("filter.gate_max_rejects=int:2:6", ParamSpec("filter.gate_max_rejects", "int", 2, 6)),
        ("learner.boxes.x=int:3:3", ParamSpec("learner.boxes.x", "int", 3, 3)),
        (
            "filter.kind=choice:kalman,differencing",
            ParamSpec("filter.kind", "choice", values=("kalman", "differencing")),
        ),
        ("task.x=choice:1,2.5,true,a", ParamSpec("task.x", "choice", values=(1, 2.5, True, "a"))),
    ],
)
def test_good_specs_parse(text: str, spec: ParamSpec) -> None:
    assert parse_param(text) == spec
    assert parse_param(spec.describe()) == spec  # describe() writes what parses back


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("learner.alpha", "expected KEY=DIST"),
        ("alpha=uniform:0:1", "SECTION.NAME"),
        ("learner..alpha=uniform:0:1", "SECTION.NAME"),
        ("learner.alpha=normal:0:1", "unknown distribution 'normal'"),
        ("learner.alpha=uniform:1:0.5", "LO must be below HI"),
        ("learner.alpha=uniform:1:1", "LO must be below HI"),
        ("learner.alpha=uniform:0:nan", "must be finite"),
        ("learner.alpha=uniform:0:x", "must be a number"),
        ("learner.alpha=uniform:0", "takes LO:HI"),
        ("learner.alpha=loguniform:0:1", "LO must be above 0"),
        ("learner.alpha=int:1.5:3", "must be integers"),
        ("learner.alpha=int:4:3", "above its HI"),
        ("learner.alpha=choice:", "choice needs values"),
        ("learner.alpha=choice:1,,2", "choice needs values"),
    ],
)
def test_bad_specs_say_what_is_wrong(text: str, says: str) -> None:
    with pytest.raises(ValueError) as caught:
        parse_param(text)
    assert says in str(caught.value)
    assert "\n" not in str(caught.value)


def test_a_key_given_twice_is_refused() -> None:
    with pytest.raises(ValueError, match=r"learner\.alpha: given twice"):
        parse_params(["learner.alpha=uniform:0.1:1", "learner.alpha=uniform:1:2"])


def test_with_values_sets_nested_keys_and_leaves_the_table_alone() -> None:
    table = load_toml(BEAM)
    out = with_values(table, {"learner.alpha": 0.3, "learner.boxes.segments": [3, 3, 3, 2], "api.port": 1})
    assert out["learner"]["alpha"] == 0.3 and out["learner"]["boxes"]["segments"] == [3, 3, 3, 2]
    assert out["api"] == {"port": 1}  # a section the file leaves out is made
    assert table["learner"]["alpha"] == 1.0


def test_the_config_loader_checks_every_endpoint() -> None:
    table = load_toml(BEAM)
    check_specs(
        table, parse_params(["learner.alpha=loguniform:0.1:10", "learner.gamma=uniform:0.8:0.99"]), BEAM
    )
    # gamma must be in (0, 1): the high end 1.0 is refused, by the config's own message.
    with pytest.raises(Exception, match=r"learner\.gamma: .*\(from --param learner\.gamma=uniform:0\.8:1\)"):
        check_specs(table, parse_params(["learner.gamma=uniform:0.8:1"]), BEAM)
    with pytest.raises(Exception, match="did you mean 'alpha'"):
        check_specs(table, parse_params(["learner.alpah=uniform:0.1:1"]), BEAM)
    with pytest.raises(Exception, match=r"filter\.kind"):
        check_specs(table, parse_params(["filter.kind=choice:kalman,median"]), BEAM)


@pytest.mark.parametrize(
    ("param", "says"),
    [
        ("learner.alpah=loguniform:0.1:10", "learner.alpah: unknown key"),
        ("learner.gamma=uniform:0.8:1.0", "learner.gamma: must be in (0.0, 1.0), got 1.0"),
        ("learner.alpha=loguniform:-1:10", "loguniform's LO must be above 0"),
        ("nosuch.alpha=uniform:0:1", "nosuch: unknown key"),
    ],
)
def test_cli_refuses_in_one_line_exit_2_before_any_trial(
    param: str, says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # The command must refuse before it even looks for Ray (a Ray the tests share may be running
    # in this process, so whether one is initialised says nothing).
    looked: list[bool] = []
    monkeypatch.setattr(tune_command, "_import_ray", lambda: looked.append(True))
    storage = tmp_path / "tune"
    code = main(["tune", str(BEAM), "--param", param, "--samples", "2", "--storage", str(storage)])
    err = capsys.readouterr().err
    assert code == 2
    assert says in err and err.count("\n") == 1, err
    assert not storage.exists()  # Tune never started: it makes its folder first
    assert not looked


def test_overlapping_held_out_seeds_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["tune", str(BEAM), "--param", "learner.alpha=uniform:0.5:1", "--seeds", "0-4", "--held-out", "4-9"]
    )
    assert code == 2
    assert "held-out seeds must not be tuning seeds: 4" in capsys.readouterr().err


def test_missing_ray_is_one_line_exit_2(tmp_path: Path) -> None:
    # sys.modules["ray"] = None makes `import ray` fail as it does where Ray is not installed.
    code = (
        "import sys; sys.modules['ray'] = None; from hil.cli import main; "
        f"sys.exit(main(['tune', {str(BEAM)!r}, '--param', 'learner.alpha=uniform:0.5:1', "
        f"'--storage', {str(tmp_path)!r}]))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == (
        "hil: tune: needs Ray Tune, which comes with the 'cluster' extra: pip install 'hil[cluster]'\n"
    )


class _StandInRay:
    """What :class:`hil.experiments.tune._Driver` calls of Ray, recorded."""

    def __init__(self, initialised: bool) -> None:
        self.initialised = initialised
        self.calls: list[tuple[str, dict[str, Any]]] = []

    def is_initialized(self) -> bool:
        return self.initialised

    def init(self, **kwargs: Any) -> None:
        self.calls.append(("init", kwargs))
        self.initialised = True

    def shutdown(self) -> None:
        self.calls.append(("shutdown", {}))
        self.initialised = False


def test_the_command_stops_only_a_ray_it_started(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(logging.getLogger("ray"), "propagate", logging.getLogger("ray").propagate)
    handlers = list(logging.getLogger("ray").handlers)
    # No Ray yet: a new local instance (never a `ray start` cluster's), with the CPUs asked for.
    local = _StandInRay(initialised=False)
    driver = tune_command._Driver(local, None, 3, tmp_path / "a.log")
    ((what, kwargs),) = local.calls
    assert what == "init" and kwargs["address"] == "local" and kwargs["num_cpus"] == 3
    assert kwargs["include_dashboard"] is False and kwargs["log_to_driver"] is False
    driver.close()
    assert local.calls[-1][0] == "shutdown" and not local.initialised
    # A cluster: this checkout's four packages shipped with the job; stopped (disconnected) at the end.
    cluster = _StandInRay(initialised=False)
    driver = tune_command._Driver(cluster, "10.0.0.1:6379", 3, tmp_path / "b.log")
    kwargs = cluster.calls[0][1]
    assert kwargs["address"] == "10.0.0.1:6379" and "num_cpus" not in kwargs
    modules = [Path(m) for m in kwargs["runtime_env"]["py_modules"]]
    assert [m.name for m in modules] == ["hil", "drivers", "learners", "sim_backends"]
    assert all((m / "__init__.py").is_file() for m in modules)
    driver.close()
    assert [c[0] for c in cluster.calls] == ["init", "shutdown"]
    # The caller's Ray: used as it is, left running.
    theirs = _StandInRay(initialised=True)
    tune_command._Driver(theirs, None, 3, tmp_path / "c.log").close()
    assert theirs.calls == [] and theirs.initialised
    assert logging.getLogger("ray").handlers == handlers  # the driver log's handler is gone again
    assert (tmp_path / "c.log").exists()


def test_a_seed_is_a_pure_function_of_config_and_seed() -> None:
    table = load_toml(BEAM)
    a = run_seed(table, str(BEAM), {"learner.alpha": 0.7}, 3, 1000, 15)
    b = run_seed(table, str(BEAM), {"learner.alpha": 0.7}, 3, 1000, 15)
    assert {k: v for k, v in a.items() if k != "wall_s"} == {k: v for k, v in b.items() if k != "wall_s"}
    assert a["score"] == (a["failures"] if a["balanced"] else 16)
    assert median_score([{"score": 3}, {"score": 16}, {"score": 16}]) == 16.0


# --------------------------------------------------------------------------------------------------
# A real search: Ray with 2 CPUs, ASHA, the held-out comparison, the outputs
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def search(tmp_path_factory: pytest.TempPathFactory, local_ray: None) -> dict[str, Any]:
    import ray

    out = tmp_path_factory.mktemp("tune")
    args = [
        "tune",
        str(BEAM),
        "--param",
        "learner.alpha=loguniform:0.01:10",
        "--samples",
        "4",
        "--seeds",
        "0-1",
        "--held-out",
        "10",
        "--stop-when-balanced",
        "1000",
        "--max-failures",
        str(MAX_FAILURES),
        "--search-seed",
        "0",
        "--concurrency",
        "1",
        "--storage",
        str(out / "storage"),
        "--name",
        "t",
        "--out",
        str(out / "best.toml"),
        "--report",
        str(out / "tune.json"),
        "--plot",
        str(out / "tune.png"),
    ]
    stdout, stderr = io.StringIO(), io.StringIO()
    # The command sets two of Ray Tune's switches in the environment, for its process: put them back.
    saved = {k: os.environ.get(k) for k in ("RAY_AIR_NEW_OUTPUT", "TUNE_DISABLE_SIGINT_HANDLER")}
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            code = main(args)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    assert code == 0, stderr.getvalue()[-3000:]
    assert ray.is_initialized()  # the caller's Ray: used, and left running
    return {
        "dir": out,
        "stdout": stdout.getvalue(),
        "stderr": stderr.getvalue(),
        "report": json.loads((out / "tune.json").read_text()),
    }


def test_the_search_samples_what_the_search_seed_says(search: dict[str, Any]) -> None:
    trials = search["report"]["trials"]
    assert [t["trial"] for t in trials] == list(range(4))
    alphas = [t["params"]["learner.alpha"] for t in trials]
    assert alphas == pytest.approx([0.81449, 0.064470, 0.013272, 0.011209], rel=1e-4)


def test_asha_stops_bad_trials_and_the_best_beats_the_worst(search: dict[str, Any]) -> None:
    report = search["report"]
    trials = report["trials"]
    stopped = [t for t in trials if t["status"] == "stopped"]
    # ASHA stops a trial at its first rung (1 of 2 seeds) that is worse than the median of those
    # recorded there before it: trial 1 against trial 0 alone, trial 2 against trials 0 and 1.
    assert {1, 2} <= {t["trial"] for t in stopped}, trials
    assert trials[0]["status"] == "completed"
    assert all(t["seeds_done"] == 1 for t in stopped)
    assert report["trials_stopped"] == len(stopped)
    best = report["best"]
    worst = max(t["metric"] for t in trials)
    assert best["status"] == "completed" and best["metric"] < worst
    assert best["params"]["learner.alpha"] > 0.1  # found outside the bad region
    # Every stopped trial was worse on seed 0 than the best trial.
    assert all(t["per_seed"][0]["failures"] >= best["per_seed"][0]["failures"] for t in stopped)
    # The metric is the median of the per-seed scores, an unbalanced seed counting max_failures + 1.
    scores = [s["failures"] if s["balanced"] else MAX_FAILURES + 1 for s in best["per_seed"]]
    assert best["metric"] == statistics.median(scores)


def test_the_best_config_loads_and_carries_the_best_trials_values(search: dict[str, Any]) -> None:
    path = search["dir"] / "best.toml"
    config = load_config(path)
    best = search["report"]["best"]
    assert config.learner.alpha == best["params"]["learner.alpha"]  # type: ignore[union-attr]
    assert config.rig.id == "beam-sim-tuned"
    # Only the tuned key and the rig id differ from the input.
    tuned, base = load_toml(path), load_toml(BEAM)
    tuned["rig"]["id"] = base["rig"]["id"]
    tuned["learner"]["alpha"] = base["learner"]["alpha"]
    assert tuned == base


def test_the_held_out_comparison_is_in_the_report_and_on_stdout(search: dict[str, Any]) -> None:
    report = search["report"]
    held = report["held_out"]
    assert held["seeds"] == [10]
    for side in ("best", "default"):
        assert [r["seed"] for r in held[side]["per_seed"]] == [10]
        assert held[side]["metric"] == held[side]["per_seed"][0]["score"]
    assert [r["seed"] for r in report["default"]["tuned_seeds"]["per_seed"]] == [0, 1]
    assert "held-out seeds 10: best " in search["stdout"]
    assert "untuned config" in search["stdout"]
    assert search["stdout"].splitlines()[0].split() == ["trial", "alpha", "failures_to_balance", "status"]


def test_progress_plot_and_tunes_files_stay_where_they_are_told(search: dict[str, Any]) -> None:
    assert "tune: 4/4 done (" in search["stderr"]
    assert (search["dir"] / "tune.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (search["dir"] / "storage" / "t").is_dir()
    assert (search["dir"] / "storage" / "t" / "ray-driver.log").exists()
