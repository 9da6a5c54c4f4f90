"""The planning model: the arm linearised about θ0, discretised exactly, the exact contact law.

One model for the users that need many cheap predictions of the contact force along a z(t),
where the verifier (:mod:`solver.verify`) is the judge and stays independent of it:

* per planning direction ψ the lateral arm in hand coordinates y = J_H(θ0) Δθ,
  M_H ÿ + D_H ẏ + K_H y = (F_x, F_y, 0) (:func:`solver.bounds.hand_space`), is discretised
  exactly over a sub-step h (the matrix exponential of the state matrix, with the contact
  force as a first-order-hold input: x⁺ = Φ x + Γ₀ F(t) + Γ₁ F(t + h));
* the force is the verifier's own non-smooth law (:func:`solver.verify.contact_force_expr`:
  the cone-and-bore wedge, max(0, ·), the edge law's |o|) at the sub-step nodes. Its value at
  the end of a sub-step depends on the state there, so each sub-step is predicted with the
  force held and corrected once with the force at the predicted end (Heun's scheme on the
  input only; the arm's own modes are exact). The sub-step resolves the contact's fastest mode
  (PLANNING_SUBSTEP_PHASE rad of it per sub-step), so an integer number Q of them spans one
  servo period;
* z(t) is the quintic Hermite through servo samples (z, ż, z̈): what the cell executes from a
  servo-sampled plan and the verifier simulates, so the model's z(t) is the verifier's. A
  motion of constant jerk per period is one such (the quintic through its samples is the
  cubic itself).

:meth:`PlanningModel.simulate` returns the normal force at every node, the wall overlap and
the lateral energy at the end (what the bore's certificate needs, :mod:`solver.certificate`),
and on request their forward sensitivities with respect to any variables the samples are
linear in (the samples themselves, or the jerk of every period).

What it leaves out, and the verifier does not: the arm's second-order kinematics (M(θ),
V(θ, θ̇), the exact deflection). On the default arm the linear model's peak differs from the
nonlinear verifier's by a few per cent (tests/test_planning_model.py): plan against the
verifier's verdict, not the model's.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from solver.bounds import hand_space
from solver.constants import (
    PLANNING_EXPM_TERMS,
    PLANNING_HORIZON_CACHE,
    PLANNING_MAX_SUBSTEPS,
    PLANNING_SUBSTEP_PHASE,
)
from solver.errors import InvalidParameter
from solver.model import Linearization, buffered_call, cached_compiled, linearize
from solver.params import Chamfer, RobotParams
from solver.profile import QUINTIC
from solver.verify import chamfer_vector, contact_force_expr

_STATE = 6  # (y, ẏ): hand deflection (m, m, rad) and its rate, {H0}
_ARM_PARAMS = 36 + 12 + 12 + 9 + 9 + 1  # Φ, Γ₀, Γ₁ (column-major), M_H, K_H, h
_CHAMFER_PARAMS = 8


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a square matrix by scaling and squaring of its Taylor series.

    The planning model's matrices are small (10 x 10) and their norm after scaling is at most
    1/2, where PLANNING_EXPM_TERMS terms of the series are exact to double precision.
    """
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.all(np.isfinite(a)):
        raise InvalidParameter("expm needs a finite square matrix", field="a")
    norm = float(np.linalg.norm(a, 1))
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    b = a / 2.0**squarings
    out = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, PLANNING_EXPM_TERMS + 1):
        term = term @ b / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


@dataclass(frozen=True)
class Discretisation:
    """The linear arm over one sub-step h with a first-order-hold force input (SI units).

    x⁺ = Φ x + Γ₀ F₀ + Γ₁ F₁, x = (y, ẏ) (m, m, rad, m/s, m/s, rad/s), F linear in time from
    F₀ (N, {H0}) at the start of the sub-step to F₁ at its end.

    Attributes
    ----------
    phi : (6, 6)
    gamma0, gamma1 : (6, 2) s²/kg
    h : s
    mass, stiffness : (3, 3) kg (kg·m² on the rotation), N/m (N·m/rad)
        M_H and K_H, for the lateral energy ½ ẏᵀ M_H ẏ + ½ yᵀ K_H y.
    """

    phi: np.ndarray
    gamma0: np.ndarray
    gamma1: np.ndarray
    h: float
    mass: np.ndarray
    stiffness: np.ndarray

    def vector(self) -> np.ndarray:
        """The arm part of the model's parameter vector, shape (79,)."""
        return np.concatenate([self.phi.ravel(order="F"), self.gamma0.ravel(order="F"),
                               self.gamma1.ravel(order="F"), self.mass.ravel(order="F"),
                               self.stiffness.ravel(order="F"), [self.h]])


