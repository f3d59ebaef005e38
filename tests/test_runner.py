"""The batch runner's one failure rule (ctxcore/runner.py), on real executors where one can
produce the fault, and on a scripted executor for the broker's faults (a lost batch, an
unreachable broker), which the Celery tests of test_reliability.py inject for real."""

from __future__ import annotations

import threading
import time
from concurrent import futures

import numpy as np
import pytest

from ctxcore import shared
from ctxcore.errors import BatchLost, ExecutorUnavailable, ObjectiveError
from ctxcore.executors import (
    Batch,
    BatchOutcome,
    InProcessExecutor,
    ProcessPoolExecutor,
    Run,
    _manager_thread,
    results_of,
    run_batch,
)
from ctxcore.runner import BatchRunner, Job, MemorySink, RunFailed


def _square(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    return {"value": float(z[0] ** 2 + theta[0] + seed), "seed": float(seed)}


def _jobs(n: int, per: int = 2) -> list[Job[int]]:
    return [Job(i, Batch.repeat(_square, [0.5], [1.0], range(i * per, (i + 1) * per)))
            for i in range(n)]


class Scripted(InProcessExecutor):
    """Runs batches in process, but fails the first submissions as scripted: ``faults`` maps a
    job's first seed to a list of exceptions, one per submission, raised before it runs
    (``ExecutorUnavailable`` from ``submit``, anything else from the future)."""

    def __init__(self, faults: dict[int, list[BaseException]]) -> None:
        self.faults = {k: list(v) for k, v in faults.items()}
        self.submits: list[int] = []

    def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
        first = batch.runs[0].seed
        self.submits.append(first)
        todo = self.faults.get(first)
        exc = todo.pop(0) if todo else None
        if isinstance(exc, ExecutorUnavailable):
            raise exc
        fut: futures.Future[BatchOutcome] = futures.Future()
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(run_batch(batch))
        return fut


def test_results_come_back_in_batch_order_whatever_the_window():
    for window in (None, 1, 2):
        sink: MemorySink[int] = MemorySink()
        report = BatchRunner(InProcessExecutor(), window=window).run(_jobs(3), sink)
        assert report.stored == 3 and not report.interrupted
        assert [r["seed"] for r in results_of(sink.outcomes)] == [0, 1, 2, 3, 4, 5]
        # value = z² + θ + seed, in closed form
        assert [r["value"] for r in results_of(sink.outcomes)] == [1.25 + s for s in range(6)]


def test_a_failing_attempt_is_retried_then_the_run_fails_with_the_last_reason():
    err = ObjectiveError("objective raised at seed 2: RuntimeError: diverged")
    ex = Scripted({2: [err, err]})
    sink: MemorySink[int] = MemorySink()
    BatchRunner(ex, attempts=3).run(_jobs(2), sink)  # 2 failures, the 3rd attempt succeeds
    assert ex.submits.count(2) == 3 and sink.attempts[1] == 3
    assert [(k, a) for k, a, _ in sink.failures] == [(1, 1), (1, 2)]

    ex = Scripted({2: [err] * 3})
    sink = MemorySink()
    with pytest.raises(RunFailed) as info:
        BatchRunner(ex, attempts=3).run(_jobs(2), sink)
    assert info.value.key == 1 and info.value.attempts == 3
    assert str(info.value) == f"batch 1 failed 3 times; last: {err}"
    assert 0 in sink.outcomes  # what was stored stays stored


def test_with_on_failed_a_batch_that_uses_up_its_attempts_fails_its_group_only():
    """Two evaluations' batches in one run: evaluation 0's second batch fails every attempt
    while its first batch and evaluation 1's second batch are still in flight. Evaluation 0 is
    failed and its pending batch cancelled; evaluation 1's in-flight batch is neither
    resubmitted nor charged an attempt (before, it was cancelled with the run and resubmitted
    as its second attempt)."""
    err = ObjectiveError("objective raised at seed 2: RuntimeError: diverged")
    held: dict[int, futures.Future[BatchOutcome]] = {}

    class Held(Scripted):  # seeds 0 and 6 start batches that finish only when released
        def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
            first = batch.runs[0].seed
            if first in (0, 6):
                self.submits.append(first)
                held[first] = futures.Future()
                self.batches = {**getattr(self, "batches", {}), first: batch}
                return held[first]
            return super().submit(batch)

    ex = Held({2: [err] * 3})
    jobs = [Job((g, b), Batch.repeat(_square, [0.5], [1.0], range(s, s + 2)))
            for g, b, s in ((0, 0, 0), (0, 1, 2), (1, 0, 4), (1, 1, 6))]
    failed: list[tuple[tuple[int, int], RunFailed]] = []

    def on_failed(key: tuple[int, int], exc: RunFailed) -> None:
        failed.append((key, exc))
        held[6].set_result(run_batch(ex.batches[6]))  # evaluation 1's batch finishes after

    sink: MemorySink[tuple[int, int]] = MemorySink()
    report = BatchRunner(ex, attempts=3).run(jobs, sink, on_failed=on_failed,
                                             group=lambda key: key[0])
    assert [(k, e.attempts, e.reason) for k, e in failed] == [((0, 1), 3, str(err))]
    assert sorted(sink.outcomes) == [(1, 0), (1, 1)] and report.stored == 2
    assert held[0].cancelled()  # evaluation 0's pending batch was dropped
    assert ex.submits.count(6) == 1 and sink.attempts[(1, 1)] == 1
    assert ex.submits.count(2) == 3
    # evaluation 1's values in closed form: z² + θ + seed
    assert [sink.outcomes[(1, b)].runs[i]["value"] for b in (0, 1) for i in (0, 1)] == \
        [1.25 + s for s in (4, 5, 6, 7)]


def test_a_lost_batch_is_resubmitted_without_counting():
    ex = Scripted({0: [BatchLost("broker restarted")] * 5})
    sink: MemorySink[int] = MemorySink()
    BatchRunner(ex, attempts=1).run(_jobs(1), sink)  # 1 attempt allowed, 5 losses survived
    assert ex.submits == [0] * 6 and sink.attempts[0] == 1 and not sink.failures
    assert results_of(sink.outcomes)[0]["value"] == 1.25


def test_other_executor_failures_count_as_attempts():
    ex = Scripted({0: [RuntimeError("task FAILURE: WorkerLostError")]})
    sink: MemorySink[int] = MemorySink()
    BatchRunner(ex, attempts=2).run(_jobs(1), sink)
    assert sink.failures == [(0, 1, "RuntimeError: task FAILURE: WorkerLostError")]


def test_an_unreachable_executor_is_waited_for_with_backoff():
    ex = Scripted({0: [ExecutorUnavailable("broker unreachable")] * 2})
    sink: MemorySink[int] = MemorySink()
    t0 = time.monotonic()
    BatchRunner(ex, attempts=1, poll=0.05).run(_jobs(1), sink)
    waited = time.monotonic() - t0
    assert ex.submits == [0, 0, 0] and 0 in sink.outcomes and not sink.failures
    assert waited >= 0.5 + 1.0  # 0.5 s, then 1 s


def test_should_stop_interrupts_a_wait_for_the_executor():
    ex = Scripted({0: [ExecutorUnavailable("down")] * 100})
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    report = BatchRunner(ex, should_stop=stop.is_set, poll=0.05).run(_jobs(1), MemorySink())
    assert report.interrupted and report.stored == 0


def _sleepy(z: np.ndarray, theta: np.ndarray, seed: int) -> float:
    time.sleep(float(z[0]))
    return float(seed)


def _pid_after(z: np.ndarray, theta: np.ndarray, seed: int) -> float:
    import os

    time.sleep(float(z[0]))
    return float(os.getpid())


def test_a_hung_batch_is_timed_out_from_its_start_and_its_process_killed():
    """One worker; a hung batch (60 s) queued behind a 0.8 s one, timeout 1.5 s. The timeout
    counts from the start of each batch: the first (0.8 s of running) passes although it was
    queued with the second; the hung one fails after 1.5 s of running, its process is killed
    (it does not keep the pool), and the pool runs the next batch at once; closing is quick."""
    import os

    pool = ProcessPoolExecutor(1)
    try:
        quick = Job(0, Batch(_pid_after, (Run((0.8,), (0.0,), 1),)))
        hung = Job(1, Batch(_pid_after, (Run((60.0,), (0.0,), 2),)))
        sink: MemorySink[int] = MemorySink()
        t0 = time.monotonic()
        with pytest.raises(RunFailed, match=r"batch 1 failed 1 times; last: batch timed out "
                                            r"after 1.5 s"):
            BatchRunner(pool, attempts=1, timeout=1.5, poll=0.05).run([quick, hung], sink)
        assert time.monotonic() - t0 < 10
        first_pid = int(sink.outcomes[0].runs[0]["value"])  # the hung batch ran in this process
        deadline = time.monotonic() + 10
        while True:  # killed (a zombie until the pool reaps it counts as gone)
            try:
                with open(f"/proc/{first_pid}/stat") as fh:
                    gone = fh.read().split()[2] == "Z"
            except FileNotFoundError:
                gone = True
            if gone or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert gone, "the hung batch's process is still running"
        out = pool.submit(Batch(_pid_after, (Run((0.0,), (0.0,), 3),))).result(60)
        assert int(out.runs[0]["value"]) != first_pid  # a fresh process of the new pool
    finally:
        t1 = time.monotonic()
        pool.close()
    assert time.monotonic() - t1 < 10
    assert os.getpid() != first_pid


def test_close_does_not_wait_for_a_hung_batch():
    pool = ProcessPoolExecutor(1)
    fut = pool.submit(Batch(_pid_after, (Run((60.0,), (0.0,), 1),)))
    t0 = time.monotonic()
    while not fut.running():
        assert time.monotonic() - t0 < 30
        time.sleep(0.05)
    t0 = time.monotonic()
    pool.close()
    assert time.monotonic() - t0 < 10


def test_close_lets_each_pools_manager_thread_end_first():
    """``close`` joins the manager threads of the live pool and of a replaced one. CPython
    3.11's exit hook wakes them through a pipe that each closes as it ends, without a lock, so
    an exit right after ``close`` (a Ctrl-C on ``ctx evaluate``) printed "OSError: [Errno 9]
    Bad file descriptor" with a traceback. Each thread is made to take 1 s to end."""
    pool = ProcessPoolExecutor(1)
    pool._replace_pool(pool._pool)  # as after a killed batch
    pool.submit(Batch(_pid_after, (Run((0.0,), (0.0,), 1),))).result(60)
    managers = [*pool._retired, _manager_thread(pool._pool)]
    assert len(managers) == 2 and all(m is not None for m in managers)
    for m in managers:
        def slow_end(end=m.join_executor_internals) -> None:
            time.sleep(1.0)
            end()
        m.join_executor_internals = slow_end
    pool.close()
    assert not [m for m in managers if m.is_alive()]


def test_an_objective_error_from_a_process_pool_names_the_seed():
    with ProcessPoolExecutor(1) as pool:
        job = Job(0, Batch.repeat(_raises_at_3, [0.0], [0.0], [1, 2, 3]))
        with pytest.raises(RunFailed, match="objective raised at seed 3: ValueError: bad seed"):
            BatchRunner(pool, attempts=2).run([job], MemorySink())


def _raises_at_3(z: np.ndarray, theta: np.ndarray, seed: int) -> float:
    if seed == 3:
        raise ValueError("bad seed")
    return 0.0


def _reads_shared(z: np.ndarray, theta: np.ndarray, seed: int) -> float:
    key = "".join(chr(int(c)) for c in z)
    return float(shared.load(key)["scale"]) * seed


def test_shared_payloads_reach_the_pool_processes_by_key():
    with ProcessPoolExecutor(1) as pool:
        key = pool.share({"scale": 2.5, "big": list(range(1000))})
        z = [float(ord(c)) for c in key]
        out = pool.submit(Batch.repeat(_reads_shared, z, [0.0], [2, 4])).result(60)
        assert [r["value"] for r in out.runs] == [5.0, 10.0]
    with pytest.raises(ObjectiveError, match="shared payload 0000 not found"):
        shared.load("0000")


def _gone(pid: int) -> bool:
    """No such process, or a zombie nobody has reaped yet (it holds no CPU or memory)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.timeout(120)
def test_pool_workers_end_when_their_parent_is_killed(tmp_path):
    """A killed ``ctx evaluate`` or ``ctx run`` (SIGKILL: no shutdown runs) leaves no pool
    process behind: each worker sees its parent gone within PARENT_POLL and exits."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from ctxcore.executors import PARENT_POLL

    root = Path(__file__).resolve().parent.parent
    script = (
        "import sys, time\n"
        "from ctxcore.executors import Batch, ProcessPoolExecutor\n"
        "from reliability_objectives import whoami\n"
        "pool = ProcessPoolExecutor(2)\n"
        "futs = [pool.submit(Batch.repeat(whoami, (0.0,), (0.0,), [i])) for i in range(8)]\n"
        "pids = {int(r['value']) for f in futs for r in f.result().runs}\n"
        "print(' '.join(map(str, sorted(pids))), flush=True)\n"
        "time.sleep(600)\n")
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{root / 'tests'}"}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=env,
                            cwd=tmp_path, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert pids and proc.pid not in pids and all(not _gone(p) for p in pids)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10 * PARENT_POLL + 10
        while not all(_gone(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert all(_gone(p) for p in pids), [p for p in pids if not _gone(p)]
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_lazy_source_is_dispatched_as_it_is_drawn():
    """A generator of jobs (a driver choosing requests one by one): each job is submitted
    before the next is drawn, and a result already in is stored before the next draw, so
    the draws overlap the runs; the results are those of the same jobs given as a list."""
    ex = Scripted({})
    sink: MemorySink[int] = MemorySink()
    seen: list[tuple[list[int], list[int]]] = []  # at each draw: (submitted, stored) so far

    def draw():
        for job in _jobs(4):
            seen.append((list(ex.submits), sorted(sink.outcomes)))
            yield job

    report = BatchRunner(ex, window=2).run(draw(), sink)
    assert report.stored == 4 and not report.interrupted
    assert seen == [([], []), ([0], [0]), ([0, 2], [0, 1]), ([0, 2, 4], [0, 1, 2])]
    listed: MemorySink[int] = MemorySink()
    BatchRunner(InProcessExecutor()).run(_jobs(4), listed)
    assert results_of(sink.outcomes) == results_of(listed.outcomes)


class Held(Scripted):
    """Runs batches in process; the futures of the jobs whose first seed is in ``hold`` stay
    pending until :meth:`release`."""

    def __init__(self, hold: set[int]) -> None:
        super().__init__({})
        self.hold, self.held = hold, []

    def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
        if batch.runs[0].seed not in self.hold:
            return super().submit(batch)
        self.submits.append(batch.runs[0].seed)
        fut: futures.Future[BatchOutcome] = futures.Future()
        self.held.append((fut, batch))
        return fut

    def release(self) -> None:
        for fut, batch in self.held:
            fut.set_result(run_batch(batch))


def test_the_batches_one_poll_finds_finished_reach_the_sink_in_one_call():
    """So that a store writes them in one transaction (``Store.store_batch_results``)."""
    ex = Held(hold={0, 2, 4})

    class Calls(MemorySink[int]):
        def __init__(self) -> None:
            super().__init__()
            self.calls: list[list[int]] = []

        def stored_many(self, items: list[tuple[int, BatchOutcome]]) -> None:
            self.calls.append(sorted(k for k, _ in items))
            super().stored_many(items)

    sink = Calls()

    def draw():
        yield from _jobs(4)  # job 3 (seeds 6, 7) is not held: done at its submission
        ex.release()  # the three held ones end together, before the next poll

    report = BatchRunner(ex).run(draw(), sink)
    assert sink.calls == [[3], [0, 1, 2]] and report.stored == 4
    assert [r["seed"] for r in results_of(sink.outcomes)] == list(range(8))


def test_the_jobs_a_freed_window_lets_in_are_recorded_dispatched_in_one_call():
    """So that a store marks them in one transaction (``Store.mark_dispatched_many``)."""
    ex = Held(hold={0, 2})

    class Calls(MemorySink[int]):
        def __init__(self) -> None:
            super().__init__()
            self.many: list[list[int]] = []

        def dispatched_many(self, items: list[tuple[int, bool]]) -> list[int]:
            self.many.append([k for k, _ in items])
            return super().dispatched_many(items)

    sink = Calls()

    def draw():
        yield from _jobs(4)  # jobs 0 and 1 fill the window of 2; 2 and 3 wait in the queue
        ex.release()  # both end together: two slots free at one turn

    report = BatchRunner(ex, window=2).run(draw(), sink)
    assert sink.many == [[2, 3]] and report.stored == 4
    assert sink.attempts == {0: 1, 1: 1, 2: 1, 3: 1}
    assert [r["seed"] for r in results_of(sink.outcomes)] == list(range(8))


def test_a_lazy_source_is_drawn_ahead_of_a_full_window():
    """With the window full the runner still draws (the next request is chosen while the
    batches in flight run) and queues what it drew until a slot frees."""
    ex = Held(hold={0})
    sink: MemorySink[int] = MemorySink()
    seen: list[list[int]] = []

    def draw():
        for job in _jobs(3):
            seen.append(list(ex.submits))
            yield job
        ex.release()  # every draw is over before job 0 ends

    report = BatchRunner(ex, window=1).run(draw(), sink)
    assert seen == [[], [0], [0]]  # jobs 1 and 2 drawn while job 0 held the only slot
    assert ex.submits == [0, 2, 4] and report.stored == 3
    assert [r["seed"] for r in results_of(sink.outcomes)] == [0, 1, 2, 3, 4, 5]


def test_a_failed_group_is_not_drawn_on():
    """A batch that used up its attempts drops its group: the later jobs of that group drawn
    from a lazy source are never submitted; the other groups run."""
    err = ObjectiveError("objective raised at seed 0: RuntimeError: diverged")
    ex = Scripted({0: [err]})
    sink: MemorySink[tuple[int, int]] = MemorySink()
    failed: list[tuple[int, int]] = []

    def draw():
        for g in range(2):
            for b in range(3):
                seed = 10 * g + b
                yield Job((g, b), Batch.repeat(_square, [0.5], [1.0], [seed]))

    report = BatchRunner(ex, attempts=1).run(draw(), sink, group=lambda key: key[0],
                                             on_failed=lambda key, exc: failed.append(key))
    assert failed == [(0, 0)] and ex.submits == [0, 10, 11, 12]
    assert sorted(sink.outcomes) == [(1, 0), (1, 1), (1, 2)] and report.stored == 3


def test_drawing_past_many_batches_in_flight_does_not_poll_them_after_every_draw(monkeypatch):
    """20,000 one-run jobs drawn lazily while every batch stays in flight (held until the
    last draw): beyond DRAW_POLL_FLIGHT in flight the runner polls at most once per ``poll``,
    so the polls stay far below one per draw (each looks at every batch: quadratic)."""
    import ctxcore.runner as runner_mod

    n = 20_000
    ex = Held(hold=set(range(n)))
    waits = []
    real_wait = futures.wait

    def counting_wait(fs, *args, **kwargs):
        waits.append(len(fs))
        return real_wait(fs, *args, **kwargs)

    monkeypatch.setattr(runner_mod.futures, "wait", counting_wait)

    def draw():
        for i in range(n):
            yield Job(i, Batch.repeat(_square, [0.5], [1.0], [i]))
        ex.release()

    sink: MemorySink[int] = MemorySink()
    report = BatchRunner(ex).run(draw(), sink)
    assert report.stored == n and len(ex.submits) == n
    assert runner_mod.DRAW_POLL_FLIGHT < len(waits) < 2_000  # one per draw would be 20,000
    assert [r["seed"] for r in results_of(sink.outcomes)] == list(range(n))


class Manual(InProcessExecutor):
    """Every batch stays pending until the test finishes it (``finish``); records how many
    were in flight at each submission."""

    def __init__(self) -> None:
        self.pending: list[tuple[futures.Future[BatchOutcome], Batch]] = []
        self.flight_at_submit: list[int] = []
        self.done = 0
        self.lock = threading.Lock()

    def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
        fut: futures.Future[BatchOutcome] = futures.Future()
        with self.lock:
            self.flight_at_submit.append(len(self.pending) - self.done + 1)
            self.pending.append((fut, batch))
        return fut

    def finish(self, k: int) -> None:
        with self.lock:
            todo = self.pending[self.done:self.done + k]
            self.done += len(todo)
        for fut, batch in todo:
            fut.set_result(run_batch(batch))


def test_a_window_function_is_read_at_every_turn():
    """``window=f``: never more than ``f()`` batches in flight, and ``f`` is read again as the
    runner turns: a share that grows lets more in at once, one that shrinks lets none in
    until the flight is below it (a study's share of the workers as studies come and go)."""
    ex, share = Manual(), [3]
    sink: MemorySink[int] = MemorySink()
    done = threading.Event()
    thread = threading.Thread(target=lambda: (BatchRunner(ex, window=lambda: share[0], poll=0.01)
                                              .run(_jobs(12), sink), done.set()), daemon=True)

    def submitted(n: int) -> None:
        deadline = time.monotonic() + 30
        while len(ex.pending) < n:
            assert time.monotonic() < deadline, (len(ex.pending), n)
            time.sleep(0.005)
        time.sleep(0.1)  # nothing more may come in meanwhile
        assert len(ex.pending) == n

    thread.start()
    submitted(3)
    share[0] = 6
    submitted(6)
    share[0] = 2
    ex.finish(3)  # 3 in flight, above the share of 2: none submitted
    submitted(6)
    ex.finish(2)  # 1 in flight: one more
    submitted(7)
    while not done.is_set():  # the rest one share at a time
        ex.finish(1)
        time.sleep(0.02)
    thread.join(10)
    assert ex.flight_at_submit == [1, 2, 3, 4, 5, 6, 2] + [2] * 5
    assert [r["seed"] for r in results_of(sink.outcomes)] == list(range(24))


def test_a_source_yielding_none_waits_for_a_result_before_drawing_again():
    """A lazy source may yield ``None`` (an asynchronous study with every slot in flight):
    the runner then waits for a batch to finish and draws again, without spinning on the
    source, and the next job it gives is submitted at once."""
    ex = Manual()
    sink: MemorySink[int] = MemorySink()
    jobs = _jobs(3)
    draws: list[int] = []  # batches stored when each None was drawn

    def source():
        yield jobs[0]
        yield jobs[1]
        while len(sink.outcomes) < 1:  # both in flight: nothing until one is stored
            draws.append(len(sink.outcomes))
            yield None
        yield jobs[2]

    done = threading.Event()
    thread = threading.Thread(target=lambda: (BatchRunner(ex, poll=1.0).run(source(), sink),
                                              done.set()), daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while len(ex.pending) < 2:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    time.sleep(2.5)  # the runner waits on the flight (poll 1 s), not on the source
    assert 1 <= len(draws) <= 4 and len(ex.pending) == 2
    t0 = time.monotonic()
    ex.finish(1)
    while len(ex.pending) < 3:  # job 2 drawn and submitted as soon as job 0 was stored
        assert time.monotonic() - t0 < 0.8  # not a poll's wait
        time.sleep(0.005)
    ex.finish(2)
    assert done.wait(10)
    thread.join(10)
    assert set(sink.outcomes) == {0, 1, 2} and draws == [0] * len(draws)
