"""``hil experiment peg-learning``: controllers, the baselines' failure, the summary and the CLI."""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from hil.experiments import peg_learning
from hil.experiments.peg_controllers import (
    DEFAULT_VARIANT,
    FORCE_SERVO_MM_PER_N,
    VARIANTS,
    OpenLoopPush,
    PDServo,
    command_from_output,
)


def test_paper_outputs_are_absolute_position_commands() -> None:
    """The paper's network: its outputs *are* the position command (zero output = 12 mm below the
    nominal hole's entrance, upright), whatever the sensed pose."""
    paper = VARIANTS["paper"]
    for sensed in (np.zeros(11), np.arange(11.0)):
        np.testing.assert_allclose(command_from_output(paper, np.zeros(5), sensed), [0, 0, -12, 0, 0])
        np.testing.assert_allclose(
            command_from_output(paper, np.array([1, -1, 1, 0.5, -0.5]), sensed), [4, -4, 6, 2.5, -2.5]
        )


def test_knowledge_adding_variants_say_what_they_add() -> None:
    sensed = np.array([4.0, -3.0, 2.0, 5.0, -6.0, 0, 0, 1.0, 0, 0, 0])
    zero = np.zeros(5)
    np.testing.assert_allclose(command_from_output(VARIANTS["relative-steps"], zero, sensed), sensed[:5])
    servo = VARIANTS["axis-servo+descent+bounded"]
    np.testing.assert_allclose(command_from_output(servo, zero, sensed), [0.0, 0.0, 1.75, 0.0, 0.0])
    force = VARIANTS["force-servo+relative-steps"]
    cmd = command_from_output(force, zero, sensed)  # hold 2.5 N: 1.5 N short, so move down
    np.testing.assert_allclose(cmd[:2], sensed[:2])
    assert cmd[2] == pytest.approx(2.0 - 1.5 * FORCE_SERVO_MM_PER_N)
    np.testing.assert_allclose(cmd[3:], [0.0, 0.0])
    assert DEFAULT_VARIANT == "paper"  # the faithful network is the default, never a variant


def test_pd_servo_aligns_before_it_descends() -> None:
    pd = PDServo()
    start = np.array([0.8, -0.4, 3.0, 1.0, 0.0, 0, 0, 0, 0, 0, 0])
    pd.start(start)
    cmd = pd.act(start)
    assert cmd[2] == pytest.approx(3.0)  # not down yet
    assert np.all(np.abs(cmd[:2]) < 0.2) and abs(cmd[3]) < 0.3  # toward the nominal axis
    aligned = np.array([0.01, -0.01, 3.0, 0.02, 0.0, 0, 0, 0, 0, 0, 0])
    assert pd.act(aligned)[2] < -20.0  # then straight down the axis
    push = OpenLoopPush()
    push.start(start)
    np.testing.assert_allclose(push.act(np.zeros(11)), [0.8, -0.4, -30.0, 1.0, 0.0])


def test_baselines_without_learning_fail_in_the_peg_world() -> None:
    """The world is hard enough: pushing down open loop and servoing to the nominal hole both fail
    on the same trials (the acceptance allows at most 20 %; here 8 trials each of a report seed,
    which the full runs put at 2-4 %)."""
    for name in ("open-loop", "pd-servo"):
        r = peg_learning.run_trials(10, 8, name, progress=False)
        assert sum(r["success"]) <= 1, name
        assert max(r["max_penetration_mm"]) <= 0.0175, name
        assert np.mean(r["final_evaluation"]) < 0.8, name  # stuck on the surface, 25 mm short


def test_summary_met_needs_faster_insertions_and_counts_penetration() -> None:
    n = 800
    good = {
        "final_evaluation": [0.97] * n,
        "success": [1.0] * n,
        "steps": [40.0] * 100 + [25.0] * 700,
        "peak_force_n": [1.0] * n,
        "max_penetration_mm": [0.01] * n,
        "max_position_uncertainty_mm": [2.0] * n,
    }
    s = peg_learning.summarize(good, learns=True)
    assert s["met"] and s["window"] == [400, 800] and s["max_penetration_mm"] == pytest.approx(0.01)
    slow = {**good, "steps": [25.0] * 100 + [40.0] * 700}  # evaluation and success fine, but slower
    assert not peg_learning.summarize(slow, learns=True)["met"]
    weak = {**good, "final_evaluation": [0.94] * n}
    assert not peg_learning.summarize(weak, learns=True)["met"]
    assert "met" not in peg_learning.summarize(good, learns=False)


