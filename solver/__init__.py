"""Physics and optimal control of compliant SCARA peg insertion.

This package imports only :mod:`numpy` and :mod:`casadi`. Everything is in SI units
(m, s, N, rad, kg, N·m/rad) at its public boundary; scaled units live inside the
integrators and the NLP only.
"""

import os

# CasADi's bundled OpenBLAS (behind IPOPT/MUMPS) busy-waits its worker threads: on two cores
# that made solves 1.5-3x slower and burnt a core in sched_yield (measured with strace). The
# matrices here are small; one thread is fastest. Must be set before the plugin loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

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