def discretise(lin: Linearization, h: float) -> Discretisation:
    """Exact first-order-hold discretisation of the linearised arm over ``h`` (s).

    With A the arm's state matrix and B the force input (the first two hand coordinates),
    exp([[A h, B h, 0], [0, 0, I], [0, 0, 0]]) = [[Φ, Γa, Γb], [0, I, I], [0, 0, I]], where
    Γa = ∫₀ʰ e^{A(h−s)} B ds and Γb = ∫₀ʰ e^{A(h−s)} B s/h ds; so Γ₀ = Γa − Γb, Γ₁ = Γb.
    """
    if not (math.isfinite(h) and h > 0):
        raise InvalidParameter(f"sub-step must be positive and finite, got {h!r}", field="h")
    M, D, K = hand_space(lin)
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-Minv @ K, -Minv @ D]])
    B = np.vstack([np.zeros((3, 2)), Minv[:, :2]])
    big = np.zeros((10, 10))
    big[:6, :6] = A * h
    big[:6, 6:8] = B * h
    big[6:8, 8:10] = np.eye(2)
    E = expm(big)
    ga, gb = E[:6, 6:8], E[:6, 8:10]
    return Discretisation(E[:6, :6], ga - gb, gb, h, M, K)


def substeps(lin: Linearization, chamfer: Chamfer, sample_period: float) -> int:
    """Sub-steps per servo period: enough that one advances the arm's fastest mode in
    contact (a spring of the contact stiffness on each lateral hand axis) by at most
    PLANNING_SUBSTEP_PHASE rad."""
    rate = lin.fastest_rate(chamfer.contact_stiffness, chamfer.contact_damping)
    q = math.ceil(rate * sample_period / PLANNING_SUBSTEP_PHASE)
    if q > PLANNING_MAX_SUBSTEPS:
        raise InvalidParameter(
            f"the planning model would need {q} sub-steps per servo period (at most "
            f"{PLANNING_MAX_SUBSTEPS}): the servo period is too long for this contact",
            field="sample_period")
    return max(1, q)


@functools.cache
def _law(edge: bool) -> ca.Function:
    """The verifier's contact law with its geometry fixed (the other law's branch folds away)."""
    d, dr = ca.SX.sym("d", 2), ca.SX.sym("d_rate", 2)
    z, zr, psi = ca.SX.sym("z"), ca.SX.sym("z_rate"), ca.SX.sym("psi")
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    fixed = ca.vertcat(ch[0:_CHAMFER_PARAMS - 1], 1.0 if edge else 0.0)
    normal, lateral, p_wall = contact_force_expr(d, dr, z, zr, psi, fixed)
    return ca.Function("planning_law", [d, dr, z, zr, psi, ch], [normal, lateral, p_wall],
                       {"cse": True})


def _period_graph(q: int, edge: bool) -> tuple[list[ca.SX], ca.SX, ca.SX, ca.SX]:
    """One servo period's inputs (x, s, ψ, arm, chamfer) and its x⁺, N (q) and p_wall (q).

    s = (z₀, ż₀, z̈₀, z₁, ż₁, z̈₁): the samples at the period's two ends, z(t) between them
    their quintic Hermite (:data:`solver.profile.QUINTIC`), which is what the cell runs.
    """
    law = _law(edge)
    x = ca.SX.sym("x", _STATE)
    s = ca.SX.sym("s", 6)
    psi = ca.SX.sym("psi")
    arm = ca.SX.sym("arm", _ARM_PARAMS)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    phi = ca.reshape(arm[0:36], 6, 6)
    g0 = ca.reshape(arm[36:48], 6, 2)
    g1 = ca.reshape(arm[48:60], 6, 2)
    h = arm[78]
    period = q * h
    scaled = ca.vertcat(s[0], s[1] * period, s[2] * period**2,
                        s[3], s[4] * period, s[5] * period**2)
    coef = ca.mtimes(ca.DM(QUINTIC.T), scaled)  # z(σ) = Σ coef_i σ^i, σ = t / period
    _, f0, _ = law(x[0:2], x[3:5], s[0], s[1], psi, ch)
    xi = x
    normals, walls = [], []
    for i in range(1, q + 1):
        sigma = i / q
        zi = sum(coef[k] * sigma**k for k in range(6))
        vi = sum(k * coef[k] * sigma ** (k - 1) for k in range(1, 6)) / period
        free = phi @ xi + g0 @ f0
        held = free + g1 @ f0  # predicted with the force held over the sub-step
        _, f_pred, _ = law(held[0:2], held[3:5], zi, vi, psi, ch)
        xi = free + g1 @ f_pred
        n1, f0, pw = law(xi[0:2], xi[3:5], zi, vi, psi, ch)
        normals.append(n1)
        walls.append(pw)
    return [x, s, psi, arm, ch], xi, ca.vertcat(*normals), ca.vertcat(*walls)


