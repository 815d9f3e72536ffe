"""One seam that runs an experiment's seeds: on local processes or on a Ray cluster, into a JSON Lines file.

An experiment describes its work as :class:`Unit` s (one per seed, or per seed and controller), each
a picklable call that is a pure function of (config, seed, options) and returns a JSON-able dict.
:func:`run_units` runs the units that are not done yet on the chosen executor and appends each
one's result to the results file the moment it completes; the experiment then builds its summary
from that file (:attr:`Finished.results`), so a resumed run's summary equals an uninterrupted
one's, and a seed gives the same result whichever executor ran it.

Executors (``--executor``):

* ``local[:JOBS]``: a pool of JOBS worker processes on this machine (JOBS 1: in this process);
  without JOBS, the experiment's default (its ``--jobs``).
* ``ray:``: a Ray instance started in this process, ``ray.init(num_cpus=JOBS)``, stopped at the end.
* ``ray:ADDRESS``: an existing Ray cluster, ``ray.init(address=ADDRESS)``: ``auto`` (the cluster
  ``ray start`` left on this machine) or ``HOST:PORT`` of its head. Every node needs the same
  project installed (the units are pickled by reference to their modules).

Ray is imported only for ``ray``; it comes with the ``cluster`` extra. A missing Ray, an
unreachable address, a malformed spec or a results file of another run is one line
(:class:`SeamError`, exit 2 in the CLI).

The results file (``--results PATH.jsonl``): a header line naming the experiment and a digest of
its options (config included), then one line per finished unit, ``{"unit", "seed", "wall_s",
"result"}`` or ``{"unit", "seed", "wall_s", "error": {"type", "message", "where"}}``, each written
and fsync'd as the unit completes. ``--resume`` keeps the units already there with a result (a unit
recorded with an error runs again) and refuses a file whose header is another run's; without it
the file is started afresh. A last line torn by a killed run is dropped with a note.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import math
import os
import socket
import statistics
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from hil.common.errors import SeamError

__all__ = [
    "ExecutorSpec",
    "Finished",
    "SeamError",
    "SeedProgress",
    "Unit",
    "add_arguments",
    "add_seed_arguments",
    "default_results",
    "file_sha256",
    "one_line_errors",
    "one_or_many",
    "options_digest",
    "parse_executor",
    "parse_seeds",
    "read_results",
    "run_unit",
    "run_units",
    "seam_from_args",
    "seeds_of",
]

RESULTS_FORMAT = "hil-experiment-results"
RESULTS_VERSION = 1
MAX_JOBS = 256
MAX_SEEDS = 1000
MAX_MESSAGE = 300  # characters of an error's message kept in the results file
CONNECT_TIMEOUT_S = 5.0  # to reach a Ray head's port before handing the address to Ray
RAY_OBJECT_STORE_BYTES = 256 * 1024 * 1024  # a local Ray's object store: results are small dicts


@dataclass(frozen=True)
class ExecutorSpec:
    """Where the units run: ``kind`` ``local`` (``jobs`` processes) or ``ray`` (``address`` None:
    a Ray started here with ``jobs`` CPUs)."""

    kind: str
    jobs: int
    address: str | None = None

    def describe(self) -> str:
        if self.kind == "local":
            return f"local, {self.jobs} {'process' if self.jobs == 1 else 'processes'}"
        return f"ray at {self.address}" if self.address else f"ray, local instance of {self.jobs} CPUs"


def parse_executor(text: str | None, default_jobs: int) -> ExecutorSpec:
    """``local``, ``local:JOBS``, ``ray``, ``ray:`` or ``ray:ADDRESS`` (``auto``, ``HOST:PORT``,
    ``ray://HOST:PORT``); None is ``local`` with ``default_jobs``.

    Raises:
        SeamError: for anything else (JOBS outside 1..256, an address with spaces or over 200
            characters, an unknown kind).
    """
    if text is None or text == "local":
        return ExecutorSpec("local", _jobs(str(default_jobs)))
    kind, sep, rest = text.partition(":")
    if kind == "local" and sep:
        return ExecutorSpec("local", _jobs(rest))
    if kind == "ray":
        if not rest:
            return ExecutorSpec("ray", _jobs(str(default_jobs)))
        if len(rest) > 200 or any(c.isspace() for c in rest) or not rest.isprintable():
            raise SeamError(f"--executor: bad Ray address {rest[:40]!r}")
        return ExecutorSpec("ray", _jobs(str(default_jobs)), rest)
    raise SeamError(f"--executor: expected local[:JOBS] or ray[:ADDRESS], got {text[:60]!r}")


def _jobs(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= MAX_JOBS:
        raise SeamError(f"--executor: jobs must be 1..{MAX_JOBS}, got {text[:20]!r}")
    return int(text)


def parse_seeds(text: str, first_seed: int = 0, *, bare: str = "count") -> list[int]:
    """``"0-9"`` -> 0..9, ``"1,4,7"`` -> [1, 4, 7] (ranges and single seeds mix: ``"0-2,7"``).

    A bare integer N keeps the meaning it had for the experiment: ``bare="count"`` N seeds from
    ``first_seed`` (beam-learning's and peg-learning's ``--seeds 10``), ``bare="seed"`` the one
    seed N (gripper-sensor-failure's ``--seeds 3``).

    Raises:
        SeamError: for anything else: negative, empty, reversed, repeated, more than 1000 seeds.
    """
    text = text.strip()
    if text.isdigit() and bare == "count":
        n = int(text)
        if not 1 <= n <= MAX_SEEDS or first_seed < 0:
            raise SeamError(f"--seeds: 1 to {MAX_SEEDS} seeds from a first seed >= 0, got {text!r}")
        return list(range(first_seed, first_seed + n))
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise SeamError(f"--seeds: expected 0-9, 1,4,7 or a count, got {text[:60]!r}")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise SeamError(f"--seeds: range {part.strip()!r} is reversed")
        if len(seeds) + b - a + 1 > MAX_SEEDS:
            raise SeamError(f"--seeds: at most {MAX_SEEDS} seeds")
        seeds.extend(range(a, b + 1))
    if len(set(seeds)) != len(seeds):
        raise SeamError(f"--seeds: a seed is repeated in {text[:60]!r}")
    return seeds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--executor``, ``--results`` and ``--resume``, for an experiment's sub-parser."""
    parser.add_argument(
        "--executor",
        metavar="SPEC",
        help="local[:JOBS] (default: local with --jobs processes), ray: (a local Ray) or ray:ADDRESS "
        "(a running cluster: auto, HOST:PORT); see docs/cluster.md",
    )
    parser.add_argument(
        "--results",
        type=Path,
        metavar="PATH.jsonl",
        help="each finished seed is appended here (default: the summary's name with .jsonl)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="skip the seeds already in --results (same experiment and options)",
    )


def add_seed_arguments(parser: argparse.ArgumentParser) -> None:
    """For an experiment of one ``--seed``: ``--seeds`` (several, on the seam), ``--jobs`` and
    :func:`add_arguments`'s options."""
    parser.add_argument(
        "--seeds",
        metavar="SEEDS",
        help="several seeds instead of --seed: 0-9 or 1,4,7 (a bare N is the one seed N); the summary "
        "then holds per_seed",
    )
    parser.add_argument(
        "--jobs", type=int, default=1, help="processes of the default executor (default 1: this one)"
    )
    add_arguments(parser)


def seeds_of(args: argparse.Namespace) -> list[int]:
    """The seeds an experiment of one ``--seed`` runs: ``--seeds`` if given, else ``[--seed]``.

    Raises:
        SeamError: for a bad ``--seeds``.
    """
    if getattr(args, "seeds", None):
        return parse_seeds(args.seeds, bare="seed")
    return [args.seed]


def one_or_many(experiment: str, seeds: Sequence[int], finished: Finished) -> dict[str, Any]:
    """The summary of an experiment of one ``--seed``: that seed's own (its format unchanged) for one
    seed, else ``{"experiment", "seeds", "per_seed": {seed: its summary}}``; ``errors`` when a seed
    raised."""
    done = [s for s in seeds if str(s) in finished.results]
    if len(seeds) == 1 and done:
        out = dict(finished.results[str(done[0])])
    else:
        out = {
            "experiment": experiment,
            "seeds": done,
            "per_seed": {str(s): finished.results[str(s)] for s in done},
        }
    if finished.errors:
        out["errors"] = finished.errors
    return out


def default_results(summary: Path | None, experiment: str) -> Path:
    """The results file beside ``summary`` (``bl.json`` -> ``bl.jsonl``), or ``var/<experiment>.jsonl``."""
    if summary is not None:
        return summary.with_suffix(".jsonl")
    return Path("var") / f"{experiment}.jsonl"


def options_digest(options: dict[str, Any]) -> str:
    """SHA-256 (16 hex digits) of ``options`` as canonical JSON: what the header of a run compares."""
    text = json.dumps(options, sort_keys=True, separators=(",", ":"), default=_plain)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes (a config's, for the options).

    Raises:
        OSError: when it cannot be read.
    """
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _plain(value: Any) -> Any:
    """JSON for numpy scalars and arrays (``tolist``/``item``), tuples as lists, else ``str``."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


@dataclass(frozen=True)
class Unit:
    """One piece of work: ``call()`` (picklable, a pure function of its bound arguments) for
    ``seed``, named ``key`` in the results file (unique in a run: ``"7"``, ``"7/learner"``)."""

    key: str
    seed: int
    call: Callable[[], dict[str, Any]]


@dataclass
class Finished:
    """What a run left in its results file: per unit key, the result or the error, in unit order."""

    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    errors: dict[str, dict[str, Any]] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)

    def error_line(self) -> str:
        """One line naming the units that raised and the first error."""
        first_key, first = next(iter(self.errors.items()))
        more = f" (and {len(self.errors) - 1} more)" if len(self.errors) > 1 else ""
        return f"seed {first_key} raised {first['type']}: {first['message']}{more}; --resume reruns them"

    def exit_code(self, experiment: str) -> int:
        """An experiment's exit code once its summary is written: 1 (with :meth:`error_line` on
        stderr, prefixed by ``experiment``) when a unit raised, else 0."""
        if not self.errors:
            return 0
        print(f"{experiment}: {self.error_line()}", file=sys.stderr)
        return 1


# --- the results file --------------------------------------------------------------------------


@dataclass
class _Read:
    header: dict[str, Any] | None
    records: dict[str, dict[str, Any]]
    good_bytes: int
    note: str | None


def read_results(path: Path) -> _Read:
    """The header and the last record per unit of a results file; a torn last line is dropped.

    Raises:
        SeamError: if a line before the last is not a JSON object, or the first is not a header.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return _Read(None, {}, 0, None)
    except OSError as exc:
        raise SeamError(f"results {path}: {exc.strerror or exc}") from exc
    header: dict[str, Any] | None = None
    records: dict[str, dict[str, Any]] = {}
    good = 0
    note = None
    lines = data.split(b"\n")
    # Each record is written with its newline in one write: a last piece without one is a line a
    # killed run did not finish (also when it happens to parse).
    tail = lines.pop()
    if tail:
        note = f"results {path}: dropped a torn last line ({len(tail)} bytes) from a killed run"
    for i, raw in enumerate(lines):
        try:
            obj = json.loads(raw)
        except ValueError:
            obj = None
        if not isinstance(obj, dict):
            raise SeamError(f"results {path}: line {i + 1} is not a JSON object")
        if i == 0:
            if obj.get("format") != RESULTS_FORMAT:
                raise SeamError(f"results {path}: not a hil experiment results file")
            header = obj
        elif isinstance(obj.get("unit"), str):
            records[obj["unit"]] = obj
        good += len(raw) + 1
    return _Read(header, records, good, note)


class ResultsLog:
    """The results file of one run, appended to line by line (each line fsync'd).

    Args:
        path: the JSON Lines file.
        header: the run's header (``format``, ``experiment``, ``digest``, ``options``).
        resume: keep what a run with the same header left there; else start afresh.
        say: where notes go (a torn line dropped, results replaced).

    Raises:
        SeamError: if ``resume`` finds another run's header or a corrupt file, or another process
            holds the file.
    """

    def __init__(self, path: Path, header: dict[str, Any], resume: bool, say: Callable[[str], None]) -> None:
        import fcntl

        self.path = path
        found = read_results(path) if resume else _Read(None, {}, 0, None)
        if found.note:
            say(found.note)
        if found.header is not None and (
            found.header.get("experiment") != header["experiment"]
            or found.header.get("digest") != header["digest"]
        ):
            raise SeamError(
                f"results {path}: another run's (experiment {found.header.get('experiment')!r}, options "
                f"digest {found.header.get('digest')!r}, this run's {header['digest']!r}); give --results "
                "another file, or drop --resume"
            )
        path.parent.mkdir(parents=True, exist_ok=True)
        if not resume and path.exists() and path.stat().st_size > 0:
            say(f"starting {path} afresh (--resume would keep the seeds in it)")
        # Opened for appending (nothing truncated before the lock is ours), then cut to what stays.
        self._file: IO[bytes] = open(path, "ab")  # noqa: SIM115  (closed by close())
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._file.close()
            raise SeamError(f"results {path}: another run is writing it") from None
        self.done = {k: r for k, r in found.records.items() if "result" in r}
        if found.header is None:
            self._file.truncate(0)
            self._write(header)
            _fsync_dir(path.parent)
        else:
            self._file.truncate(found.good_bytes)  # the torn tail, so that the next line starts clean
            os.fsync(self._file.fileno())

    def _write(self, obj: dict[str, Any]) -> None:
        self._file.write(json.dumps(obj, default=_plain).encode() + b"\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def append(self, record: dict[str, Any]) -> None:
        """Write one unit's record and fsync it.

        Raises:
            OSError: when the disk refuses it.
        """
        self._write(record)

    def close(self) -> None:
        self._file.close()


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --- running a unit ----------------------------------------------------------------------------


def run_unit(call: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Run one unit where the executor put it; never raises for the unit's own exceptions.

    Returns:
        ``{"json": the result as JSON text, "wall_s": s}`` or ``{"error": {"type", "message",
        "where"}, "wall_s": s}``: the result is serialised here, so that a value JSON cannot hold
        fails in its unit and every executor hands back the same text.
    """
    t0 = time.monotonic()
    try:
        text = json.dumps(call(), default=_plain)
    except Exception as exc:
        return {"error": describe_error(exc), "wall_s": round(time.monotonic() - t0, 3)}
    return {"json": text, "wall_s": round(time.monotonic() - t0, 3)}


def describe_error(exc: BaseException) -> dict[str, str]:
    """An exception as ``{"type", "message" (its first line, at most 300 characters), "where"}``."""
    lines = str(exc).strip().splitlines()
    message = lines[0] if lines else ""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f"{Path(frames[-1].filename).name}:{frames[-1].lineno} in {frames[-1].name}" if frames else ""
    return {"type": type(exc).__name__, "message": message[:MAX_MESSAGE], "where": where}


def _executed(spec: ExecutorSpec, units: Sequence[Unit]) -> Iterator[tuple[Unit, dict[str, Any]]]:
    """(unit, :func:`run_unit`'s outcome) as each completes, on the executor of ``spec`` (for
    ``ray``, :func:`start_ray` has run)."""
    if not units:
        return
    if spec.kind == "ray":
        yield from _on_ray(units)
    elif spec.jobs == 1:
        for unit in units:
            yield unit, run_unit(unit.call)
    else:
        yield from _on_processes(spec.jobs, units)


def _on_processes(jobs: int, units: Sequence[Unit]) -> Iterator[tuple[Unit, dict[str, Any]]]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # Spawned, not forked: a worker must not share the results file's descriptor (and its lock,
    # which a worker outliving a killed run would keep) nor this process's threads.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(units)), mp_context=context) as pool:
        futures = {pool.submit(run_unit, u.call): u for u in units}
        try:
            for future in as_completed(futures):
                try:
                    outcome = future.result()
                except Exception as exc:  # the worker died (BrokenProcessPool), or the unit did not pickle
                    outcome = {"error": describe_error(exc), "wall_s": None}
                yield futures[future], outcome
        finally:
            for future in futures:  # a KeyboardInterrupt or a closed generator: start nothing new
                future.cancel()


def start_ray(spec: ExecutorSpec) -> bool:
    """Connect to the Ray of ``spec`` (or start a local one); True if this call started it (and
    :func:`stop_ray` should stop it). A Ray already initialised in this process is used as it is.

    Raises:
        SeamError: Ray is not installed, nothing listens at the address, or ``ray.init`` fails
            (no cluster for ``auto``, authentication refused, ...).
    """
    try:
        import ray
    except ImportError:
        raise SeamError(
            "--executor ray needs Ray, which comes with the 'cluster' extra: pip install 'hil[cluster]'"
        ) from None
    if ray.is_initialized():
        return False
    if spec.address is not None:
        _check_reachable(spec.address)
    try:
        if spec.address is None:
            # A new local instance (never one someone else started on this machine), advertised
            # on loopback: a local run's traffic stays on this host.
            ray.init(
                address="local",
                _node_ip_address="127.0.0.1",
                num_cpus=spec.jobs,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
                object_store_memory=RAY_OBJECT_STORE_BYTES,
            )
        else:
            ray.init(address=spec.address, log_to_driver=False, logging_level=logging.WARNING)
    except Exception as exc:  # ConnectionError, AuthenticationError, RuntimeError: all one line
        where = f"at {spec.address}" if spec.address else "locally"
        reason = describe_error(exc)["message"]
        raise SeamError(f"--executor: cannot start Ray {where}: {reason}") from exc
    return True


def stop_ray() -> None:
    """Disconnect from (and, for a local instance, stop) the Ray this process started."""
    import ray

    ray.shutdown()


def _on_ray(units: Sequence[Unit]) -> Iterator[tuple[Unit, dict[str, Any]]]:
    import ray

    remote = ray.remote(num_cpus=1, max_retries=0)(run_unit)
    pending = {remote.remote(u.call): u for u in units}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                unit = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as exc:  # the worker or its node died
                    outcome = {"error": describe_error(exc), "wall_s": None}
                yield unit, outcome
    finally:
        for ref in pending:  # interrupted: the cluster need not finish what nobody will read
            ray.cancel(ref, force=True)


def _check_reachable(address: str) -> None:
    """Fail in one line, within :data:`CONNECT_TIMEOUT_S`, if nothing listens at ``HOST:PORT``
    (Ray itself retries for a long time); ``auto`` and ``ray://`` are left to Ray.

    Raises:
        SeamError: when the port refuses or does not answer.
    """
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except (OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise SeamError(f"--executor: no Ray cluster at {address}: {reason}") from None


# --- progress ----------------------------------------------------------------------------------


class SeedProgress:
    """Seeds done out of all, with the median of ``metric`` so far, on stderr.

    On a terminal a ``rich`` bar with each finished seed's line above it; otherwise (a log, a pipe)
    one plain line per seed. ``quiet``: nothing.
    """

    def __init__(
        self,
        experiment: str,
        total: int,
        metric_name: str,
        quiet: bool,
        stream: IO[str] | None = None,
    ) -> None:
        self.experiment = experiment
        self.total = total
        self.metric_name = metric_name
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.values: list[float] = []
        self.done = 0
        self._bar: Any = None
        self._task: Any = None
        if not quiet and self.stream.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn(f"{experiment} seeds"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[median]}"),
                TimeElapsedColumn(),
                console=Console(file=self.stream),
            )
            self._task = self._bar.add_task("", total=total, median="")
            self._bar.start()

    def median(self) -> str:
        if not self.values:
            return ""
        m = statistics.median(self.values)
        return f"median {self.metric_name} {m:g}" if math.isfinite(m) else f"median {self.metric_name} n/a"

    def advance(self, value: float | None, line: str) -> None:
        """One seed finished (or was reused): its metric (None: none) and its line."""
        self.done += 1
        if value is not None:
            self.values.append(value)
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.console.print(line, markup=False, highlight=False)
            self._bar.update(self._task, completed=self.done, median=self.median())
        else:
            med = self.median()
            print(
                f"{line}  [{self.done}/{self.total}{', ' + med if med else ''}]", file=self.stream, flush=True
            )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


# --- the seam ----------------------------------------------------------------------------------


def run_units(
    experiment: str,
    units: Sequence[Unit],
    options: dict[str, Any],
    *,
    executor: ExecutorSpec,
    results: Path,
    resume: bool,
    quiet: bool,
    metric: Callable[[dict[str, Any]], float | None] = lambda r: None,
    metric_name: str = "",
    describe: Callable[[str, dict[str, Any]], str] = lambda key, r: "done",
    say: Callable[[str], None] | None = None,
) -> Finished:
    """Run the ``units`` not yet in ``results`` on ``executor``; each is appended as it completes.

    Args:
        experiment: the experiment's name (the header's, and the progress line's).
        units: the run's work, in the summary's order (keys unique).
        options: everything besides the seed that the results depend on (config digest included).
        executor: where to run them (:func:`parse_executor`).
        results: the JSON Lines file.
        resume: keep the units already in ``results`` (same experiment and options digest).
        quiet: no progress and no notes.
        metric: a unit result's number for the progress's median (None: it has none).
        metric_name: what that number is ("failures").
        describe: a finished unit's progress line from its key and result.
        say: where notes go (default stderr unless ``quiet``).

    Returns:
        The results and errors of every unit, read back from ``results`` (in unit order).

    Raises:
        SeamError: for an executor that cannot start, or a ``results`` file of another run.
        OSError: when ``results`` cannot be written.
    """
    if say is None:
        say = (lambda _m: None) if quiet else (lambda m: print(f"{experiment}: {m}", file=sys.stderr))
    keys = [u.key for u in units]
    if len(set(keys)) != len(keys):
        raise ValueError("unit keys must be unique")
    header = {
        "format": RESULTS_FORMAT,
        "version": RESULTS_VERSION,
        "experiment": experiment,
        "digest": options_digest(options),
        "options": options,
    }
    # The executor first: an unreachable cluster leaves no results file behind.
    started_ray = start_ray(executor) if executor.kind == "ray" else False
    try:
        log = ResultsLog(results, header, resume, say)
    except BaseException:
        if started_ray:
            stop_ray()
        raise
    finished = Finished()
    progress = SeedProgress(experiment, len(units), metric_name, quiet)
    try:
        todo = [u for u in units if u.key not in log.done]
        for u in units:
            if u.key in log.done:
                finished.reused.append(u.key)
                r = log.done[u.key]["result"]
                progress.advance(metric(r), f"  seed {u.key}: {describe(u.key, r)} (from {results.name})")
        if finished.reused:
            say(f"resuming: {len(finished.reused)} of {len(units)} in {results}, {len(todo)} to run")
        for unit, outcome in _executed(executor, todo):
            record: dict[str, Any] = {"unit": unit.key, "seed": unit.seed, "wall_s": outcome["wall_s"]}
            if "error" in outcome:
                record["error"] = err = outcome["error"]
            else:
                record["result"] = json.loads(outcome["json"])
            log.append(record)  # on disk before anything says it is done
            finished.ran.append(unit.key)
            if "error" in record:
                progress.advance(None, f"  seed {unit.key}: ERROR {err['type']}: {err['message']}")
            else:
                result = record["result"]
                progress.advance(metric(result), f"  seed {unit.key}: {describe(unit.key, result)}")
    finally:
        progress.close()
        log.close()
        if started_ray:
            stop_ray()
    # The summary comes from the file, whatever ran now or before.
    records = read_results(results).records
    for key in keys:
        rec = records.get(key)
        if rec is not None and "result" in rec:
            finished.results[key] = rec["result"]
        elif rec is not None and "error" in rec:
            finished.errors[key] = rec["error"]
        else:  # cannot happen unless the file was changed under us
            finished.errors[key] = {"type": "Missing", "message": f"no record in {results}", "where": ""}
    return finished


def seam_from_args(
    args: argparse.Namespace, experiment: str, summary: Path | None, default_jobs: int
) -> tuple[ExecutorSpec, Path]:
    """The executor and the results file an experiment's parsed arguments ask for.

    Raises:
        SeamError: for a bad ``--executor``.
    """
    spec = parse_executor(getattr(args, "executor", None), default_jobs)
    path = getattr(args, "results", None) or default_results(summary, experiment)
    return spec, path


@contextlib.contextmanager
def one_line_errors(experiment: str) -> Iterator[None]:
    """For a stand-alone ``python -m`` entry point: a :class:`SeamError` as one line and exit 2.

    Raises:
        SystemExit: with code 2 on a :class:`SeamError`.
    """
    try:
        yield
    except SeamError as exc:
        print(f"{experiment}: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
