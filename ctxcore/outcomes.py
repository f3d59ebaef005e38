"""Outcomes: the per-run metrics a study models besides (or instead of) its scalar ``value``.

An evaluation's runs are summarized once (:func:`ctxcore.executors.summarize_runs`: mean, min,
max and sd of every metric, in seed order); an outcome is read from that summary, so a study
restored from SQL sees exactly the numbers the uninterrupted one saw. Each outcome is aggregated
(``mean``, ``rate`` of a 0/1 indicator smoothed to ``(k + ½) / (n + 1)``, the ``min`` or
``max`` run, or a normal ``quantile`` ``mean + Φ⁻¹(level)·sd``) and transformed
(``none``, ``log``, ``logit``) before its GP sees it; the variance of the aggregate goes through
the transform to first order (the delta method) for ``surrogate.noise: known``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from statistics import NormalDist

from ctxcore.errors import StudyStateError
from ctxcore.spec import Constraint, OutcomeSpec, StudySpec

#: Aggregates are clipped into ``[TINY, 1 - TINY]`` for ``logit`` and above ``TINY`` for ``log``.
TINY = 1e-9


def transform(kind: str, x: float) -> float:
    """The GP's scale of an aggregate (also applied to a constraint's bound)."""
    if kind == "log":
        return math.log(max(x, TINY))
    if kind == "logit":
        p = min(max(x, TINY), 1.0 - TINY)
        return math.log(p / (1.0 - p))
    return x


def _slope(kind: str, x: float) -> float:
    if kind == "log":
        return 1.0 / max(x, TINY)
    if kind == "logit":
        p = min(max(x, TINY), 1.0 - TINY)
        return 1.0 / (p * (1.0 - p))
    return 1.0


def outcome(summary: Mapping[str, Mapping[str, float]] | None, name: str, spec: OutcomeSpec,
            n_runs: int) -> tuple[float, float | None]:
    """``(transformed aggregate, its variance or None)`` of metric ``name`` over ``n_runs``.

    Raises:
        StudyStateError: the runs did not report the metric.
    """
    agg, var = _aggregate(summary, name, spec, n_runs)
    y = transform(spec.transform, agg)
    return y, None if var is None else var * _slope(spec.transform, agg) ** 2


def score(spec: StudySpec, value: float | None,
          summary: Mapping[str, Mapping[str, float]] | None, n_runs: int) -> float | None:
    """What an evaluation scored in the study's own terms, for "best so far": its ``value``
    when the study optimizes ``value``; else its target's aggregate (untransformed) when every
    constraint holds on the evaluation's own aggregates, and ``None`` (not a candidate) when
    one fails, when the evaluation failed or when its runs lack a metric."""
    obj = spec.objective
    if value is None:
        return None
    if obj.target == "value" and not obj.constraints:
        return value
    try:
        for c in obj.parsed_constraints:
            agg = _aggregate(summary, c.metric, obj.outcomes[c.metric], n_runs)[0]
            if not (agg <= c.bound if c.op == "<=" else agg >= c.bound):
                return None
        if obj.target == "value":
            return value
        return _aggregate(summary, obj.target, obj.outcomes[obj.target], n_runs)[0]
    except StudyStateError:
        return None


def _aggregate(summary: Mapping[str, Mapping[str, float]] | None, name: str, spec: OutcomeSpec,
               n_runs: int) -> tuple[float, float | None]:
    """``(aggregate, its variance or None)`` of metric ``name``, untransformed."""
    if summary is None or name not in summary:
        have = sorted(summary or {})
        raise StudyStateError(f"the objective's runs report no metric {name!r} (they report "
                              f"{have}); fix objective.outcomes or the objective")
    stats = summary[name]
    mean = float(stats["mean"])
    if spec.aggregate == "rate":
        k = mean * n_runs
        agg = (k + 0.5) / (n_runs + 1.0)
        var: float | None = agg * (1.0 - agg) / n_runs
    elif spec.aggregate in ("min", "max"):  # the worst or best run; its variance is unknown
        agg, var = float(stats[spec.aggregate]), None
    elif spec.aggregate == "quantile":
        sd = stats.get("sd")
        if sd is None or n_runs < 2:
            raise StudyStateError(f"outcome {name!r}: a quantile needs the sd of at least two "
                                  "runs; raise objective.simulations")
        zq = NormalDist().inv_cdf(float(spec.level))  # type: ignore[arg-type]
        # sd / c4(n) is unbiased for σ (the sample sd is biased low: optimistic in the tail)
        c4 = math.sqrt(2.0 / (n_runs - 1)) * math.exp(
            math.lgamma(n_runs / 2.0) - math.lgamma((n_runs - 1) / 2.0))
        sigma = float(sd) / c4
        agg = mean + zq * sigma
        # normal theory: Var(mean) = σ²/n, Var(sd) ≈ σ²/(2(n − 1)), independent
        var = sigma ** 2 * (1.0 / n_runs + zq * zq / (2.0 * (n_runs - 1)))
    else:
        agg = mean
        sd = stats.get("sd")
        var = None if sd is None or n_runs < 2 else float(sd) ** 2 / n_runs
    return agg, var


def bound(constraint: Constraint, spec: OutcomeSpec) -> float:
    """The constraint's bound on the GP's (transformed) scale."""
    return transform(spec.transform, constraint.bound)
