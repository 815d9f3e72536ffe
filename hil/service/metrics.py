"""The daemon's Prometheus metrics: one collector that reads the session at each scrape.

Nothing is copied per tick: a scrape reads the loop's fixed-memory histograms and the session's
counters (plain reads from the HTTP thread). Names and values follow Prometheus' conventions: base
units (seconds), ``_total`` on counters, a ``hil_build_info`` gauge of value 1 whose labels say
what runs, and a ``rig`` label (the config's ``[rig] id``) on every series, so that one Prometheus
scraping a fleet tells the rigs apart without relabelling.

* ``hil_build_info{version,python,rig_kind}`` (gauge): 1; hil's and Python's versions, the rig's kind;
* ``hil_loop_lateness_seconds`` (histogram): how late each tick started after its deadline, s;
* ``hil_loop_compute_seconds`` (histogram): each tick's compute time (the whole tick function), s;
* ``hil_loop_overruns_total``: loop slots missed;
* ``hil_ticks_total``, ``hil_failures_total``: learning ticks and failures (across restarts);
* ``hil_safety_trips_total{kind}``: safety trips by kind;
* ``hil_frames_rejected_total``: frames the backend rejected (bad CRC, repeated counter);
* ``hil_mode{mode}`` (gauge): 1 for the current control mode, 0 for the others;
* ``hil_learning`` (gauge): 1 while learning is on;
* ``hil_model_nis{channel}`` (gauge): the drift watch's NIS mean of each measured channel over its
  window (1 for a model that fits), ``hil_model_innovation_bias{channel}`` (gauge): the mean
  innovation over the window, in the channel's unit (its name's suffix), and ``hil_model_drift``
  (gauge): 1 while any channel's model does not fit. Absent for a filter without a model; a channel
  without samples in its window has no NIS and no bias sample.

Before this layout the two histograms were ``hil_loop_lateness_us`` and ``hil_loop_compute_us``
(microseconds) and no series carried a ``rig`` label.
"""

from __future__ import annotations

import platform
from collections.abc import Iterator, Mapping
from importlib import metadata
from typing import Any

from prometheus_client.metrics_core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector, CollectorRegistry
from prometheus_client.utils import floatToGoString

from hil.core.session import CONTROL_MODES, Session

LATENCY_EDGES_US: tuple[int, ...] = (50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000)
"""Histogram bucket edges for loop lateness and compute time, us (exposed in seconds: 5e-05 .. 0.05).
Integers, so that each edge falls exactly on a bucket boundary of :class:`hil.core.stats.Histogram`."""

OPENAPI_DESCRIPTION = (
    "Text exposition format, or OpenMetrics when the Accept header asks for it. Read from the session at "
    "each scrape; every series carries the label rig (the config's rig id): hil_build_info{version,python,"
    "rig_kind} (1), hil_loop_lateness_seconds and hil_loop_compute_seconds histograms, "
    "hil_loop_overruns_total, hil_ticks_total, hil_failures_total, hil_safety_trips_total{kind}, "
    "hil_frames_rejected_total, hil_mode{mode} (1 for the current mode), hil_learning, and for a filter "
    "with a model hil_model_nis{channel}, hil_model_innovation_bias{channel} (the channel's unit) and "
    "hil_model_drift (1 while the model does not fit). Durations in seconds."
)
"""What the OpenAPI document says of ``GET /metrics``."""


def snapshot(counter: Mapping[str, int]) -> dict[str, int]:
    """A copy of a dict the loop thread may be adding a key to right now.

    Copying races with an insertion ("dictionary changed size during iteration"); insertions are
    rare (a trip kind seen for the first time), so a retry succeeds.
    """
    for _ in range(10):
        try:
            return {str(k): int(v) for k, v in dict(counter).items()}
        except RuntimeError:
            continue
    return {}


def frames_rejected(session: Session) -> int:
    """Frames the backend rejected (the sum of its ``rejected_*`` counters; 0 without stats)."""
    backend = session.rig.backend
    stats = backend.stats() if hasattr(backend, "stats") else {}
    return sum(v for k, v in stats.items() if k.startswith("rejected_") and isinstance(v, int))


def hil_version() -> str:
    """The installed distribution's version (``0+unknown`` in a source tree that was never installed)."""
    try:
        return metadata.version("hil")
    except metadata.PackageNotFoundError:
        return "0+unknown"


