"""``hil experiment snake-headlift``: CACLA + RBF learns to lift PIKo's head (seed 002), in pybullet.

1. **Maximum reachable head height** (the reference), by a documented search over the pitch joints
   (yaw 0): a coarse grid of ``GRID_DEG`` per joint (5^4 = 625 poses), each commanded from the start
   pose through the same servos and held for ``SETTLE_S``; a pose counts only if it is *statically
   reached*: the head moved less than ``STATIC_TOL_M`` over the last ``STATIC_WINDOW_S`` and the
   joints are within ``JOINT_TOL_RAD`` of the targets (not sagging under the 11.5 Nm limit). Then a
   coordinate-wise local refinement (steps 10, 5, 2.5 deg, each joint +-, accept improvements) from
   the best ``REFINE_STARTS`` grid poses. The best pose tips the tail up as a counterweight (the
   robot balances on its middle module); the maximum with the tail kept on the ground is searched
   and reported too.
2. **Learning**: CACLA (learners.cacla) over a Gaussian RBF network on the head's (x', z)
   (hil.tasks.snake), outputs V and one target angle per active pitch joint, Gaussian exploration
   with a decaying sigma; reward = height gained per step; ``--episodes`` episodes of fixed length.
   The head height at the end of every episode is recorded; every ``--eval-every`` episodes (and at
   the end) one greedy episode (no exploration) measures what has been learned.

   Action range: by default the policy asks for pitch angles in [0, 75] deg (``--min-angle 0``), not
   the full +-75 deg. With the full range (``--min-angle -75``) some seeds (seed 1) fall into a local
   optimum early: bending down arches the body and lifts the head ~3 cm, and from that arched pose
   every exploratory step towards an upward bend first loses height (28 deg/s moves a joint only
   14 deg per 0.5 s step), so the TD error is never positive and CACLA never leaves it. The maximum
   found by the search uses only upward bends, so the restriction does not exclude the optimum.

The summary reports the maximum, the final greedy ("learned") height, their ratio against the 90 %
acceptance target, and wall times. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

GRID_DEG = (-75.0, -37.5, 0.0, 37.5, 75.0)
SETTLE_S = 4.0  # 75 deg at 28 deg/s takes 2.7 s
STATIC_WINDOW_S = 0.5
STATIC_TOL_M = 0.001
JOINT_TOL_RAD = math.radians(3.0)
REFINE_STEPS_DEG = (10.0, 5.0, 2.5)
REFINE_STARTS = 3
TARGET_FRACTION = 0.9
TAIL_GROUND_M = 0.045  # tail centre below this: the tail module still lies on the ground (0.040 flat)
JOINT_LIMIT = math.radians(75.0)  # sim_backends.bullet.snake.JOINT_LIMIT_RAD, without importing pybullet


def hold_pose(snake: Any, pitch_rad: np.ndarray) -> tuple[float, bool, float]:
    """Command ``pitch_rad`` from the start pose.

    Returns:
        (settled head height m, statically reached, settled tail centre height m).
    """
    snake.reset()
    snake.set_targets(pitch_rad)
    snake.step(SETTLE_S - STATIC_WINDOW_S)
    before = snake.head_height_m()
    snake.step(STATIC_WINDOW_S)
    after = snake.head_height_m()
    reached = np.all(
        np.abs(snake.joint_angles()[: len(pitch_rad)] - np.clip(pitch_rad, -JOINT_LIMIT, JOINT_LIMIT))
        < JOINT_TOL_RAD
    )
    tail_z = float(snake.module_positions()[0, 2])
    return after, bool(abs(after - before) < STATIC_TOL_M and reached), tail_z


def _refine(
    snake: Any, starts: list[tuple[float, tuple[float, ...]]], admissible: Any
) -> tuple[float, tuple[float, ...], int]:
    """Coordinate-wise hill climbing from each start; returns (height m, pose deg, poses evaluated)."""
    limit = math.degrees(JOINT_LIMIT)
    best_h, best_pose = starts[0]
    evaluated = 0
    for h0, start in starts[:REFINE_STARTS]:
        h, pose = h0, list(start)
        for step in REFINE_STEPS_DEG:
            improved = True
            while improved:
                improved = False
                for j in range(len(pose)):
                    for sign in (1.0, -1.0):
                        cand = list(pose)
                        cand[j] = min(max(cand[j] + sign * step, -limit), limit)
                        if cand == pose:
                            continue
                        hc, ok, tail_z = hold_pose(snake, np.radians(cand))
                        evaluated += 1
                        if ok and admissible(tail_z) and hc > h + 1e-4:
                            h, pose, improved = hc, cand, True
        if h > best_h:
            best_h, best_pose = h, tuple(pose)
    return best_h, tuple(best_pose), evaluated


def search_maximum(snake: Any, log: Any = None) -> dict[str, Any]:
    """Coarse grid + local refinement over the four pitch joints (see the module docstring).

    Two maxima: any statically reached pose (the reference for the learner, whose policy may tip the
    tail up as a counterweight), and the poses that keep the tail module on the ground (its centre
    below ``TAIL_GROUND_M``), reported for comparison.
    """
    from sim_backends.bullet.snake import N_JOINTS

    t0 = time.monotonic()
    scored: list[tuple[float, tuple[float, ...]]] = []
    grounded: list[tuple[float, tuple[float, ...]]] = []
    evaluated = 0
    for pose in itertools.product(GRID_DEG, repeat=N_JOINTS):
        h, ok, tail_z = hold_pose(snake, np.radians(pose))
        evaluated += 1
        if ok:
            scored.append((h, pose))
            if tail_z < TAIL_GROUND_M:
                grounded.append((h, pose))
    scored.sort(reverse=True)
    grounded.sort(reverse=True)
    if log:
        log(f"grid: {evaluated} poses, {len(scored)} static, best {scored[0][0]:.4f} m at {scored[0][1]}")
    best_h, best_pose, n = _refine(snake, scored, lambda _z: True)
    evaluated += n
    g_h, g_pose, n = _refine(snake, grounded, lambda z: z < TAIL_GROUND_M)
    evaluated += n
    _, _, tail_z = hold_pose(snake, np.radians(best_pose))
    if log:
        log(
            f"refined: best {best_h:.4f} m at {tuple(round(a, 1) for a in best_pose)} deg (tail centre at "
            f"{tail_z:.3f} m); tail on the ground: {g_h:.4f} m at {tuple(round(a, 1) for a in g_pose)}"
        )
    return {
        "max_head_height_m": best_h,
        "pose_pitch_deg": list(best_pose),
        "tail_height_at_max_m": tail_z,
        "grid_best_m": scored[0][0],
        "grid_best_pose_deg": list(scored[0][1]),
        "max_tail_on_ground_m": g_h,
        "pose_tail_on_ground_deg": list(g_pose),
        "poses_evaluated": evaluated,
        "wall_s": time.monotonic() - t0,
    }


def run_episode(task: Any, agent: Any, *, learn: bool) -> float:
    """One episode; with ``learn`` the agent explores and updates, else it acts greedily. Returns z, m."""
    s = task.reset()
    done = False
    while not done:
        a = agent.act(s) if learn else agent.greedy(s)
        s, r, done = task.step(a)
        if learn:
            agent.learn(r, s, done)
    return task.head_height_m


def learn(
    snake: Any,
    *,
    seed: int,
    episodes: int,
    eval_every: int,
    config: Any,
    hyper: dict[str, float],
    log: Any = None,
) -> dict[str, Any]:
    """CACLA + RBF over ``episodes`` episodes; returns heights per episode and greedy evaluations."""
    from hil.tasks.snake import STATE_HIGH, STATE_LOW, HeadLiftTask
    from learners.cacla import CACLA, RBFNetwork

    task = HeadLiftTask(snake, config)
    m = config.active_joints
    # Squared-distance, normalised RBF: with eq. (3.1) as printed, the 0.05 m spacing gives practically
    # non-overlapping nodes (learners.cacla docstring) and states between centres would get no action.
    net = RBFNetwork(STATE_LOW, STATE_HIGH, hyper["spacing"], 1 + m, squared_distance=True, normalize=True)
    updates = episodes * config.steps
    decay = (hyper["sigma_min"] / hyper["sigma"]) ** (1.0 / max(1, updates)) if hyper["sigma"] > 0 else 1.0
    agent = CACLA(
        net,
        np.random.default_rng(seed),
        alpha=hyper["alpha"],
        beta=hyper["beta"],
        gamma=hyper["gamma"],
        sigma=hyper["sigma"],
        sigma_decay=decay,
        sigma_min=hyper["sigma_min"],
        action_low=task.action_low,
        action_high=task.action_high,
    )
    t0 = time.monotonic()
    heights: list[float] = []
    evals: list[tuple[int, float]] = []
    for ep in range(1, episodes + 1):
        heights.append(run_episode(task, agent, learn=True))
        if ep % eval_every == 0 or ep == episodes:
            evals.append((ep, run_episode(task, agent, learn=False)))
            if log:
                log(
                    f"episode {ep}/{episodes}: explore {heights[-1]:.4f} m, greedy {evals[-1][1]:.4f} m, "
                    f"sigma {agent.sigma:.3f}, {time.monotonic() - t0:.0f} s"
                )
    greedy_pose = np.degrees(task.snake.joint_angles()[:4]).round(1).tolist()
    greedy_tail_m = float(task.snake.module_positions()[0, 2])
    return {
        "episode_head_height_m": heights,
        "greedy_eval": [{"episode": e, "head_height_m": h} for e, h in evals],
        "learned_head_height_m": evals[-1][1],
        "best_greedy_head_height_m": max(h for _, h in evals),
        "learned_final_pitch_deg": greedy_pose,
        "learned_final_tail_height_m": greedy_tail_m,
        "wall_s": time.monotonic() - t0,
        "hyperparameters": agent.hyperparameters(),
    }


def plot(result: dict[str, Any], maximum: float | None, path: Path, title: str) -> None:
    """Head height per episode (exploring and greedy) against the maximum reachable."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    h = result["episode_head_height_m"]
    ax.plot(range(1, len(h) + 1), h, ".", ms=3, alpha=0.5, label="end of episode (exploring)")
    ev = result["greedy_eval"]
    ax.plot([e["episode"] for e in ev], [e["head_height_m"] for e in ev], "o-", label="greedy policy")
    if maximum is not None:
        ax.axhline(maximum, color="k", ls="--", label=f"maximum reachable {maximum:.3f} m")
        ax.axhline(TARGET_FRACTION * maximum, color="r", ls=":", label="90 % of maximum")
    ax.set_xlabel("episode")
    ax.set_ylabel("head height, m")
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options, for the CLI's ``experiment snake-headlift`` sub-parser."""
    parser.add_argument("--seed", type=int, default=0, help="seed of the exploration noise")
    parser.add_argument("--episodes", type=int, default=500, help="learning episodes")
    parser.add_argument("--steps", type=int, default=8, help="actions per episode")
    parser.add_argument("--period", type=float, default=0.5, metavar="S", help="action hold time, s")
    parser.add_argument("--active-joints", type=int, default=4, help="pitch joints learned, from the head")
    parser.add_argument(
        "--min-angle", type=float, default=0.0, metavar="DEG", help="lowest pitch target (-75 = full range)"
    )
    parser.add_argument("--eval-every", type=int, default=25, help="greedy evaluation every N episodes")
    parser.add_argument("--alpha", type=float, default=1.0, help="actor learning rate")
    parser.add_argument("--beta", type=float, default=0.2, help="critic learning rate")
    parser.add_argument("--gamma", type=float, default=0.95, help="discount")
    parser.add_argument("--sigma", type=float, default=0.4, help="initial exploration sigma, rad")
    parser.add_argument("--sigma-min", type=float, default=0.05, help="final exploration sigma, rad")
    parser.add_argument("--spacing", type=float, default=0.05, help="RBF centre spacing, m")
    parser.add_argument("--no-search", action="store_true", help="skip the maximum search")
    parser.add_argument("--summary", type=Path, metavar="PATH", help="write the summary JSON here")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write snake_headlift.png here")


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0)."""
    from hil.cli import write_json_atomic
    from hil.tasks.snake import HeadLiftConfig
    from sim_backends.bullet.snake import BulletSnake

    def log(msg: str) -> None:
        print(f"snake-headlift: {msg}", file=sys.stderr, flush=True)

    t0 = time.monotonic()
    config = HeadLiftConfig(
        steps=args.steps,
        control_period_s=args.period,
        active_joints=args.active_joints,
        min_angle_rad=math.radians(args.min_angle),
    )
    hyper = {
        "alpha": args.alpha,
        "beta": args.beta,
        "gamma": args.gamma,
        "sigma": args.sigma,
        "sigma_min": args.sigma_min,
        "spacing": args.spacing,
    }
    with BulletSnake() as snake:
        search = None if args.no_search else search_maximum(snake, log)
        result = learn(
            snake, seed=args.seed, episodes=args.episodes, eval_every=args.eval_every, config=config,
            hyper=hyper, log=log,
        )  # fmt: skip
    maximum = None if search is None else search["max_head_height_m"]
    learned = result["learned_head_height_m"]
    fraction = None if maximum is None else learned / maximum
    summary = {
        "seed": args.seed,
        "episodes": args.episodes,
        "task": {"steps": config.steps, "control_period_s": config.control_period_s,
                 "active_joints": config.active_joints, "min_angle_deg": args.min_angle},
        "maximum": search,
        "learning": result,
        "learned_head_height_m": learned,
        "max_head_height_m": maximum,
        "learned_fraction_of_max": fraction,
        "target_fraction": TARGET_FRACTION,
        "target_met": None if fraction is None else bool(fraction >= TARGET_FRACTION),
        "wall_s": time.monotonic() - t0,
    }  # fmt: skip
    if args.summary is not None:
        write_json_atomic(args.summary, summary)
    if args.plots is not None:
        plot(
            result, maximum, args.plots / "snake_headlift.png", f"PIKo head lift, CACLA+RBF, seed {args.seed}"
        )
    frac = "n/a" if fraction is None else f"{100 * fraction:.1f} %"
    log(
        f"learned {learned:.4f} m vs maximum {maximum if maximum is None else round(maximum, 4)} m "
        f"({frac}); learning {result['wall_s']:.0f} s, total {summary['wall_s']:.0f} s"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m``); ``hil experiment`` calls :func:`run` directly."""
    parser = argparse.ArgumentParser(prog="snake-headlift", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
