"""solver.vectorize: numpy evaluation of CasADi's own instruction list agrees with CasADi."""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np
import pytest

from solver import response, verify
from solver.params import Chamfer, ibm7545
from solver.vectorize import Vectorized
from solver.verify import _force_function, chamfer_vector


def _casadi(f: ca.Function, n: int, *args: np.ndarray | float) -> list[np.ndarray]:
    out = f.map(n)(*args)
    return [np.array(o) for o in (out if isinstance(out, tuple) else [out])]


def test_every_listed_operation_matches_casadi() -> None:
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    exprs = [-x, x * x, 2 * x, ca.sqrt(ca.fabs(x)), ca.exp(x), ca.log(ca.fabs(x) + 1),
             ca.sin(x), ca.cos(x), ca.tan(x), ca.asin(ca.tanh(x)), ca.acos(ca.tanh(y)),
             ca.atan(x), ca.sinh(x), ca.cosh(x), ca.tanh(x), ca.sign(x), ca.floor(x),
             ca.ceil(x), 1 / x, ca.logic_not(x > 0), x + y, x - y, x * y, x / y,
             ca.fabs(x) ** y, x ** 3, ca.fmin(x, y), ca.fmax(x, y), ca.atan2(x, y),
             ca.hypot(x, y), ca.copysign(x, y), x < y, x <= y, x == y, x != y,
             ca.logic_and(x > 0, y > 0), ca.logic_or(x > 0, y > 0), ca.if_else(x > y, x, 0)]
    f = ca.Function("all_ops", [x, y], [ca.vertcat(*exprs)])
    rng = np.random.default_rng(1)
    xs, ys = rng.normal(size=500), rng.normal(size=500)
    xs[:5] = ys[:5]  # ties, for the comparisons
    got = Vectorized(f)(xs, ys)[0]
    (want,) = _casadi(f, 500, xs[None, :], ys[None, :])
    assert got.shape == want.shape
    # numpy's and the C library's transcendental functions may differ in the last bits (acos
    # near ±1 amplifies that to 5e-14 here): agreement to 1e-12, not bit for bit
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-300)


def test_if_else_zero_keeps_casadis_semantics_for_inf() -> None:
    x = ca.SX.sym("x")
    f = ca.Function("gate", [x], [ca.if_else(x > 0, 1 / x, 0)])
    got = Vectorized(f)(np.array([0.0, 2.0, -1.0]))[0].ravel()
    assert got.tolist() == [0.0, 0.5, 0.0]


def test_an_operation_not_listed_is_refused() -> None:
    x = ca.SX.sym("x")
    with pytest.raises(NotImplementedError, match="erf_fn"):
        Vectorized(ca.Function("erf_fn", [x], [ca.erf(x)]))


def test_shapes_are_checked_by_name() -> None:
    x = ca.SX.sym("x", 2)
    f = Vectorized(ca.Function("two", [x], [ca.sum1(x)]))
    with pytest.raises(ValueError, match="two: input 0 must have 2 rows"):
        f(np.zeros((3, 4)))
    assert f(np.array([1.0, 2.0]))[0].tolist() == [[3.0]]  # the same at every point


@pytest.mark.parametrize("geometry", ["edge", "paper"])
@pytest.mark.parametrize("wall_only", [False, True])
def test_verifier_forces_agree_with_casadi(geometry: str, wall_only: bool) -> None:
    """The verifier's contact force: numpy and CasADi agree bit for bit on random states."""
    model_f = _force_function(wall_only)
    # the same expression as a CasADi function, evaluated by CasADi's map
    rng = np.random.default_rng(2)
    n = 2000
    x = rng.normal(size=(6, n)) * 0.3
    psi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-1e-5, 3e-5, n)
    zr = rng.normal(size=n) * 1e-2
    p, ch = ibm7545().vector(), chamfer_vector(Chamfer(geometry=geometry))
    got = model_f(x, p, ch, psi, z, zr)[0].ravel()
    want = np.array(model_f.source.map(n)(x, p, ch, psi, z, zr)).ravel()
    assert np.mean(got > 0) > 0.3  # contact at many of the points: the test means something
    np.testing.assert_array_equal(got, want)


def test_verifier_deflections_agree_with_casadi() -> None:
    from solver.model import get_model

    f = get_model().deflection
    dq = np.random.default_rng(3).normal(size=(3, 500)) * 1e-3
    got = Vectorized(f)(dq, ibm7545().vector())[0]
    want = np.array(f.map(500)(dq, ibm7545().vector()))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)


