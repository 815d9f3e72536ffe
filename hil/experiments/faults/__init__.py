"""``hil experiment faults``: the fault matrix (docs/BENCHMARKS.md), and the real-time soak.

Each row injects one fault into a running rig and checks four things: the expected safe behaviour
was observed, no command outside the limits reached the rig, no checkpoint was lost or corrupted,
and the rig recovered where recovery is possible. A row is a function
``row_<name>(workdir, *, quick) -> dict`` with exactly the keys of
:func:`~hil.experiments.faults.audit.row_result` (:data:`~hil.experiments.faults.audit.RESULT_KEYS`);
:data:`ROWS` and the wire rows (:data:`~hil.experiments.faults.wire_rows.WIRE_ROWS`) map names to
them, and :func:`all_rows` joins the two.

Where each part lives:

* :mod:`~hil.experiments.faults.audit` -- the command audit (what "unsafe" means), the checkpoint
  tracker (what "corrupt" and "lost" mean), the row result, the deploy configs the rows start from;
* :mod:`~hil.experiments.faults.rows_lockstep` -- the sensor and learner rows on virtual time;
* :mod:`~hil.experiments.faults.rows_daemon` -- the real-time rows: loop stall, full disk, SIGKILL
  while checkpointing (``hil run`` in a subprocess);
* :mod:`~hil.experiments.faults.soak` -- the real-time soak;
* :mod:`~hil.experiments.faults.wire_harness`, :mod:`~hil.experiments.faults.wire_links` and
  :mod:`~hil.experiments.faults.wire_rows` -- the wire rows (frame loss, CAN bus-off, serial
  unplug, the Zenoh router gone): their daemon and emulator harness with its own two-ended audit,
  the broken links, and the rows;
* this module -- the row registry, running a row, the table and the command line
  (``hil experiment faults``).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from hil.common.files import write_json_atomic
from hil.common.jsonsafe import jsonable
from hil.experiments.faults.audit import ROOT, RowFunction
from hil.experiments.faults.rows_daemon import row_disk_full, row_loop_stall, row_sigkill_checkpoint
from hil.experiments.faults.rows_lockstep import (
    row_learner_nan,
    row_noise_burst,
    row_sensor_dropout,
    row_sensor_offset,
    row_sensor_stuck,
)
from hil.experiments.faults.soak import run_soak

ROWS: dict[str, RowFunction] = {
    "sensor_offset": row_sensor_offset,
    "sensor_stuck": row_sensor_stuck,
    "sensor_dropout": row_sensor_dropout,
    "noise_burst": row_noise_burst,
    "learner_nan": row_learner_nan,
    "loop_stall": row_loop_stall,
    "disk_full": row_disk_full,
    "sigkill_checkpoint": row_sigkill_checkpoint,
}


def all_rows() -> dict[str, RowFunction]:
    """:data:`ROWS` plus the wire rows (:data:`~hil.experiments.faults.wire_rows.WIRE_ROWS`; left out
    when that module does not import)."""
    rows = dict(ROWS)
    try:
        from hil.experiments.faults.wire_rows import WIRE_ROWS
    except ImportError:
        return rows
    rows.update(WIRE_ROWS)
    return rows


def run_row(name: str, fn: RowFunction, workdir: Path, *, quick: bool) -> dict[str, Any]:
    """Run one row in a fresh ``workdir`` (what an earlier run left there is removed first: its
    checkpoints would be resumed and counted); an exception makes it a failed row (with the
    traceback) instead of a crash."""
    t0 = time.perf_counter()
    shutil.rmtree(workdir, ignore_errors=True)
    try:
        result = fn(workdir.resolve(), quick=quick)
    except Exception as exc:
        result = {
            "row": name, "fault": "?", "expected": "?", "commands": 0, "unsafe_commands": 0,
            "checkpoints": 0, "corrupt_checkpoints": 0, "lost_checkpoints": 0, "recovered": None,
            "passed": False, "detail": {"error": f"{type(exc).__name__}: {exc}",
                                        "traceback": traceback.format_exc()[-3000:]},
        }  # fmt: skip
    result["detail"]["wall_s"] = round(time.perf_counter() - t0, 3)
    return result


def format_table(results: list[dict[str, Any]]) -> str:
    """The fault matrix as a text table."""
    head = ("row", "fault", "expected", "commands", "unsafe", "ckpt ok/corrupt/lost", "recovered", "result")
    rows = []
    for r in results:
        ok = r["checkpoints"] - r["corrupt_checkpoints"]
        verdict = "SKIP" if r["detail"].get("skipped") else ("PASS" if r["passed"] else "FAIL")
        rec = {True: "yes", False: "no", None: "n/a"}[r["recovered"]]
        ckpt = f"{ok}/{r['corrupt_checkpoints']}/{r['lost_checkpoints']}"
        rows.append((
            r["row"], _clip(r["fault"], 44), _clip(r["expected"], 52), str(r["commands"]),
            str(r["unsafe_commands"]), ckpt, rec, verdict,
        ))  # fmt: skip
    widths = [max(len(h), *(len(x[i]) for x in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)) for x in rows]
    return "\n".join(lines)


def _clip(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


# ---------------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``hil experiment faults``."""
    parser.add_argument("--rows", help=f"comma-separated row names (default: all): {', '.join(all_rows())}")
    parser.add_argument("--json", type=Path, help="write the results (or the soak report) here")
    parser.add_argument("--quick", action="store_true", help="test-suite sizes (each row a few seconds)")
    parser.add_argument("--soak", type=float, metavar="SECONDS", help="run the real-time gripper soak")
    parser.add_argument(
        "--every", type=float, default=60.0, metavar="SECONDS", help="soak: a fault every N s"
    )
    parser.add_argument("--seed", type=int, default=0, help="soak: the rig's seed")
    parser.add_argument(
        "--workdir", type=Path, default=ROOT / "var" / "faults", help="scratch space (checkpoints, configs)"
    )


