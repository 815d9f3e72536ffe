"""``hil.experiments.ppo_beam``: the env it trains on, the missing-extra message, and (with the optional
``ppo`` extra installed) the criterion counting on a short real PPO run."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from hil.experiments import ppo_beam

HAVE_SB3 = importlib.util.find_spec("stable_baselines3") is not None and importlib.util.find_spec("torch")


def test_env_time_limit_is_the_criterion() -> None:
    """The registered 1200-step limit is lifted to the criterion, so an episode can reach it."""
    env = ppo_beam.make_env(1500)
    try:
        assert env.spec is not None and env.spec.max_episode_steps == 1500
        env.reset(seed=0)
        # Holding the beam level drops the ball off an end: a failure (terminated), not the time limit.
        ticks, terminated, truncated = 0, False, False
        while not (terminated or truncated):
            _, reward, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
            ticks += 1
        assert terminated and not truncated and ticks < 1500 and reward == -1.0
    finally:
        env.close()


@pytest.mark.skipif(bool(HAVE_SB3), reason="the optional ppo extra is installed")
def test_missing_extra_names_the_install() -> None:
    with pytest.raises(SystemExit, match=r"pip install -e '\.\[ppo\]'"):
        ppo_beam.train(0, max_steps=10)


def test_short_run_counts_like_the_session() -> None:
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch")
    # An untrained policy's luckier episodes reach 100 ticks (seed 1: in its first rollout, ~800 steps), so
    # this checks the counting, not learning; the zero-voltage policy fails within 142-579 ticks.
    balance = 100
    s = ppo_beam.train(1, balance_ticks=balance, max_steps=20_480, progress=False)
    assert s["balanced"] and s["stop_reason"] == "balanced"
    assert s["steps_to_balance"] == s["steps"] and s["longest_run_ticks"] == balance
    assert s["failures"] == len(s["episode_ticks"]) == s["episodes"]
    assert all(t < balance for t in s["episode_ticks"])
    # Every step is in a failed episode (its run plus the failure tick) or in the final, balanced run.
    assert sum(t + 1 for t in s["episode_ticks"]) + balance == s["steps"]
    assert s["deterministic_eval"]["ticks"] <= balance


def test_seeds_go_through_the_executor_seam(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--seeds runs each seed as a unit of the seam: one line per seed in the results file, the
    summary's per_seed, --resume running nothing again. PPO itself (the optional extra) is replaced
    by a function of the seed so that this runs without it; the real one is above."""
    import argparse
    import json

    calls: list[int] = []

    def train(seed: int, **_: object) -> dict[str, object]:
        calls.append(seed)
        return {"seed": seed, "balanced": seed % 2 == 0, "failures": 10 * seed, "steps": 100 + seed,
                "steps_to_balance": 100 + seed, "wall_to_balance_s": 1.0, "cpu_to_balance_s": 1.0,
                "wall_s": 1.0, "stop_reason": "balanced", "longest_run_ticks": 5}  # fmt: skip

    monkeypatch.setattr(ppo_beam, "train", train)
    monkeypatch.setattr(ppo_beam, "_require_sb3", lambda: None)
    parser = argparse.ArgumentParser()
    ppo_beam.add_arguments(parser)
    out = tmp_path / "ppo.json"
    args = ["--seeds", "3-5", "--no-eval", "--quiet", "--json", str(out)]
    assert ppo_beam.run(parser.parse_args(args)) == 0
    assert sorted(calls) == [3, 4, 5]
    lines = (tmp_path / "ppo.jsonl").read_text().splitlines()
    assert sorted(json.loads(line)["unit"] for line in lines[1:]) == ["3", "4", "5"]
    summary = json.loads(out.read_text())
    assert summary["seeds"] == [3, 4, 5] and summary["per_seed"]["4"]["failures"] == 40
    assert ppo_beam.run(parser.parse_args([*args, "--resume"])) == 0
    assert sorted(calls) == [3, 4, 5]  # nothing ran again
