"""The study spec: one pydantic model for the REST body, the CLI's YAML file and the Python API.

Every field but ``name``, ``objective.name``, ``contexts`` and ``variables`` has a default
(DESIGN.md §4). Validation errors name the offending field, e.g. ``contexts.0.low``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from operator import attrgetter
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    model_validator,
)

from ctxcore.errors import CtxError, SpecError, validation_message
from ctxcore.space import MAX_DIMS, Box, ContextDistribution, Dim

#: Documented upper limits; a spec above them is refused rather than run for days.
MAX_OUTER_ITERATIONS = 500
MAX_INNER_ITERATIONS = 500
MAX_SIMULATIONS = 100_000
MAX_SURROGATE_POINTS = 5_000
MAX_REFIT_EVERY = 100
#: Upper limits of ``parallel``: inner loops run at once, points per inner step.
MAX_PARALLEL_CONTEXTS = 64
MAX_INNER_BATCH = 32
#: pseudo contexts of the served policy (their GP_s has n + this many points: cubic in it)
MAX_PSEUDO_CONTEXTS = 1_000

T = TypeVar("T")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OutcomeSpec(_Model):
    """How one per-run metric is aggregated over an evaluation's runs and modelled.

    ``aggregate: mean`` averages the metric; ``rate`` treats it as a 0/1 indicator and uses
    ``(k + ½) / (n + 1)`` (never exactly 0 or 1, so ``logit`` stays finite); ``min`` and ``max``
    take the worst or best run (e.g. the smallest distance any run came to a collision: a
    continuous margin that a GP models far better than a rate of rare events). The GP models
    the transformed aggregate: ``none``, ``log`` (positive metrics spanning orders of
    magnitude) or ``logit`` (rates).

    ``aggregate: quantile`` with ``level: p`` estimates the metric's ``p``-quantile over
    fresh runs under a normal model, ``mean + Φ⁻¹(p)·sd`` — a chance constraint
    ``quantile ≥ r`` bounds ``P(metric < r)`` by ``p`` (e.g. ``p = 0.001`` for a collision
    rate of 1e-3), where the worst of ``n`` runs only bounds a fresh run's chance of being
    worse by ``1/(n + 1)`` whatever the margin. It can be negative, so its transform is
    ``none``.
    """

    transform: Literal["none", "log", "logit"] = "none"
    aggregate: Literal["mean", "rate", "min", "max", "quantile"] = "mean"
    #: the quantile's level ``p`` with ``aggregate: quantile`` (and only then)
    level: Annotated[float, Field(gt=0.0, lt=1.0)] | None = None

    @model_validator(mode="after")
    def _level_with_quantile(self) -> OutcomeSpec:
        if self.aggregate == "quantile":
            if self.level is None:
                raise ValueError("aggregate 'quantile' needs a level in (0, 1), e.g. "
                                 "level: 0.001 for the 0.1 % quantile")
            if self.transform != "none":
                raise ValueError(f"aggregate 'quantile' takes transform 'none' (a normal "
                                 f"quantile can be negative), not {self.transform!r}")
        elif self.level is not None:
            raise ValueError(f"level is only read with aggregate 'quantile' (aggregate is "
                             f"{self.aggregate!r}); remove it or set aggregate: quantile")
        return self


_CONSTRAINT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=)\s*([-+0-9.eE]+)\s*$")


@dataclass(frozen=True)
class Constraint:
    """``metric <= bound`` or ``metric >= bound`` on an outcome's aggregate."""

    metric: str
    op: str  # "<=" or ">="
    bound: float

    @classmethod
    def parse(cls, text: str) -> Constraint:
        m = _CONSTRAINT.match(text)
        if m is None:
            raise ValueError(f"{text!r} is not of the form 'metric <= number' or "
                             "'metric >= number'")
        try:
            bound = float(m.group(3))
        except ValueError:
            raise ValueError(f"{m.group(3)!r} in {text!r} is not a number") from None
        if not math.isfinite(bound):
            raise ValueError(f"the bound of {text!r} must be finite")
        return cls(m.group(1), m.group(2), bound)


