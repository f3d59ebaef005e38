"""The resumable ask/tell driver of a study: paper Alg. 1 (inner) inside Alg. 2 (outer).

``ask()`` returns the next :class:`Request` (outer index, inner index, z, θ, seeds); ``tell()``
records its value. The driver's whole state rebuilds from the spec plus the ordered list of told
values (:meth:`StudyDriver.restore`), either by replaying every fit or, much faster, from the
hyperparameter checkpoint the driver hands out after each tell (:meth:`StudyDriver.checkpoint`).
Both paths ask exactly the points the uninterrupted study would.

Sequence of a study (``J`` outer iterations, ``K`` inner iterations, ``n₀`` initial points):

* outer ``j``: context ``θ_j`` — a scrambled Sobol point for ``j < outer.initial``, then
  ``argmax log det Σ_s(θ)`` (or ``trace``, ``ipv``, ``random``, ``grid``);
* inner ``k``: for the first context, ``n₀`` Sobol points in z; then ``K`` acquisition steps
  with θ fixed — UCB ``z = argmax μ_o + β_k^½ σ_o`` (``β_k = β·decay^k`` or CGP-UCB's
  schedule) or log noisy EI — refitting ``GP_o`` after each value;
* end of the inner loop: ``z*_j = argmax_z μ_o(z, θ_j)`` (or the best observed, or the evaluated
  z with the best posterior mean), ``GP_s`` is refitted on ``(θ, z*)`` and a new policy version
  is published.

Several pending requests (``parallel.contexts`` P × ``parallel.inner_batch`` q): the study is a
sequence of synchronous batches fixed by :func:`batch_schedule` (the spec alone). Up to P inner
loops run at once (a finished one frees its slot for the next context); each contributes up to
q consecutive steps to a batch. A new context is chosen with the running ones' solutions
believed at GP_s's mean (kriging believer, so log-det/trace/ipv see them); within a batch each
acquisition sees every point chosen before it (UCB on GP_o conditioned on them at its mean,
GP-BUCB; qLogNEI with ``X_pending``). ``ask_batch()`` returns the batch; ``stream()`` yields
it one request at a time, each chosen when drawn, so that a caller runs the first requests
while the driver chooses the next. Its requests are told in any order, the data applied in the
batch's order and every GP refitted once, after the last. The points asked do not depend on the
workers or their timing; restore works with a partly told batch. With P = q = 1 none of this
runs: the driver is the sequential one.

``parallel.mode: asynchronous`` drops the batches: up to P·q requests are always in flight
(at most q per context, at most P contexts with positions left to ask; a context that has
asked its last position frees its slot for the next context at once), each told value is
applied the moment it arrives (its data, conditioned on at once; GP_o's hyperparameters
refitted as often as synchronous batches would, once per P·q values; then, if it was its
context's last, z*, GP_s's refit and a new policy), and a new
request is asked into the freed slot with every request in flight pending. No worker then
waits for a batch's slowest request or for the refit between batches, but the points depend
on the order in which evaluations end: the same order of tells gives the same study (the
tells are stored in that order), and restore takes the told values in their order plus the
requests in flight.

``surrogate.refit_lag: 1`` takes GP_o's refits (and the outcomes' GPs') off the serial part:
a refit due at a tell is owed, not made; once the next request (batch) is chosen it is built
on the data as they are and trained on a background thread, under the torch lock, while that
request's evaluations run, and adopted at its tell (batch: when the batch is complete). The
hyperparameters then lag one step behind the data, which are still conditioned on at once.
What is fitted depends on the told values alone, never on the timing, and a checkpoint names
the owed refit, so restore makes it again.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from functools import wraps
from typing import Any, TypeVar

import numpy as np

from ctxcore.errors import StudyStateError
from ctxcore.models.common import HyperparameterBacked, Params
from ctxcore.models.solution import SolutionModel
from ctxcore.models.surrogate import ConstraintModel, Surrogate
from ctxcore.outcomes import bound, outcome
from ctxcore.policy import Policy
from ctxcore.seeding import TORCH_STATE_LOCK, derive, sobol
from ctxcore.spec import StudySpec

CHECKPOINT_FORMAT = 1

#: Candidate contexts and z of ``outer.sampling: regret``.
REGRET_CONTEXTS, REGRET_Z = 128, 128



F = TypeVar("F", bound=Callable[..., Any])


class _LaggedFit:
    """A refit owed at told position ``at`` (``surrogate.refit_lag: 1``): the models' trainings
    (:meth:`HyperparameterBacked.prepare_fit`, built on the data of that step), run on a thread
    of their own under the torch lock, or at once with ``background`` false (restore)."""

    def __init__(self, at: tuple[int, int], trains: list[Callable[[], Params]],
                 background: bool) -> None:
        self.at = at
        self._trains = trains
        self._params: list[Params] | None = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._thread = threading.Thread(target=self._run, name="ctx-lagged-fit",
                                            daemon=True)
            self._thread.start()
        else:
            self._run()

    def _run(self) -> None:
        try:
            with TORCH_STATE_LOCK:
                self._params = [train() for train in self._trains]
        except BaseException as exc:  # re-raised by params(), in the tell that adopts it
            self._error = exc

    def wait(self) -> None:
        """Until the fit ended; call without holding the torch lock (the fit takes it)."""
        if self._thread is not None:
            self._thread.join()

    def params(self) -> list[Params]:
        self.wait()
        if self._error is not None:
            raise self._error
        assert self._params is not None
        return self._params


def _holding_torch_state(fn: F) -> F:
    """Run a whole driver step under :data:`ctxcore.seeding.TORCH_STATE_LOCK` (one GP thread
    per process), so two studies stepped from two threads never interleave their model work."""
    @wraps(fn)
    def step(*args: Any, **kwargs: Any) -> Any:
        with TORCH_STATE_LOCK:
            return fn(*args, **kwargs)
    return step  # type: ignore[return-value]

@dataclass(frozen=True)
class Request:
    """One evaluation to make: ``J(z, θ)`` averaged over ``seeds``."""

    outer: int
    inner: int
    theta: tuple[float, ...]
    z: tuple[float, ...]
    seeds: tuple[int, ...]
    kind: str  # "sobol", "ucb" or "qlognei"


@dataclass(frozen=True)
class Observation:
    """A told request: its value ``J`` (user's sense), or ``None`` when the evaluation failed,
    and the variance of that value (its mean over runs) when it is known."""

    request: Request
    value: float | None
    variance: float | None = None
    #: the runs' summary (``ctxcore.executors.summarize_runs``) when outcomes are modelled
    metrics: dict[str, Any] | None = None


@dataclass(frozen=True)
class Solution:
    """One outer-loop result ``(θ_j, z*_j)``."""

    outer: int
    theta: tuple[float, ...]
    z: tuple[float, ...]
    #: the noise variance of z* per variable (unit cube) with ``solution_model.noise:
    #: argmax_spread``, else None
    z_var: tuple[float, ...] | None = None


@dataclass(frozen=True)
class TellResult:
    """What a tell changed: a finished inner loop yields a solution and a new policy version."""

    policy_version: int | None = None
    checkpoint: dict[str, Any] = field(default_factory=dict)
    #: every inner loop this tell finished (a batch may finish several)
    solutions: tuple[Solution, ...] = ()
    #: False while a batch still has requests to tell (nothing was refitted)
    batch_complete: bool = True

    @property
    def solution(self) -> Solution | None:
        """The last inner loop this tell finished, if any."""
        return self.solutions[-1] if self.solutions else None


def batch_schedule(spec: StudySpec) -> list[list[tuple[int, int]]]:
    """The ``(outer, inner)`` positions of every batch of a study, in the order they are asked.

    Up to ``parallel.contexts`` inner loops run at once (rolling: a finished one frees its slot
    for the next context at the next batch), each contributing up to ``parallel.inner_batch``
    consecutive steps to a batch. Depends on the spec only, never on values or timing; with
    the defaults every batch is one request: the sequential study.
    """
    P, q, J = spec.parallel.contexts, spec.parallel.inner_batch, spec.outer.iterations
    active: list[int] = []
    asked: dict[int, int] = {}
    next_j = 0
    out: list[list[tuple[int, int]]] = []
    while active or next_j < J:
        while len(active) < P and next_j < J:
            active.append(next_j)
            asked[next_j] = 0
            next_j += 1
        batch = []
        for j in active:
            k0 = asked[j]
            n = min(q, spec.inner_total(j) - k0)
            batch.extend((j, k) for k in range(k0, k0 + n))
            asked[j] = k0 + n
        out.append(batch)
        active = [j for j in active if asked[j] < spec.inner_total(j)]
    return out


class StudyDriver:
    """The state machine of one study (see the module docstring).

    Example:
        >>> driver = StudyDriver(spec)                    # doctest: +SKIP
        >>> while (req := driver.ask()) is not None:      # doctest: +SKIP
        ...     driver.tell(req, evaluate(req))
        >>> driver.policy.predict(theta).mean             # doctest: +SKIP
    """

    def __init__(self, spec: StudySpec, study_id: str | None = None) -> None:
        self.spec = spec
        self.study_id = study_id
        self.variables = spec.variable_box
        self.contexts = spec.context_box
        sg = spec.surrogate
        self.surrogate = Surrogate(self.variables, self.contexts, kernel=sg.kernel,
                                   max_points=sg.max_points, replacement=sg.replacement,
                                   warp=sg.warp, noise=sg.noise)
        # one GP per constrained outcome, on the same points as the target's (known noise
        # where the aggregate has a known variance: a mean or a rate, not a min or max)
        outcomes = spec.objective.outcomes
        self.constraints: dict[str, ConstraintModel] = {
            c.metric: ConstraintModel(
                Surrogate(self.variables, self.contexts, kernel=sg.kernel,
                          max_points=sg.max_points, replacement=sg.replacement,
                          noise=sg.noise if outcomes[c.metric].aggregate in ("mean", "rate",
                                                                           "quantile")
                          else "learned"),
                c.op, bound(c, outcomes[c.metric]))
            for c in spec.objective.parsed_constraints}
        sm = spec.solution_model
        self.solution_model = SolutionModel(self.contexts, self.variables, kernel=sm.kernel,
                                            outputs=sm.outputs, noise=sm.noise,
                                            dkl_steps=sm.dkl_steps, dkl_lr=sm.dkl_lr,
                                            distribution=spec.context_distribution)
        self.history: list[Observation] = []
        self.solutions: list[Solution] = []
        self.policy: Policy | None = None
        self._pseudo_thetas: np.ndarray | None = None  # solution_model.pseudo_contexts
        self._outer = 0
        self._inner = 0
        self._theta: np.ndarray | None = None
        self._pending: Request | None = None
        seed = spec.seed
        # Sobol sequences of the whole study, drawn once from derived seeds.
        self._sobol_ctx = sobol(self.contexts.dim, spec.outer.initial,
                                derive(seed, "sobol-context"))
        n_z = spec.inner.initial + spec.inner.iterations  # spare points for failed evaluations
        self._sobol_z = sobol(self.variables.dim, n_z, derive(seed, "sobol-variables"))
        self._sobol_used = 0
        self._fitting = True  # False while restoring from a checkpoint
        #: ``surrogate.refit_lag: 1``: the told position of a refit owed and not launched yet,
        #: and the launched one not adopted yet; ``_background`` false runs it at once (restore)
        self._lagged = spec.surrogate.refit_lag == 1
        self._fit_owed: tuple[int, int] | None = None
        self._fit_running: _LaggedFit | None = None
        self._background = True
        if spec.objective.seeds == "common":
            self._common_seeds = tuple(derive(seed, "sim", r)
                                       for r in range(spec.objective.simulations))
        #: several pending requests (``parallel``); the sequential path below is untouched
        self.batched = spec.parallel.batched
        if self.batched:
            # contexts started before any inner loop finished continue the Sobol sequence
            self._sobol_ctx = sobol(self.contexts.dim,
                                    max(spec.outer.initial, spec.parallel.contexts),
                                    derive(seed, "sobol-context"))
            self._schedule = batch_schedule(spec)
            self._batch_index = 0
            self._batch: list[Request] | None = None  # the current batch's chosen requests
            self._chooser: Iterator[Request] | None = None  # chooses the rest of them
            self._told: dict[tuple[int, int], tuple[Any, ...]] = {}
            self._thetas: dict[int, np.ndarray] = {}  # running inner loops' contexts
            self._counts: dict[int, int] = {}  # told values applied per running inner loop
            self._restored: dict[int, Solution] | None = None
            #: restore from a checkpoint: the told requests of the partly told batch, taken
            #: as stored instead of chosen again (another machine's rounding, or another
            #: library version, may choose a slightly different point)
            self._as_stored: dict[tuple[int, int], Request] = {}
        #: ``parallel.mode: asynchronous``: requests in flight instead of batches (below)
        self.asynchronous = spec.parallel.asynchronous
        if self.asynchronous:
            # a context may start before any inner loop finished, well past the P first ones
            self._sobol_ctx = sobol(self.contexts.dim, spec.outer.iterations,
                                    derive(seed, "sobol-context"))
            self._next_j = 0  # the next context to start
            self._flight: dict[tuple[int, int], Request] = {}  # asked, not told, ask order
            self._told_at: dict[int, set[int]] = {}  # running contexts' told positions
            self._since_refit = 0  # values told since GP_o's hyperparameters were refitted
            self._refitted = False  # once the first value arrived

    # -- progress --------------------------------------------------------------------------
    def inner_total(self, outer: int) -> int:
        """Evaluations in the inner loop of outer iteration ``outer``."""
        return self.spec.inner_total(outer)

    @property
    def done(self) -> bool:
        if self.asynchronous:
            return self._next_j >= self.spec.outer.iterations and not self._thetas
        if self.batched:
            return self._batch_index >= len(self._schedule)
        return self._outer >= self.spec.outer.iterations

    @property
    def position(self) -> tuple[int, int]:
        """``(outer, inner)`` of the next request (batched: the first not told yet;
        asynchronous: the oldest running context and how many of its values were told)."""
        if self.asynchronous:
            if not self._thetas:
                return self._next_j, 0
            j = min(self._thetas)
            return j, len(self._told_at[j])
        if self.batched:
            if self.done:
                return self.spec.outer.iterations, 0
            if self._batch is not None:
                for r in self._batch:
                    if (r.outer, r.inner) not in self._told:
                        return r.outer, r.inner
            return self._schedule[self._batch_index][0]
        return self._outer, self._inner

    @property
    def policy_version(self) -> int:
        return len(self.solutions)

    # -- ask -------------------------------------------------------------------------------
    @_holding_torch_state
    def ask(self) -> Request | None:
        """The next request, or ``None`` when the study is complete. Idempotent until told.

        With ``parallel`` settings: the first request of the current batch not told yet."""
        if self.done:
            return None
        if self.asynchronous:
            return next(iter(self.ask_batch()), None)
        if self.batched:
            return next((r for r in self.ask_batch()
                         if (r.outer, r.inner) not in self._told), None)
        if self._pending is None:
            self._pending = self._make_request()
            self._launch_owed_fit()
        return self._pending

    def ask_batch(self) -> list[Request]:
        """Every request of the current batch (told ones included), ``[]`` when the study is
        complete. Idempotent until the whole batch is told, in any order; nothing is refitted
        before that. Sequential specs: ``[ask()]``."""
        if not self.batched:
            req = self.ask()
            return [] if req is None else [req]
        if self.done:
            return []
        if self.asynchronous:  # every free slot filled: the requests in flight
            while self._choose_async() is not None:
                pass
            return list(self._flight.values())
        while self._choose_next() is not None:
            pass
        return list(self._batch or [])

    def stream(self) -> Iterator[Request]:
        """The untold requests of the current batch, each chosen when it is drawn: a caller
        dispatches one while the driver chooses the next (with ``parallel`` settings each
        draw runs that request's acquisition, under the torch lock, releasing it between
        draws). It yields the requests :meth:`ask_batch` returns, in its order, skipping the
        told ones; tells are allowed between draws. Sequential specs: the pending request.

        The points do not depend on when the draws happen: each request is chosen from the
        data before its batch and the points chosen before it, never from a value told in
        the meantime (those are applied when the whole batch is told)."""
        if not self.batched:
            req = self.ask()
            if req is not None:
                yield req
            return
        if self.asynchronous:
            yield from self._stream_async()
            return
        index, seen = self._batch_index, 0
        while not self.done and self._batch_index == index:
            batch = self._batch or []
            if seen < len(batch):
                req, seen = batch[seen], seen + 1
                if (req.outer, req.inner) not in self._told:
                    yield req
            elif self._choose_next() is None:
                return

    @_holding_torch_state
    def _choose_next(self) -> Request | None:
        """Choose the current batch's next request (``None`` once all are chosen)."""
        if self.done:
            return None
        if self._batch is None:
            self._batch = []
            self._chooser = self._batch_requests(self._schedule[self._batch_index])
        if self._chooser is None:
            return None
        req = next(self._chooser, None)
        if req is None:
            self._chooser = None
            return None
        self._batch.append(req)
        if len(self._batch) == len(self._schedule[self._batch_index]):
            self._launch_owed_fit()  # the whole batch is chosen: fit while it runs
        return req

    @property
    def untold(self) -> list[Request]:
        """The requests of the current batch not told yet (``[]`` before ``ask_batch``)."""
        if not self.batched:
            return [] if self._pending is None else [self._pending]
        if self.asynchronous:
            return list(self._flight.values())
        return [r for r in self._batch or [] if (r.outer, r.inner) not in self._told]

    def _seeds(self, j: int, k: int) -> tuple[int, ...]:
        if self.spec.objective.seeds == "common":
            return self._common_seeds
        return tuple(derive(self.spec.seed, "sim", j, k, r)
                     for r in range(self.spec.objective.simulations))

    def _confirm_seeds(self, j: int, k: int) -> tuple[int, ...]:
        """The seeds of the confirmation at ``(j, k)``, derived apart from the runs' (``sim``)."""
        return tuple(derive(self.spec.seed, "confirm", j, k, r)
                     for r in range(self.spec.objective.simulations))

    def _make_request(self) -> Request:
        j, k = self._outer, self._inner
        if self._theta is None:
            self._theta = self._next_context(j)
        theta = self._theta
        n0 = self.spec.inner.initial if j == 0 else 0
        if k >= n0 + self.spec.inner.iterations and self.surrogate.n > 0:  # confirmations
            z = self._confirm_candidate(j)
            seeds = self._confirm_seeds(j, k)
            return Request(j, k, tuple(map(float, theta)), tuple(map(float, z)), seeds,
                           "confirm")
        if k < n0 or self.surrogate.n == 0:
            z = self.variables.from_unit(self._sobol_z[self._sobol_used % len(self._sobol_z)])
            kind = "sobol"
        else:
            inner = self.spec.inner
            seed = derive(self.spec.seed, "ucb", j, k)
            if inner.acquisition == "qlognei":
                z = self.surrogate.nei_argmax(theta, seed=seed,
                                              constraints=list(self.constraints.values()))
            else:
                z = self.surrogate.ucb_argmax(theta, self._beta(k - n0), seed=seed)
            kind = inner.acquisition
        return Request(j, k, tuple(map(float, theta)), tuple(map(float, z)), self._seeds(j, k),
                       kind)

    def _batch_requests(self, pairs: list[tuple[int, int]]) -> Iterator[Request]:
        """The requests at ``pairs`` (one batch of :func:`batch_schedule`), chosen greedily in
        order, one per ``next()``: the new contexts first, each with the running ones
        pending, then each acquisition with every point chosen before it in the batch pending
        (all contexts share GP_o)."""
        for j in sorted({j for j, k in pairs if k == 0}):
            running = [self._thetas[i] for i in sorted(self._thetas)]
            stored = [r for r in self._as_stored.values() if r.outer == j]
            self._thetas[j] = np.array(stored[0].theta) if stored else \
                self._batch_context(j, running)
            self._counts[j] = 0
        pending: list[Request] = []
        sobol_i = self._sobol_used
        for j, k in pairs:
            req = self._as_stored_at(j, k) or self._request_at(j, k, pending, sobol_i)
            sobol_i += req.kind == "sobol"
            pending.append(req)
            yield req

    def _as_stored_at(self, j: int, k: int) -> Request | None:
        """The stored told request at ``(j, k)`` being restored (``_as_stored``), checked
        against what the spec alone sets: its context's θ and its seeds."""
        req = self._as_stored.get((j, k))
        if req is None:
            return None
        seeds = self._confirm_seeds(j, k) if req.kind == "confirm" else self._seeds(j, k)
        if req.seeds != seeds or not np.allclose(req.theta, self._thetas[j], atol=1e-9):
            raise StudyStateError(
                f"stored evaluation (outer {j}, inner {k}) has seeds or a context this spec "
                f"does not give it (θ={req.theta} against {tuple(self._thetas[j])}); the spec "
                "changed since it was stored")
        return req

    def _request_at(self, j: int, k: int, pending: list[Request], sobol_i: int) -> Request:
        """Position ``(j, k)`` of running context ``j``, chosen with the ``pending`` requests
        (asked, not told; all contexts share GP_o) believed: a confirmation (not one of
        ``pending``'s), the ``sobol_i``-th Sobol point, or the acquisition's argmax (UCB on
        GP_o conditioned on them at its mean, GP-BUCB; qLogNEI with ``X_pending``)."""
        theta = self._thetas[j]
        inner = self.spec.inner
        n0 = inner.initial if j == 0 else 0
        seeds = self._seeds(j, k)
        if k >= n0 + inner.iterations and self.surrogate.n > 0:
            also = [self.variables.to_unit(r.z) for r in pending
                    if r.outer == j and r.kind == "confirm"]
            z = self._confirm_candidate(j, theta, also)
            seeds = self._confirm_seeds(j, k)
            kind = "confirm"
        elif k < n0 or self.surrogate.n == 0:
            z = self.variables.from_unit(self._sobol_z[sobol_i % len(self._sobol_z)])
            kind = "sobol"
        else:
            points = [(np.asarray(r.z, float), np.asarray(r.theta, float)) for r in pending]
            seed = derive(self.spec.seed, "ucb", j, k)
            if inner.acquisition == "qlognei":
                z = self.surrogate.nei_argmax(theta, seed=seed,
                                              constraints=list(self.constraints.values()),
                                              pending=points)
            else:
                model = self.surrogate.believing(points) if points else self.surrogate
                z = model.ucb_argmax(theta, self._beta(k - n0), seed=seed)
            kind = inner.acquisition
        return Request(j, k, tuple(map(float, theta)), tuple(map(float, z)), seeds, kind)

    def _batch_context(self, j: int, running: list[np.ndarray]) -> np.ndarray:
        """Context ``j`` chosen with the ``running`` contexts' solutions pending (kriging
        believer: fantasized at GP_s's mean); Sobol before any inner loop has finished."""
        outer = self.spec.outer
        if j < outer.initial or self.solution_model.n == 0:
            return self.contexts.from_unit(self._sobol_ctx[j])
        if outer.sampling in ("logdet", "trace", "ipv"):
            model = self.solution_model.believing(running) if running else self.solution_model
            return model.next_context(outer.sampling, seed=derive(self.spec.seed, "outer", j))
        if outer.sampling == "random":
            rng = np.random.default_rng(derive(self.spec.seed, "random-context", j))
            return self.solution_model.distribution.sample(rng)
        if outer.sampling == "grid":
            return self._grid_context(running)
        raise StudyStateError(f"outer.sampling {outer.sampling!r} does not run in parallel")

    def _confirm_candidate(self, j: int, theta: np.ndarray | None = None,
                           also: list[np.ndarray] | None = None) -> np.ndarray:
        """The evaluated z of context ``j`` that ranks best (posterior mean, feasible first)
        among those not confirmed yet (nor in ``also``, unit rows chosen in this batch); the
        best one again once every point is confirmed."""
        confirmed = [self.variables.to_unit(o.request.z) for o in self.history
                     if o.request.outer == j and o.request.kind == "confirm"] + list(also or [])
        theta = self._theta if theta is None else theta
        ranked = self.surrogate.rank_evaluated(j, list(self.constraints.values()),
                                               self.spec.inner.delta)
        if not ranked:  # every evaluation of this context failed: the posterior-mean argmax
            return self.surrogate.mean_argmax(theta, seed=derive(self.spec.seed,
                                                                 "confirm-argmax", j))
        for z in ranked:  # the same point up to rounding through the unit cube
            u = self.variables.to_unit(z)
            if not any(np.allclose(u, c, rtol=0.0, atol=1e-9) for c in confirmed):
                return z
        return ranked[0]

    def _beta(self, step: int) -> float:
        """UCB's β at acquisition step ``step`` of the current inner loop (0-based)."""
        inner = self.spec.inner
        if inner.beta_schedule == "cgp_ucb":
            # Krause & Ong 2011 (after Srinivas et al. 2010, Thm. 2): t = evaluations so far
            t = self.surrogate.n + 1
            d = self.variables.dim + self.contexts.dim
            return 2.0 * math.log(t ** (d / 2.0 + 2.0) * math.pi ** 2 / (3.0 * inner.beta_delta))
        return inner.beta * inner.beta_decay ** step

    def _next_context(self, j: int) -> np.ndarray:
        outer = self.spec.outer
        if j < outer.initial:
            return self.contexts.from_unit(self._sobol_ctx[j])
        if outer.sampling in ("logdet", "trace", "ipv"):
            return self.solution_model.next_context(outer.sampling,
                                                    seed=derive(self.spec.seed, "outer", j))
        if outer.sampling == "regret":
            return self._regret_context(j)
        if outer.sampling == "random":
            rng = np.random.default_rng(derive(self.spec.seed, "random-context", j))
            return self.solution_model.distribution.sample(rng)
        return self._grid_context()

    def _regret_context(self, j: int, n_contexts: int = REGRET_CONTEXTS,
                        n_z: int = REGRET_Z, chunk: int = 16) -> np.ndarray:
        """The candidate context where the policy looks worst: ``argmax_θ max_z UCB_o(z, θ) −
        μ_o(π(θ), θ)``, UCB with ``2σ_o``, over ``n_contexts`` Sobol contexts (mapped to the
        context distribution) and ``n_z`` Sobol z (plus the policy's own z).

        Value-aware where log-det and trace are not: a context where ``J`` barely depends on z
        has no gap to close, however uncertain the solution model is there; an unexplored one
        has a large ``σ_o`` and so a large optimistic gap. Written here (no library ranks
        contexts by a policy's regret); a finite candidate set keeps it deterministic and
        cheap (the posterior mean at ``n_contexts × (n_z + 1)`` points).
        """
        assert self.policy is not None  # after the Sobol contexts: at least one solution
        thetas = self.contexts.from_unit(self.solution_model.distribution.from_uniform(
            sobol(self.contexts.dim, n_contexts, derive(self.spec.seed, "regret-contexts", j))))
        zs = self.variables.from_unit(sobol(self.variables.dim, n_z,
                                            derive(self.spec.seed, "regret-z", j)))
        policy_z = self.policy.predict(thetas).mean  # (n_contexts, d_z), clipped to the box
        gaps = np.empty(n_contexts)
        for lo in range(0, n_contexts, chunk):
            t = thetas[lo:lo + chunk]
            m = len(t)
            z_all = np.concatenate([np.tile(zs, (m, 1)), policy_z[lo:lo + m]])
            t_all = np.concatenate([np.repeat(t, n_z, axis=0), t])
            mean, var = self.surrogate.predict(z_all, t_all)
            ucb = (mean[: m * n_z] + 2.0 * np.sqrt(np.maximum(var[: m * n_z], 0.0)))
            gaps[lo:lo + m] = ucb.reshape(m, n_z).max(axis=1) - mean[m * n_z:]
        return thetas[int(np.argmax(gaps))]

    def _grid_context(self, running: list[np.ndarray] | None = None) -> np.ndarray:
        """The point of a regular grid farthest from every context sampled so far (maximin),
        the ``running`` ones included."""
        d = self.contexts.dim
        levels = max(2, math.ceil(self.spec.outer.iterations ** (1.0 / d)))
        axis = np.linspace(0.0, 1.0, levels)
        grid = np.array(list(itertools.product(axis, repeat=d)))
        seen = np.array([self.contexts.to_unit(s.theta) for s in self.solutions] +
                        [self.contexts.to_unit(t) for t in running or []])
        if len(seen) == 0:
            return self.contexts.from_unit(grid[0])
        dist = np.sqrt(((grid[:, None, :] - seen[None]) ** 2).sum(-1)).min(1)
        return self.contexts.from_unit(grid[int(np.argmax(dist))])

    # -- tell ------------------------------------------------------------------------------
    def tell(self, request: Request, value: float | None, variance: float | None = None,
             metrics: dict[str, Any] | None = None) -> TellResult:
        """Record the value of the pending request (``None``: the evaluation failed and its
        point is skipped, never fed to the surrogate), the variance of that value (the
        variance of a mean over runs; required with ``surrogate.noise: known``) and the runs'
        summary ``metrics`` (required when ``objective.outcomes`` are modelled). Refits every
        GP of the inner loop (its hyperparameters at the steps ``surrogate.refit_every``
        names; between them the new value is conditioned on); at the end of an inner loop
        computes ``z*``, refits ``GP_s`` and publishes a new policy.

        With ``parallel`` settings any request of the current batch may be told, in any
        order; the data are applied in the batch's order and every model refitted once, when
        the last of the batch is told (``TellResult.batch_complete``).

        With ``surrogate.refit_lag: 1`` a tell first waits for the refit running since the
        request (batch) was chosen."""
        if self._fit_running is not None:
            self._fit_running.wait()  # outside the torch lock, which the fit holds
        return self._tell(request, value, variance, metrics)

    @_holding_torch_state
    def _tell(self, request: Request, value: float | None, variance: float | None,
              metrics: dict[str, Any] | None) -> TellResult:
        if self.asynchronous:
            return self._tell_async(request, value, variance, metrics)
        if self.batched:
            return self._tell_batched(request, value, variance, metrics)
        if self._pending is None or request != self._pending:
            raise StudyStateError(
                f"tell for request (outer {request.outer}, inner {request.inner}) but the study "
                f"awaits {self._describe_pending()}")
        self._check_value(value, variance)
        self._adopt_fit()
        self._record(request, value, variance, metrics)
        if value is not None and self._refit_due([request]):
            self._refit(request)
        solution = None
        if self._inner >= self.inner_total(self._outer):
            solution = self._finish_outer(restored=None)
        return TellResult(policy_version=self.policy_version if solution else None,
                          checkpoint=self.checkpoint(),
                          solutions=() if solution is None else (solution,))

    def _check_value(self, value: float | None, variance: float | None) -> None:
        if value is not None and not math.isfinite(value):
            raise StudyStateError(f"value {value} is not finite; tell None for a failed evaluation")
        if value is not None and self.spec.surrogate.noise == "known" and (
                variance is None or not math.isfinite(variance) or variance < 0):
            raise StudyStateError(
                f"surrogate.noise is 'known' but the variance told is {variance}; tell the "
                "variance of the value's mean over its runs (ctxcore.executors.value_variance)")

    def _targets(self, request: Request, value: float | None, variance: float | None,
                 metrics: dict[str, Any] | None) -> Any:
        """The modelled outcomes of a told value (raises on a missing metric, changing
        nothing)."""
        if value is None:
            return None
        obj = self.spec.objective
        n = len(request.seeds)
        target = (value, variance) if obj.target == "value" else \
            outcome(metrics, obj.target, obj.outcomes[obj.target], n)
        others = [outcome(metrics, name, obj.outcomes[name], n) for name in self.constraints]
        return target, others

    def _observe(self, request: Request, value: float | None, variance: float | None,
                 metrics: dict[str, Any] | None) -> None:
        """Append a told value to the history (with the runs' summary when outcomes are
        modelled)."""
        self.history.append(Observation(request, value, variance,
                                        metrics if self.constraints or
                                        self.spec.objective.target != "value" else None))

    def _add_values(self, request: Request, targets: Any) -> None:
        """Add a told request's modelled outcomes (``_targets``) to GP_o and the outcomes'
        GPs (no fitting)."""
        target, others = targets
        z, theta = np.array(request.z), np.array(request.theta)
        known = self.spec.surrogate.noise == "known"
        self.surrogate.add(z, theta, self.spec.sign * target[0], request.outer,
                           yvar=target[1] if known else None)
        for (y, var), c in zip(others, self.constraints.values(), strict=True):
            c.surrogate.add(z, theta, y, request.outer,
                            yvar=var if c.surrogate.noise == "known" else None)

    def _add_solution(self, sol: Solution) -> None:
        """Record a finished inner loop's solution and add it to GP_s's data (no fitting)."""
        self.solutions.append(sol)
        self.solution_model.add(np.array(sol.theta), np.array(sol.z),
                                None if sol.z_var is None else np.array(sol.z_var))

    def _tell_batched(self, request: Request, value: float | None, variance: float | None,
                      metrics: dict[str, Any] | None) -> TellResult:
        key = (request.outer, request.inner)
        asked = {(r.outer, r.inner): r for r in self._batch or []}
        if asked.get(key) != request:
            awaits = ", ".join(f"({r.outer}, {r.inner})" for r in self.untold) or \
                ("nothing (it is complete)" if self.done else "no tell (call ask_batch first)")
            raise StudyStateError(
                f"tell for request (outer {request.outer}, inner {request.inner}) but the study "
                f"awaits {awaits}")
        if key in self._told:
            raise StudyStateError(
                f"request (outer {request.outer}, inner {request.inner}) was already told")
        self._check_value(value, variance)
        targets = self._targets(request, value, variance, metrics)
        self._told[key] = (value, variance, metrics, targets)
        self._observe(request, value, variance, metrics)
        if len(self._told) < len(self._schedule[self._batch_index]):  # some not even chosen
            return TellResult(checkpoint=self.checkpoint(), batch_complete=False)
        return self._complete_batch()

    def _complete_batch(self) -> TellResult:
        """Apply a fully told batch in its order, refit GP_o (and the outcomes' GPs) once,
        finish the inner loops it completes and refit GP_s once."""
        assert self._batch is not None
        self._adopt_fit()
        told: list[Request] = []  # the requests with a value, in the batch's order
        for req in self._batch:
            value, _, _, targets = self._told[(req.outer, req.inner)]
            if req.kind == "sobol":
                self._sobol_used += 1
            self._counts[req.outer] += 1
            if value is None:
                continue
            told.append(req)
            self._add_values(req, targets)
        if told and self._fitting and self._refit_due(told):
            self._refit(told[-1])
        finished = [j for j in sorted(self._thetas) if self._counts[j] >= self.inner_total(j)]
        new: list[Solution] = []
        for j in finished:
            theta = self._thetas[j]
            if self._restored is not None:
                sol = self._restored[j]
            else:
                sol = self._new_solution(j, theta)
            new.append(sol)
        for sol in new:
            self._add_solution(sol)
            del self._thetas[sol.outer], self._counts[sol.outer]
        if new and self._fitting:
            self.solution_model.fit(derive(self.spec.seed, "fit-solution", new[-1].outer))
            self._publish()
        self._batch_index += 1
        self._batch = None
        self._chooser = None
        self._told = {}
        return TellResult(policy_version=self.policy_version if new else None,
                          checkpoint=self.checkpoint(), solutions=tuple(new))

    def _refit_due(self, told: list[Request]) -> bool:
        """Whether the values just told (each with a value) refit GP_o's hyperparameters:
        always before its first fit, then at every ``surrogate.refit_every``-th inner step of a
        context and at its last. A function of the told positions alone, so a restored study
        refits where the uninterrupted one did."""
        every = self.spec.surrogate.refit_every
        if every == 1 or self.surrogate.params is None:
            return True
        return any((r.inner + 1) % every == 0 or r.inner + 1 >= self.inner_total(r.outer)
                   for r in told)

    def _refit(self, last: Request) -> None:
        """Refit GP_o and the outcomes' GPs, warm-started, seeded by the last told position
        (``surrogate.refit_lag: 1``: owed, once each has been fitted a first time)."""
        models = self._refitted_models()
        if self._lagged and all(m.params is not None for m, _ in models):
            self._fit_owed = (last.outer, last.inner)
            return
        for m, key in models:
            m.fit(derive(self.spec.seed, key, last.outer, last.inner))

    def _refitted_models(self) -> list[tuple[HyperparameterBacked, str]]:
        """GP_o and the outcomes' GPs with the key that seeds their fits, in fitting order."""
        return [(self.surrogate, "fit-surrogate")] + [
            (c.surrogate, f"fit-outcome-{name}") for name, c in self.constraints.items()]

    def _launch_owed_fit(self) -> None:
        """Start the owed refit on the data as they are now (the next request is chosen)."""
        if self._fit_owed is None:
            return
        j, k = self._fit_owed
        trains = [m.prepare_fit(derive(self.spec.seed, key, j, k))
                  for m, key in self._refitted_models()]
        self._fit_running = _LaggedFit((j, k), trains, self._background)
        self._fit_owed = None

    def _adopt_fit(self) -> None:
        """Take the launched refit's hyperparameters (raises what its fit raised)."""
        if self._fit_running is None:
            return
        params = self._fit_running.params()
        self._fit_running = None
        for (m, _), p in zip(self._refitted_models(), params, strict=True):
            m.load(p)

    def _describe_pending(self) -> str:
        if self._pending is None:
            return "no tell (call ask first)" if not self.done else "nothing (it is complete)"
        return f"(outer {self._pending.outer}, inner {self._pending.inner})"

    def _record(self, request: Request, value: float | None, variance: float | None = None,
                metrics: dict[str, Any] | None = None) -> None:
        """Apply a told value to the data (no fitting)."""
        # every outcome read first: a missing metric changes nothing
        targets = self._targets(request, value, variance, metrics)
        self._observe(request, value, variance, metrics)
        if request.kind == "sobol":
            self._sobol_used += 1
        if targets is not None:
            self._add_values(request, targets)
        self._inner += 1
        self._pending = None

    def _finish_outer(self, restored: Solution | None) -> Solution:
        j = self._outer
        theta = self._theta
        assert theta is not None
        sol = self._new_solution(j, theta) if restored is None else restored
        self._add_solution(sol)
        if self._fitting:
            self.solution_model.fit(derive(self.spec.seed, "fit-solution", j))
            self._publish()
        self._outer += 1
        self._inner = 0
        self._theta = None
        return sol

    def _new_solution(self, j: int, theta: np.ndarray) -> Solution:
        """Context ``j``'s z* and, with ``solution_model.noise: argmax_spread``, its spread
        (constraint-aware: the spread of the feasible optimum)."""
        z_star = self._solve_inner(j, theta)
        z_var = None
        if self.spec.solution_model.noise == "argmax_spread":
            z_var = tuple(map(float, self.surrogate.argmax_spread(
                theta, j, seed=derive(self.spec.seed, "z-star-spread", j),
                constraints=list(self.constraints.values()))))
        return Solution(j, tuple(map(float, theta)), tuple(map(float, z_star)), z_var)

    def _solve_inner(self, j: int, theta: np.ndarray) -> np.ndarray:
        if self.surrogate.n == 0:
            raise StudyStateError(
                "every evaluation so far failed, so the surrogate has no data; check the "
                "objective (see the evaluations' errors)")
        returns = self.spec.inner.returns
        if j in self.surrogate.outer:  # else every point of this context failed or was evicted
            if returns == "best_observed":
                return self.surrogate.best_observed(j)
            if returns == "best_evaluated_mean":
                inner = self.spec.inner
                near = self._policy_z(theta) if inner.tolerance > 0 and \
                    inner.tie_break == "nearest_policy" else None
                return self.surrogate.best_evaluated_mean(
                    j, list(self.constraints.values()), inner.delta, tolerance=inner.tolerance,
                    tie_break=inner.tie_break, near=near)
        return self.surrogate.mean_argmax(theta, seed=derive(self.spec.seed, "z-star", j))

    def _policy_z(self, theta: np.ndarray) -> np.ndarray | None:
        """The current policy's z at ``theta`` (``μ_s``, fitted on the solutions before this
        one), ``None`` before its first fit."""
        if self.solution_model.n == 0 or self.solution_model.params is None:
            return None
        return self.solution_model.posterior(np.atleast_2d(theta))[0][0]

    def _publish(self) -> None:
        model = self.solution_model
        if (self.spec.solution_model.pseudo_contexts and self.surrogate.params is not None
                and self.solution_model.params is not None):
            model = self._policy_model()
        art = model.export(version=self.policy_version, study_id=self.study_id)
        if model is not self.solution_model:  # the policy's solutions: the studied contexts'
            art["solutions"] = self.solution_model.solution_pairs()
            art["pseudo_contexts"] = self.spec.solution_model.pseudo_contexts
            if self.constraints:  # how the artifact was made: the pseudo contexts' level
                art["pseudo_delta"] = self._pseudo_delta()
        self.policy = Policy(art)

    def _pseudo_delta(self) -> float:
        """The feasibility level of the pseudo contexts' z: ``solution_model.pseudo_delta``,
        else ``inner.delta``."""
        own = self.spec.solution_model.pseudo_delta
        return self.spec.inner.delta if own is None else own

    def _policy_model(self) -> SolutionModel:
        """The served policy's GP_s with ``solution_model.pseudo_contexts``: GP_s's data plus
        the surrogate's recommendation at each pseudo context (:meth:`Surrogate.recommend_at`,
        the rule of ``inner.returns``), conditioned on all of them with GP_s's own
        hyperparameters: the pseudo contexts' z are more values of the function GP_s was
        fitted to (the same rule at other contexts), so no second fit. Measured on one seed
        each of ``synthetic.discontinuous`` and ``synthetic.context4`` at 10 × 8 with 128
        pseudo contexts, against a refit of the hyperparameters on all points: normalized
        regret 0.0301 / 0.00084 against 0.0282 / 0.00086, the study 40 s against 90 s (the
        paper's policy: 0.104 / 0.0208, 31 s). A function of the study's state (the
        checkpointed models), so a restored study serves the same policy; GP_s itself, which
        chooses the contexts, is left as it is."""
        sm, version = self.spec.solution_model, self.policy_version
        if self._pseudo_thetas is None:
            u = sobol(self.contexts.dim, sm.pseudo_contexts, derive(self.spec.seed, "pseudo"))
            self._pseudo_thetas = self.contexts.from_unit(
                self.spec.context_distribution.from_uniform(u))
        zs = self.surrogate.recommend_at(
            self._pseudo_thetas, self.spec.inner.returns,
            seed=derive(self.spec.seed, "pseudo-z", version),
            constraints=list(self.constraints.values()),
            delta=self._pseudo_delta())
        return self.solution_model.conditioned_on(self._pseudo_thetas, zs)

    # -- checkpoint and restore ------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """JSON-able state that, with the told values, restores the driver without refitting:
        the hyperparameters of both models and the solutions of the finished outer loops."""
        owed = self._fit_running.at if self._fit_running is not None else self._fit_owed
        return {
            "format": CHECKPOINT_FORMAT,
            "n_told": len(self.history),
            "surrogate": self.surrogate.params,
            "outcomes": {name: c.surrogate.params for name, c in self.constraints.items()},
            "solution_model": self.solution_model.params,
            "solutions": [asdict(s) for s in self.solutions],
            # surrogate.refit_lag: 1: the refit owed or running, made again after a restore
            "fit_owed": None if owed is None else list(owed),
        }

    @classmethod
    @_holding_torch_state
    def restore(cls, spec: StudySpec, observations: list[Observation],
                checkpoint: dict[str, Any] | None = None,
                study_id: str | None = None,
                in_flight: list[Request] | None = None) -> StudyDriver:
        """Rebuild a driver from its told values.

        With ``checkpoint`` (from :meth:`checkpoint` after the last of ``observations``) no model
        is refitted; without it every fit is replayed. Either way each observation must be
        what the driver would have asked, else :class:`StudyStateError`.

        ``parallel.mode: asynchronous``: the observations in the order they were told (what
        was asked depended on it, so nothing is asked again to check them), and
        ``in_flight`` the requests asked and not told, in the order they were asked: they
        are in flight again, the same points, and the study goes on as the uninterrupted one
        would with the same order of tells.
        """
        driver = cls(spec, study_id=study_id)
        if driver.asynchronous:
            return driver._restore_async(observations, checkpoint, in_flight or [])
        if in_flight:
            raise StudyStateError("requests in flight are restored only with parallel.mode "
                                  "'asynchronous'; the other modes ask them again")
        driver._background = False  # this thread holds the torch lock: lagged fits at once
        try:
            return driver._restore_ordered(observations, checkpoint)
        finally:
            driver._background = True

    def _restore_ordered(self, observations: list[Observation],
                         checkpoint: dict[str, Any] | None) -> StudyDriver:
        """:meth:`restore` for the sequential driver and the synchronous batches."""
        if self.batched:
            return self._restore_batched(observations, checkpoint)
        if checkpoint is None:
            for obs in observations:
                self._check_matches(self.ask(), obs.request)
                self.tell(self.ask(), obs.value, obs.variance,  # type: ignore[arg-type]
                          obs.metrics)
            return self
        _check_checkpoint(checkpoint, len(observations))
        solutions = _checkpoint_solutions(checkpoint)
        self._fitting = False
        for obs in observations:
            req = obs.request
            if (req.outer, req.inner) != self.position:
                raise StudyStateError(
                    f"observation (outer {req.outer}, inner {req.inner}) out of order; expected "
                    f"{self.position}")
            if self._theta is None:
                self._theta = np.array(req.theta)
            self._record(req, obs.value, obs.variance, obs.metrics)
            if self._inner >= self.inner_total(self._outer):
                self._finish_outer(solutions[self._outer])
        self._fitting = True
        self._load_checkpoint(checkpoint)
        return self

    def _load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Every model's hyperparameters from ``checkpoint``, then the policy (no refit)."""
        self.surrogate.load(checkpoint["surrogate"])
        for name, c in self.constraints.items():
            c.surrogate.load(checkpoint["outcomes"][name])
        self.solution_model.load(checkpoint["solution_model"])
        owed = checkpoint.get("fit_owed")
        self._fit_owed = None if owed is None else (int(owed[0]), int(owed[1]))
        if self.solutions:
            self._publish()

    def _restore_batched(self, observations: list[Observation],
                         checkpoint: dict[str, Any] | None) -> StudyDriver:
        """:meth:`restore` with ``parallel`` settings: observations of one batch in any order,
        the last batch possibly told in part (its other requests are asked again, the same)."""
        def tell_in_batch(obs: Observation) -> None:
            batch = {(r.outer, r.inner): r for r in self.ask_batch()}
            req = obs.request
            asked = batch.get((req.outer, req.inner))
            if asked is None:
                raise StudyStateError(
                    f"observation (outer {req.outer}, inner {req.inner}) is not in the batch the "
                    f"study asks ({', '.join(f'({j}, {k})' for j, k in batch) or 'none'})")
            self._check_matches(asked, req)
            self.tell(asked, obs.value, obs.variance, obs.metrics)

        if checkpoint is None:
            for obs in observations:
                tell_in_batch(obs)
            return self
        _check_checkpoint(checkpoint, len(observations))
        by_key = {(o.request.outer, o.request.inner): o for o in observations}
        if len(by_key) != len(observations):
            raise StudyStateError("two observations of one (outer, inner) position")
        self._restored = {sol.outer: sol for sol in _checkpoint_solutions(checkpoint)}
        self._fitting = False
        used: set[tuple[int, int]] = set()
        while not self.done:  # whole batches: from the observations, nothing fitted or asked
            pairs = self._schedule[self._batch_index]
            if not all(p in by_key for p in pairs):
                break
            for j, k in pairs:
                if k == 0:
                    self._thetas[j] = np.array(by_key[(j, k)].request.theta)
                    self._counts[j] = 0
            self._batch = [by_key[p].request for p in pairs]
            for p in pairs:
                o = by_key[p]
                self._tell_batched(o.request, o.value, o.variance, o.metrics)
                used.add(p)
        self._fitting = True
        self._restored = None
        self._load_checkpoint(checkpoint)
        # the history in the stored order; the rest belongs to the batch asked now
        mine = {(o.request.outer, o.request.inner): o for o in self.history}
        self.history = [mine[k] for o in observations
                        if (k := (o.request.outer, o.request.inner)) in used]
        # The partly told batch: its told requests are taken as stored, the others chosen
        # with them pending, as the uninterrupted study chose them. Choosing the told ones
        # again would ask this machine to repeat another's floating point: a study resumed
        # by an orchestrator on another CPU (another BLAS kernel) or after a library upgrade
        # would fail where a rounding difference in a fit moved an argmax. Their seeds and
        # positions are still checked (the spec alone sets them).
        rest = [o for o in observations if (o.request.outer, o.request.inner) not in used]
        self._as_stored = {(o.request.outer, o.request.inner): o.request for o in rest}
        try:
            for obs in rest:
                tell_in_batch(obs)
        finally:
            self._as_stored = {}
        return self

    # -- asynchronous mode -----------------------------------------------------------------
    def _free(self, j: int) -> list[int]:
        """Positions of running context ``j`` neither told nor in flight."""
        told = self._told_at[j]
        return [k for k in range(self.inner_total(j))
                if k not in told and (j, k) not in self._flight]

    @_holding_torch_state
    def _choose_async(self) -> Request | None:
        """Ask one request into a free slot, ``None`` when there is none (P·q requests in
        flight, or nothing left to ask): the next position of the oldest context with
        positions left to ask and fewer than q requests in flight, else the first position of
        a new context while fewer than P contexts have positions left to ask (chosen with the
        running ones believed at GP_s's mean); each chosen with every request in flight
        pending."""
        par = self.spec.parallel
        if len(self._flight) >= par.contexts * par.inner_batch:
            return None
        asking = [j for j in sorted(self._thetas) if self._free(j)]
        room = [j for j in asking
                if sum(1 for (i, _) in self._flight if i == j) < par.inner_batch]
        if room:
            j = room[0]
        elif len(asking) < par.contexts and self._next_j < self.spec.outer.iterations:
            # started only to be asked at once: every started context has a request stored
            # (its θ with it), so restore never has to choose a context again
            j = self._next_j
            running = [self._thetas[i] for i in sorted(self._thetas)]
            self._thetas[j] = self._batch_context(j, running)
            self._told_at[j] = set()
            self._next_j += 1
        else:
            return None
        req = self._request_at(j, self._free(j)[0], list(self._flight.values()),
                               self._sobol_used)
        self._sobol_used += req.kind == "sobol"
        self._flight[(req.outer, req.inner)] = req
        return req

    def _stream_async(self) -> Iterator[Request | None]:
        """The requests in flight (asked before this stream, e.g. restored), then a new one
        whenever a slot is free, ``None`` while none is (tell one first); ends when the study
        is complete."""
        yield from list(self._flight.values())
        while not self.done:
            yield self._choose_async()

    def _tell_async(self, request: Request, value: float | None, variance: float | None,
                    metrics: dict[str, Any] | None) -> TellResult:
        """Apply one value at once: its data, the refit it is due, and, when it was its
        context's last, that context's z*, GP_s's refit and a new policy."""
        key = (request.outer, request.inner)
        if self._flight.get(key) != request:
            awaits = ", ".join(f"({r.outer}, {r.inner})" for r in self._flight.values()) or \
                ("nothing (it is complete)" if self.done else "no tell (call ask first)")
            raise StudyStateError(
                f"tell for request (outer {request.outer}, inner {request.inner}) but the study "
                f"has in flight {awaits}")
        self._check_value(value, variance)
        targets = self._targets(request, value, variance, metrics)
        del self._flight[key]
        j = request.outer
        self._told_at[j].add(request.inner)
        self._observe(request, value, variance, metrics)
        if targets is not None:
            self._add_values(request, targets)
            self._since_refit += 1
        finishes = len(self._told_at[j]) >= self.inner_total(j)
        if self.surrogate.n > 0 and self._async_refit_due():
            self._refitted, self._since_refit = True, 0
            if self._fitting:
                self._refit(request)
        solution = None
        if finishes:
            theta = self._thetas.pop(j)
            del self._told_at[j]
            solution = self._restored[j] if self._restored is not None else \
                self._new_solution(j, theta)
            self._add_solution(solution)
            if self._fitting:
                if self._async_solution_refit_due():
                    self.solution_model.fit(derive(self.spec.seed, "fit-solution", j))
                self._publish()
        return TellResult(policy_version=self.policy_version if solution else None,
                          checkpoint=self.checkpoint(),
                          solutions=() if solution is None else (solution,))

    def _async_refit_due(self) -> bool:
        """Whether this tell refits GP_o's hyperparameters (and the outcomes' GPs): at the
        first value and once ``P·q·surrogate.refit_every`` values were told since the last
        refit: as often as the synchronous batches refit. In between, each value is
        conditioned on with the hyperparameters the GP has (exact, and cheap next to a fit,
        which would otherwise be the serial part between any two requests). A context's last
        value is no exception: its z* comes from hyperparameters at most P·q values old. (A
        refit there too was most of this mode's GP_o fits, all of them at the study's end,
        where contexts finish one after another with no run left to hide them behind;
        docs/scaling.md, "GP_o not refitted at a context's end".) A function of the order of
        tells alone, so restore refits where the study did."""
        par = self.spec.parallel
        cadence = par.contexts * par.inner_batch * self.spec.surrogate.refit_every
        return not self._refitted or self._since_refit >= cadence

    def _async_solution_refit_due(self) -> bool:
        """Whether a finished context refits GP_s's hyperparameters: at the first solution,
        while at least P contexts are left unfinished, and at the study's last solution (the
        final policy). The P − 1 finishes before the last only condition GP_s on their
        solution with the hyperparameters it has (the exact posterior), and publish the
        policy from it: by then at most P − 1 contexts remain, nearly all of them running,
        so few outer choices would see the refit, and a refit per finished context was the
        larger part of this mode's extra serial work. A function of the number of solutions
        alone, so replay refits where the study did (which contexts had started is not
        stored)."""
        remaining = self.spec.outer.iterations - len(self.solutions)
        return (self.solution_model.params is None or remaining == 0
                or remaining >= self.spec.parallel.contexts)

    def _adopt(self, req: Request) -> None:
        """Put a stored request back in flight (its context started from its θ)."""
        j, k = req.outer, req.inner
        if not 0 <= j < self.spec.outer.iterations or not 0 <= k < self.inner_total(j):
            raise StudyStateError(f"stored evaluation (outer {j}, inner {k}) is outside this "
                                  "spec's study; the spec changed since it was stored")
        if j not in self._thetas:
            if j < self._next_j and any(s.outer == j for s in self.solutions):
                raise StudyStateError(f"stored evaluation (outer {j}, inner {k}) belongs to "
                                      "a context whose inner loop was complete")
            self._thetas[j] = np.array(req.theta)
            self._told_at[j] = set()
            self._next_j = max(self._next_j, j + 1)
        elif not np.allclose(self._thetas[j], req.theta, atol=1e-9):
            raise StudyStateError(f"stored evaluation (outer {j}, inner {k}) has θ={req.theta}, "
                                  f"another context than its loop's θ={tuple(self._thetas[j])}")
        if k in self._told_at[j] or (j, k) in self._flight:
            raise StudyStateError(f"two stored evaluations at (outer {j}, inner {k})")
        if req.kind == "sobol":
            self._sobol_used += 1
        self._flight[(j, k)] = req

    def _restore_async(self, observations: list[Observation],
                       checkpoint: dict[str, Any] | None,
                       in_flight: list[Request]) -> StudyDriver:
        """:meth:`restore` in asynchronous mode: each observation put in flight and told, in
        the stored order (refitting as the study did, or, with ``checkpoint``, nothing),
        then ``in_flight`` put back."""
        if checkpoint is not None:
            _check_checkpoint(checkpoint, len(observations))
            self._restored = {s.outer: s for s in _checkpoint_solutions(checkpoint)}
            self._fitting = False
        for obs in observations:
            self._adopt(obs.request)
            self._tell_async(obs.request, obs.value, obs.variance, obs.metrics)
        for req in in_flight:
            self._adopt(req)
        missing = [j for j in range(self._next_j) if j not in self._thetas
                   and not any(s.outer == j for s in self.solutions)]
        if missing:
            raise StudyStateError(f"contexts {missing} have no stored evaluation although later "
                                  "ones do; restore needs every evaluation in flight")
        if checkpoint is not None:
            self._fitting = True
            self._restored = None
            self._load_checkpoint(checkpoint)
        return self

    def _check_matches(self, asked: Request | None, told: Request) -> None:
        if asked is None:
            raise StudyStateError("more observations than the study has evaluations")
        same = (asked.outer, asked.inner, asked.seeds) == (told.outer, told.inner, told.seeds) \
            and np.allclose(asked.z, told.z, atol=1e-9) \
            and np.allclose(asked.theta, told.theta, atol=1e-9)
        if not same:
            raise StudyStateError(
                f"stored evaluation (outer {told.outer}, inner {told.inner}) z={told.z} "
                f"θ={told.theta} is not what this spec asks (z={asked.z}, θ={asked.theta}); "
                "the spec or the library version changed since it was stored, or this "
                "machine rounds the fits differently (another CPU or BLAS): a restore from the "
                "study's checkpoint does not refit what was told and does not depend on it")


def _check_checkpoint(checkpoint: dict[str, Any], n_told: int) -> None:
    if checkpoint.get("format") != CHECKPOINT_FORMAT or checkpoint.get("n_told") != n_told:
        raise StudyStateError(
            f"checkpoint is for {checkpoint.get('n_told')} told values, got "
            f"{n_told}; restore without a checkpoint to replay every fit")


def _checkpoint_solutions(checkpoint: dict[str, Any]) -> list[Solution]:
    return [Solution(s["outer"], tuple(s["theta"]), tuple(s["z"]),
                     None if s.get("z_var") is None else tuple(s["z_var"]))
            for s in checkpoint["solutions"]]
