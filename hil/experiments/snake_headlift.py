"""``hil experiment snake-headlift``: CACLA + RBF learns to lift PIKo's head (seed 002), in pybullet.

1. **Maximum reachable head height** (the reference), by a documented search over the pitch joints
   (yaw 0): a coarse grid of ``GRID_DEG`` per joint (5^4 = 625 poses), each commanded from the start
   pose through the same servos and held for ``SETTLE_S``; a pose counts only if it is *statically
   reached*: the head moved less than ``STATIC_TOL_M`` over the last ``STATIC_WINDOW_S`` and the
   joints are within ``JOINT_TOL_RAD`` of the targets (not sagging under the 11.5 Nm limit). Then a
   coordinate-wise local refinement (steps 10, 5, 2.5 deg, each joint +-, accept improvements) from
   the best ``REFINE_STARTS`` grid poses. With the Table 2.1 module (sim_backends.bullet.snake) the
   best pose bends the first joint down: the tail and the second module form a low arch, resting on
   their tapered ends, and the front modules rise from it. Two restricted maxima are searched and
   reported beside it: with the tail kept on the ground, and with upward bends only (every angle
   >= 0, the learner's default action range; that pose tips the tail up as a counterweight). The
   search is local: a policy may end an episode a little above it (e.g. a pose still moving at
   the end of the episode, which the search does not count).
2. **Learning**: CACLA (learners.cacla) over a Gaussian RBF network on the head's (x', z)
   (sim_backends.tasks.snake), outputs V and one target angle per active pitch joint, Gaussian exploration
   with a decaying sigma; reward = height gained per step; ``--episodes`` episodes of fixed length.
   The head height at the end of every episode is recorded; every ``--eval-every`` episodes (and at
   the end) one greedy episode (no exploration) measures what has been learned. After the last one
   the final command is held ``HOLD_CHECK_S`` longer, to tell a statically held pose from one still
   moving when the episode ends (the search counts only the former).

   Action range: by default the policy asks for pitch angles in [0, 75] deg (``--min-angle 0``), not
   the full +-75 deg. On an earlier, smaller module (0.080 m square) the full range let some seeds
   fall into a local optimum early: bending down arches the body and lifts the head a little, and
   from that arched pose every exploratory step towards an upward bend first loses height (28 deg/s
   moves a joint only 14 deg per 0.5 s step), so the TD error is never positive and CACLA never
   leaves it. With the Table 2.1 module the highest static pose bends the first joint down, outside
   the default range, so the ratio to the maximum is a little pessimistic for the default; the full
   range (``--min-angle -75``) met the target on no more of the tuning seeds (5-9) than the default.
3. **Baselines that do not learn**, in the same world and task, from the same start: holding the
   body straight (a zero command), the untrained learner's greedy policy (its zero weights), a
   fixed open-loop command of every active joint at the top of the action range (75 deg, the robot
   curls up), and uniformly random actions over the action range (``--random-episodes`` episodes,
   ``RANDOM_EPISODES`` by default; the mean and the best end height). Each is also reported as a
   fraction of the maximum.

The summary reports the maximum, the final greedy ("learned") height, their ratio against the 90 %
acceptance target, the baselines and wall times. Progress goes to stderr: the search's poses and
the learning's episodes with the time left, on a line redrawn in place on a terminal (plain lines
every few seconds elsewhere), and a line of its own after each stage.

``--seeds 0-4`` learns with several seeds on the executor seam (:mod:`hil.experiments.executor`:
``--executor``, ``--results``, ``--resume``), each on a fresh simulated snake after the one search
(which no seed changes); the summary then holds ``per_seed``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import math
import sys
import time
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np

from hil.common.progress import ProgressLine
from sim_backends.bullet.snake import JOINT_LIMIT_RAD, MODULE_HEIGHT_M

GRID_DEG = (-75.0, -37.5, 0.0, 37.5, 75.0)
SETTLE_S = 4.0  # 75 deg at 28 deg/s takes 2.7 s
STATIC_WINDOW_S = 0.5
STATIC_TOL_M = 0.001
JOINT_TOL_RAD = math.radians(3.0)
REFINE_STEPS_DEG = (10.0, 5.0, 2.5)
REFINE_STARTS = 3
TARGET_FRACTION = 0.9
# Tail centre below this: the tail module still lies on the ground (its centre is MODULE_HEIGHT_M / 2
# above it lying flat; 5 mm for the contact and a slight tilt).
TAIL_GROUND_M = MODULE_HEIGHT_M / 2.0 + 0.005
JOINT_LIMIT = JOINT_LIMIT_RAD
RANDOM_EPISODES = 20  # episodes of the random-action baseline
HOLD_CHECK_S = 2.0  # the learned final command held this much longer, s (>= STATIC_WINDOW_S)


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


def _left(t0: float, done: int, total: int) -> str:
    """The elapsed and the remaining time, ``", N s, about M s left"``, after ``done`` of ``total``
    items started at ``t0`` (time.monotonic)."""
    elapsed = time.monotonic() - t0
    return f", {elapsed:.0f} s, about {elapsed / max(done, 1) * (total - done):.0f} s left"


def _refine(
    snake: Any,
    starts: list[tuple[float, tuple[float, ...]]],
    admissible: Any,
    low_deg: float = -math.degrees(JOINT_LIMIT),
    progress: ProgressLine | None = None,
    what: str = "",
) -> tuple[float, tuple[float, ...], int]:
    """Coordinate-wise hill climbing from each start, angles kept in [``low_deg``, 75] deg; with
    ``progress``, the start, the step and the best height so far (``what``: which maximum).

    Returns:
        (height m, pose deg, poses evaluated).
    """
    limit = math.degrees(JOINT_LIMIT)
    best_h, best_pose = starts[0]
    evaluated = 0
    n_starts = min(len(starts), REFINE_STARTS)
    for k, (h0, start) in enumerate(starts[:REFINE_STARTS], 1):
        h, pose = h0, list(start)
        for step in REFINE_STEPS_DEG:
            improved = True
            while improved:
                improved = False
                for j in range(len(pose)):
                    for sign in (1.0, -1.0):
                        cand = list(pose)
                        cand[j] = min(max(cand[j] + sign * step, low_deg), limit)
                        if cand == pose:
                            continue
                        hc, ok, tail_z = hold_pose(snake, np.radians(cand))
                        evaluated += 1
                        if ok and admissible(tail_z) and hc > h + 1e-4:
                            h, pose, improved = hc, cand, True
                        if progress is not None and progress.due():
                            progress.show(
                                f"snake-headlift: refining ({what}) from start {k}/{n_starts}, step "
                                f"{step:g} deg: {evaluated} poses, best {max(h, best_h):.4f} m"
                            )
        if h > best_h:
            best_h, best_pose = h, tuple(pose)
    return best_h, tuple(best_pose), evaluated


def search_maximum(snake: Any, log: Any = None, progress: ProgressLine | None = None) -> dict[str, Any]:
    """Coarse grid + local refinement over the four pitch joints (see the module docstring).

    Three maxima: any statically reached pose (the reference for the learner), the poses that keep
    the tail module on the ground (its centre below ``TAIL_GROUND_M``), and the poses with upward
    bends only (every angle >= 0, the learner's default action range), the last two for comparison.
    ``log`` gets a line after each stage; ``progress`` shows the poses tried, the best height so
    far and (on the grid) the time left.
    """
    from sim_backends.bullet.snake import N_JOINTS

    t0 = time.monotonic()
    scored: list[tuple[float, tuple[float, ...]]] = []
    grounded: list[tuple[float, tuple[float, ...]]] = []
    evaluated = 0
    total = len(GRID_DEG) ** N_JOINTS
    best = -math.inf
    for pose in itertools.product(GRID_DEG, repeat=N_JOINTS):
        h, ok, tail_z = hold_pose(snake, np.radians(pose))
        evaluated += 1
        if ok:
            scored.append((h, pose))
            best = max(best, h)
            if tail_z < TAIL_GROUND_M:
                grounded.append((h, pose))
        if progress is not None and evaluated < total and progress.due():
            progress.show(
                f"snake-headlift: grid {evaluated}/{total} poses, {len(scored)} static, best "
                f"{best:.4f} m{_left(t0, evaluated, total)}"
            )
    scored.sort(reverse=True)
    grounded.sort(reverse=True)
    if log:
        log(f"grid: {evaluated} poses, {len(scored)} static, best {scored[0][0]:.4f} m at {scored[0][1]}")
    best_h, best_pose, n = _refine(snake, scored, lambda _z: True, progress=progress, what="any pose")
    evaluated += n
    g_h, g_pose, n = _refine(
        snake, grounded, lambda z: z < TAIL_GROUND_M, progress=progress, what="tail on the ground"
    )
    evaluated += n
    upward = [(h, pose) for h, pose in scored if min(pose) >= 0.0]
    u_h, u_pose, n = _refine(
        snake, upward, lambda _z: True, low_deg=0.0, progress=progress, what="upward bends only"
    )
    evaluated += n
    _, _, tail_z = hold_pose(snake, np.radians(best_pose))
    if log:
        log(
            f"refined: best {best_h:.4f} m at {tuple(round(a, 1) for a in best_pose)} deg (tail centre at "
            f"{tail_z:.3f} m); tail on the ground: {g_h:.4f} m at {tuple(round(a, 1) for a in g_pose)}; "
            f"upward bends only: {u_h:.4f} m at {tuple(round(a, 1) for a in u_pose)}"
        )
    return {
        "max_head_height_m": best_h,
        "pose_pitch_deg": list(best_pose),
        "tail_height_at_max_m": tail_z,
        "grid_best_m": scored[0][0],
        "grid_best_pose_deg": list(scored[0][1]),
        "max_tail_on_ground_m": g_h,
        "pose_tail_on_ground_deg": list(g_pose),
        "max_upward_only_m": u_h,
        "pose_upward_only_deg": list(u_pose),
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


def run_open_loop(task: Any, action: Any) -> float:
    """One episode of ``action(state)`` (rad, the active joints), no learning. Returns the end z, m."""
    s = task.reset()
    done = False
    while not done:
        s, _, done = task.step(action(s))
    return task.head_height_m


def baselines(
    task: Any,
    agent: Any,
    *,
    seed: int,
    maximum: float | None,
    random_episodes: int = RANDOM_EPISODES,
    progress: ProgressLine | None = None,
) -> dict[str, Any]:
    """Head heights at the end of an episode of the controllers that do not learn (module docstring).

    Args:
        task: the head-lift task (its action range bounds the fixed and random commands).
        agent: the learner before any learning (its greedy policy is the untrained baseline).
        seed: seeds the random actions (a stream separate from the learner's).
        maximum: the searched maximum head height, m, or None; each baseline's fraction of it.
        random_episodes: episodes of random actions (>= 1).
        progress: shows the random episodes run and the time left.

    Returns:
        {name: {"head_height_m": m, "fraction_of_max": float | None}, ...}; ``random`` also has
        ``best_head_height_m`` and ``episodes``.

    Raises:
        ValueError: if ``random_episodes`` < 1.
    """
    if random_episodes < 1:
        raise ValueError(f"random_episodes must be >= 1, got {random_episodes}")
    t0 = time.monotonic()
    low, high = task.action_low, task.action_high
    straight = np.clip(np.zeros_like(low), low, high)
    rng = np.random.default_rng((seed, 2))  # not the learner's stream: the learning run is unchanged
    heights = {
        "straight": run_open_loop(task, lambda _s: straight),
        "untrained": run_episode(task, agent, learn=False),
        "curl_max": run_open_loop(task, lambda _s: high),
    }
    random_h: list[float] = []
    for i in range(1, random_episodes + 1):
        random_h.append(run_open_loop(task, lambda _s: rng.uniform(low, high)))
        if progress is not None and i < random_episodes and progress.due():
            progress.show(
                f"snake-headlift: baselines: random episode {i}/{random_episodes}"
                f"{_left(t0, i + 3, random_episodes + 3)}"
            )

    def frac(h: float) -> float | None:
        return None if maximum is None else h / maximum

    out: dict[str, Any] = {k: {"head_height_m": h, "fraction_of_max": frac(h)} for k, h in heights.items()}
    out["random"] = {
        "head_height_m": float(np.mean(random_h)),
        "fraction_of_max": frac(float(np.mean(random_h))),
        "best_head_height_m": max(random_h),
        "best_fraction_of_max": frac(max(random_h)),
        "episodes": random_episodes,
    }
    out["wall_s"] = time.monotonic() - t0
    return out


class Hyper(TypedDict):
    """:func:`learn`'s hyperparameters (alpha_min None or absent: a constant actor rate)."""

    alpha: float
    beta: float
    gamma: float
    sigma: float
    sigma_min: float
    spacing: float
    alpha_min: NotRequired[float | None]


def learn(
    snake: Any,
    *,
    seed: int,
    episodes: int,
    eval_every: int,
    config: Any,
    hyper: Hyper,
    maximum: float | None = None,
    random_episodes: int = RANDOM_EPISODES,
    log: Any = None,
    progress: ProgressLine | None = None,
) -> dict[str, Any]:
    """CACLA + RBF over ``episodes`` episodes, after the baselines (:func:`baselines`, against
    ``maximum`` m). Returns heights per episode, greedy evaluations and the baselines (``baselines``).
    ``log`` gets the baselines and each greedy evaluation; ``progress`` the episodes and time left.

    ``hyper``: alpha, beta, gamma, sigma, sigma_min, spacing, and optionally alpha_min (None or
    absent: a constant actor rate).

    Raises:
        ValueError: for alpha_min <= 0, or a bad hyperparameter (from learners.cacla).
    """
    from learners.cacla import CACLA, RBFNetwork
    from sim_backends.tasks.snake import STATE_HIGH, STATE_LOW, HeadLiftTask

    task = HeadLiftTask(snake, config)
    m = config.active_joints
    # Squared-distance, normalised RBF: with eq. (3.1) as printed, the 0.05 m spacing gives practically
    # non-overlapping nodes (learners.cacla docstring) and states between centres would get no action.
    net = RBFNetwork(STATE_LOW, STATE_HIGH, hyper["spacing"], 1 + m, squared_distance=True, normalize=True)
    updates = episodes * config.steps
    decay = (hyper["sigma_min"] / hyper["sigma"]) ** (1.0 / max(1, updates)) if hyper["sigma"] > 0 else 1.0
    # The actor's rate falls the same way, from alpha to alpha_min over the run (alpha_min None or
    # >= alpha: constant).
    alpha_min = hyper.get("alpha_min")
    alpha_min = hyper["alpha"] if alpha_min is None else min(alpha_min, hyper["alpha"])
    if alpha_min <= 0.0:
        raise ValueError(f"alpha_min must be > 0, got {alpha_min}")
    alpha_decay = (alpha_min / hyper["alpha"]) ** (1.0 / max(1, updates))
    agent = CACLA(
        net,
        np.random.default_rng(seed),
        alpha=hyper["alpha"],
        beta=hyper["beta"],
        gamma=hyper["gamma"],
        sigma=hyper["sigma"],
        sigma_decay=decay,
        sigma_min=hyper["sigma_min"],
        alpha_decay=alpha_decay,
        alpha_min=alpha_min,
        action_low=task.action_low,
        action_high=task.action_high,
    )
    base = baselines(
        task, agent, seed=seed, maximum=maximum, random_episodes=random_episodes, progress=progress
    )
    if log:
        log(
            "baselines (end head height): "
            + ", ".join(
                f"{k} {v['head_height_m']:.4f} m"
                + ("" if v["fraction_of_max"] is None else f" ({100 * v['fraction_of_max']:.1f} %)")
                for k, v in base.items()
                if k != "wall_s"
            )
            + f"; random best {base['random']['best_head_height_m']:.4f} m"
        )
    t0 = time.monotonic()
    heights: list[float] = []
    evals: list[tuple[int, float]] = []
    for ep in range(1, episodes + 1):
        heights.append(run_episode(task, agent, learn=True))
        if progress is not None and ep < episodes and progress.due():
            progress.show(
                f"snake-headlift: episode {ep}/{episodes}, explore {heights[-1]:.4f} m, sigma "
                f"{agent.sigma:.3f}{_left(t0, ep, episodes)}"
            )
        if ep % eval_every == 0 or ep == episodes:
            evals.append((ep, run_episode(task, agent, learn=False)))
            if log:
                log(
                    f"episode {ep}/{episodes}: explore {heights[-1]:.4f} m, greedy {evals[-1][1]:.4f} m, "
                    f"sigma {agent.sigma:.3f}, {time.monotonic() - t0:.0f} s"
                )
    greedy_pose = np.degrees(task.snake.joint_angles()[:4]).round(1).tolist()
    greedy_tail_m = float(task.snake.module_positions()[0, 2])
    # Same targets, more time: does the final pose stay (as the search's poses must)?
    task.snake.step(HOLD_CHECK_S - STATIC_WINDOW_S)
    before = task.snake.head_height_m()
    task.snake.step(STATIC_WINDOW_S)
    held = task.snake.head_height_m()
    return {
        "episode_head_height_m": heights,
        "greedy_eval": [{"episode": e, "head_height_m": h} for e, h in evals],
        "learned_head_height_m": evals[-1][1],
        "best_greedy_head_height_m": max(h for _, h in evals),
        "learned_final_pitch_deg": greedy_pose,
        "learned_final_tail_height_m": greedy_tail_m,
        "learned_held_head_height_m": held,
        "learned_held_static": bool(abs(held - before) < STATIC_TOL_M),
        "wall_s": time.monotonic() - t0,
        "hyperparameters": agent.hyperparameters(),
        "baselines": base,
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
    parser.add_argument("--alpha", type=float, default=1.0, help="actor learning rate (at the start)")
    parser.add_argument(
        "--alpha-min", type=float, default=None, help="final actor learning rate (default: constant alpha)"
    )
    parser.add_argument("--beta", type=float, default=0.2, help="critic learning rate")
    parser.add_argument("--gamma", type=float, default=0.95, help="discount")
    parser.add_argument("--sigma", type=float, default=0.4, help="initial exploration sigma, rad")
    parser.add_argument("--sigma-min", type=float, default=0.05, help="final exploration sigma, rad")
    parser.add_argument("--spacing", type=float, default=0.05, help="RBF centre spacing, m")
    parser.add_argument(
        "--random-episodes", type=int, default=RANDOM_EPISODES, help="episodes of the random baseline"
    )
    parser.add_argument("--no-search", action="store_true", help="skip the maximum search")
    parser.add_argument("--summary", type=Path, metavar="PATH", help="write the summary JSON here")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write snake_headlift.png here")
    parser.add_argument("--quiet", action="store_true", help="no per-seed progress lines")
    from hil.experiments.executor import add_seed_arguments

    add_seed_arguments(parser)


def learn_seed(
    seed: int,
    *,
    episodes: int,
    eval_every: int,
    config: Any,
    hyper: Hyper,
    maximum: float | None,
    random_episodes: int,
    verbose: bool,
) -> dict[str, Any]:
    """One seed's :func:`learn` on a fresh :class:`~sim_backends.bullet.snake.BulletSnake`: the seam's
    unit of work (``verbose``: its progress on stderr, for a run in this process)."""
    from sim_backends.bullet.snake import BulletSnake

    progress = ProgressLine(sys.stderr) if verbose else None

    def log(msg: str) -> None:
        if progress is not None:
            progress.note(f"snake-headlift: {msg}")

    with BulletSnake() as snake:
        result = learn(
            snake, seed=seed, episodes=episodes, eval_every=eval_every, config=config, hyper=hyper,
            maximum=maximum, random_episodes=random_episodes, log=log, progress=progress,
        )  # fmt: skip
    if progress is not None:
        progress.close()
    return result


def run(args: argparse.Namespace) -> int:
    """Run the experiment from parsed arguments; returns the process exit code (0, 1 if a seed raised).

    Raises:
        SeamError: for a bad ``--seeds`` or ``--executor``, or ``--resume`` on another run's results.
    """
    from hil.common.files import write_json_atomic
    from sim_backends.bullet.snake import BulletSnake
    from sim_backends.tasks.snake import HeadLiftConfig

    progress = ProgressLine(sys.stderr)

    def log(msg: str) -> None:
        progress.note(f"snake-headlift: {msg}")

    t0 = time.monotonic()
    config = HeadLiftConfig(
        steps=args.steps,
        control_period_s=args.period,
        active_joints=args.active_joints,
        min_angle_rad=math.radians(args.min_angle),
    )
    hyper: Hyper = {
        "alpha": args.alpha,
        "alpha_min": args.alpha_min,
        "beta": args.beta,
        "gamma": args.gamma,
        "sigma": args.sigma,
        "sigma_min": args.sigma_min,
        "spacing": args.spacing,
    }
    from hil.experiments.executor import Unit, one_or_many, run_units, seam_from_args, seeds_of

    seeds = seeds_of(args)
    spec, results = seam_from_args(args, "snake-headlift", args.summary, args.jobs)
    with BulletSnake() as snake:
        search = None if args.no_search else search_maximum(snake, log, progress)
    maximum = None if search is None else search["max_head_height_m"]
    in_process = spec.kind == "local" and spec.jobs == 1
    learn_one = functools.partial(
        learn_seed,
        episodes=args.episodes,
        eval_every=args.eval_every,
        config=config,
        hyper=hyper,
        maximum=maximum,
        random_episodes=args.random_episodes,
        verbose=in_process,
    )
    units = [Unit(str(seed), seed, functools.partial(learn_one, seed)) for seed in seeds]
    options = {
        "episodes": args.episodes,
        "task": dataclasses.asdict(config),
        "hyper": dict(hyper),
        "random_episodes": args.random_episodes,
        "max_head_height_m": maximum,
    }
    finished = run_units(
        "snake-headlift",
        units,
        options,
        executor=spec,
        results=results,
        resume=args.resume,
        quiet=args.quiet or len(seeds) == 1,
        metric=lambda r: r["learned_head_height_m"],
        metric_name="learned head height m",
        describe=lambda _k, r: f"learned {r['learned_head_height_m']:.4f} m",
    )
    for seed in seeds:
        if str(seed) in finished.results:
            finished.results[str(seed)] = _seed_summary(
                args, seed, config, search, finished.results[str(seed)]
            )
    done = [s for s in seeds if str(s) in finished.results]
    for seed in done:
        summary = finished.results[str(seed)]
        summary["wall_s"] = time.monotonic() - t0
        result = summary["learning"]
        learned, fraction = summary["learned_head_height_m"], summary["learned_fraction_of_max"]
        frac = "n/a" if fraction is None else f"{100 * fraction:.1f} %"
        log(
            f"seed {seed}: learned {learned:.4f} m vs maximum "
            f"{maximum if maximum is None else round(maximum, 4)} m ({frac}); "
            f"held {HOLD_CHECK_S:.0f} s longer "
            f"{result['learned_held_head_height_m']:.4f} m "
            f"({'static' if result['learned_held_static'] else 'still moving'}); "
            f"learning {result['wall_s']:.0f} s, total {summary['wall_s']:.0f} s"
        )
    if args.summary is not None:
        write_json_atomic(args.summary, one_or_many("snake-headlift", seeds, finished))
    if args.plots is not None and done:
        first = finished.results[str(done[0])]
        plot(
            first["learning"], maximum, args.plots / "snake_headlift.png",
            f"PIKo head lift, CACLA+RBF, seed {done[0]}",
        )  # fmt: skip
    if finished.errors:
        log(finished.error_line())
        return 1
    return 0


def _seed_summary(
    args: argparse.Namespace, seed: int, config: Any, search: dict[str, Any] | None, result: dict[str, Any]
) -> dict[str, Any]:
    """One seed's summary, in the format of a run of one ``--seed``."""
    maximum = None if search is None else search["max_head_height_m"]
    base = result.pop("baselines")  # reported once, at the top level of the summary
    learned = result["learned_head_height_m"]
    fraction = None if maximum is None else learned / maximum
    return {
        "seed": seed,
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
        "baselines": base,
        "wall_s": None,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m``); ``hil experiment`` calls :func:`run` directly."""
    parser = argparse.ArgumentParser(prog="snake-headlift", description=__doc__)
    add_arguments(parser)
    from hil.experiments.executor import one_line_errors

    with one_line_errors("snake-headlift"):
        return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
