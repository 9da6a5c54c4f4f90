"""A job's time limit and stop request, honoured by the solver where it can stop cleanly.

A worker runs each job inside :func:`time_limit`. The solver calls :func:`check` between its
steps (every IPOPT iteration, through :class:`solver.nlp.IpoptStop`; every integrator call of
the verifier and the step responses; every attempt of the planning loop; every step of the
NLP's initial simulation), so a job past its limit, or one whose client has gone, ends within
one such step (or the fraction of a second of its answer after the last one) with
:class:`~solver.errors.TimeLimitExceeded` or :class:`~solver.errors.Cancelled`. The worker
keeps its built solvers. Killing it instead (the pool's fallback) costs a rebuild of tens of
seconds, and in a single-process server nothing can kill the solving thread.

A plan also has a softer deadline, :func:`answer_by`: past it the optimiser stops (IPOPT at
its next iteration, the planning loop before its next attempt) and the planner answers with
what it has, verified as always; nothing raises. The service sets it inside the hard limit,
with room left for the answer's verification and baselines (app.jobs), so that a plan is
answered within its admitted time rather than cut off with a timeout.

Both live in context variables, so each thread sees only its own job's. Outside
:func:`time_limit` and :func:`answer_by` nothing is ever stopped. :class:`Background` runs a
part of a job in a thread of its own under the same two, and stops it when the job no longer
wants it.
"""

from __future__ import annotations

import contextvars
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Generic, TypeVar

from solver.errors import Cancelled, InvalidParameter, TimeLimitExceeded

_T = TypeVar("_T")


@dataclass(frozen=True)
class _Budget:
    deadline: float | None  # time.monotonic() at which the job is out of time
    seconds: float | None  # the limit as given, for the message
    stop: Callable[[], bool] | None  # True once the job's answer is no longer wanted


class _Due:
    """An answer-by time: time.monotonic() by which optimisers answer, and the seconds given
    (for messages). Mutable, so that whoever started a :class:`Background` can move it."""

    def __init__(self, seconds: float, stated: float | None = None) -> None:
        if not (seconds > 0 and seconds < float("inf")):
            raise InvalidParameter("the answer-by time must be positive and finite",
                                   field="seconds")
        self.at = time.monotonic() + seconds
        self.seconds = seconds if stated is None else stated


class _Threads:
    """How many threads a part of a job may keep busy at once (None: as many as it has)."""

    def __init__(self, count: int | None) -> None:
        if count is not None and count < 1:
            raise InvalidParameter("a thread allowance must be at least 1", field="threads")
        self.count = count


_BUDGET: ContextVar[_Budget | None] = ContextVar("solver_budget", default=None)
_ANSWER_BY: ContextVar[_Due | None] = ContextVar("solver_answer_by", default=None)
_THREADS: ContextVar[_Threads | None] = ContextVar("solver_threads", default=None)


@contextmanager
def time_limit(seconds: float | None = None,
               stop: Callable[[], bool] | None = None, *,
               stated: float | None = None) -> Iterator[None]:
    """Run the enclosed solver calls under a time limit (s, None for none) and a stop request.

    ``stop`` is polled at every check, so it must be cheap (e.g. ``Event.is_set``).
    ``stated`` (s) is the limit the message names, where ``seconds`` is what is left of it
    (a job that waited in a queue); default ``seconds``.
    """
    if seconds is not None and not seconds > 0:
        raise InvalidParameter("the time limit must be positive", field="seconds")
    deadline = None if seconds is None else time.monotonic() + seconds
    token = _BUDGET.set(_Budget(deadline, seconds if stated is None else stated, stop))
    try:
        yield
    finally:
        _BUDGET.reset(token)


def check() -> None:
    """Raise if the current job is past its time limit (first: a pool that answered the
    timeout also asks the job to stop) or was asked to stop."""
    budget = _BUDGET.get()
    if budget is None:
        return
    if budget.deadline is not None and time.monotonic() > budget.deadline:
        raise TimeLimitExceeded(f"the solve exceeded the time limit of {budget.seconds:g} s")
    if budget.stop is not None and budget.stop():
        raise Cancelled("the solve was stopped: its answer is no longer wanted")


def exhausted() -> bool:
    """Whether :func:`check` would raise (without raising)."""
    try:
        check()
    except (Cancelled, TimeLimitExceeded):
        return True
    return False


def remaining() -> float | None:
    """Seconds left before the current job's time limit (None: no limit; may be negative)."""
    budget = _BUDGET.get()
    if budget is None or budget.deadline is None:
        return None
    return budget.deadline - time.monotonic()


