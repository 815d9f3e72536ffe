"""What ``hil tune`` leaves behind: the trial table, the best config as TOML, the plot.

The trial records are plain dicts (the report's ``trials``): ``trial`` (index in Tune's order),
``params`` (dotted key -> value), ``status`` (``completed``, ``stopped`` by the scheduler after
``seeds_done`` of the seeds, or ``error``), ``metric`` (the median over the seeds it ran, or None)
and ``per_seed``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.config.tomlwrite import dump_toml
from hil.experiments.tune_space import ParamSpec, Scalar, with_values

MAX_RIG_ID = 64  # [rig] id's own limit (hil.config.RigConfig)


def show_value(value: Any) -> str:
    """A parameter's value for the table: floats to 4 significant digits."""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def show_metric(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:g}"


def status_text(record: dict[str, Any], n_seeds: int) -> str:
    """``completed``, ``stopped after 1/5 seeds`` or ``error: ...`` for the table."""
    if record["status"] == "stopped":
        return f"stopped after {record['seeds_done']}/{n_seeds} seeds"
    if record["status"] == "error":
        return f"error: {record.get('error') or '?'}"[:80]
    return "completed"


def trial_table(
    records: Sequence[dict[str, Any]], specs: Sequence[ParamSpec], metric: str, n_seeds: int
) -> str:
    """The trials as a fixed-width table, one row each in trial order (no trailing newline)."""
    names = [s.key.rsplit(".", 1)[-1] for s in specs]
    # Two keys with the same last part (learner.alpha, task.alpha) are shown with their full paths.
    if len(set(names)) != len(names):
        names = [s.key for s in specs]
    widths = [max(len(n), 9) for n in names]
    head = [
        "trial",
        *[n.rjust(w) for n, w in zip(names, widths, strict=True)],
        metric.rjust(len(metric)),
        "status",
    ]
    lines = ["  ".join(head)]
    for r in records:
        cells = [f"{r['trial']:>5}"]
        cells += [show_value(r["params"].get(s.key)).rjust(w) for s, w in zip(specs, widths, strict=True)]
        cells += [show_metric(r["metric"]).rjust(len(metric)), status_text(r, n_seeds)]
        lines.append("  ".join(cells))
    return "\n".join(lines)


def best_toml(table: dict[str, Any], values: dict[str, Scalar], header: Sequence[str]) -> str:
    """The input config's table with the tuned keys set and the rig id suffixed ``-tuned``, as TOML.

    The rig id changes so that ``hil run`` of the tuned config keeps its checkpoints apart from the
    untuned rig's (which it would otherwise resume). ``header`` lines become comments on top.
    The text loses the input's comments (TOML writers keep none); keys and values are the input's.
    """
    out = with_values(table, values)
    rig = out.get("rig")
    if isinstance(rig, dict) and isinstance(rig.get("id"), str):
        rig["id"] = rig["id"][: MAX_RIG_ID - len("-tuned")] + "-tuned"
    comments = "".join(f"# {line}\n" for line in header)
    return comments + dump_toml(out)


def plot_tune(
    records: Sequence[dict[str, Any]],
    specs: Sequence[ParamSpec],
    metric: str,
    n_seeds: int,
    path: Path,
    title: str,
    *,
    cap: float | None = None,
    best: int | None = None,
) -> None:
    """The search as a PNG: the metric against each parameter (log axes for loguniform), completed
    and stopped trials apart, the best trial starred, and each trial's running median against the
    seeds it ran (the curve the scheduler saw). ``cap`` (the score of a seed that did not balance)
    is drawn as a dashed line."""
    from hil.experiments.plots import _pyplot

    plt = _pyplot()
    panels = len(specs) + 1
    cols = min(panels, 3)
    rows = math.ceil(panels / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), dpi=110, squeeze=False)
    flat = [ax for row in axes for ax in row]
    style = {"completed": ("o", "C0"), "stopped": ("x", "C3"), "error": ("s", "grey")}
    for ax, spec in zip(flat, specs, strict=False):
        for status, (marker, colour) in style.items():
            pts = [
                (r["params"][spec.key], r["metric"])
                for r in records
                if r["status"] == status and r["metric"] is not None and spec.key in r["params"]
            ]
            if not pts:
                continue
            xs, ys = zip(*pts, strict=True)
            if spec.dist == "choice":
                labels = [show_value(v) for v in spec.values]
                xs = tuple(labels.index(show_value(x)) for x in xs)
                ax.set_xticks(range(len(labels)), labels)
            ax.scatter(xs, ys, marker=marker, c=colour, s=22, alpha=0.8, label=status)
        chosen = [r for r in records if r["trial"] == best and r["metric"] is not None]
        if chosen and spec.key in chosen[0]["params"] and spec.dist != "choice":
            ax.scatter(
                [chosen[0]["params"][spec.key]],
                [chosen[0]["metric"]],
                marker="*",
                s=140,
                c="gold",
                edgecolors="k",
                zorder=3,
                label=f"best (trial {best})",
            )
        if cap is not None:
            ax.axhline(cap, c="grey", ls="--", lw=0.8)
        if spec.dist == "loguniform":
            ax.set_xscale("log")
        ax.set_xlabel(spec.key)
        ax.set_ylabel(metric)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    curve = flat[len(specs)]
    for r in records:
        running = [s["running_metric"] for s in r["per_seed"]]
        if not running:
            continue
        colour = style.get(r["status"], ("o", "grey"))[1]
        curve.plot(range(1, len(running) + 1), running, marker=".", lw=0.7, alpha=0.6, c=colour)
    if cap is not None:
        curve.axhline(cap, c="grey", ls="--", lw=0.8, label="did not balance")
        curve.legend(fontsize=7)
    curve.set_xticks(range(1, n_seeds + 1))
    curve.set_xlabel(f"seeds run (of {n_seeds})")
    curve.set_ylabel(f"median {metric} so far")
    curve.set_title("what the scheduler saw (red: stopped)", fontsize=9)
    curve.grid(True, alpha=0.3)
    for ax in flat[panels:]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