@functools.cache
def _period(q: int, edge: bool) -> ca.Function:
    """One servo period of Q = ``q`` sub-steps for one direction, with its Jacobians.

    (x (6), s (6), ψ, arm (79), chamfer (8)) ->
    (x⁺ (6), N (q), p_wall (q), ∂x⁺/∂x (6x6), ∂x⁺/∂s (6x6), ∂N/∂x (qx6), ∂N/∂s (qx6)), with
    s the samples (z, ż, z̈) at the period's start and end: z(t) inside the period is their
    quintic Hermite (a cubic of constant jerk is one), so six numbers carry the period's
    whole dependence on the motion. N and p_wall are at nodes 1..q (node 0 is the previous
    period's last). Where the law has a kink (contact starts, the corner) the Jacobian is
    that of the side CasADi's if_else takes.
    """
    inputs, xi, normal, wall = _period_graph(q, edge)
    x, s = inputs[0], inputs[1]
    outs = [xi, normal, wall, ca.jacobian(xi, x), ca.jacobian(xi, s),
            ca.jacobian(normal, x), ca.jacobian(normal, s)]
    return cached_compiled(lambda opts: ca.Function(
        f"planning_period_{q}_{'edge' if edge else 'paper'}", inputs, outs,
        {**opts, "cse": True}))


def prepare(robot: RobotParams, chamfer: Chamfer, sample_period: float) -> None:
    """Compile (or load from the JIT cache) the period function the planning model needs for
    this arm, part and servo period (s), e.g. at start-up: a servo plan of the default
    request then compiles nothing (its first compile, ~15 s, ran inside the plan's held job,
    which a loaded machine cut short as not_converged)."""
    _period(substeps(linearize(robot), chamfer, sample_period), chamfer.geometry == "edge")


@functools.cache
def _period_values(q: int, edge: bool) -> ca.Function:
    """:func:`_period`'s first three outputs alone, interpreted (CasADi's virtual machine):
    nothing is compiled, so a sub-step count no process has used before costs no compile
    (the compiled period function with its Jacobians took ~15 s to build at Q = 6). Measured
    at Q = 6, 30 periods, 16 directions: 14.5 ms a call against the compiled one's 10.2."""
    inputs, xi, normal, wall = _period_graph(q, edge)
    return ca.Function(f"planning_values_{q}_{'edge' if edge else 'paper'}", inputs,
                       [xi, normal, wall], {"cse": True})


@functools.lru_cache(maxsize=PLANNING_HORIZON_CACHE)
def _horizon(q: int, edge: bool, n: int, m: int, jacobians: bool, interpreted: bool = False
             ) -> ca.Function:
    """n periods for m directions in one call.

    (S (6 x n), ψ (1 x m), arm, chamfer) -> (x_end (6 x m), N (q x n·m), p_wall (q x n·m)),
    with column p of S the samples at period p's two ends; with ``jacobians`` also every
    period's ∂x⁺/∂x, ∂x⁺/∂s (6 x 6·n·m each), ∂N/∂x and ∂N/∂s (q x 6·n·m each), from which
    :meth:`PlanningModel.simulate_samples` chains the sensitivities to any variables in
    numpy: carried through CasADi, 6·k of them per period, they cost 5-10 times the
    simulation. The compiled period (:func:`_period`) does the work; mapaccum and map keep
    the loops out of Python. ``interpreted`` (values only): compiling nothing
    (:func:`_period_values`).
    """
    period = _period_values(q, edge) if interpreted and not jacobians else _period(q, edge)
    x, s, psi = ca.MX.sym("x", _STATE), ca.MX.sym("s", 6), ca.MX.sym("psi")
    arm, ch = ca.MX.sym("arm", _ARM_PARAMS), ca.MX.sym("chamfer", _CHAMFER_PARAMS)
    out = period.call([x, s, psi, arm, ch])
    step = ca.Function("planning_step", [x, s, psi, arm, ch], out if jacobians else out[:3])
    run = step.mapaccum("planning_periods", n)
    sx, px = ca.MX.sym("S", 6, n), ca.MX.sym("psi")
    acc, *rest = run(ca.DM.zeros(_STATE), sx, px, arm, ch)
    one = ca.Function("planning_direction", [sx, px, arm, ch], [acc[:, -1], *rest])
    return one.map(m) if m > 1 else one