@contextmanager
def answer_by(seconds: float | None, *, stated: float | None = None) -> Iterator[None]:
    """Within: optimisers stop once ``seconds`` (s from now; None for never) have passed and
    answer with their best so far (:func:`overdue`). Unlike :func:`time_limit`, nothing is
    raised: the caller decides what its answer is. ``stated`` (s) is the budget messages name
    where ``seconds`` is what is left of it; default ``seconds``."""
    token = _ANSWER_BY.set(None if seconds is None else _Due(seconds, stated))
    try:
        yield
    finally:
        _ANSWER_BY.reset(token)


def overdue() -> bool:
    """Whether the :func:`answer_by` time has passed."""
    due = _ANSWER_BY.get()
    return due is not None and time.monotonic() > due.at


def answer_seconds() -> float | None:
    """The budget the enclosing :func:`answer_by` states, s (None outside one)."""
    due = _ANSWER_BY.get()
    return None if due is None else due.seconds


def threads() -> int | None:
    """How many threads the current part of a job may keep busy (None: no allowance set, as
    many as it has; :class:`Background` sets one)."""
    allowed = _THREADS.get()
    return None if allowed is None else allowed.count


@contextmanager
def _also_stop(flag: Callable[[], bool]) -> Iterator[None]:
    """Within: :func:`check` also stops when ``flag()`` is true, under the same time limit."""
    outer = _BUDGET.get()
    given = None if outer is None else outer.stop
    stop = flag if given is None else (lambda: flag() or given())
    token = _BUDGET.set(_Budget(None if outer is None else outer.deadline,
                                None if outer is None else outer.seconds, stop))
    try:
        yield
    finally:
        _BUDGET.reset(token)


class Background(Generic[_T]):
    """``work()`` run at once in a thread of its own, beside the caller: a part of a job that
    does not need the caller's result (the best constant speed, while the plan is optimised).

    It runs in a copy of the caller's context, so under the caller's time limit and stop
    request (:func:`time_limit`), and it stops as they say. ``answer_seconds`` gives it an
    answer-by time of its own (:func:`answer_by`; None: the caller's, if any), ``threads`` a
    thread allowance (:func:`threads`; the verifier integrates on that many lanes): 1 keeps
    the work to one core, the other left to the caller while both run. Once the caller is done,
    :meth:`widen` gives the work what it would have had after the caller: a later answer-by
    time, more threads.

    :meth:`result` waits for it and returns its value or raises its exception (``seconds``:
    its wall time). :meth:`abandon` asks it to stop at its next :func:`check` and waits
    until it has, so that a job that failed leaves nothing running (the thread is not a
    daemon: a job never ends with work of its own still going). As a context manager it
    abandons the work when an exception leaves the block (the caller's part failed).
    """

    def __init__(self, work: Callable[[], _T], *, answer_seconds: float | None = None,
                 threads: int | None = None, name: str = "job-background") -> None:
        self._unwanted = threading.Event()
        self._value: _T | None = None
        self._error: BaseException | None = None
        self.seconds = math.nan
        context = contextvars.copy_context()
        self._due = None if answer_seconds is None else _Due(answer_seconds)
        if self._due is not None:
            context.run(_ANSWER_BY.set, self._due)
        self._threads = _Threads(threads)
        context.run(_THREADS.set, self._threads)

        def run() -> None:
            start = time.monotonic()
            try:
                with _also_stop(self._unwanted.is_set):
                    self._value = work()
            except BaseException as exc:  # handed to result(), raised there
                self._error = exc
            finally:
                self.seconds = time.monotonic() - start

        self._thread = threading.Thread(target=context.run, args=(run,), name=name)
        self._thread.start()

    def __enter__(self) -> Background[_T]:
        return self

    def __exit__(self, kind: type[BaseException] | None, *_: object) -> None:
        if kind is not None:
            self.abandon()  # nothing of a failed job keeps running

    def widen(self, answer_seconds: float | None = None) -> None:
        """The caller is done: the work may use every thread it has, and answer by
        ``answer_seconds`` from now where that is later than its own answer-by time (None:
        keep it)."""
        self._threads.count = None
        if self._due is not None and answer_seconds is not None:
            later = _Due(answer_seconds)
            if later.at > self._due.at:
                self._due.at, self._due.seconds = later.at, self._due.seconds + (
                    later.at - self._due.at)

    def result(self) -> _T:
        """Wait for ``work()`` and return what it returned (or raise what it raised)."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value  # type: ignore[return-value]

    def abandon(self) -> None:
        """Ask ``work()`` to stop (:class:`~solver.errors.Cancelled` at its next check) and
        wait until it has. :meth:`result` then raises that (or gives what it finished with,
        had it finished first)."""
        self._unwanted.set()
        self._thread.join()