class ObjectiveSpec(_Model):
    """Which objective to evaluate and how many runs make one evaluation ``J(z, θ)``.

    With ``outcomes`` and ``constraints`` the study optimizes the outcome ``target`` subject to
    the constraints, each outcome modelled by its own GP, instead of a penalty folded into one
    scalar ``value`` (the paper's formulation, the default).
    """

    name: Annotated[str, Field(min_length=1, max_length=200)]
    params: dict[str, Any] = Field(default_factory=dict)
    simulations: Annotated[int, Field(ge=1, le=MAX_SIMULATIONS)] = 20
    batch_size: Annotated[int, Field(ge=1, le=MAX_SIMULATIONS)] = 5
    seeds: Literal["common", "independent"] = "common"
    #: how per-run metrics are aggregated and transformed; the target and every constrained
    #: outcome get a GP of their own (``value`` needs no entry)
    outcomes: Annotated[dict[str, OutcomeSpec], Field(max_length=8)] = Field(
        default_factory=dict)
    #: the outcome the study optimizes in ``sense``
    target: Annotated[str, Field(min_length=1, max_length=100)] = "value"
    #: ``"metric <= number"`` or ``"metric >= number"`` on outcomes' aggregates
    constraints: Annotated[list[str], Field(max_length=8)] = Field(default_factory=list)

    @model_validator(mode="after")
    def _outcomes_known(self) -> ObjectiveSpec:
        if self.target != "value" and self.target not in self.outcomes:
            raise ValueError(f"target {self.target!r} is not among outcomes "
                             f"{sorted(self.outcomes)} (or 'value')")
        for name, o in self.outcomes.items():
            if o.aggregate == "quantile" and self.simulations < 2:
                raise ValueError(f"outcomes.{name}: a quantile is estimated from the sd of the "
                                 f"runs; set objective.simulations >= 2 (it is "
                                 f"{self.simulations})")
        for i, text in enumerate(self.constraints):
            try:
                c = Constraint.parse(text)
            except ValueError as exc:
                raise ValueError(f"constraints.{i}: {exc}") from None
            if c.metric not in self.outcomes:
                raise ValueError(f"constraints.{i}: {c.metric!r} is not among outcomes "
                                 f"{sorted(self.outcomes)}; add it to objective.outcomes")
            if c.metric == self.target:
                raise ValueError(f"constraints.{i}: {c.metric!r} is the target")
            if self.outcomes[c.metric].aggregate == "rate":
                # the smoothed rate of n runs lies in [½/(n+1), (n+½)/(n+1)]
                n = self.simulations
                lo, hi = 0.5 / (n + 1), (n + 0.5) / (n + 1)
                if (c.op == ">=" and c.bound > hi) or (c.op == "<=" and c.bound < lo):
                    raise ValueError(
                        f"constraints.{i}: {text!r} cannot hold for any evaluation: the rate "
                        f"of {n} runs, smoothed as (k + 1/2)/(n + 1), lies in [{lo:.4g}, "
                        f"{hi:.4g}]; raise objective.simulations or loosen the bound")
        return self

    @property
    def parsed_constraints(self) -> list[Constraint]:
        return [Constraint.parse(t) for t in self.constraints]

    @model_validator(mode="after")
    def _params_valid(self) -> ObjectiveSpec:
        from ctxcore.objectives.registry import validate_params

        try:
            self.params = validate_params(self.name, self.params)
        except CtxError as exc:
            raise ValueError(str(exc)) from None
        return self


class NormalContexts(_Model):
    """Each context normal with this mean and standard deviation (actual units, one value per
    context), independent, truncated to the context box."""

    type: Literal["normal"]
    mean: list[Annotated[float, Field(allow_inf_nan=False)]]
    std: list[Annotated[float, Field(gt=0, allow_inf_nan=False)]]


def _distribution_tag(v: Any) -> str | None:
    if isinstance(v, str):
        return v
    if isinstance(v, dict):
        return v.get("type")
    return getattr(v, "type", None)


