"""A job's time limit and stop request, honoured by the solver where it can stop cleanly.

A worker runs each job inside :func:`time_limit`. The solver calls :func:`check` between its
steps (every IPOPT iteration, through :class:`solver.nlp.IpoptStop`; every integrator call of
the verifier and the step responses; every attempt of the planning loop; every step of the
NLP's initial simulation), so a job past its limit, or one whose client has gone, ends within
one such step (or the fraction of a second of its answer after the last one) with
:class:`~solver.errors.TimeLimitExceeded` or :class:`~solver.errors.Cancelled`. The worker
keeps its built solvers. Killing it instead (the pool's fallback) costs a rebuild of tens of
seconds, and in a single-process server nothing can kill the solving thread.

The limit lives in a context variable, so each thread sees only its own job's. Outside
:func:`time_limit` nothing is ever stopped.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

from solver.errors import Cancelled, InvalidParameter, TimeLimitExceeded


@dataclass(frozen=True)
class _Budget:
    deadline: float | None  # time.monotonic() at which the job is out of time
    seconds: float | None  # the limit as given, for the message
    stop: Callable[[], bool] | None  # True once the job's answer is no longer wanted


_BUDGET: ContextVar[_Budget | None] = ContextVar("solver_budget", default=None)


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