@functools.lru_cache(maxsize=64)
def _energy_map(edge: bool, m: int) -> ca.Function:
    """:func:`_energy` over m directions, made once per count: a new map per call was a new
    function for solver.model.buffered_call to learn each time (found by review)."""
    return _energy(edge).map(m) if m > 1 else _energy(edge)


@functools.cache
def _energy(edge: bool) -> ca.Function:
    """(x (6), ψ, arm, chamfer) -> (E, ∂E/∂x): ½ ẏᵀ M_H ẏ + ½ yᵀ K_H y + ½ k_c max(0, s)², J."""
    x = ca.SX.sym("x", _STATE)
    psi = ca.SX.sym("psi")
    arm = ca.SX.sym("arm", _ARM_PARAMS)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    M = ca.reshape(arm[60:69], 3, 3)
    K = ca.reshape(arm[69:78], 3, 3)
    _, _, p_wall = _law(edge)(x[0:2], x[3:5], 0, 0, psi, ch)
    y, yd = x[0:3], x[3:6]
    e = 0.5 * yd.T @ M @ yd + 0.5 * y.T @ K @ y + 0.5 * ch[3] * ca.fmax(p_wall, 0) ** 2
    return ca.Function("planning_energy", [x, psi, arm, ch], [e, ca.gradient(e, x)])


@dataclass(frozen=True)
class Prediction:
    """What the planning model predicts along one z(t) for directions ψ (SI units).

    Attributes
    ----------
    t : (n,) s
        Node times from first contact, h apart.
    normal : (m, n) N
        Normal contact force per direction and node (node 0 is at rest, out of contact).
    wall : (m, n) m
        Wall overlap |o| − c (negative: clear of the wall).
    state : (m, 6)
        (y, ẏ) at the last node.
    energy : (m,) J
        Lateral energy at the last node, with the wall's share (solver.certificate's E).
    d_normal : (m, n, k) or None
        ∂normal/∂u for the k variables u of the simulation's basis (per unit jerk of each
        period for :meth:`PlanningModel.simulate`).
    d_energy : (m, k) or None
    d_state : (m, 6, k) or None
        ∂state/∂u: with the energy's Hessian in the state, the energy's curvature in the
        variables (a Gauss-Newton term for the planner's QP).
    """

    t: np.ndarray
    normal: np.ndarray
    wall: np.ndarray
    state: np.ndarray
    energy: np.ndarray
    d_normal: np.ndarray | None = None
    d_energy: np.ndarray | None = None
    d_state: np.ndarray | None = None

    def peak(self) -> np.ndarray:
        """Largest normal force per direction (m,), N."""
        return np.asarray(self.normal.max(axis=1))