#: ``"uniform"`` or a ``NormalContexts``, told apart by ``type`` so that an error names only
#: the form meant
ContextDistributionSpec = Annotated[
    Annotated[Literal["uniform"], Tag("uniform")] | Annotated[NormalContexts, Tag("normal")],
    Discriminator(_distribution_tag, custom_error_type="context_distribution",
                  custom_error_message="should be 'uniform' or {type: normal, mean: [...], "
                                       "std: [...]}")]


class OuterSpec(_Model):
    """Outer loop (paper Alg. 2): how many contexts, how many of them Sobol, and how to pick."""

    iterations: Annotated[int, Field(ge=1, le=MAX_OUTER_ITERATIONS)] = 30
    initial: Annotated[int, Field(ge=1, le=MAX_OUTER_ITERATIONS)] = 5
    #: ``ipv``: the context whose solution most reduces GP_s's variance integrated over
    #: ``context_distribution`` (needs ``solution_model.outputs: independent`` when d_z > 1).
    #: ``regret``: value-aware, the context where the surrogate's optimistic best
    #: ``max_z μ_o + 2σ_o`` most exceeds ``μ_o`` at the current policy's z (see the driver)
    sampling: Literal["logdet", "trace", "ipv", "regret", "random", "grid"] = "logdet"
    #: where contexts occur when the policy runs (``ctxcore.space.ContextDistribution``):
    #: ``uniform`` over the box, or ``{type: normal, mean: [...], std: [...]}``; ``ipv``
    #: integrates over it, ``random`` draws from it, ``regret`` takes its candidates from it
    context_distribution: ContextDistributionSpec = "uniform"

    @model_validator(mode="after")
    def _initial_le_iterations(self) -> OuterSpec:
        if self.initial > self.iterations:
            raise ValueError(f"initial ({self.initial}) must be <= iterations ({self.iterations})")
        return self


class InnerSpec(_Model):
    """Inner loop (paper Alg. 1): UCB steps per context, Sobol points for the first context."""

    iterations: Annotated[int, Field(ge=1, le=MAX_INNER_ITERATIONS)] = 30
    initial: Annotated[int, Field(ge=1, le=MAX_INNER_ITERATIONS)] = 5
    #: ``ucb``: ``μ + β^½ σ`` (paper eq. 6); ``qlognei``: BoTorch's log noisy expected
    #: improvement over every evaluated z, placed at the current context.
    acquisition: Literal["ucb", "qlognei"] = "ucb"
    beta: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)] = 100.0
    beta_decay: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 1.0
    #: ``decay``: ``β · beta_decay^k`` (constant with the default decay 1); ``cgp_ucb``: the
    #: schedule of Krause & Ong 2011, ``β_t = 2 log(t^(d/2+2) π² / (3 δ))``, ``t`` the number of
    #: evaluations so far, ``d = d_z + d_θ``, ``δ = beta_delta`` (``beta`` is then unused).
    beta_schedule: Literal["decay", "cgp_ucb"] = "decay"
    beta_delta: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = 0.1
    #: what ``z*`` is at the end of an inner loop: ``posterior_mean`` ``argmax_z μ_o`` (the
    #: paper's; a point never evaluated), ``best_observed`` (the reference code's; the winner's
    #: curse under noise), ``best_evaluated_mean`` (the evaluated z of this context with the best
    #: posterior mean, Ax's rule under noise).
    returns: Literal["posterior_mean", "best_observed", "best_evaluated_mean"] = "posterior_mean"
    #: with constraints, z* is a point feasible with probability >= 1 - delta
    delta: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = 0.05
    #: after the acquisition steps of a context, re-evaluate its ``confirm`` most promising
    #: evaluated points (best posterior mean first) on fresh seeds before z* is chosen; counted
    #: in the budget and stored as evaluations of kind ``confirm``
    confirm: Annotated[int, Field(ge=0, le=20)] = 0
    #: with ``best_evaluated_mean``: the feasible candidates within ``tolerance`` of the best
    #: posterior mean count as tied (on the surrogate's scale: with a ``log`` target a
    #: relative tolerance, 0.05 is about 5 %); 0 (the default) keeps the best alone
    tolerance: Annotated[float, Field(ge=0, le=1e6, allow_inf_nan=False)] = 0.0
    #: which tied candidate is z*: ``nearest_policy`` the one nearest (in the unit cube) to the
    #: current policy's z at this context (keeps z* from jumping between near-equal branches);
    #: ``most_feasible`` the one most probably feasible (needs constraints)
    tie_break: Literal["nearest_policy", "most_feasible"] = "nearest_policy"


