"""``hil bench``'s "learners" section: what one tick of each learner costs as the learner grows.

A tick is one ``act`` and one ``learn``, timed together (``time.perf_counter_ns``) on a stream
of plausible inputs with a fixed seed; each size's cost is the median over ``ticks`` ticks (after
a warm-up), and over ``repeats`` sweeps the median of the sweeps' medians (the machine's other
work moves single sweeps). Learners are built directly, not through a rig:

* ``srv-boxes`` (seed 000, :mod:`learners.actor_critic`) and ``ase-ace`` (Barto, Sutton &
  Anderson 1983, :mod:`learners.ase_ace`), dense (``trace_floor=0``, the papers' bookkeeping) and
  sparse (``trace_floor`` = the rig's :data:`hil.core.rig.SPARSE_TRACE_FLOOR`, the step compiled
  where numba can compile, as the rig's fast core runs it): 180 -> 20,000 boxes, the
  four segment counts of the beam's grid grown together. Inputs: an Ornstein-Uhlenbeck wander
  over the beam's state ranges, a failure (reinforcement -1, episode ends) when the position
  leaves its range.
* ``garic reference`` and ``garic fast`` (seed 001, :mod:`learners.garic` over
  :class:`learners.fuzzy.NeurofuzzyNetwork`; the kernels of :mod:`learners.garic_kernels`
  interpreted, the reference core's, and compiled, the fast core's): 20 -> 500 rules, slip and force
  centres grown together; inputs a wander over 0-80 mm/s and
  0-2500 mN, a failure every ~300 ticks.
* ``peg`` (seed 000's peg-in-hole network, :class:`learners.srv_backprop.SRVBackpropNetwork`):
  11-30-30-5 -> 11-256-256-5; the size is the number of weights. Inputs uniform in [-1, 1],
  reinforcement uniform in [0, 1].
* ``cacla`` (the snake's CACLA over a normalised RBF network, :mod:`learners.cacla`, as
  :func:`hil.experiments.snake_headlift.learn` builds it): ~15 -> ~1,000 centres over the
  head-lift state box, centre spacing shrunk; inputs a wander over the box.

Each learner's cost is fitted as ``cost ~ size^slope`` (least squares over all sizes, and between
the two largest): a slope above ~1 would mean an operation worse than linear in the size.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.experiments.table_cells import cell
from learners import jit

BEAM_RANGES = ((-0.19, 0.19), (-0.3, 0.3), (-0.105, 0.105), (-1.0, 1.0))
BOX_SEGMENTS = ((5, 6, 3, 2), (8, 6, 5, 2), (10, 10, 6, 2), (15, 12, 6, 3), (20, 20, 10, 2), (20, 20, 10, 5))
GARIC_CENTRES = ((5, 4), (8, 5), (10, 8), (15, 10), (20, 14), (25, 20))  # slip x force = rules
PEG_HIDDEN = (30, 48, 76, 120, 190, 256)
CACLA_CENTRES = (15, 40, 100, 250, 500, 1000)  # targets; the grid gives the nearest it can
SIZE_UNIT = {
    "srv-boxes dense": "boxes",
    "srv-boxes sparse": "boxes",
    "ase-ace dense": "boxes",
    "ase-ace sparse": "boxes",
    "garic reference": "rules",
    "garic fast": "rules",
    "peg": "weights",
    "cacla": "centres",
}

Step = tuple[np.ndarray, float, np.ndarray, bool]  # (x, reinforcement, x_next, failure)
Built = tuple[Any, list[Step], int]  # (learner, its input stream, its size)


def _pick(values: Sequence[Any], n: int) -> list[Any]:
    """``n`` of ``values`` spread from the first to the last (all of them if n >= len)."""
    if n >= len(values):
        return list(values)
    if n <= 1:
        return [values[-1]]
    return [values[round(i * (len(values) - 1) / (n - 1))] for i in range(n)]


def _wander(
    rng: np.random.Generator, n: int, dims: int, step: float | np.ndarray = 0.1
) -> Iterator[np.ndarray]:
    """n steps of an Ornstein-Uhlenbeck process per dimension, in units of the half range (a
    stationary standard deviation of ~0.5 at step 0.1, so mostly within +-1)."""
    x = np.zeros(dims)
    noise = rng.standard_normal((n, dims))
    for k in range(n):
        x = 0.98 * x + step * noise[k]
        yield x


def _chain(states: Sequence[np.ndarray], rewards: Sequence[float], failures: Sequence[bool]) -> list[Step]:
    return [(states[k], float(rewards[k]), states[k + 1], bool(failures[k])) for k in range(len(states) - 1)]


def _boxes(name: str, segments: tuple[int, ...], floor: float, seed: int, n: int, fast: bool) -> Built:
    from learners.actor_critic import SRVBoxesActorCritic
    from learners.ase_ace import ASEACE
    from learners.base import Learner
    from learners.boxes import Boxes

    boxes = Boxes(BEAM_RANGES, segments)
    learner: Learner
    if name == "srv-boxes":
        learner = SRVBoxesActorCritic(boxes, np.random.default_rng(seed), trace_floor=floor, fast=fast)
    else:
        learner = ASEACE(boxes, np.random.default_rng(seed), trace_floor=floor, fast=fast)
    rng = np.random.default_rng(seed + 1)
    half = np.array([hi for _, hi in BEAM_RANGES])
    states, failures = [np.zeros(4)], []
    # The position wanders a little faster than the rest: a failure every ~100-200 ticks, so that
    # the critic is non-zero (and every error too) after the warm-up, as in a learning run.
    for u in _wander(rng, n, 4, step=np.array([0.15, 0.1, 0.1, 0.1])):
        failures.append(bool(abs(u[0]) > 1.0))  # the ball left the beam: the episode ends
        states.append(u * half)
        if failures[-1]:
            u[:] = rng.uniform(-0.5, 0.5, 4)
    return learner, _chain(states, [-1.0 if f else 0.0 for f in failures], failures), boxes.size


def _garic(centres: tuple[int, int], seed: int, n: int, fast: bool) -> Built:
    from learners.fuzzy import NeurofuzzyNetwork
    from learners.garic import GARIC

    n_slip, n_force = centres
    net = NeurofuzzyNetwork(
        slip_centres=np.linspace(0.0, 80.0, n_slip).tolist(),
        force_centres=np.linspace(0.0, 2500.0, n_force).tolist(),
        rng=np.random.default_rng(seed),
        fast=fast,
    )
    learner = GARIC(net, np.random.default_rng(seed + 1), fast=fast)
    rng = np.random.default_rng(seed + 2)
    scale = np.array([40.0, 1250.0])  # half of 0-80 mm/s slip and 0-2500 mN force
    states = [scale.copy()] + [np.clip((u + 1.0) * scale, 0.0, 2.0 * scale) for u in _wander(rng, n, 2)]
    failures = (rng.random(n) < 1.0 / 300.0).tolist()  # a dropped or crushed part now and then
    return learner, _chain(states, [-1.0 if f else 0.0 for f in failures], failures), net.n_rules


def _peg(hidden: int, seed: int, n: int) -> Built:
    from hil.experiments.peg_controllers import LEARNING_RATE
    from learners.srv_backprop import SRVBackpropNetwork

    # The peg experiment's rate at 30 hidden units, scaled by 30 / hidden above: at the full rate
    # the wider networks diverge to inf on this stream (the cost of a step is the same).
    rate = LEARNING_RATE * min(1.0, 30.0 / hidden)
    learner = SRVBackpropNetwork(
        11, np.random.default_rng(seed), hidden=(hidden, hidden), n_outputs=5, action_low=-1.0,
        action_high=1.0, alpha_hidden=rate, alpha_output=rate, beta=rate,
    )  # fmt: skip
    size = sum(int(v.size) for v in learner.parameters().values())
    rng = np.random.default_rng(seed + 1)
    # Sensed forces and positions over INPUT_SCALE (peg_controllers): smooth, mostly within +-1;
    # the reinforcement in [0, 1] follows how close the first input is to 0.
    states = [np.zeros(11)] + [np.clip(u, -1.0, 1.0) for u in _wander(rng, n, 11)]
    rewards = [1.0 - min(1.0, abs(float(x[0]))) for x in states[1:]]
    failures = [k % 200 == 199 for k in range(n)]  # an insertion attempt ends
    return learner, _chain(states, rewards, failures), size


def _cacla(target: int, seed: int, n: int) -> Built:
    from learners.cacla import CACLA, RBFNetwork
    from sim_backends.tasks.snake import STATE_HIGH, STATE_LOW, HeadLiftConfig

    low, high = np.array(STATE_LOW), np.array(STATE_HIGH)
    spacing = math.sqrt(float(np.prod(high - low)) / target)
    m = HeadLiftConfig().active_joints
    # As snake_headlift.learn builds it: squared distance, normalised.
    net = RBFNetwork(STATE_LOW, STATE_HIGH, spacing, 1 + m, squared_distance=True, normalize=True)
    learner = CACLA(net, np.random.default_rng(seed), action_low=0.0, action_high=1.0)
    rng = np.random.default_rng(seed + 1)
    mid, half = (low + high) / 2.0, (high - low) / 2.0
    states = [mid.copy()] + [np.clip(mid + half * u, low, high) for u in _wander(rng, n, 2, step=0.05)]
    rewards = [float(x[1]) for x in states[1:]]  # the head's height, m
    failures = [k % 50 == 49 for k in range(n)]  # an episode's last control step
    return learner, _chain(states, rewards, failures), int(net.centres.shape[0])


def _time_ticks(learner: Any, stream: list[Step], warmup: int) -> np.ndarray:
    """Per-tick cost (act + learn) of the ticks after the first ``warmup``, us."""
    act, learn = learner.act, learner.learn
    for x, r, x_next, failure in stream[:warmup]:
        act(x)
        learn(r, x_next, failure)
    timed = stream[warmup:]
    out = np.empty(len(timed))
    clock = time.perf_counter_ns
    for i, (x, r, x_next, failure) in enumerate(timed):
        t0 = clock()
        act(x)
        learn(r, x_next, failure)
        out[i] = clock() - t0
    return out / 1e3


def slopes(sizes: Sequence[float], costs: Sequence[float]) -> dict[str, float | None]:
    """Log-log slope of cost against size: least squares over all points, and the last two.

    None where fewer than two sizes (or a non-positive value) leave nothing to fit.
    """
    s = np.asarray(sizes, dtype=float)
    c = np.asarray(costs, dtype=float)
    if len(s) < 2 or np.any(s <= 0) or np.any(c <= 0):
        return {"overall": None, "top": None}
    ls, lc = np.log(s), np.log(c)
    overall = float(np.polyfit(ls, lc, 1)[0])
    top = float((lc[-1] - lc[-2]) / (ls[-1] - ls[-2]))
    return {"overall": round(overall, 2), "top": round(top, 2)}


def _builders(n_sizes: int, floor: float, seed: int, n: int) -> dict[str, list[Callable[[], Built]]]:
    out: dict[str, list[Callable[[], Built]]] = {}
    for name in ("srv-boxes", "ase-ace"):
        # The sparse step compiled (the rig's fast core) where numba can compile here.
        for variant, fl in (("dense", 0.0), ("sparse", floor)):
            out[f"{name} {variant}"] = [
                functools.partial(_boxes, name, s, fl, seed, n, jit.available())
                for s in _pick(BOX_SEGMENTS, n_sizes)
            ]
    # GARIC's kernels interpreted (the reference core's) and compiled (the fast core's, what the rig
    # builds by default; interpreted again where numba cannot compile).
    for variant, fast in (("reference", False), ("fast", jit.available())):
        out[f"garic {variant}"] = [
            functools.partial(_garic, c, seed, n, fast) for c in _pick(GARIC_CENTRES, n_sizes)
        ]
    out["peg"] = [functools.partial(_peg, h, seed, n) for h in _pick(PEG_HIDDEN, n_sizes)]
    out["cacla"] = [functools.partial(_cacla, t, seed, n) for t in _pick(CACLA_CENTRES, n_sizes)]
    return out


def run_learners(
    *, ticks: int = 2000, warmup: int = 2000, repeats: int = 3, sizes: int = 6, seed: int = 0,
    say: Callable[[str], None] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Cost per tick of every learner at ``sizes`` sizes (of the six per learner); see the module doc.

    Returns ``{"ticks", "repeats", "trace_floor", "learners": {name: {"unit", "rows": [{"size",
    "p50_us", "p90_us", ("touched_per_tick", "detail")}], "slope": {"overall", "top"}}}}``; p50 is
    the median over the repeats of each sweep's median, p90 likewise.

    Raises:
        ValueError: if ticks, repeats or sizes is < 1.
    """
    from hil.core.rig import SPARSE_TRACE_FLOOR

    if ticks < 1 or repeats < 1 or sizes < 1:
        raise ValueError(f"ticks, repeats and sizes must be >= 1, got {ticks}, {repeats}, {sizes}")
    builders = _builders(sizes, SPARSE_TRACE_FLOOR, seed, warmup + ticks)
    learners: dict[str, Any] = {}
    for name, makers in builders.items():
        if say is not None:
            say(f"learner costs: {name} ...")
        rows: list[dict[str, Any]] = []
        runs: list[list[np.ndarray]] = [[] for _ in makers]
        for _ in range(repeats):
            for k, make in enumerate(makers):
                learner, stream, size = make()  # fresh learner, same stream: each repeat is the same run
                with np.errstate(all="ignore"):  # a diverging learner is reported, not warned about
                    runs[k].append(_time_ticks(learner, stream, warmup))
                if len(rows) <= k:
                    row: dict[str, Any] = {"size": size}
                    sparse = getattr(learner, "_sparse", None)
                    if sparse is not None:
                        row["touched_per_tick"] = round(sparse.touched / (ticks + warmup), 1)
                    if name == "peg":
                        row["detail"] = "11-" + "-".join(str(h) for h in learner.hidden) + "-5"
                    row["finite"] = all(bool(np.all(np.isfinite(v))) for v in learner.parameters().values())
                    rows.append(row)
        for row, samples in zip(rows, runs, strict=True):
            row["p50_us"] = round(float(np.median([np.percentile(s, 50) for s in samples])), 2)
            row["p90_us"] = round(float(np.median([np.percentile(s, 90) for s in samples])), 2)
            # The dense boxes learners skip the weight update when the error is 0 (most ticks
            # early on, far from failures): their cost is bimodal and the mean shows both modes.
            row["mean_us"] = round(float(np.median([np.mean(s) for s in samples])), 2)
        learners[name] = {
            "unit": SIZE_UNIT[name],
            "rows": rows,
            "slope": slopes([r["size"] for r in rows], [r["p50_us"] for r in rows]),
            "slope_mean": slopes([r["size"] for r in rows], [r["mean_us"] for r in rows]),
        }
    return {
        "ticks": ticks,
        "warmup": warmup,
        "repeats": repeats,
        "trace_floor": SPARSE_TRACE_FLOOR,
        "learners": learners,
    }


