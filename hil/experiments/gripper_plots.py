"""PNG plots of seed 001 Figs. 9-12 (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.experiments.plots import _pyplot


def _three_panels(traces: list[tuple[dict[str, list[float]], str, str]], path: Path, title: str) -> None:
    """Slip, motor voltage and (true) force against time, one line per trace (Figs. 9-11)."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), dpi=110, sharex=True)
    for trace, label, style in traces:
        t = trace["t"]
        axes[0].plot(t, trace["raw.slip_mm_s"], style, lw=0.9, label=label)
        axes[1].plot(t, trace["command_V"], style, lw=0.9, label=label)
        axes[2].plot(t, trace["truth.grip_force_mN"], style, lw=0.9, label=label)
    axes[0].set_ylabel("(a) object slip (mm/s)")
    axes[1].set_ylabel("(b) motor voltage (V)")
    axes[2].set_ylabel("(c) applied force (mN)")
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_all(directory: Path, traces: dict[str, Any], summary: dict[str, Any], *, tests: int) -> None:
    """fig9.png .. fig12.png as in seed 001 section 8.2, from one seed.

    ``traces``: ``normal`` and ``failed`` (the supervised controller alone) and
    ``per_mode_first_test`` (mode -> the first test's trace per interaction, None where not kept);
    ``summary``: that seed's summary (drops per interaction summed over its ``tests`` tests).
    """
    _three_panels(
        [(traces["normal"], "normal", "-"), (traces["failed"], "force failure at 5.5 s", "--")],
        directory / "fig9.png",
        "Supervised learning: normal (-) and with sensor failure (--) (seed 001 Fig. 9)",
    )
    first = traces["per_mode_first_test"]
    rl = first.get("rl", [])
    if len(rl) < 2 or rl[1] is None:
        return
    _three_panels(
        [(rl[1], "1st interaction after failure", "-"), (rl[5], "5th interaction after", "--")]
        if len(rl) > 5 and rl[5] is not None
        else [(rl[1], "1st interaction after failure", "-")],
        directory / "fig10.png",
        "Reinforcement learning after the sensor failure (seed 001 Fig. 10)",
    )
    hybrid = first.get("hybrid", [])
    supervised = first.get("supervised", [])
    if len(hybrid) < 2 or len(supervised) < 2 or hybrid[1] is None or supervised[1] is None:
        return
    _three_panels(
        [(hybrid[1], "hybrid", "-"), (supervised[1], "supervised", "--")],
        directory / "fig11.png",
        "Hybrid (-) and supervised (--), first interaction after the failure (seed 001 Fig. 11)",
    )
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4), dpi=110)
    n = len(summary["drops"]["rl"])
    ax.plot(
        range(1, n + 1),
        summary["drops"]["rl"],
        "-o",
        label=f"reinforcement learning (total {summary['total_drops']['rl']})",
    )
    ax.plot(
        range(1, n + 1),
        summary["drops"]["hybrid"],
        "--s",
        label=f"hybrid (total {summary['total_drops']['hybrid']})",
    )
    ax.set_xlabel("interaction (the failure at 5.5 s of the first)")
    ax.set_ylabel(f"drops over {tests} tests")
    ax.set_title(f"Drops after a simulated force-sensor failure, seed {summary['seed']} (seed 001 Fig. 12)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(directory / "fig12.png")
    plt.close(fig)
