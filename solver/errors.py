"""The solver's exception hierarchy.

Every error names the argument (or the physical reason) it is about, so that the web layer can
map it to a response with a field path and a machine-readable code without parsing messages.
"""

from __future__ import annotations


class SolverError(Exception):
    """Base class of every error raised on purpose by :mod:`solver`.

    Attributes
    ----------
    code : str
        Stable, machine-readable identifier (snake case), e.g. ``"self_locking_chamfer"``.
    field : str or None
        Dotted name of the offending argument where one is to blame, e.g. ``"joint_stiffness[1]"``.
    """

    code = "solver_error"

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidParameter(SolverError, ValueError):
    """A number is outside its physical domain (negative mass, non-finite value, bad shape)."""

    code = "invalid_parameter"


class SingularConfiguration(InvalidParameter):
    """The hand Jacobian J_H is rank-deficient at θ0: the arm has no lateral compliance matrix."""

    code = "singular_configuration"


class TooExpensive(InvalidParameter):
    """Valid, but its estimated cost is over the per-request budget (the fields that drive it
    are named in the message)."""

    code = "too_expensive"


class InfeasibleProblem(SolverError, ValueError):
    """The request is valid but physically impossible: no insertion plan exists."""

    code = "infeasible_problem"


class UnreachableHole(InfeasibleProblem):
    """The hole is outside the arm's workspace, or so near its boundary that the arm is singular."""

    code = "unreachable_hole"


class SelfLockingChamfer(InfeasibleProblem):
    """tan α ≤ μ: friction cancels the lateral push of the chamfer (Eq. 1), the peg jams."""

    code = "self_locking_chamfer"


class MisalignmentTooLarge(InfeasibleProblem):
    """In some direction ψ the arm's static deflection at the force bound is smaller than e."""

    code = "misalignment_too_large"


class InsertionTooSlow(InfeasibleProblem):
    """The limits make the chamfer stage longer than MAX_STAGE_DURATION (a unit slip?)."""

    code = "insertion_too_slow"


class NotConverged(SolverError, RuntimeError):
    """A numerical method did not converge (integrator or NLP); carries its status."""

    code = "not_converged"

    def __init__(self, message: str, *, status: str = "failed", field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.status = status


class Stopped(Exception):
    """Base of the two ways a job is stopped from outside (:func:`solver.budget.time_limit`).

    Deliberately not a :class:`SolverError`: code that handles a solver failure (an
    integrator that failed, a plot left out) must never swallow a stop; only the job's runner
    catches it. Same ``code`` and ``message`` attributes.
    """

    code = "stopped"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message
        self.field: str | None = None


class TimeLimitExceeded(Stopped):
    """The job ran past its time limit and stopped."""

    code = "timeout"


class Cancelled(Stopped):
    """The job was asked to stop: nobody awaits its answer."""

    code = "cancelled"