def _cell(v: Any) -> str:
    return cell(v, digits=2, plain_below=100.0)  # per-tick costs: microseconds to 0.01


def format_markdown(section: dict[str, Any]) -> list[str]:
    """The section's tables: one per learner (size, p50, p90), then the slopes."""
    lines = [
        f"Per tick (one act + one learn), median of {section['repeats']} sweeps of "
        f"{_cell(section['ticks'])} ticks each; sparse trace floor {section['trace_floor']:g}.",
    ]
    for name, entry in section["learners"].items():
        sparse = any("touched_per_tick" in r for r in entry["rows"])
        detail = any("detail" in r for r in entry["rows"])
        head = (
            f"| {name}: {entry['unit']} |" + (" network |" if detail else "") + " p50 us | p90 us | mean us |"
        )
        head += " boxes touched per tick |" if sparse else ""
        cols = head.count("|") - 1
        lines += ["", head, "|" + "---:|" * cols]
        for r in entry["rows"]:
            cells = [_cell(r["size"])] + ([r.get("detail", "")] if detail else [])
            cells += [_cell(r["p50_us"]), _cell(r["p90_us"]), _cell(r["mean_us"])]
            cells += [_cell(r.get("touched_per_tick"))] if sparse else []
            lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "| learner | sizes | slope of p50 (all sizes) | (two largest) | slope of mean (all) | "
        "(two largest) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for name, entry in section["learners"].items():
        rows = entry["rows"]
        span = f"{_cell(rows[0]['size'])} -> {_cell(rows[-1]['size'])} {entry['unit']}"
        s, m = entry["slope"], entry["slope_mean"]
        lines.append(
            f"| {name} | {span} | {_cell(s['overall'])} | {_cell(s['top'])} | {_cell(m['overall'])} | "
            f"{_cell(m['top'])} |"
        )
    return lines


def plot(section: dict[str, Any], path: Path) -> None:
    """Mean cost per tick against size, log-log, one line per learner, as a PNG at ``path``.

    The mean, not the p50: the dense boxes learners' cost is bimodal (ticks with a zero error skip
    the weight update), and which mode the median falls in changes with the size."""
    from hil.experiments.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.4, 4.0), dpi=90)
    for name, entry in section["learners"].items():
        rows = entry["rows"]
        style = "--" if name.endswith("dense") else "-"
        ax.loglog(
            [r["size"] for r in rows], [r["mean_us"] for r in rows], style, marker="o", markersize=3,
            label=f"{name} ({entry['unit']}, slope {_cell(entry['slope_mean']['overall'])})",
        )  # fmt: skip
    ax.set_xlabel("size (boxes, rules, weights or centres)")
    ax.set_ylabel("us per tick (act + learn), mean")
    ax.set_title("Learner cost as it grows")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))  # off the lines
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
