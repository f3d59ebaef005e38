"""Prometheus metrics of one app instance (its own registry, so several apps can coexist)."""

from __future__ import annotations

from collections.abc import Iterator

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from services.api.models import STUDY_STATUSES
from services.api.store import Store


class _StoreCollector(Collector):
    """Database-derived gauges, read at scrape time."""

    def __init__(self, store: Store) -> None:
        self.store = store

    def collect(self) -> Iterator[Metric]:
        counts = self.store.counts_by_status()
        studies = GaugeMetricFamily("ctx_studies", "Studies by status", labels=["status"])
        for status in STUDY_STATUSES:
            studies.add_metric([status], counts.get(status, 0))
        yield studies
        totals = self.store.totals()
        yield GaugeMetricFamily("ctx_evaluations_done", "Evaluations finished (done or failed)",
                                value=totals["evaluations"])
        yield GaugeMetricFamily("ctx_runs_done", "Simulation runs stored", value=totals["runs"])
        yield GaugeMetricFamily("ctx_batches_waiting", "Batches pending or dispatched",
                                value=totals["batches_waiting"])


class ServiceMetrics:
    """Histograms fed by the orchestrator and the /policy path, plus the store's gauges."""

    def __init__(self, store: Store) -> None:
        self.registry = CollectorRegistry()
        self.batch_seconds = Histogram(
            "ctx_batch_duration_seconds", "Duration of one batch of runs",
            buckets=(0.01, 0.05, 0.1, 0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600),
            registry=self.registry)
        self.policy_seconds = Histogram(
            "ctx_policy_request_seconds", "Time to answer one /policy request (server side)",
            buckets=(0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.05, 0.1, 1),
            registry=self.registry)
        self.registry.register(_StoreCollector(store))

    def render(self) -> tuple[bytes, str]:
        """The exposition text and its content type."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
