"""Physics and optimal control of compliant SCARA peg insertion.

This package imports only :mod:`numpy` and :mod:`casadi`. Everything is in SI units
(m, s, N, rad, kg, N·m/rad) at its public boundary; scaled units live inside the
integrators and the NLP only.
"""

from solver.errors import (
    InfeasibleProblem,
    InvalidParameter,
    MisalignmentTooLarge,
    NotConverged,
    SelfLockingChamfer,
    SingularConfiguration,
    SolverError,
)
from solver.params import Chamfer, RobotParams, ibm7545

__all__ = [
    "Chamfer",
    "InfeasibleProblem",
    "InvalidParameter",
    "MisalignmentTooLarge",
    "NotConverged",
    "RobotParams",
    "SelfLockingChamfer",
    "SingularConfiguration",
    "SolverError",
    "ibm7545",
]