class SurrogateSpec(_Model):
    """The shared surrogate ``GP_o(z, θ)``: kernel, data cap, and replacement rule."""

    kernel: Literal["matern32", "matern52", "rbf"] = "matern32"
    max_points: Annotated[int, Field(ge=10, le=MAX_SURROGATE_POINTS)] = 600
    replacement: Literal["fifo", "density"] = "fifo"
    #: ``bilog`` models ``sign(y)·log(1+|y|)`` instead of ``y`` (monotone: same argmax).
    warp: Literal["none", "bilog"] = "none"
    #: ``learned``: one Gaussian noise variance fitted with the kernel; ``known``: each
    #: evaluation's own variance of the mean, ``sd²/simulations`` over its runs, given to the GP
    #: as fixed heteroscedastic noise (needs ``objective.simulations >= 2``).
    noise: Literal["learned", "known"] = "learned"
    #: refit the hyperparameters (warm-started) at every ``refit_every``-th inner step of a
    #: context and at its last step; between refits each new value is conditioned on with the
    #: last fitted hyperparameters (the exact posterior, no marginal-likelihood fit). ``1``
    #: refits after every value, as the paper does. Applies to the outcomes' GPs too. With
    #: ``parallel.mode: asynchronous``: once per ``P·q·refit_every`` values told, a context's
    #: last value no exception (and at the first value).
    refit_every: Annotated[int, Field(ge=1, le=MAX_REFIT_EVERY)] = 1
    #: ``1``: each refit is fitted on the data as they were one step earlier (one request;
    #: with ``parallel`` batches one batch) and runs on a background thread while that step's
    #: evaluations run, so the fit leaves the study's serial part; every value is still
    #: conditioned on at once (the exact posterior under the hyperparameters fitted last). The
    #: first fit is made at once. ``0`` (the default, the paper's): each refit on all values
    #: told, before the next request is chosen. Not with ``parallel.mode: asynchronous``.
    refit_lag: Annotated[int, Field(ge=0, le=1)] = 0


class SolutionModelSpec(_Model):
    """The solution model ``GP_s(θ) → z*``; ``dkl`` trains an MLP feature map with Adam."""

    kernel: Literal["matern32", "rbf", "dkl"] = "matern32"
    #: several variables: ``icm`` (paper eq. 2, one data kernel shared by every output),
    #: ``independent`` (one GP per output, each with its own lengthscales; not with ``dkl``)
    #: or ``lmc`` (linear model of coregionalization: ``Σ_c B_c ⊗ K_c``, one component per
    #: output, each with its own lengthscales; correlated outputs; not with ``dkl``)
    outputs: Literal["icm", "independent", "lmc"] = "icm"
    #: ``learned``: one noise variance per output, fitted; ``argmax_spread``: each solution's
    #: own noise, the spread of ``argmax_z`` over posterior draws of GP_o at its context, so
    #: that a context where z* is not identifiable does not drag the policy (with constraints:
    #: the spread of the feasible optimum; needs independent outputs or one variable)
    noise: Literal["learned", "argmax_spread"] = "learned"
    #: the served policy's GP_s is conditioned, with GP_s's own fitted hyperparameters, on the
    #: studied contexts' z* and on this many more contexts (quasi-random points of
    #: ``outer.context_distribution``, fixed per study), each with the surrogate's own
    #: recommendation there by the rule of ``inner.returns``:
    #: ``argmax_z μ_o(z, θ)``, or the evaluated z (of any context) with the best posterior
    #: mean at θ, feasible with probability >= 1 - ``inner.delta``. So between the studied
    #: contexts the policy follows GP_o's optimum instead of interpolating z* (which averages
    #: two branches where z* jumps). The outer loop still chooses contexts with GP_s on the
    #: studied contexts alone: the study asks the same points; only the policy changes.
    #: 0 (the default): the paper's GP_s on the studied contexts
    pseudo_contexts: Annotated[int, Field(ge=0, le=MAX_PSEUDO_CONTEXTS)] = 0
    #: with constraints, the pseudo contexts' z is feasible with probability >= 1 - this
    #: (``None``: ``inner.delta``). A policy-only setting like ``pseudo_contexts``: far from
    #: the studied contexts the constraint GPs are uncertain, so the same delta picks more
    #: conservative designs there than at the studied contexts
    pseudo_delta: Annotated[float | None, Field(gt=0, lt=1, allow_inf_nan=False)] = None
    dkl_steps: Annotated[int, Field(ge=1, le=20_000)] = 300
    dkl_lr: Annotated[float, Field(gt=0, le=1.0)] = 0.01


