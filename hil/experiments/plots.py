"""PNG plots of the paper's figures (matplotlib, headless Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType

Trace = dict[str, list[float]]  # trace columns by name (Session.trace_columns)


def _pyplot() -> ModuleType:
    """matplotlib.pyplot on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_fig12(
    episodes: Mapping[int, Sequence[int]],
    path: Path,
    title: str,
    final_runs: Mapping[int, int] | None = None,
) -> None:
    """Seed 000 Fig. 12: number of steps before each failure, against the failure number.

    ``final_runs`` (ticks of the last, unfailed run of each seed) is drawn as a marker after the
    last failure: the run that ended the experiment by balancing.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    for seed, ticks in episodes.items():
        (line,) = ax.plot(range(1, len(ticks) + 1), ticks, lw=0.8, alpha=0.8, label=f"seed {seed}")
        if final_runs and final_runs.get(seed):
            ax.plot([len(ticks) + 1], [final_runs[seed]], marker="*", ms=9, color=line.get_color())
    ax.set_yscale("log")
    ax.set_xlabel("failure number")
    ax.set_ylabel("steps before failure (50 ms)")
    ax.set_title(f"Steps before each failure (seed 000 Fig. 12) - {title}\n* = the final run, unfailed")
    ax.grid(True, which="both", alpha=0.3)
    if len(episodes) <= 12:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_fig13(trace: Trace, path: Path, title: str) -> None:
    """Seed 000 Fig. 13: ball position and velocity after learning, started near an end."""
    plt = _pyplot()
    steps = list(range(len(trace["t"])))
    fig, (ax_x, ax_v) = plt.subplots(2, 1, figsize=(8, 5.5), dpi=110, sharex=True)
    ax_x.plot(steps, trace["truth.ball_position_m"], lw=1.2, label="true")
    ax_x.plot(steps, trace["est.0"], lw=0.8, ls="--", label="estimated")
    ax_x.scatter(steps, trace["raw.ball_position_m"], s=2, c="grey", label="sensor")
    ax_x.axhline(0.19, c="r", lw=0.6)
    ax_x.axhline(-0.19, c="r", lw=0.6)
    ax_x.set_ylabel("ball position (m)")
    ax_x.legend(fontsize=7, loc="upper right")
    ax_v.plot(steps, trace["truth.ball_velocity_m_s"], lw=1.2, label="true")
    ax_v.plot(steps, trace["est.1"], lw=0.8, ls="--", label="estimated")
    ax_v.set_ylabel("ball velocity (m/s)")
    ax_v.set_xlabel("steps (50 ms)")
    ax_v.legend(fontsize=7, loc="upper right")
    for ax in (ax_x, ax_v):
        ax.grid(True, alpha=0.3)
    ax_x.set_title(f"After learning, ball placed near the end (seed 000 Fig. 13) - {title}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