def test_cli_run_writes_summary_and_figure(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    peg_learning.add_arguments(parser)
    args = parser.parse_args(
        [
            "--seed",
            "3",
            "--trials",
            "3",
            "--controllers",
            "learner,open-loop,pd-servo",
            "--jobs",
            "1",
            "--summary",
            str(tmp_path / "s.json"),
            "--plots",
            str(tmp_path),
            "--quiet",
        ]
    )
    assert peg_learning.run(args) == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["seeds"] == [3]
    assert set(summary["per_seed"]["3"]) == {"learner", "open-loop", "pd-servo"}
    assert len(summary["per_seed"]["3"]["learner"]["per_trial"]["steps"]) == 3
    assert summary["variant"]["name"] == "paper"
    assert (tmp_path / "peg_learning_seed3.png").exists()
    bad = parser.parse_args(["--controllers", "learner,nobody", "--quiet"])
    assert peg_learning.run(bad) == 2


def test_a_killed_run_resumes_from_its_results_and_refuses_other_options(tmp_path: Path) -> None:
    """Each finished (seed, controller) run is in the results file at once; --resume reuses them and
    refuses the results of other options."""
    from hil.experiments.executor import SeamError

    variant = VARIANTS[DEFAULT_VARIANT]
    results = tmp_path / "peg.jsonl"
    run = functools.partial(
        peg_learning.run_experiment, [2], 2, ["open-loop", "pd-servo"], variant, jobs=1, progress=False
    )
    first = run(results=results)
    lines = results.read_text().splitlines()
    assert sorted(json.loads(line)["unit"] for line in lines[1:]) == ["2/open-loop", "2/pd-servo"]
    # Mark the stored open-loop run so reuse is visible; drop the pd-servo one (as a kill would).
    stored = json.loads(lines[1])
    stored["result"]["wall_time_s"] = -1.0
    results.write_text("\n".join([lines[0], json.dumps(stored)]) + "\n")
    again = run(results=results, resume=True)
    reused, redone = sorted(again["per_seed"]["2"].items(), key=lambda kv: kv[1]["wall_time_s"])
    assert reused[1]["wall_time_s"] == -1.0 and redone[1]["wall_time_s"] >= 0.0
    assert again["per_seed"]["2"][redone[0]]["per_trial"] == first["per_seed"]["2"][redone[0]]["per_trial"]
    # Other options (here the trial count) never mix with results made with different ones.
    with pytest.raises(SeamError, match="another run's"):
        peg_learning.run_experiment(
            [2], 3, ["open-loop"], variant, jobs=1, progress=False, results=results, resume=True
        )


def _fixed_trials(controller: str, n: int, seed: int = 0) -> list[tuple[bool, int]]:
    """``n`` trials of one controller, each starting with the peg 5 mm inside the bore (no offset)."""
    from hil.experiments.peg_controllers import make_controller
    from sim_backends.bullet.peg import PegWorld
    from sim_backends.tasks.peg import PegTask

    ctl = make_controller(controller, VARIANTS["paper"], seed)
    task = PegTask()
    out = []
    with PegWorld(seed=seed) as world:
        for _ in range(n):
            sensed = world.reset(np.array([0.0, 0.0, -5.0, 0.0, 0.0]), bias_mm=np.zeros(2))
            task.reset()
            ctl.start(sensed)
            while True:
                sensed = world.step(ctl.act(sensed))
                ev = task.evaluate(sensed, world.inserted())
                ctl.learn(ev.reinforcement, sensed, ev.done)
                if ev.done:
                    break
            out.append((ev.success, ev.steps))
    return out


def test_the_paper_network_learns_what_the_evaluation_rewards_at_once() -> None:
    """The mechanism the learning curve rests on: with the peg started inside the bore, pushing it
    deeper raises the paper's evaluation at once, and the SRV network learns it within a few
    trials (measured, seeds 0-2: 1-4 of the first 5 trials, then 5 of 5 in about 21 steps); the
    untrained network holds its initial command (12 mm deep) and never finishes. What it cannot
    learn in the honest world is the search for the hole, whose reward comes only at the drop."""
    learner = _fixed_trials("learner", 12)
    assert all(ok for ok, _ in learner[-4:])
    assert np.mean([steps for _, steps in learner[-4:]]) < 40
    untrained = _fixed_trials("untrained", 4)
    assert not any(ok for ok, _ in untrained)


def test_trials_show_progress_as_plain_lines_off_a_terminal(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """stderr captured (not a terminal): plain lines, the trial and the time left, and a line per run."""
    import functools

    from hil.common.progress import ProgressLine

    monkeypatch.setattr(peg_learning, "ProgressLine", functools.partial(ProgressLine, every_s=1e-9))
    variant = VARIANTS[DEFAULT_VARIANT]
    peg_learning.run_experiment([2], 3, ["open-loop"], variant, jobs=1, progress=True)
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert [line for line in lines if "seed 2 open-loop: trial 1/3" in line and "s left" in line], err
    assert not [line for line in lines if "trial 3/3" in line]  # the run's own line says it is done
    assert [line for line in lines if "seed 2/open-loop: done in" in line and "[1/1" in line], err


@pytest.mark.parametrize("trials", [1, 6, 30, 800])
def test_the_summary_plot_is_labelled_for_the_trials_it_shows(trials: int) -> None:
    """A short run (--trials under 800) is labelled for what it is: the means' window in the title,
    the reported window shaded and named as the summary line names it, whole trials on the x axis."""
    rng = np.random.default_rng(0)
    per_trial = {
        "final_evaluation": rng.uniform(0.3, 1.0, trials).tolist(),  # below the full run's 0.5 floor
        "success": rng.integers(0, 2, trials).astype(float).tolist(),
        "steps": rng.integers(10, 101, trials).astype(float).tolist(),
    }
    summary = {
        "seeds": [0],
        "trials": trials,
        "controllers": ["learner", "open-loop"],
        "variant": {"name": DEFAULT_VARIANT},
        "per_seed": {"0": {c: {"first_trial": 0, "per_trial": per_trial} for c in ("learner", "open-loop")}},
    }
    fig = peg_learning.seeds_figure([summary])
    try:
        title = fig.get_suptitle()
        evaluation, success, steps = fig.axes
        window = peg_learning.window_start(trials)
        means = "one trial" if trials == 1 else f"{min(trials, peg_learning.SMOOTH)}-trial means"
        assert means in title, title
        labels = [t.get_text() for t in success.get_legend().get_texts()]
        assert f"window: trials {window}-{trials}" in labels
        assert evaluation.get_xlim() == (0.5, trials + 0.5)
        assert all(float(t).is_integer() for t in evaluation.get_xticks())
        lowest = min(float(np.min(line.get_ydata())) for line in evaluation.get_lines())
        assert evaluation.get_ylim()[0] <= lowest  # no curve cut off below
        assert steps.get_xlabel() == "trial"
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