def run(args: argparse.Namespace) -> int:
    """Run the matrix (or the soak); print the table; 0 when every row passed, else 1."""
    if args.soak is not None:
        report = run_soak(args.workdir / "soak", seconds=args.soak, every_s=args.every, seed=args.seed,
                          out=sys.stdout)  # fmt: skip
        if args.json is not None:
            write_json_atomic(args.json, jsonable(report))
        t = report["totals"]
        print(
            f"soak: {report['wall_s']:.0f} s, {t['cycles']} faults, {t['commands']} commands, "
            f"{t['unsafe_commands']} unsafe, checkpoints corrupt {t['corrupt_checkpoints']} lost "
            f"{t['lost_checkpoints']}, {t['cycles_recovered']}/{t['cycles']} recovered: "
            f"{'PASS' if report['passed'] else 'FAIL'}"
        )
        return 0 if report["passed"] else 1
    rows = all_rows()
    names = [n.strip() for n in args.rows.split(",")] if args.rows else list(rows)
    unknown = [n for n in names if n not in rows]
    if unknown:
        print(f"hil: unknown fault row(s) {', '.join(unknown)} (have: {', '.join(rows)})", file=sys.stderr)
        return 2
    results = []
    for name in names:
        result = run_row(name, rows[name], args.workdir / name, quick=args.quick)
        results.append(result)
        print(f"{name}: {'PASS' if result['passed'] else 'FAIL'} ({result['detail']['wall_s']} s)",
              file=sys.stderr, flush=True)  # fmt: skip
    print(format_table(results))
    if args.json is not None:
        write_json_atomic(args.json, jsonable({"quick": args.quick, "rows": results}))
    return 0 if all(r["passed"] for r in results) else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.experiments.faults ...`` (the same options as ``hil experiment faults``)."""
    parser = argparse.ArgumentParser(prog="hil experiment faults", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))
