"""``hil experiment ppo-beam``: PPO (stable-baselines3) on the simulated beam, against the SRV actor-critic.

What users would pick instead of the project's learners: stable-baselines3's PPO with an ``MlpPolicy``,
default hyperparameters, on CPU, trained on ``gymnasium.make("hil/BallBeam-v0")`` (the same simulated
rig, config ``deploy/beam-sim.toml``, as ``hil experiment beam-learning``). The criterion is the SRV
experiment's: the run stops at the first episode in which the ball has stayed up for ``--balance``
(default 12,000) consecutive ticks of 50 ms (10 min of rig time) without a failure, counted while
learning (PPO's stochastic policy, as the SRV learner explores while it learns). The summary reports
environment steps (ticks), failures (episodes ended by ``terminated``, the task's failure), wall time
and this process's CPU time to the criterion, or that it was not reached within ``--max-steps`` /
``--max-wall`` with the longest episode seen. After the run, one deterministic episode (the policy's
mean action, no learning) of up to ``--balance`` ticks is run from a fresh rig and its length
reported, as a check of what was learned.

Differences from the SRV run, which the numbers must be read with:

* The registered id carries ``max_episode_steps=1200`` (60 s); an episode could then never reach
  12,000 ticks, so the env is made with ``max_episode_steps=--balance``: an episode that reaches the
  time limit is exactly one that balanced, and the run stops there.
* After a failure the env is ``reset`` (the simulated rig is rebuilt, the ball placed anew); the SRV
  session instead runs the task's recovery manoeuvre, whose ticks count in its ``ticks``. PPO's steps
  are all policy-controlled.
* ``torch.set_num_threads(1)`` by default (``--torch-threads``): the 64x64 MLP gains nothing from
  more threads and the machine's 2 cores are shared.

The dependencies are an optional extra, installed into a separate venv so the project's venv (and CI)
stay lean. Install a CPU-only torch first (from the PyTorch index where it is reachable, or a local
``torch-*+cpu`` wheel), then the extra; plain PyPI torch also works but pulls the CUDA wheels (GBs)::

    python3.11 -m venv var/ppo-venv
    var/ppo-venv/bin/pip install torch --index-url https://download.pytorch.org/whl/cpu   # or a +cpu wheel
    var/ppo-venv/bin/pip install -e '.[ppo]'
    var/ppo-venv/bin/python -m hil.experiments.ppo_beam --seed 0 --json var/ppo/ppo-seed0.json

``--seeds 0-4`` trains several seeds on the executor seam (:mod:`hil.experiments.executor`:
``--executor``, ``--results``, ``--resume``; the ``ppo`` extra must be on every node that runs
one); ``--json`` then holds ``per_seed``. With ``--max-wall`` a seed's result depends on the
machine's speed, not only on the seed.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

BALANCE_TICKS = 12_000  # seed 000's criterion, as in beam-learning's --stop-when-balanced
PROGRESS_EVERY = 50_000  # env steps between progress lines on stderr


def _require_sb3() -> None:
    """Fail with the install line rather than a bare ImportError.

    Raises:
        SystemExit: if stable-baselines3 or torch is not importable.
    """
    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise SystemExit(
            f"ppo-beam needs the optional 'ppo' extra ({exc.name} is missing): "
            "pip install -e '.[ppo]' (into a separate venv, see hil/experiments/ppo_beam.py)"
        ) from exc


def make_env(balance_ticks: int) -> Any:
    """``hil/BallBeam-v0`` with a time limit of ``balance_ticks`` (so an episode can reach the criterion)."""
    import gymnasium

    import sim_backends.gym_envs  # noqa: F401  (registers hil/BallBeam-v0)

    return gymnasium.make("hil/BallBeam-v0", max_episode_steps=balance_ticks)


def _callback_class() -> type:
    """The criterion callback; defined lazily so importing this module does not need stable-baselines3."""
    from stable_baselines3.common.callbacks import BaseCallback

    class BalanceCallback(BaseCallback):
        """Counts env steps, failures and the current run; stops at the criterion or a limit.

        The run length is the SRV session's ``run_ticks``: steps since the last episode start without a
        failure; a failure is an episode ended by ``terminated`` (not by the time limit).
        """

        def __init__(self, balance_ticks: int, max_wall_s: float | None, progress: bool) -> None:
            super().__init__()
            self.balance_ticks = balance_ticks
            self.max_wall_s = max_wall_s
            self.progress = progress
            self.steps = 0
            self.failures = 0
            self.episodes = 0
            self.run_ticks = 0
            self.longest_run_ticks = 0
            self.episode_ticks: list[int] = []  # length of each failed episode (Fig. 12's y axis)
            self.balanced = False
            self.stop_reason: str | None = None
            self.t0 = time.monotonic()
            self.cpu0 = time.process_time()
            self.wall_to_balance_s: float | None = None
            self.cpu_to_balance_s: float | None = None
            self.steps_to_balance: int | None = None

        def _on_training_start(self) -> None:
            self.t0 = time.monotonic()
            self.cpu0 = time.process_time()

        def _on_step(self) -> bool:
            # One env (DummyVecEnv of 1): dones/infos have one entry.
            done = bool(self.locals["dones"][0])
            info = self.locals["infos"][0]
            self.steps += 1
            # As Session counts: a failure tick ends the run and is not part of it.
            if done and not info.get("TimeLimit.truncated", False):
                self.failures += 1
                self.episode_ticks.append(self.run_ticks)
                self.run_ticks = 0
            else:
                self.run_ticks += 1
                self.longest_run_ticks = max(self.longest_run_ticks, self.run_ticks)
                if self.run_ticks >= self.balance_ticks:
                    self.balanced = True
                    self.stop_reason = "balanced"
                    self.steps_to_balance = self.steps
                    self.wall_to_balance_s = time.monotonic() - self.t0
                    self.cpu_to_balance_s = time.process_time() - self.cpu0
                    return False
            if done:
                self.episodes += 1
                self.run_ticks = 0  # a time limit shorter than the criterion also starts a new run
            if self.progress and self.steps % PROGRESS_EVERY == 0:
                wall = time.monotonic() - self.t0
                print(
                    f"ppo-beam: {self.steps:>9} steps  failures {self.failures:>6}  "
                    f"longest {self.longest_run_ticks:>6}  {wall:>7.0f} s  {self.steps / wall:>6.0f} steps/s",
                    file=sys.stderr,
                    flush=True,
                )
            if self.max_wall_s is not None and time.monotonic() - self.t0 >= self.max_wall_s:
                self.stop_reason = "max_wall"
                return False
            return True

    return BalanceCallback


def evaluate_deterministic(model: Any, balance_ticks: int, seed: int) -> dict[str, Any]:
    """One episode of the policy's mean action, from a fresh rig (``reset(seed=seed)``), no learning.

    Returns:
        ``ticks`` (until failure or ``balance_ticks``) and ``failed``.
    """
    env = make_env(balance_ticks)
    try:
        obs, _ = env.reset(seed=seed)
        ticks = 0
        failed = False
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, _ = env.step(action)
            ticks += 1
            if terminated or truncated:
                failed = bool(terminated)
                break
        return {"ticks": ticks, "failed": failed}
    finally:
        env.close()


def train(
    seed: int,
    *,
    balance_ticks: int = BALANCE_TICKS,
    max_steps: int = 2_000_000,
    max_wall_s: float | None = None,
    torch_threads: int = 1,
    progress: bool = True,
    final_eval: bool = True,
) -> dict[str, Any]:
    """Train PPO from scratch with ``seed`` until the criterion, ``max_steps`` or ``max_wall_s``.

    Args:
        seed: seeds PPO (torch, numpy, action sampling) and the env's reset sequence.
        balance_ticks: consecutive ticks without failure that count as balanced.
        max_steps: env-step budget (PPO rounds it up to a whole rollout of ``n_steps``).
        max_wall_s: wall-time budget, s (None: none).
        torch_threads: ``torch.set_num_threads``.
        final_eval: run the deterministic check episode afterwards.

    Returns:
        The summary (see the module docstring).

    Raises:
        SystemExit: if the optional dependencies are missing.
    """
    _require_sb3()
    import stable_baselines3
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(torch_threads)
    env = make_env(balance_ticks)
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    callback = _callback_class()(balance_ticks, max_wall_s, progress)
    t0, cpu0 = time.monotonic(), time.process_time()
    model.learn(total_timesteps=max_steps, callback=callback)
    wall = time.monotonic() - t0
    stop_reason = callback.stop_reason or "max_steps"
    summary: dict[str, Any] = {
        "experiment": "ppo-beam",
        "learner": "sb3-ppo",
        "seed": seed,
        "balance_ticks": balance_ticks,
        "max_steps": max_steps,
        "max_wall_s": max_wall_s,
        "balanced": callback.balanced,
        "stop_reason": stop_reason,
        "steps": callback.steps,
        "failures": callback.failures,
        "episodes": callback.episodes,
        "longest_run_ticks": callback.longest_run_ticks,
        "steps_to_balance": callback.steps_to_balance,
        "wall_to_balance_s": callback.wall_to_balance_s,
        # CPU time of this process (env and torch, 1 thread by default): less sensitive than wall time to
        # other load on a shared machine.
        "cpu_to_balance_s": callback.cpu_to_balance_s,
        "cpu_s": round(time.process_time() - cpu0, 2),
        "wall_s": round(wall, 2),
        "steps_per_s": round(callback.steps / wall, 1) if wall > 0 else None,
        "hyperparameters": {
            "policy": "MlpPolicy",
            "n_steps": model.n_steps,
            "batch_size": model.batch_size,
            "n_epochs": model.n_epochs,
            "gamma": model.gamma,
            "learning_rate": model.learning_rate,
        },
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
        },
        "episode_ticks": callback.episode_ticks,
    }
    env.close()
    if final_eval:
        summary["deterministic_eval"] = evaluate_deterministic(model, balance_ticks, seed + 1_000_003)
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options, for the CLI's ``experiment ppo-beam`` sub-parser."""
    parser.add_argument("--seed", type=int, default=0, help="seed of PPO and the env (default 0)")
    parser.add_argument(
        "--max-steps", type=int, default=2_000_000, metavar="N", help="env-step budget (default 2,000,000)"
    )
    parser.add_argument("--max-wall", type=float, metavar="S", help="wall-time budget, s (default none)")
    parser.add_argument(
        "--balance", type=int, default=BALANCE_TICKS, metavar="N", help="ticks that count as balanced"
    )
    parser.add_argument("--torch-threads", type=int, default=1, metavar="N", help="torch threads (default 1)")
    parser.add_argument("--no-eval", action="store_true", help="skip the deterministic check episode")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the summary JSON here")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    from hil.experiments.executor import add_seed_arguments

    add_seed_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0, 1 if a seed raised).

    Raises:
        SystemExit: if the optional dependencies are missing.
        SeamError: for a bad ``--seeds`` or ``--executor``, or ``--resume`` on another run's results.
    """
    import functools

    from hil.common.files import write_json_atomic
    from hil.experiments.executor import Unit, one_or_many, run_units, seam_from_args, seeds_of

    seeds = seeds_of(args)
    spec, results = seam_from_args(args, "ppo-beam", args.json, args.jobs)
    _require_sb3()  # here, in one line, rather than once per seed from the workers
    train_one = functools.partial(
        train,
        balance_ticks=args.balance,
        max_steps=args.max_steps,
        max_wall_s=args.max_wall,
        torch_threads=args.torch_threads,
        progress=not args.quiet and spec.kind == "local" and spec.jobs == 1,
        final_eval=not args.no_eval,
    )
    options = {
        "balance_ticks": args.balance,
        "max_steps": args.max_steps,
        "max_wall_s": args.max_wall,
        "torch_threads": args.torch_threads,
        "final_eval": not args.no_eval,
    }
    finished = run_units(
        "ppo-beam",
        [Unit(str(seed), seed, functools.partial(train_one, seed)) for seed in seeds],
        options,
        executor=spec,
        results=results,
        resume=args.resume,
        quiet=args.quiet or len(seeds) == 1,
        metric=lambda r: float(r["failures"]) if r["balanced"] else math.inf,
        metric_name="failures to balance",
        describe=lambda _k, r: f"{'balanced' if r['balanced'] else 'NOT balanced'}, {r['failures']} failures",
    )
    if args.json is not None:
        write_json_atomic(args.json, one_or_many("ppo-beam", seeds, finished))
    for seed in seeds:
        if str(seed) in finished.results:
            _report(args, seed, finished.results[str(seed)])
    return finished.exit_code("ppo-beam")


def _report(args: argparse.Namespace, seed: int, summary: dict[str, Any]) -> None:
    """One seed's verdict line on stderr."""
    if summary["balanced"]:
        verdict = (
            f"balanced {args.balance} ticks after {summary['steps_to_balance']} steps, "
            f"{summary['failures']} failures, {summary['wall_to_balance_s']:.0f} s wall, "
            f"{summary['cpu_to_balance_s']:.0f} s CPU"
        )
    else:
        verdict = (
            f"not balanced within {summary['steps']} steps / {summary['wall_s']:.0f} s "
            f"({summary['stop_reason']}); {summary['failures']} failures, "
            f"longest run {summary['longest_run_ticks']} ticks"
        )
    det = summary.get("deterministic_eval")
    check = f"; deterministic check {det['ticks']} ticks" if det else ""
    print(f"ppo-beam: seed {seed}: {verdict}{check}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m``); ``hil experiment`` calls :func:`run` directly."""
    parser = argparse.ArgumentParser(prog="ppo-beam", description=__doc__)
    add_arguments(parser)
    from hil.experiments.executor import one_line_errors

    with one_line_errors("ppo-beam"):
        return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