def test_response_pointwise_agrees_with_casadi() -> None:
    """Deflection, rate, torque and acceleration of the step responses (a 3x3 solve inside)."""
    from solver.response import _pointwise_one

    f = _pointwise_one()
    rng = np.random.default_rng(4)
    n = 400
    args = (rng.normal(size=(3, n)) * 1e-3, rng.normal(size=(3, n)) * 1e-2,
            rng.normal(size=(2, n)), ibm7545().vector())
    for got, want in zip(Vectorized(f)(*args), f.map(n)(*args), strict=True):
        np.testing.assert_allclose(got, np.array(want), rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("wall_only", [False, True])
def test_verifier_force_rates_agree_with_casadi(wall_only: bool) -> None:
    """The force's rate and the contact events, evaluated from the common-subexpression-
    eliminated instructions, are CasADi's own values of the function as built, to the bit."""
    from solver.verify import _rate_function

    f = _rate_function(wall_only)
    rng = np.random.default_rng(5)
    n = 1500
    args = (rng.normal(size=(6, n)) * 0.3, ibm7545().vector(), chamfer_vector(Chamfer()),
            rng.uniform(0, 2 * np.pi, n), rng.uniform(-1e-5, 3e-5, n),
            rng.normal(size=n) * 1e-2, rng.normal(size=n))
    got = f(*args)
    want = f.source.map(n)(*args)
    assert np.mean(got[0] != 0) > 0.3  # in contact at many points: the test means something
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, np.array(w))


def test_vectorized_evaluates_each_subexpression_once() -> None:
    """sin(x) written twice is one instruction: the program is CasADi's after its CSE."""
    x = ca.SX.sym("x")
    f = ca.Function("twice", [x], [ca.sin(x) * ca.sin(x) + ca.sin(x)])
    sines = [op for op, *_ in Vectorized(f)._program if op == ca.OP_SIN]
    assert len(sines) == 1
    np.testing.assert_array_equal(Vectorized(f)(np.array([0.3, 1.0]))[0].ravel(),
                                  np.sin([0.3, 1.0]) ** 2 + np.sin([0.3, 1.0]))


def _with_specials(args: list[np.ndarray], n: int) -> list[np.ndarray]:
    """Each row of each (rows, n) argument in turn set to 0, -0, ±inf, NaN and 1e300 over six
    points of its own (the others keep their ordinary values)."""
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e300])
    out, k = [], 0
    for a in args:
        a = np.array(a, dtype=float)
        for row in range(a.shape[0]):
            a[row, (np.arange(6) + 6 * k) % n] = special
            k += 1
        out.append(a)
    return out


_VECTORIZED: dict[str, Callable[[], Vectorized]] = {  # built when a test asks for one
    "force": lambda: _force_function(False), "wall force": lambda: _force_function(True),
    "rate": lambda: verify._rate_function(False), "wall rate": lambda: verify._rate_function(True),
    "deflection": lambda: verify._deflection(), "bore energy": lambda: verify._bore_energy(),
    "response pointwise": lambda: response._pointwise()}