class ParallelSpec(_Model):
    """How many evaluations a study asks at once (synchronous batches, or ``mode:
    asynchronous``: always that many in flight; see the driver).

    ``contexts``: inner loops run concurrently, each new context chosen jointly with the
    running ones (their solutions fantasized at the solution model's mean: kriging believer);
    ``inner_batch``: points per inner step of each context (UCB on the GP conditioned on the
    batch's pending points at their posterior mean, GP-BUCB; ``qlognei`` with BoTorch's
    ``X_pending``). A batch holds up to ``contexts × inner_batch`` requests, fixed before any of
    it is told, so the points asked do not depend on the workers or their timing. The default
    (1, 1) is the sequential study, exactly.
    """

    contexts: Annotated[int, Field(ge=1, le=MAX_PARALLEL_CONTEXTS)] = 1
    inner_batch: Annotated[int, Field(ge=1, le=MAX_INNER_BATCH)] = 1
    #: ``synchronous``: the batches above, the same points whatever the timing;
    #: ``asynchronous``: up to ``contexts × inner_batch`` requests always in flight, a new one
    #: asked (and each value applied; the hyperparameters refitted once per
    #: ``contexts × inner_batch`` values, as batches would) the moment any evaluation ends, so
    #: no worker waits for a batch's slowest evaluation; the points then depend on the order
    #: in which evaluations end (the same order gives the same study).
    mode: Literal["synchronous", "asynchronous"] = "synchronous"

    @property
    def batched(self) -> bool:
        return self.contexts > 1 or self.inner_batch > 1

    @property
    def asynchronous(self) -> bool:
        return self.mode == "asynchronous"