class PlanningModel:
    """The linear arm and the exact contact law of one request, on a sub-step grid.

    Parameters
    ----------
    robot, chamfer
        The request's arm and part.
    sample_period : s
        The cell's servo period; the sub-step is sample_period / Q.
    substep_count : int, optional
        Q; default :func:`substeps`.
    """

    def __init__(self, robot: RobotParams, chamfer: Chamfer, sample_period: float, *,
                 substep_count: int | None = None) -> None:
        if not (math.isfinite(sample_period) and sample_period > 0):
            raise InvalidParameter("sample_period must be positive", field="sample_period")
        lin = linearize(robot)
        q = substeps(lin, chamfer, sample_period) if substep_count is None else substep_count
        if not (isinstance(q, int) and 1 <= q <= PLANNING_MAX_SUBSTEPS):
            raise InvalidParameter(f"substep_count must be an integer in [1, "
                                   f"{PLANNING_MAX_SUBSTEPS}]", field="substep_count")
        self.chamfer = chamfer
        self.sample_period = float(sample_period)
        self.q = q
        self.h = self.sample_period / q
        self.arm = discretise(lin, self.h)
        self._arm = self.arm.vector()
        self._chamfer = chamfer_vector(chamfer)

    def simulate(self, jerk: np.ndarray, psi: np.ndarray, *, sensitivities: bool = False
                 ) -> Prediction:
        """Simulate every direction along a motion from rest with constant jerk per period.

        Parameters
        ----------
        jerk : (n,) m/s³
            Jerk of each servo period (the quintic Hermite through the samples of such a
            motion is the cubic itself).
        psi : (m,) rad
        sensitivities : bool
            Also return the sensitivities to the n jerks (:meth:`simulate_samples`).
        """
        jerk = _jerks(jerk)
        maps = sample_maps(jerk.size, self.sample_period)  # (n + 1, 3, n) per unit jerk
        return self.simulate_samples(maps @ jerk, psi, basis=maps if sensitivities else None)

    def simulate_samples(self, samples: np.ndarray, psi: np.ndarray, *,
                         basis: np.ndarray | None = None, interpreted: bool = False
                         ) -> Prediction:
        """Simulate every direction along the quintic Hermite through servo samples.

        Parameters
        ----------
        samples : (n + 1, 3) m, m/s, m/s²
            (z, ż, z̈) at the servo samples 0, P, ..., n·P, z from first contact (the arm is at
            rest there; the motion need not be).
        psi : (m,) rad
        basis : (n + 1, 3, k), optional
            ∂samples/∂u for k variables u: the prediction then carries the forward
            sensitivities of the forces, the end state and the energy to u (one pass for all
            directions).
        interpreted : bool
            Without ``basis``: evaluate without compiling anything (a little slower; for
            callers that must not wait for a first compile of this sub-step count,
            :func:`_period_values`).
        """
        samples = np.asarray(samples, dtype=float)
        if samples.ndim != 2 or samples.shape[0] < 2 or samples.shape[1] != 3 or \
                not np.all(np.isfinite(samples)):
            raise InvalidParameter("samples must be finite, shape (n + 1, 3), n >= 1",
                                   field="samples")
        psi = _directions(psi)
        n = samples.shape[0] - 1
        if basis is not None:
            basis = np.asarray(basis, dtype=float)
            if basis.ndim != 3 or basis.shape[:2] != (n + 1, 3) or basis.shape[2] < 1 or \
                    not np.all(np.isfinite(basis)):
                raise InvalidParameter(f"basis must be finite, shape ({n + 1}, 3, k), k >= 1",
                                       field="basis")
        ends = np.hstack([samples[:-1], samples[1:]]).T  # (6, n): each period's two ends
        return self._run(ends, psi, basis, interpreted)

    def _run(self, ends: np.ndarray, psi: np.ndarray, basis: np.ndarray | None,
             interpreted: bool) -> Prediction:
        """The horizon on per-period end pairs ``ends`` (6 x n), as a Prediction."""
        n = ends.shape[1]
        run = _horizon(self.q, self.chamfer.geometry == "edge", n, psi.size, basis is not None,
                       interpreted)
        return self._prediction(buffered_call(run, ends, psi[None, :], self._arm,
                                              self._chamfer), n, psi, basis)

    def predict(self, starts: np.ndarray, jerk: np.ndarray, psi: np.ndarray, *,
                interpreted: bool = False) -> Prediction:
        """Simulate every direction along any motion that is one cubic per servo period.

        Parameters
        ----------
        starts : (n, 3) m, m/s, m/s²
            (z, ż, z̈) at the start of each period, z from first contact; the first start need
            not be at rest (the arm is, at first contact).
        jerk : (n,) m/s³
            Each period's constant jerk.
        psi : (m,) rad
        interpreted : bool
            See :meth:`simulate_samples`.
        """
        starts = np.asarray(starts, dtype=float)
        jerk = _jerks(jerk)
        if starts.shape != (jerk.size, 3) or not np.all(np.isfinite(starts)):
            raise InvalidParameter(f"starts must be finite, shape ({jerk.size}, 3)",
                                   field="starts")
        # each period is the cubic from its own start: its end is that cubic's, which need
        # not be the next period's start (a motion whose knots fall between the periods)
        p = self.sample_period
        z, v, a = starts[:, 0], starts[:, 1], starts[:, 2]
        ends = np.stack([z + v * p + a * p**2 / 2 + jerk * p**3 / 6,
                         v + a * p + jerk * p**2 / 2, a + jerk * p], axis=1)
        return self._run(np.hstack([starts, ends]).T, _directions(psi), None, interpreted)

    def _prediction(self, out: list[np.ndarray], n: int, psi: np.ndarray,
                    basis: np.ndarray | None) -> Prediction:
        """A horizon function's outputs for ``psi`` as a :class:`Prediction`; with ``basis``
        ((n + 1, 3, k): ∂samples/∂u) the sensitivities to u, chained period by period."""
        m, q = psi.size, self.q
        row = psi[None, :]
        x = out[0]  # (6, m)
        normal = np.zeros((m, n * q + 1))
        wall = np.zeros((m, n * q + 1))
        wall[:, 0] = -self.chamfer.clearance
        # (q, m·n): direction-major, then period; each period's nodes in order
        normal[:, 1:] = out[1].reshape(q, m, n).transpose(1, 2, 0).reshape(m, -1)
        wall[:, 1:] = out[2].reshape(q, m, n).transpose(1, 2, 0).reshape(m, -1)
        S = d_normal = d_energy = None
        if basis is not None:
            k = basis.shape[2]
            jx, js = (o.reshape(_STATE, m, n, 6).transpose(1, 2, 0, 3)
                      for o in out[3:5])  # (m, n, 6, 6)
            nx, ns = (o.reshape(q, m, n, 6).transpose(1, 2, 0, 3)
                      for o in out[5:7])  # (m, n, q, 6)
            d_ends = np.concatenate([basis[:-1], basis[1:]], axis=1)  # (n, 6, k)
            S = np.zeros((m, _STATE, k))
            d_normal = np.zeros((m, n * q + 1, k))
            for p in range(n):
                # period p's forces from its start state's sensitivity and its samples'
                d_normal[:, 1 + p * q:1 + (p + 1) * q] = nx[:, p] @ S + ns[:, p] @ d_ends[p]
                S = jx[:, p] @ S + js[:, p] @ d_ends[p]
        edge = self.chamfer.geometry == "edge"
        e_fun = _energy_map(edge, m)
        e_out = buffered_call(e_fun, x, row, self._arm[:, None], self._chamfer[:, None])
        energy = e_out[0].ravel()
        if S is not None:
            d_energy = np.einsum("mi,mik->mk", e_out[1].T, S)
        return Prediction(np.arange(n * q + 1) * self.h, normal, wall, x.T.copy(), energy,
                          d_normal, d_energy, S)


