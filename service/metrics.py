"""Prometheus metrics of one service process (its own registry, so apps don't collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from gmmbo.service.ask_phases import AskTiming
from gmmbo.service.storage import StorageTotals

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class ServiceMetrics:
    """Request and ask latency, GP fit time, studies and trials."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.request_seconds = Histogram(
            "gmmbo_request_seconds",
            "HTTP request latency by route",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.ask_seconds = Histogram(
            "gmmbo_ask_seconds",
            "Latency of asks that created trials, by where they came from",
            ["source"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.ask_phase_seconds = Histogram(
            "gmmbo_ask_phase_seconds",
            "Where the time of an ask a computation answered went, by phase: waiting behind "
            "other computations (queue), reads, waiting for a preparation in flight, getting "
            "the GP (model), the acquisition search (suggest), inserts, other; an ask's "
            "phases sum to its latency",
            ["phase"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.ask_models = Counter(
            "gmmbo_ask_models",
            "GP asks by how their computation got the GP: cached, carried (the last fit's "
            "hyperparameters), awaited (another thread's fit), fitted (its own fit)",
            ["way"],
            registry=self.registry,
        )
        self.fit_seconds = Histogram(
            "gmmbo_gp_fit_seconds",
            "Marginal-likelihood fit time of a study's GP",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.suggestions = Counter(
            "gmmbo_suggestions",
            "Suggestion computations, by source: the asks that waited while a study computed "
            "are served by its next one",
            ["source"],
            registry=self.registry,
        )
        self.suggested_asks = Counter(
            "gmmbo_suggested_asks",
            "Asks answered by those computations, by source",
            ["source"],
            registry=self.registry,
        )
        self.studies = Gauge("gmmbo_studies", "Studies in the database", registry=self.registry)
        self.cached_studies = Gauge(
            "gmmbo_gp_cached_studies",
            "Studies whose GP this process keeps in memory (bounded by GMMBO_GP_CACHE_SIZE)",
            registry=self.registry,
        )
        self.trials = Gauge(
            "gmmbo_trials", "Trials in the database by status", ["status"], registry=self.registry
        )

    def count_suggestion(self, source: str, trials: int, asks: int) -> None:
        """One suggestion of ``trials`` trials computed for ``asks`` asks."""
        self.suggestions.labels(source).inc()
        self.suggested_asks.labels(source).inc(asks)

    def observe_ask(self, timing: AskTiming) -> None:
        """One answered ask's phases (and, for a GP ask, how its GP was got)."""
        for phase, seconds in timing.phases.items():
            self.ask_phase_seconds.labels(phase).observe(seconds)
        if timing.model_way is not None:
            self.ask_models.labels(timing.model_way).inc()

    def set_totals(self, totals: StorageTotals) -> None:
        """The studies and trials gauges from the storage's aggregate counts."""
        self.studies.set(totals.studies)
        for status, count in totals.trials.items():
            self.trials.labels(status).set(count)
