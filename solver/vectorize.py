"""Evaluate a CasADi SX function on many points at once with numpy.

CasADi evaluates a mapped function point by point: ~2 µs per point for the verifier's contact
force (253 operations as built, 32 of them trigonometric), whether interpreted, JIT-compiled or
thread-mapped (measured: 25-32 ms for 12,288 points in every variant; the thread map did not
run faster on two cores). The same algorithm run once over numpy arrays, one operation at a
time for all points, costs ~10 ns per point and operation, several times less. The algorithm
is CasADi's own (its instruction list), so nothing is written twice; an operation not listed
in ``_UNARY`` or ``_BINARY`` is refused when the evaluator is built, never guessed.

The instruction list is CasADi's after its common-subexpression elimination (``casadi.cse``):
the verifier's contact force is 253 instructions as built and 190 after it, its trigonometric
ones 32 and 16 (the forward kinematics repeats each joint's sine and cosine), and numpy's sine
of an array costs as much as 30 multiplications of it. cse also simplifies what merging
reveals (u − u to 0, u/u to 1, which turns a NaN of log(0)/log(0) into 1), so the guarantee is
per function, and tests/test_vectorize.py holds each one the verifier and the step responses
evaluate this way to the function as built: on random, zero, infinite and NaN inputs to
1e-12 with NaN where NaN, and the verifier's forces and rates to the bit on random states.
The ODEs the integrators compile after the same elimination (``solver.model.eliminated``) are
held to the written ones to the bit there too.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from solver.constants import VECTORIZE_BLOCK_POINTS

_Array = np.ndarray | float

_UNARY: dict[int, Callable[[_Array], _Array]] = {
    ca.OP_ASSIGN: lambda a: a,
    ca.OP_NEG: np.negative,
    ca.OP_SQ: np.square,
    ca.OP_TWICE: lambda a: 2.0 * a,
    ca.OP_SQRT: np.sqrt,
    ca.OP_EXP: np.exp,
    ca.OP_LOG: np.log,
    ca.OP_SIN: np.sin,
    ca.OP_COS: np.cos,
    ca.OP_TAN: np.tan,
    ca.OP_ASIN: np.arcsin,
    ca.OP_ACOS: np.arccos,
    ca.OP_ATAN: np.arctan,
    ca.OP_SINH: np.sinh,
    ca.OP_COSH: np.cosh,
    ca.OP_TANH: np.tanh,
    ca.OP_FABS: np.abs,
    ca.OP_SIGN: np.sign,
    ca.OP_FLOOR: np.floor,
    ca.OP_CEIL: np.ceil,
    ca.OP_INV: np.reciprocal,
    ca.OP_NOT: lambda a: np.where(a == 0, 1.0, 0.0),
}
_BINARY: dict[int, Callable[[_Array, _Array], _Array]] = {
    ca.OP_ADD: np.add,
    ca.OP_SUB: np.subtract,
    ca.OP_MUL: np.multiply,
    ca.OP_DIV: np.divide,
    ca.OP_POW: np.power,
    ca.OP_CONSTPOW: np.power,
    ca.OP_FMIN: np.fmin,
    ca.OP_FMAX: np.fmax,
    ca.OP_ATAN2: np.arctan2,
    ca.OP_HYPOT: np.hypot,
    ca.OP_COPYSIGN: np.copysign,
    ca.OP_LT: lambda a, b: np.where(a < b, 1.0, 0.0),
    ca.OP_LE: lambda a, b: np.where(a <= b, 1.0, 0.0),
    ca.OP_EQ: lambda a, b: np.where(a == b, 1.0, 0.0),
    ca.OP_NE: lambda a, b: np.where(a != b, 1.0, 0.0),
    ca.OP_AND: lambda a, b: np.where((a != 0) & (b != 0), 1.0, 0.0),
    ca.OP_OR: lambda a, b: np.where((a != 0) | (b != 0), 1.0, 0.0),
    # CasADi's if_else_zero(c, x) is 0 where c is false, even where x is inf or NaN
    ca.OP_IF_ELSE_ZERO: lambda c, x: np.where(c != 0, x, 0.0),
}


class Vectorized:
    """An SX function evaluated over n points by numpy, one instruction for all points.

    Parameters
    ----------
    f : casadi.Function
        An SXFunction with dense column-vector inputs and outputs.

    Calling it with one array per input, each of shape (nnz,) (the same for every point),
    (nnz, n), or (n,) for a scalar input, returns one (nnz_out, n) array per output (n = 1 if
    nothing varies).
    """

    def __init__(self, f: ca.Function) -> None:
        if not f.is_a("SXFunction"):
            raise TypeError(f"{f.name()}: only SX functions can be vectorised")
        self.source = f  # the CasADi function itself (for cross-checks)
        self.name = f.name()
        f = ca.Function(f.name(), f.sx_in(), ca.cse(f.call(f.sx_in())),
                        f.name_in(), f.name_out())
        self.n_in, self.n_out = f.n_in(), f.n_out()
        self.sizes_in = [f.nnz_in(i) for i in range(self.n_in)]
        self.sizes_out = [f.nnz_out(i) for i in range(self.n_out)]
        program: list[tuple[int, tuple[int, ...], tuple[int, ...], float]] = []
        for k in range(f.n_instructions()):
            op = f.instruction_id(k)
            if op not in _UNARY and op not in _BINARY and op not in (
                    ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST):
                raise NotImplementedError(f"{self.name}: CasADi operation {op} not vectorised")
            const = f.instruction_constant(k) if op == ca.OP_CONST else 0.0
            program.append((op, tuple(f.instruction_input(k)), tuple(f.instruction_output(k)),
                            float(const)))
        self._program = program
        self._work = f.sz_w()

    def __call__(self, *args: np.ndarray | float) -> list[np.ndarray]:
        if len(args) != self.n_in:
            raise ValueError(f"{self.name}: {self.n_in} inputs expected, got {len(args)}")
        inputs: list[np.ndarray] = []
        n = 1
        for i, (a, size) in enumerate(zip(args, self.sizes_in, strict=True)):
            arr = np.asarray(a, dtype=float)
            if arr.ndim <= 1:  # (size,): the same at every point; (n,) for a scalar input
                arr = arr.reshape(size, 1) if arr.size == size else arr.reshape(1, -1)
            if arr.ndim != 2 or arr.shape[0] != size:
                raise ValueError(f"{self.name}: input {i} must have {size} rows, "
                                 f"got shape {np.shape(a)}")
            if arr.shape[1] != 1:
                if n not in (1, arr.shape[1]):
                    raise ValueError(f"{self.name}: input {i} has {arr.shape[1]} points, "
                                     f"another has {n}")
                n = arr.shape[1]
            inputs.append(arr)
        if n <= VECTORIZE_BLOCK_POINTS:  # most calls: one block, no copy
            return self._run(inputs, n)
        out = [np.zeros((size, n)) for size in self.sizes_out]
        # in blocks of points: one operation over all of a verification's 74k samples read and
        # wrote 1.7 MB, out of the caches; the verifier's contact force took 24.5 ms in one go
        # and 13.4 in blocks of 16,384 (the same values: every operation is per point)
        for start in range(0, n, VECTORIZE_BLOCK_POINTS):
            stop = min(n, start + VECTORIZE_BLOCK_POINTS)
            part = [a if a.shape[1] == 1 else a[:, start:stop] for a in inputs]
            for o, block in zip(out, self._run(part, stop - start), strict=True):
                o[:, start:stop] = block
        return out

    def _run(self, inputs: list[np.ndarray], n: int) -> list[np.ndarray]:
        """The program on ``inputs`` (each (size, n) or (size, 1)): the outputs (size, n)."""
        w: list[_Array] = [0.0] * self._work
        out = [np.zeros((size, n)) for size in self.sizes_out]
        with np.errstate(all="ignore"):  # CasADi's IEEE semantics: inf and NaN, no warnings
            for op, i_in, i_out, const in self._program:
                if op == ca.OP_INPUT:
                    col = inputs[i_in[0]][i_in[1]]
                    w[i_out[0]] = float(col[0]) if col.size == 1 else col
                elif op == ca.OP_OUTPUT:
                    out[i_out[0]][i_out[1]] = w[i_in[0]]
                elif op == ca.OP_CONST:
                    w[i_out[0]] = const
                elif op in _BINARY:
                    w[i_out[0]] = _BINARY[op](w[i_in[0]], w[i_in[1]])
                else:
                    w[i_out[0]] = _UNARY[op](w[i_in[0]])
        return out


__all__ = ["Vectorized"]