class SessionCollector(Collector):
    """Prometheus collector that reads ``session`` at each scrape (see the module docstring).

    Args:
        session: the running session; its config's rig id and kind label the series.
    """

    def __init__(self, session: Session) -> None:
        self.session = session
        rig = session.rig.config.rig
        self.rig_id = rig.id
        self._build = (hil_version(), platform.python_version(), rig.kind)

    def describe(self) -> Iterator[Metric]:
        # Names only, so the registry can check for clashes without reading the session.
        yield GaugeMetricFamily("hil_build_info", "")
        yield HistogramMetricFamily("hil_loop_lateness_seconds", "")
        yield HistogramMetricFamily("hil_loop_compute_seconds", "")
        for name in (
            "hil_loop_overruns",
            "hil_ticks",
            "hil_failures",
            "hil_safety_trips",
            "hil_frames_rejected",
        ):
            yield CounterMetricFamily(name, "")
        yield GaugeMetricFamily("hil_mode", "")
        yield GaugeMetricFamily("hil_learning", "")
        if self.session.rig.drift is not None:
            for name in ("hil_model_nis", "hil_model_innovation_bias", "hil_model_drift"):
                yield GaugeMetricFamily(name, "")

    def collect(self) -> Iterator[Metric]:
        s = self.session
        rig = [self.rig_id]
        stats = s.loop.stats
        info = GaugeMetricFamily(
            "hil_build_info",
            "hil's version, Python's and the rig's kind",
            labels=["rig", "version", "python", "rig_kind"],
        )
        info.add_metric([*rig, *self._build], 1.0)
        yield info
        for name, hist, doc in (
            ("hil_loop_lateness_seconds", stats.lateness, "Tick start after its deadline, seconds"),
            ("hil_loop_compute_seconds", stats.compute, "Tick compute time, seconds"),
        ):
            cumulative, count, total_us = hist.cumulative(LATENCY_EDGES_US)
            buckets: list[tuple[str, float]] = [
                (floatToGoString(edge / 1e6), n) for edge, n in zip(LATENCY_EDGES_US, cumulative, strict=True)
            ]
            buckets.append(("+Inf", count))
            family = HistogramMetricFamily(name, doc, labels=["rig"])
            family.add_metric(rig, buckets, sum_value=total_us / 1e6)
            yield family
        for name, doc, value in (
            ("hil_loop_overruns", "Missed loop slots", stats.overruns),
            ("hil_ticks", "Learning ticks (across restarts)", s.progress.ticks),
            ("hil_failures", "Failures (across restarts)", s.progress.failures),
            ("hil_frames_rejected", "Frames the backend rejected", frames_rejected(s)),
        ):
            counter = CounterMetricFamily(name, doc, labels=["rig"])
            counter.add_metric(rig, value)
            yield counter
        trips = CounterMetricFamily("hil_safety_trips", "Safety trips by kind", labels=["rig", "kind"])
        for kind, n in sorted(snapshot(s.rig.safety.trips).items()):
            trips.add_metric([*rig, kind], n)
        yield trips
        mode = GaugeMetricFamily("hil_mode", "1 for the current control mode", labels=["rig", "mode"])
        current = s.mode
        for m in (*CONTROL_MODES, *(() if current in CONTROL_MODES else (current,))):
            mode.add_metric([*rig, m], 1.0 if m == current else 0.0)
        yield mode
        learning = GaugeMetricFamily("hil_learning", "1 while learning is on", labels=["rig"])
        learning.add_metric(rig, 1.0 if s.learning else 0.0)
        yield learning
        if s.rig.drift is not None:
            yield from model_families(s.rig.drift.stats(), rig)


def model_families(model: Mapping[str, Any], rig: list[str]) -> Iterator[Metric]:
    """The drift watch's gauges from its ``stats()`` (see the module docstring)."""
    nis = GaugeMetricFamily(
        "hil_model_nis", "NIS mean of the filter's innovations over the drift window (1: the model fits)",
        labels=["rig", "channel"],
    )  # fmt: skip
    bias = GaugeMetricFamily(
        "hil_model_innovation_bias", "Mean innovation over the drift window, in the channel's unit",
        labels=["rig", "channel"],
    )  # fmt: skip
    for channel, ch in model["channels"].items():
        if ch["nis_mean"] is not None:
            nis.add_metric([*rig, channel], ch["nis_mean"])
            bias.add_metric([*rig, channel], ch["bias"])
    yield nis
    yield bias
    drift = GaugeMetricFamily("hil_model_drift", "1 while the filter's model does not fit", labels=["rig"])
    drift.add_metric(rig, 1.0 if model["drift"] else 0.0)
    yield drift


def registry_for(session: Session) -> CollectorRegistry:
    """A registry holding only the session's collector (no process or platform collectors)."""
    registry = CollectorRegistry()
    registry.register(SessionCollector(session))
    return registry