def _jerks(jerk: np.ndarray) -> np.ndarray:
    """Jerks as a finite vector, shape (n,), n >= 1 (InvalidParameter naming ``jerk``)."""
    out = np.asarray(jerk, dtype=float)
    if out.ndim != 1 or out.size < 1 or not np.all(np.isfinite(out)):
        raise InvalidParameter("jerk must be a finite vector, shape (n,), n >= 1", field="jerk")
    return out


def _directions(psi: np.ndarray) -> np.ndarray:
    """ψ as a finite vector, shape (m,), m >= 1 (InvalidParameter naming ``psi`` otherwise)."""
    out = np.atleast_1d(np.asarray(psi, dtype=float))
    if out.ndim != 1 or out.size < 1 or not np.all(np.isfinite(out)):
        raise InvalidParameter("psi must be a finite vector, shape (m,)", field="psi")
    return out


@functools.lru_cache(maxsize=PLANNING_HORIZON_CACHE)
def sample_maps(n: int, period: float) -> np.ndarray:
    """(z, ż, z̈) at the n + 1 samples of n periods of constant jerk from rest, per unit jerk
    of each period: shape (n + 1, 3, n), read-only (the state is linear in the jerks)."""
    out = np.zeros((n + 1, 3, n))
    step = np.array([[1.0, period, period**2 / 2], [0.0, 1.0, period], [0.0, 0.0, 1.0]])
    kick = np.array([period**3 / 6, period**2 / 2, period])
    for p in range(n):
        out[p + 1] = step @ out[p]
        out[p + 1, :, p] += kick
    out.setflags(write=False)
    return out
