"""``hil bench``: the product's own numbers, all measured in one run on the machine at hand.

Sections (see docs/BENCHMARKS.md for the table and how to read it):

* **loops**: the real daemon (``hil run`` in a child process, telemetry on, HTTP off) at 17 ms
  (the gripper: GARIC) and 50 ms (the beam: SRV + boxes, Kalman filter), each four ways:

  - ``naive``: every punctuality measure of :mod:`hil.service.realtime` off, i.e. ``time.sleep`` to
    absolute deadlines with Python's default GC and GIL switch interval. This is the loop a careful
    user writes by hand (absolute deadlines, so no drift); a ``time.sleep(period)`` loop would
    also drift by the compute time every tick.
  - ``hil``: sleep-then-spin, GC in the slack, GIL switch interval 200 us; SCHED_OTHER.
  - ``hil_reference``: ``hil`` with the reference numerical core (``HIL_CORE=reference``): the
    original code's compute and lateness beside the fast core's, in the same run.
  - ``hil_fifo``: the same plus SCHED_FIFO (``--sched-fifo``, default 50) and the loop pinned to
    one CPU (``--cpu``, default the last one), where permitted.

  Reported: lateness p50/p99/max per variant, and the naive/hil p99 ratios.
* **compute**: per-stage compute p50/p99 (read, filter, learn, safety, write, publish) and the
  total per tick, from the ``hil_fifo`` runs of the beam and the gripper.
* **lockstep**: ticks per second of each simulated rig on virtual time (``hil run --lockstep``),
  under the fast and the reference core (the speed-up, and whether the two runs agree), and steps
  per second of the pybullet peg and snake worlds.
* **zenoh**: the in-loop publish cost (the ``publish`` stage: queueing a tick for the telemetry
  thread) and the telemetry thread's own ``put`` of a tick-sized payload on a real peer session.
* **wire**: command-to-sensor round trip over each emulated transport (:mod:`wire_roundtrip`);
  udp-multicast runs in a network namespace of its own (``unshare -rn``) or is reported skipped.
* **learners**: per-tick cost of each learner as it grows, in this process
  (:mod:`hil.experiments.bench_learners`); ``--plot PATH`` draws it.
* **realtime_ratio**: a fixed small work timed in a tight loop vs once per 17 ms after a sleep,
  and the real-time / lockstep p50 of each loop stage from this run's loop and lockstep runs
  (:mod:`hil.experiments.bench_realtime`).

``--only learners,realtime_ratio`` runs just those sections (the per-stage ratios need the loops
and lockstep sections in the same run: without them only the micro-measurement runs).

Every variant runs in a fresh process with its own checkpoint directory and a free telemetry port,
so the numbers do not depend on what ran before, and nothing the user has is touched.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.config.tomlwrite import toml_value
from hil.experiments.table_cells import cell

ROOT = Path(__file__).resolve().parents[2]
LOOP_RIGS = {17: "deploy/gripper-sim.toml", 50: "deploy/beam-sim.toml"}
LOCKSTEP_RIGS = {
    "beam (analytic)": "deploy/beam-sim.toml",
    "gripper (analytic)": "deploy/gripper-sim.toml",
    "beam (pybullet)": "deploy/beam-bullet.toml",
    "gripper (pybullet)": "deploy/gripper-bullet.toml",
}
VARIANTS = ("naive", "hil_reference", "hil", "hil_fifo")
# The core each variant's daemon runs (hil/core/numerics.py): hil_reference is hil with the reference
# core, so the two rows are the fast and the original numerical core in the same loop, same run.
VARIANT_CORE = {"naive": "fast", "hil_reference": "reference", "hil": "fast", "hil_fifo": "fast"}
SECTIONS = ("loops", "lockstep", "zenoh", "wire", "learners", "realtime_ratio")
NAIVE_REALTIME = {"spin_us": 0.0, "gc_freeze": False, "gil_switch_us": 0.0, "sched_fifo_priority": 0}
HIL_REALTIME = {"sched_fifo_priority": 0}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def variant_config(
    base: Path, out: Path, rig_id: str, checkpoints: Path, sections: dict[str, dict[str, Any]]
) -> Path:
    """Write ``base`` with another rig id, checkpoint directory and extra sections to ``out``.

    Raises:
        ValueError: if ``base`` has no ``[rig] id`` or checkpoint ``directory`` line to replace, or
            already has one of the ``sections``.
    """
    text = base.read_text()
    text, n_id = re.subn(r'(?m)^id = "[^"]*"', f"id = {json.dumps(rig_id)}", text, count=1)
    text, n_dir = re.subn(
        r'(?m)^directory = "[^"]*"', f"directory = {json.dumps(str(checkpoints))}", text, count=1
    )
    if not (n_id and n_dir):
        raise ValueError(f"{base}: expected an 'id = ...' and a checkpoint 'directory = ...' line")
    for name, keys in sections.items():
        if re.search(rf"(?m)^\[{re.escape(name)}\]", text):
            raise ValueError(f"{base}: already has a [{name}] section")
        text += f"\n[{name}]\n" + "".join(f"{k} = {toml_value(v)}\n" for k, v in keys.items())
    out.write_text(text)
    return out


def _hil(*args: str, timeout_s: float, core: str = "fast") -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "hil.cli", *args]
    env = {**os.environ, "HIL_CORE": core}
    return subprocess.run(
        cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, check=False, env=env
    )


def run_loop_variant(
    period_ms: int, variant: str, duration_s: float, tmp: Path, fifo: int, cpu: int | None
) -> dict[str, Any]:
    """One real-time ``hil run`` of the rig at ``period_ms`` in ``variant``; its loop numbers."""
    base = ROOT / LOOP_RIGS[period_ms]
    port = _free_port()
    realtime = dict(NAIVE_REALTIME if variant == "naive" else HIL_REALTIME)
    name = f"bench-{period_ms}ms-{variant}"
    config = variant_config(
        base,
        tmp / f"{name}.toml",
        name,
        tmp / name / "checkpoints",
        {
            "realtime": realtime,
            "telemetry": {"listen": [f"tcp/127.0.0.1:{port}"]},
            "api": {"enabled": False},
        },
    )
    summary = tmp / f"{name}.json"
    extra: list[str] = []
    if variant == "hil_fifo":
        extra += ["--sched-fifo", str(fifo)]
        if cpu is not None:
            extra += ["--cpu", str(cpu)]
    proc = _hil(
        "run", str(config), "--duration", str(duration_s), "--quiet", "--summary", str(summary), *extra,
        timeout_s=duration_s * 2 + 120, core=VARIANT_CORE[variant],
    )  # fmt: skip
    if proc.returncode != 0 or not summary.exists():
        raise RuntimeError(f"{name}: hil run exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
    s = json.loads(summary.read_text())
    loop = s["loop"]
    return {
        "rig": LOOP_RIGS[period_ms],
        "learner": s.get("learner", {}).get("kind")
        if isinstance(s.get("learner"), dict)
        else s.get("learner"),
        "core": s.get("core"),
        "ticks": loop["ticks"],
        "overruns": loop["overruns"],
        "lateness_us": loop["lateness_us"],
        "compute_us": loop["compute_us"],
        "stages_us": loop["stages_us"],
        "realtime": s.get("realtime"),
        "telemetry": {k: s.get("telemetry", {}).get(k) for k in ("published", "dropped", "errors")},
        "warnings": [line for line in proc.stderr.splitlines() if "warning" in line],
    }


def run_lockstep(config: str, duration_s: float, tmp: Path, core: str = "fast") -> dict[str, Any]:
    """Ticks per second of ``config``'s simulated rig on virtual time (learning on), ``core``'s."""
    base = ROOT / config
    if not base.exists():
        return {"config": config, "skipped": "no such config"}
    name = f"bench-lockstep-{base.stem}-{core}"
    cfg = variant_config(base, tmp / f"{name}.toml", name, tmp / name / "checkpoints", {})
    summary = tmp / f"{name}.json"
    proc = _hil(
        "run", str(cfg), "--lockstep", "--duration", str(duration_s), "--quiet", "--no-telemetry",
        "--summary", str(summary), timeout_s=600, core=core,
    )  # fmt: skip
    if proc.returncode != 0 or not summary.exists():
        return {"config": config, "error": proc.stderr.strip()[-300:]}
    s = json.loads(summary.read_text())
    return {
        "config": config,
        "core": s.get("core"),
        "ticks": s["ticks"],
        "failures": s["failures"],
        "longest_run_ticks": s["longest_run_ticks"],
        "ticks_per_s": round(float(s["ticks_per_s"]), 0),
        "compute_p99_us": s["loop"]["compute_us"]["p99"],
        "compute_us": s["loop"]["compute_us"],  # for the realtime_ratio section
        "stages_us": s["loop"]["stages_us"],
    }


def run_lockstep_both(config: str, duration_s: float, tmp: Path) -> dict[str, Any]:
    """:func:`run_lockstep` under the fast core (the row's own keys) and the reference core
    (``reference``), with the speed-up and whether the two runs agree (failures, longest run)."""
    row = run_lockstep(config, duration_s, tmp, "fast")
    ref = run_lockstep(config, duration_s, tmp, "reference")
    row["reference"] = ref
    row["speedup"] = _ratio(row.get("ticks_per_s"), ref.get("ticks_per_s"))
    keys = ("ticks", "failures", "longest_run_ticks")
    row["same_run"] = all(k in row and row.get(k) == ref.get(k) for k in keys)
    return row


def run_worlds(steps: int) -> dict[str, Any]:
    """Steps per second of the pybullet peg and snake worlds under fixed commands."""
    out: dict[str, Any] = {}
    from sim_backends.bullet.peg import PegWorld

    with PegWorld(seed=0) as world:
        world.reset()
        cmd = world.command.copy()
        t0 = time.perf_counter()
        for i in range(steps):
            if i % 100 == 0:
                world.reset()
                cmd = world.command.copy()
            cmd[2] -= 0.2
            world.step(cmd)
        out["peg (pybullet, 50 ms steps)"] = round(steps / (time.perf_counter() - t0), 0)
    from sim_backends.bullet.snake import N_JOINTS, BulletSnake
    from sim_backends.tasks.snake import HeadLiftConfig

    period = HeadLiftConfig().control_period_s
    with BulletSnake() as snake:
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        for i in range(steps):
            if i % 100 == 0:
                snake.reset()
            snake.set_targets(rng.uniform(0.0, 1.0, N_JOINTS))
            snake.step(period)
        out[f"snake (pybullet, {period * 1e3:.0f} ms control steps)"] = round(
            steps / (time.perf_counter() - t0), 0
        )
    return out


def run_zenoh_put(n: int) -> dict[str, Any]:
    """``put`` of a tick-sized JSON payload to a subscriber in another session, us.

    Two peer sessions on loopback (one listening on a free port, the other connected with a
    subscriber), so each put really serialises and sends; a put nobody subscribes to is a no-op.
    """
    import threading

    import zenoh

    port = _free_port()
    conf_pub = zenoh.Config()
    conf_pub.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf_pub.insert_json5("scouting/multicast/enabled", "false")
    conf_sub = zenoh.Config()
    conf_sub.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf_sub.insert_json5("scouting/multicast/enabled", "false")
    payload = json.dumps({"t": 1.0, "k": 1, "obs": [0.1] * 6, "filtered": [0.1] * 6, "command": 1.0}).encode()
    received = [0]
    first = threading.Event()

    def on_sample(sample: Any) -> None:
        received[0] += 1
        first.set()

    pub_session = zenoh.open(conf_pub)
    sub_session = zenoh.open(conf_sub)
    try:
        sub = sub_session.declare_subscriber("hil/bench/telemetry", on_sample)
        drop = zenoh.CongestionControl.DROP
        pub = pub_session.declare_publisher("hil/bench/telemetry", congestion_control=drop)
        deadline = time.monotonic() + 10.0
        while not first.is_set() and time.monotonic() < deadline:  # until the route exists
            pub.put(payload)
            first.wait(0.05)
        if not first.is_set():
            raise RuntimeError("zenoh bench: the subscriber received nothing in 10 s")
        received[0] = 0
        times = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            pub.put(payload)
            times.append((time.perf_counter_ns() - t0) / 1e3)
            time.sleep(0.0005)  # telemetry's pace is one batch per 5 ms, not a flood
        end = time.monotonic() + 5.0
        while received[0] < n and time.monotonic() < end:
            time.sleep(0.01)
        pub.undeclare()
        sub.undeclare()
    finally:
        sub_session.close()
        pub_session.close()
    arr = np.asarray(times)
    return {
        "n": n,
        "received": received[0],
        "p50_us": round(float(np.percentile(arr, 50)), 1),
        "p99_us": round(float(np.percentile(arr, 99)), 1),
        "max_us": round(float(arr.max()), 1),
    }


def run_wire(n: int, tmp: Path) -> list[dict[str, Any]]:
    """Round trips over slcan-pty and serial-pty here, udp-multicast inside its own network namespace."""
    from hil.experiments.wire_roundtrip import run_transport

    results = [run_transport(name, n) for name in ("slcan-pty", "serial-pty")]
    out = tmp / "wire-udp.json"
    script = (
        "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && "
        f"{sys.executable} -m hil.cli bench wire-roundtrip --transport udp-multicast --n {n} --summary {out}"
    )
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        results.append(
            {"transport": "udp-multicast", "skipped": "needs unshare and ip (util-linux, iproute2)"}
        )
        return results
    proc = subprocess.run(
        ["unshare", "-rn", "sh", "-c", script],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    if proc.returncode == 0 and out.exists():
        results.extend(json.loads(out.read_text())["results"])
    else:
        results.append({"transport": "udp-multicast", "skipped": proc.stderr.strip()[-300:]})
    return results


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpus": os.cpu_count(),
        "cpu_model": model,
        "kernel": platform.release(),
        "python": platform.python_version(),
        "load_average_at_start": list(os.getloadavg()),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 1) if a is not None and b else None


def selected_sections(args: argparse.Namespace) -> set[str]:
    """The sections this run measures: ``--only``'s (default all), minus the ``--skip-*`` ones."""
    chosen = set(args.only) if args.only else set(SECTIONS)
    for name in SECTIONS:
        if getattr(args, f"skip_{name}", False):
            chosen.discard(name)
    return chosen


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Every selected section in order; progress on stderr."""

    def say(msg: str) -> None:
        if not args.quiet:
            print(f"bench: {msg}", file=sys.stderr, flush=True)

    sections = selected_sections(args)
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    result: dict[str, Any] = {"machine": machine(), "duration_s": args.duration, "sections": sorted(sections)}
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp_name:
        tmp = Path(tmp_name)
        loops: dict[str, Any] = {}
        if "loops" in sections:
            for period in args.periods:
                row: dict[str, Any] = {}
                for variant in VARIANTS:
                    say(f"{period} ms loop, {variant}, {args.duration:.0f} s ...")
                    row[variant] = run_loop_variant(period, variant, args.duration, tmp, args.sched_fifo, cpu)
                    lat = row[variant]["lateness_us"]
                    say(f"  lateness p50 {lat['p50']} p99 {lat['p99']} max {lat['max']} us")
                naive99 = row["naive"]["lateness_us"]["p99"]
                row["ratio_p99_naive_over_hil"] = _ratio(naive99, row["hil"]["lateness_us"]["p99"])
                row["ratio_p99_naive_over_hil_fifo"] = _ratio(naive99, row["hil_fifo"]["lateness_us"]["p99"])
                loops[f"{period}ms"] = row
            result["loops"] = loops
            result["compute"] = {
                LOOP_RIGS[p]: {
                    "total_us": loops[f"{p}ms"]["hil_fifo"]["compute_us"],
                    "stages_us": loops[f"{p}ms"]["hil_fifo"]["stages_us"],
                }
                for p in args.periods
            }
        if "lockstep" in sections:
            lock: dict[str, Any] = {}
            for label, config in LOCKSTEP_RIGS.items():
                say(f"lockstep {label} ...")
                lock[label] = run_lockstep_both(config, args.lockstep_duration, tmp)
                ref = lock[label].get("reference", {})
                say(
                    f"  {lock[label].get('ticks_per_s', lock[label])} ticks/s (reference core "
                    f"{ref.get('ticks_per_s', ref)}; same run: {lock[label].get('same_run')})"
                )
            say("pybullet peg and snake worlds ...")
            lock["worlds_steps_per_s"] = run_worlds(args.world_steps)
            result["lockstep"] = lock
        if "zenoh" in sections:
            say("zenoh put ...")
            result["zenoh"] = {
                "put": run_zenoh_put(args.zenoh_n),
                "publish_stage_in_loop_us": {
                    f"{p}ms": loops[f"{p}ms"]["hil_fifo"]["stages_us"].get("publish")
                    for p in args.periods
                    if loops
                },
            }
        if "wire" in sections:
            say("wire round trips ...")
            result["wire"] = run_wire(args.wire_n, tmp)
    if "learners" in sections:
        from hil.experiments import bench_learners

        result["learners"] = bench_learners.run_learners(
            ticks=args.learner_ticks, warmup=args.learner_warmup, repeats=args.learner_repeats,
            sizes=args.learner_sizes, say=say,
        )  # fmt: skip
        if args.plot is not None:
            bench_learners.plot(result["learners"], args.plot)
            say(f"learner costs plotted in {args.plot}")
    if "realtime_ratio" in sections:
        from hil.experiments import bench_realtime

        say(f"realtime ratio: fixed work, {args.rt_n} samples per mode ...")
        rt: dict[str, Any] = {"micro": bench_realtime.run_micro(args.rt_n)}
        if "loops" in result and "lockstep" in result:
            rt["stages"] = bench_realtime.stage_ratios(result["loops"], result["lockstep"], LOOP_RIGS)
        else:
            rt["stages_skipped"] = "needs the loops and lockstep sections in the same run"
        result["realtime_ratio"] = rt
    return result


def _hist(h: dict[str, Any]) -> str:
    """A histogram summary's p50, p99 and max as three table cells."""
    return f"{cell(h['p50'])} | {cell(h['p99'])} | {cell(h['max'])}"


def format_markdown(result: dict[str, Any]) -> str:
    """The benchmark's tables as Markdown (what docs/BENCHMARKS.md shows)."""
    m = result["machine"]
    lines = [
        f"Measured {m['date']} on {m['cpus']} CPUs ({m['cpu_model']}), Linux {m['kernel']}, Python "
        f"{m['python']}; load average at start {', '.join(f'{x:.2f}' for x in m['load_average_at_start'])}"
        + (f"; {cell(result['duration_s'])} s per real-time run." if result.get("loops") else "."),
    ]
    if result.get("loops"):
        lines += [
            "",
            "| loop | variant | core | ticks | lateness p50 us | p99 us | max us | overruns "
            "| naive p99 / p99 | compute p50 us | p99 us |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
    for key, row in result.get("loops", {}).items():
        naive99 = row["naive"]["lateness_us"]["p99"]
        for v in VARIANTS:
            r = row[v]
            lat = r["lateness_us"]
            ratio = "" if v == "naive" else f"{_ratio(naive99, lat['p99'])}x"
            comp = r["compute_us"]
            lines.append(
                f"| {key} ({Path(r['rig']).stem}, {r['learner']}) | {v} | {r.get('core') or '-'} | "
                f"{cell(r['ticks'])} | {_hist(lat)} | {r['overruns']} | {ratio} | {cell(comp['p50'])} | "
                f"{cell(comp['p99'])} |"
            )
    if result.get("compute"):
        lines += ["", "| rig | stage | p50 us | p99 us | max us |", "|---|---|---:|---:|---:|"]
        for rig, c in result["compute"].items():
            for stage, h in c["stages_us"].items():
                lines.append(f"| {Path(rig).stem} | {stage} | {_hist(h)} |")
            t = c["total_us"]
            lines.append(
                f"| {Path(rig).stem} | **tick** | {cell(t['p50'])} | {cell(t['p99'])} | {cell(t['max'])} |"
            )
    lock = result.get("lockstep")
    if lock:
        lines += [
            "",
            "| simulated rig (lockstep, learning) | ticks | failures | ticks/s | compute p99 us "
            "| reference core ticks/s | compute p99 us | speed-up | same run |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---|",
        ]
        for label, r in lock.items():
            if label == "worlds_steps_per_s":
                continue
            ref = r.get("reference", {})
            same = {True: "yes", False: "**no**"}.get(r.get("same_run"), "-")
            lines.append(
                f"| {label} | {cell(r.get('ticks'))} | {cell(r.get('failures'))} | "
                f"{cell(r.get('ticks_per_s'))} | {cell(r.get('compute_p99_us'))} | "
                f"{cell(ref.get('ticks_per_s'))} | {cell(ref.get('compute_p99_us'))} | "
                f"{cell(r.get('speedup'))}x | {same} |"
            )
        for label, rate in lock.get("worlds_steps_per_s", {}).items():
            lines.append(f"| {label} | | | {cell(rate)} steps/s | | | | | |")
    z = result.get("zenoh")
    if z:
        put = z["put"]
        lines += [
            "",
            "| Zenoh | p50 us | p99 us | max us |",
            "|---|---:|---:|---:|",
            f"| put to a subscriber in another session ({put.get('received', '?')}/{put['n']} received) | "
            f"{cell(put['p50_us'])} | {cell(put['p99_us'])} | {cell(put['max_us'])} |",
        ]
        for key, h in z["publish_stage_in_loop_us"].items():
            if h:
                lines.append(f"| publish stage in the {key} loop | {_hist(h)} |")
    wire = result.get("wire")
    if wire:
        lines += [
            "",
            "| transport (round trip) | n | lost | p50 us | p99 us | max us |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for w in wire:
            if "skipped" in w:
                lines.append(f"| {w['transport']} | skipped: {w['skipped']} | | | | |")
            else:
                lines.append(
                    f"| {w['transport']} | {cell(w['n'])} | {w['lost']} | {cell(w['p50_us'])} | "
                    f"{cell(w['p99_us'])} | {cell(w['max_us'])} |"
                )
    if result.get("learners"):
        from hil.experiments import bench_learners

        lines += ["", *bench_learners.format_markdown(result["learners"])]
    if result.get("realtime_ratio"):
        from hil.experiments import bench_realtime

        lines += ["", *bench_realtime.format_markdown(result["realtime_ratio"])]
    return "\n".join(lines) + "\n"


def _sections(text: str) -> tuple[str, ...]:
    """``--only``'s value: comma-separated section names.

    Raises:
        argparse.ArgumentTypeError: for a name that is not one of :data:`SECTIONS`.
    """
    names = tuple(n.strip().replace("-", "_") for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in SECTIONS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown section(s) {bad}: expected some of {', '.join(SECTIONS)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``hil bench``'s own options (the ``wire-roundtrip`` sub-command keeps its own)."""
    parser.add_argument("--json", type=Path, metavar="PATH", help="write every number here")
    parser.add_argument("--markdown", type=Path, metavar="PATH", help="write the tables (Markdown) here")
    parser.add_argument(
        "--duration", type=float, default=60.0, help="seconds of each real-time loop run (default 60)"
    )
    parser.add_argument(
        "--periods",
        type=lambda s: tuple(int(p) for p in s.split(",")),
        default=(17, 50),
        help="loop periods to run, ms: 17 (gripper), 50 (beam) or both (default 17,50)",
    )
    parser.add_argument("--sched-fifo", type=int, default=50, metavar="PRIO", help="priority of hil_fifo")
    parser.add_argument("--cpu", type=int, help="CPU of the hil_fifo loop thread (default: the last one)")
    parser.add_argument("--lockstep-duration", type=float, default=600.0, help="virtual seconds per rig")
    parser.add_argument("--world-steps", type=int, default=300, help="peg/snake steps timed")
    parser.add_argument("--zenoh-n", type=int, default=5000, help="puts timed")
    parser.add_argument("--wire-n", type=int, default=1000, help="round trips per transport")
    parser.add_argument(
        "--only",
        type=_sections,
        metavar="SECTION[,SECTION]",
        help=f"run only these sections ({', '.join(SECTIONS)}; default all)",
    )
    parser.add_argument("--skip-lockstep", action="store_true")
    parser.add_argument("--skip-wire", action="store_true")
    parser.add_argument("--skip-learners", action="store_true")
    parser.add_argument("--skip-realtime-ratio", action="store_true")
    parser.add_argument(
        "--plot", type=Path, metavar="PATH", help="learners section: draw the cost curves (PNG) here"
    )
    parser.add_argument("--learner-ticks", type=int, default=2000, help="timed ticks per learner size")
    parser.add_argument("--learner-warmup", type=int, default=2000, help="untimed ticks before them")
    parser.add_argument("--learner-repeats", type=int, default=3, help="sweeps; the median is reported")
    parser.add_argument("--learner-sizes", type=int, default=6, help="sizes per learner, of 6 (log-spaced)")
    parser.add_argument("--rt-n", type=int, default=300, help="realtime_ratio: samples per work and mode")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; returns the exit code (0, or 1 when a section failed)."""
    from hil.common.files import write_json_atomic

    bad = [p for p in args.periods if p not in LOOP_RIGS]
    if bad:
        print(f"hil bench: --periods: no rig for {bad} ms (have {sorted(LOOP_RIGS)})", file=sys.stderr)
        return 2
    try:
        result = run_bench(args)
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        print(f"hil bench: {exc}", file=sys.stderr)
        return 1
    if args.json is not None:
        write_json_atomic(args.json, result)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(format_markdown(result))
    for key, row in result.get("loops", {}).items():
        naive, hil_ref, hil, fifo = (row[v]["lateness_us"] for v in VARIANTS)
        print(
            f"{key}: lateness p99 naive {naive['p99']} us, hil (reference core) {hil_ref['p99']} us, "
            f"hil {hil['p99']} us, hil+fifo {fifo['p99']} us "
            f"(max {fifo['max']} us); naive/hil {row['ratio_p99_naive_over_hil']}x, "
            f"naive/hil+fifo {row['ratio_p99_naive_over_hil_fifo']}x",
            file=sys.stderr,
        )
    for name, entry in result.get("learners", {}).get("learners", {}).items():
        rows, slope = entry["rows"], entry["slope"]
        print(
            f"{name}: {rows[0]['p50_us']} us/tick at {rows[0]['size']:,} {entry['unit']}, "
            f"{rows[-1]['p50_us']} us at {rows[-1]['size']:,}; slope {slope['overall']} "
            f"(two largest {slope['top']})",
            file=sys.stderr,
        )
    for name, r in result.get("realtime_ratio", {}).get("micro", {}).get("works", {}).items():
        print(
            f"{name}: p50 {r['tight']['p50_us']} us in a tight loop, {r['sleep']['p50_us']} us after a sleep "
            f"({r['ratio_p50']['sleep']}x), {r['sleep_spin']['p50_us']} us after sleep+spin "
            f"({r['ratio_p50']['sleep_spin']}x)",
            file=sys.stderr,
        )
    return 0