@pytest.mark.parametrize("name", list(_VECTORIZED))
def test_vectorized_functions_keep_casadis_values_at_special_inputs(name: str) -> None:
    """Every function the verifier and the step responses evaluate by numpy, on ordinary,
    zero, infinite and NaN inputs: CasADi's own values of the function as built (NaN where
    NaN, inf where inf). cse may simplify (u/u to 1), and a NaN the certificate reads as a
    failure must not become a number."""
    f = _VECTORIZED[name]()
    rng = np.random.default_rng(7)
    n = 6 * sum(f.sizes_in)
    args = [rng.normal(size=(size, n)) * 0.3 for size in f.sizes_in]
    # the robot's and the contact's parameters as a request gives them (finite: a NaN robot
    # is refused upstream); the states and the profile's values get the special ones
    fixed = {"p_0": ibm7545().vector(), "chamfer_0": chamfer_vector(Chamfer())}
    symbols = [f.source.sx_in(i)[0].name() for i in range(f.n_in)]
    varying = [i for i, sym in enumerate(symbols) if sym not in fixed]
    for i, sym in enumerate(symbols):
        if sym in fixed:
            args[i] = np.repeat(fixed[sym][:, None], n, 1)
    for i, a in zip(varying, _with_specials([args[i] for i in varying], n), strict=True):
        args[i] = a
    got = f(*args)
    want = f.source.map(n)(*args)
    for g, w in zip(got, want if isinstance(want, tuple) else [want], strict=True):
        w = np.array(w)
        assert np.isfinite(w).mean() > 0.3  # (the forces' fmax and fmin take NaN to 0)
        np.testing.assert_array_equal(np.isnan(g), np.isnan(w))
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("window", ["chunk", "bore", "response"])
def test_the_eliminated_right_hand_sides_are_the_written_ones(window: str) -> None:
    """The verifier's ODEs and the step responses' after solver.model.eliminated (what their
    integrators compile) and as written, on random states and parameters and on zeros,
    infinities and NaNs: the same values to the bit, NaN where NaN (cse also simplifies, e.g.
    u/u to 1: none of that may change a value here)."""
    from solver.model import eliminated

    dae = response._dae(8)[0] if window == "response" else verify._dae(window)[0]
    ins = [dae["x"], dae["t"], dae["p"]]
    written = ca.Function("written", ins, [dae["ode"]])
    compiled = ca.Function("eliminated", ins, [eliminated(dae)["ode"]])
    assert compiled.n_instructions() < written.n_instructions()
    rng = np.random.default_rng(6)
    n = 400
    robot = ibm7545().vector() if window == "response" else np.concatenate(
        [ibm7545().vector(), chamfer_vector(Chamfer())])
    p = np.repeat(robot[:, None], n, 1)
    x = rng.normal(size=(6, n)) * 0.3
    t = rng.uniform(0.0, 1.0, (1, n))
    x, rest = _with_specials([x, rng.normal(size=(dae["p"].numel() - p.shape[0], n))], n)
    par = np.vstack([p, rest])
    got = np.array(compiled.map(n)(x, t, par))
    want = np.array(written.map(n)(x, t, par))
    assert np.isnan(want).any()  # the special values reached it
    assert np.isfinite(want).mean() > 0.5  # mostly ordinary numbers
    np.testing.assert_array_equal(got, want)  # NaN where NaN


@pytest.mark.parametrize("window", ["chunk", "bore"])
def test_the_verifiers_compiled_right_hand_sides_are_the_written_ones(window: str) -> None:
    """What the verifier's integrators compile (verify._compiled_dae: eliminated, and its
    parameter-only parts computed once per call by ``expand``) gives the written ODE's values
    to the bit on random and special inputs, NaN where NaN: moving a part out of the
    right-hand side changes no operation."""
    written_dae = verify._dae(window)[0]
    dae, expand, _ = verify._compiled_dae(window)
    assert dae["p"].numel() > written_dae["p"].numel()  # something was moved out
    written = ca.Function("written", [written_dae["x"], written_dae["t"], written_dae["p"]],
                          [written_dae["ode"]])
    compiled = ca.Function("compiled", [dae["x"], dae["t"], dae["p"]], [dae["ode"]])
    assert compiled.n_instructions() < 0.8 * written.n_instructions()
    rng = np.random.default_rng(7)
    n = 400
    robot = np.concatenate([ibm7545().vector(), chamfer_vector(Chamfer())])
    x = rng.normal(size=(6, n)) * 0.3
    t = rng.uniform(0.0, 1.0, (1, n))
    rest = rng.normal(size=(written_dae["p"].numel() - robot.size, n))
    x, p, rest = _with_specials([x, np.repeat(robot[:, None], n, 1), rest], n)
    par = np.vstack([p, rest])
    got = np.array(compiled.map(n)(x, t, expand(par)[0]))
    want = np.array(written.map(n)(x, t, par))
    assert np.isnan(want).any() and np.isfinite(want).mean() > 0.5
    np.testing.assert_array_equal(got, want)  # NaN where NaN


def test_evaluation_in_blocks_of_points_gives_the_same_values(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Past VECTORIZE_BLOCK_POINTS points the program runs block by block (the caches): the
    verifier's contact force on 1,000 random states in blocks of 7 points, a constant input
    among them, is the one-block evaluation to the bit."""
    import solver.vectorize as vectorize_module

    f = _force_function(False)
    rng = np.random.default_rng(9)
    n = 1000
    x = rng.normal(size=(6, n)) * 0.05
    args = (x, ibm7545().vector(), chamfer_vector(Chamfer()), rng.uniform(0, 2 * np.pi, n),
            rng.uniform(0.0, 1e-3, n), 0.01)
    whole = f(*args)[0]
    monkeypatch.setattr(vectorize_module, "VECTORIZE_BLOCK_POINTS", 7)
    blocks = f(*args)[0]
    assert blocks.shape == whole.shape == (1, n) and np.any(whole != 0.0)
    np.testing.assert_array_equal(blocks, whole)