class StudySpec(_Model):
    """A whole study (DESIGN.md §4).

    Example:
        >>> spec = StudySpec.model_validate({
        ...     "name": "demo", "objective": {"name": "synthetic.quadratic1d"},
        ...     "contexts": [{"name": "t", "low": 0, "high": 2}],
        ...     "variables": [{"name": "z", "low": -1, "high": 2}]})
        >>> spec.outer.sampling
        'logdet'
    """

    name: Annotated[str, Field(min_length=1, max_length=200)]
    objective: ObjectiveSpec
    sense: Literal["minimize", "maximize"] = "minimize"
    contexts: Annotated[list[Dim], Field(min_length=1, max_length=MAX_DIMS)]
    variables: Annotated[list[Dim], Field(min_length=1, max_length=MAX_DIMS)]
    outer: OuterSpec = Field(default_factory=OuterSpec)
    inner: InnerSpec = Field(default_factory=InnerSpec)
    surrogate: SurrogateSpec = Field(default_factory=SurrogateSpec)
    solution_model: SolutionModelSpec = Field(default_factory=SolutionModelSpec)
    parallel: ParallelSpec = Field(default_factory=ParallelSpec)
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0

    @model_validator(mode="after")
    def _unique_names(self) -> StudySpec:
        names = [d.name for d in self.contexts] + [d.name for d in self.variables]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate dimension names across contexts and variables: {dup}")
        return self

    @model_validator(mode="after")
    def _compatible_options(self) -> StudySpec:
        sm = self.solution_model
        if sm.outputs in ("independent", "lmc") and sm.kernel == "dkl":
            raise ValueError(f"solution_model.outputs {sm.outputs!r} does not go with kernel "
                             "'dkl' (a deep kernel is shared by every output): use outputs "
                             "'icm' or kernel 'matern32'/'rbf'")
        if sm.noise == "argmax_spread" and (sm.kernel == "dkl" or (
                len(self.variables) > 1 and sm.outputs in ("icm", "lmc"))):
            raise ValueError("solution_model.noise 'argmax_spread' needs solution_model.outputs "
                             "'independent' (or one variable) and a matern32/rbf kernel")
        if sm.pseudo_contexts and sm.noise == "argmax_spread":
            raise ValueError("solution_model.pseudo_contexts does not go with noise "
                             "'argmax_spread' (the pseudo contexts' z has no spread): use "
                             "noise 'learned' or pseudo_contexts 0")
        if sm.pseudo_delta is not None and not (sm.pseudo_contexts and self.objective.constraints):
            raise ValueError("solution_model.pseudo_delta is the feasibility level of the "
                             "pseudo contexts' z: it needs solution_model.pseudo_contexts > 0 "
                             "and objective.constraints; remove it or set both")
        if sm.pseudo_contexts and self.inner.returns == "best_observed":
            raise ValueError("solution_model.pseudo_contexts needs inner.returns "
                             "'posterior_mean' or 'best_evaluated_mean' (a context never "
                             "evaluated has no best observed z)")
        if (self.outer.sampling == "ipv" and len(self.variables) > 1
                and sm.outputs in ("icm", "lmc")):
            raise ValueError("outer.sampling 'ipv' with several variables needs "
                             "solution_model.outputs 'independent' (its exact update of the "
                             "integrated variance holds for uncorrelated outputs, not for the "
                             "ICM or LMC)")
        if self.objective.constraints and (self.inner.acquisition != "qlognei" or
                                           self.inner.returns != "best_evaluated_mean"):
            raise ValueError("objective.constraints need inner.acquisition 'qlognei' (UCB "
                             "cannot weigh feasibility) and inner.returns "
                             "'best_evaluated_mean' (z* feasible with probability >= 1 - "
                             "inner.delta)")
        if self.inner.tolerance > 0 and self.inner.returns != "best_evaluated_mean":
            raise ValueError("inner.tolerance ties evaluated candidates: it needs "
                             "inner.returns 'best_evaluated_mean'")
        if self.inner.tie_break == "most_feasible" and not self.objective.constraints:
            raise ValueError("inner.tie_break 'most_feasible' needs objective.constraints "
                             "(without them every candidate is feasible)")
        if self.objective.constraints and self.surrogate.replacement != "fifo":
            raise ValueError("objective.constraints need surrogate.replacement 'fifo' (every "
                             "outcome's GP keeps the same points)")
        par = self.parallel
        if par.contexts > self.outer.iterations:
            raise ValueError(f"parallel.contexts ({par.contexts}) must be <= outer.iterations "
                             f"({self.outer.iterations}): one running inner loop per context")
        if par.inner_batch > self.inner.iterations:
            raise ValueError(f"parallel.inner_batch ({par.inner_batch}) must be <= "
                             f"inner.iterations ({self.inner.iterations})")
        if par.asynchronous and not par.batched:
            raise ValueError("parallel.mode 'asynchronous' needs parallel.contexts or "
                             "parallel.inner_batch above 1 (with one request in flight a study "
                             "is sequential)")
        if par.asynchronous and self.surrogate.refit_lag:
            raise ValueError("surrogate.refit_lag 1 does not go with parallel.mode "
                             "'asynchronous' (it refits on its own cadence as values arrive): "
                             "use refit_lag 0 or the synchronous batches")
        if par.contexts > 1 and self.outer.sampling == "regret":
            raise ValueError("parallel.contexts > 1 does not go with outer.sampling 'regret' "
                             "(it ranks contexts by the current policy, not known for running "
                             "contexts): use logdet, trace, ipv, random or grid")
        obj = self.objective
        if self.surrogate.noise == "known" and obj.target != "value" and \
                obj.outcomes[obj.target].aggregate in ("min", "max"):
            raise ValueError("surrogate.noise 'known' needs the target's aggregate to be 'mean', "
                             "'rate' or 'quantile' (the variance of a min or max over runs is "
                             "not known)")
        if self.surrogate.noise == "known" and self.objective.simulations < 2:
            raise ValueError("surrogate.noise 'known' estimates each evaluation's noise from "
                             "its runs: it needs objective.simulations >= 2 (or use 'learned')")
        dist = self.outer.context_distribution
        if not isinstance(dist, str):
            names = [c.name for c in self.contexts]
            for field in ("mean", "std"):
                if len(getattr(dist, field)) != len(names):
                    raise ValueError(
                        f"outer.context_distribution.{field} has {len(getattr(dist, field))} "
                        f"values, expected one per context ({', '.join(names)})")
            for c, m in zip(self.contexts, dist.mean, strict=True):
                if not c.low <= m <= c.high:
                    raise ValueError(f"outer.context_distribution.mean of {c.name!r} is {m:g}, "
                                     f"outside its range [{c.low:g}, {c.high:g}]")
        return self

    @property
    def context_distribution(self) -> ContextDistribution:
        dist = self.outer.context_distribution
        if isinstance(dist, str):
            return ContextDistribution(self.context_box)
        return ContextDistribution(self.context_box, dist.mean, dist.std)

    @property
    def context_box(self) -> Box:
        return Box(self.contexts)

    @property
    def variable_box(self) -> Box:
        return Box(self.variables)

    @property
    def sign(self) -> float:
        """+1 to maximize, −1 to minimize: the internal models always maximize ``sign·J``."""
        return 1.0 if self.sense == "maximize" else -1.0

    def best(self, items: Iterable[T],
             key: Callable[[T], float | None] = attrgetter("value")) -> T | None:
        """The item of ``items`` whose ``key`` (default: its ``value``) is best under ``sense``,
        the first of equals; items whose ``key`` is None are skipped; None when none is left.

        ``spec.best(evaluations)`` is the best evaluation, ``spec.best(values, key=lambda v:
        v)`` the best of plain values."""
        scored = [(k, item) for item in items if (k := key(item)) is not None]
        if not scored:
            return None
        return max(scored, key=lambda pair: self.sign * pair[0])[1]

    def inner_total(self, outer: int) -> int:
        """Evaluations in the inner loop of outer iteration ``outer``: its acquisition steps
        and confirmations, plus the Sobol points of the first context."""
        return (self.inner.iterations + self.inner.confirm
                + (self.inner.initial if outer == 0 else 0))

    @property
    def total_evaluations(self) -> int:
        """Evaluations the study makes: the first context's Sobol points plus every
        acquisition step and confirmation."""
        return self.inner.initial + self.outer.iterations * (self.inner.iterations +
                                                              self.inner.confirm)

    @classmethod
    def budget_of(cls, data: dict[str, Any]) -> StudySpec:
        """A spec holding only the validated ``outer`` and ``inner`` of the stored spec ``data``:
        enough for :meth:`inner_total` and :attr:`total_evaluations`, without validating the
        objective (which imports its module)."""
        return cls.model_construct(outer=OuterSpec.model_validate(data.get("outer", {})),
                                   inner=InnerSpec.model_validate(data.get("inner", {})))

    @classmethod
    def parse(cls, data: Any) -> StudySpec:
        """Validate ``data``, raising :class:`SpecError` whose message lists every bad field."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise SpecError(validation_message(exc)) from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> StudySpec:
        """Load and validate a YAML spec file; errors name the file and the offending fields."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise SpecError(f"cannot read spec {path}: {exc.strerror}") from None
        except yaml.YAMLError as exc:
            raise SpecError(f"{path} is not valid YAML: {exc}") from None
        if not isinstance(data, dict):
            raise SpecError(
                f"{path}: a spec is a mapping with name, objective, contexts and variables")
        try:
            return cls.parse(data)
        except SpecError as exc:
            raise SpecError(f"{path}: {exc}") from None

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)

