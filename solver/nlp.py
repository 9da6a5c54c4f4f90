"""Minimum-time insertion as a direct transcription NLP (CasADi + IPOPT), built once per shape.

Formulation (all in nondimensional variables; every physical number is a parameter)
------------------------------------------------------------------------------------
* One common insertion profile: z-axis states (z, ż, z̈) at the N + 1 knots with a piecewise-
  constant jerk, propagated *exactly* (a cubic per interval), so the profile handed to the cell
  is exactly the optimised one. Starts at rest (z = ż = z̈ = 0), ends at z = Δz_end.
* Contact directions ψ_j, j = 1..n, uniform over [0, π). The planning model is the arm
  linearised about θ0 (the paper finds J_H almost constant); a linear arm answers a force along
  ψ + π with the mirror image of its answer along ψ, so [0, π) covers [0, 2π). The verifier
  checks all of [0, 2π) on the full nonlinear model.
* Each scenario's arm in hand coordinates y = J_H(θ0) Δθ = (Δx, Δy, ρ):
  M_H ÿ + D_H ẏ + K_H y = (F_l u_j, 0), M_H = J⁻ᵀ M J⁻¹ (and so on), collocated with Radau IIA
  of degree 3 (stiffly accurate: the contact adds a stiff lateral spring) in implicit form; or
  (Shape.method "shooting") integrated by Q classical Runge-Kutta sub-steps per interval whose
  end states are variables, Q chosen so that RK4 neither goes unstable nor damps the fastest
  mode in contact by more than 1 % over the horizon (:func:`shooting_substeps`; the normal
  force is then a row of g, not a variable). docs/methods.md measures the two side by side.
* Contact (MODEL.md §2a, the same wedge of cone and bore as the verifier): the remaining offset
  ρ_j of the peg from the hole axis and the push direction n_j come from the chosen law
  ("edge": o = e·u − d, ρ = √(|o|² + ε_o²) ≥ |o|, n = o/ρ; "paper": ρ = e − (Δr_l − rise),
  n = u), the penetration is min(cone, wall) with cone = (ρ − e + z/tan α) sin α and
  wall = ρ − c, and N_j = smax(k_c (p + (c_c/k_c) ṗ)). The smooth min (plus half its ε) and
  the smooth max, smax(x) = (x + √(x² + ε²))/2 ≥ max(0, x), both over-estimate the force, on
  the safe side of the bound. F = N_j (sin α − μ cos α) n_j on the cone, N_j n_j on the wall
  (blended by the smooth min's weight). Contact loss is allowed and carries (almost) no force.
* The horizon ends where z is past the corner (Chamfer.corner_depth): from there only the bore
  wall can touch and the z axis no longer matters. What the arm still does afterwards is bounded
  by its energy (solver.certificate): E_j(T) <= the cap the planner sets per ψ.
* 0 <= N_j <= N_max at every collocation point; |ż| <= v_max, |z̈| <= a_max, |jerk| <= j_max.
* Time: one duration h_k per interval with equality links h_k = h_{k+1} (a free final time
  multiplying every equation would put a dense column in the KKT matrix). Minimise Σ h_k plus a
  jerk regularisation that keeps the profile smooth at the servo scale.
* Derivatives: every collocation and touch row depends on one (interval, direction) pair's
  variables only (shooting: one (sub-step, direction) pair's), so those rows, IPOPT's Jacobian
  and its Lagrangian Hessian are one interval's (sub-step's) functions, compiled once per
  machine (:func:`solver.model.cached_compiled`) and mapped over the pairs in an MX graph, then
  scattered into place (:func:`_assembled`); CasADi's AD differentiates only the few other rows.
"""

from __future__ import annotations

import ctypes
import functools
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

import casadi as ca
import numpy as np

from solver import budget
from solver.constants import (
    MALLOC_KEEP_BYTES,
    MALLOC_MMAP_FALLBACK,
    NLP_COLLOCATION_DEGREE,
    NLP_CONTACT_SLACK,
    NLP_CORNER_SMOOTHING,
    NLP_ENERGY_PENALTY,
    NLP_GUESS_CHUNK,
    NLP_GUESS_HORIZON,
    NLP_GUESS_RISE,
    NLP_GUESS_SPEED,
    NLP_GUESS_STEP,
    NLP_IPOPT_FAR_WARM_OPTIONS,
    NLP_IPOPT_OPTIONS,
    NLP_IPOPT_WARM_OPTIONS,
    NLP_JERK_REGULARISATION,
    NLP_MESH_GRADING,
    NLP_METHODS,
    NLP_OFFSET_SMOOTHING,
    NLP_SHAPE_CACHE,
    NLP_SMOOTHING,
    SHOOTING_AMPLITUDE_LOSS,
    SHOOTING_MAX_SUBSTEPS,
    SHOOTING_PHASE,
    SHOOTING_SUBSTEPS,
)
from solver.errors import InvalidParameter
from solver.model import cached_compiled

# Parameter layout (nondimensional), see ProblemData.vector(): its matrices' entry counts in
# order (Ã, B̃, C̃, M̃_E, K̃_E, 3x3 each, column-major), then its scalars
VECTOR_MATRICES = (9, 9, 9, 9, 9)
_P_MATRICES = sum(VECTOR_MATRICES)
_P_SCALARS = 9  # f = sin α − μ cos α, κ, sin α, c̃_c, e/R, ε, jerk weight, c/e, edge


@dataclass(frozen=True)
class Shape:
    """The structure of one NLP: ψ count over [0, π), number of intervals, and how the arm is
    discretised inside an interval.

    ``method`` is ``"collocation"`` (Radau IIA of degree NLP_COLLOCATION_DEGREE) or
    ``"shooting"`` (``substeps`` explicit Runge-Kutta steps per interval, each state a
    variable: multiple shooting); ``substeps`` is ignored by collocation (keep it 1).
    """

    psi_count: int
    intervals: int
    method: str = "collocation"
    substeps: int = 1

    def __post_init__(self) -> None:
        if not 1 <= self.psi_count <= 64:
            raise InvalidParameter("psi_count must be in [1, 64]", field="psi_count")
        if not 4 <= self.intervals <= 400:
            raise InvalidParameter("intervals must be in [4, 400]", field="intervals")
        if self.method not in NLP_METHODS:
            raise InvalidParameter(f"method must be one of {', '.join(NLP_METHODS)}",
                                   field="method")
        top = SHOOTING_MAX_SUBSTEPS if self.method == "shooting" else 1
        if not 1 <= self.substeps <= top:
            raise InvalidParameter(f"substeps must be in [1, {top}] for {self.method}",
                                   field="substeps")

    @property
    def psi(self) -> np.ndarray:
        """Planning directions ψ_j = jπ/n, rad, shape (psi_count,)."""
        return np.arange(self.psi_count) * math.pi / self.psi_count

    @property
    def points(self) -> int:
        """Arm states per interval and direction after its start (collocation points or
        sub-step ends; the last is the interval's end)."""
        return NLP_COLLOCATION_DEGREE if self.method == "collocation" else self.substeps


@dataclass(frozen=True)
class ProblemData:
    """Nondimensional numbers of one request (see :func:`solver.plan.problem_data`).

    Attributes
    ----------
    A, B, C : (3, 3)
        Scaled M_H, D_H, K_H (rows scaled by the force bound, columns by the deflection scale).
    M_E, K_E : (3, 3)
        Scaled symmetric M_H and K_H of the energy, in units of e·N_max.
    lateral_factor : 1
        sin α − μ cos α.
    kappa : 1
        Force per unit of normal penetration in units of e: k_c e / N_max.
    sin_alpha : 1
        sin α.
    damping : 1
        c_c / (k_c t_s).
    rho : 1
        e / R.
    clearance : 1
        c / e.
    edge : bool
        The exact edge law (True) or the paper's (False).
    z_final : 1
        Depth of the horizon's end (past the corner) in units of e·tan α.
    v_max, a_max, j_max : 1
        z-axis limits in units of e·tan α (the depth scale) and t_s.
    time_scale : s
        t_s.
    jerk_weight : 1
        Weight of the mean squared scaled jerk in the objective. It keeps the profile free of
        jerk chatter at the mesh scale, which a servo-sampled profile cannot carry (measured:
        without it the 1 ms samples of the default plan exceeded the bound by 3 % at a
        planning direction); 0 for an analytic check sampled arbitrarily finely.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    M_E: np.ndarray
    K_E: np.ndarray
    lateral_factor: float
    kappa: float
    sin_alpha: float
    damping: float
    rho: float
    clearance: float
    edge: bool
    z_final: float
    v_max: float
    a_max: float
    j_max: float
    time_scale: float
    jerk_weight: float = NLP_JERK_REGULARISATION

    def vector(self, smoothing: float = NLP_SMOOTHING) -> np.ndarray:
        """Parameter vector of the NLP, shape (54,): the five 3 x 3 matrices A, B, C, M_E,
        K_E (column-major, :data:`VECTOR_MATRICES` entries each), then nine scalars."""
        return np.concatenate([
            self.A.ravel(order="F"), self.B.ravel(order="F"), self.C.ravel(order="F"),
            self.M_E.ravel(order="F"), self.K_E.ravel(order="F"),
            [self.lateral_factor, self.kappa, self.sin_alpha, self.damping, self.rho, smoothing,
             self.jerk_weight, self.clearance, float(self.edge)],
        ])


@dataclass(frozen=True)
class Layout:
    """Index arrays into the NLP's decision vector."""

    h: np.ndarray  # (N,)
    z: np.ndarray  # (N + 1, 3): z, ż, z̈
    jerk: np.ndarray  # (N,)
    x_knot: np.ndarray  # (n_psi, N + 1, 6)
    x_col: np.ndarray  # (n_psi, N, d, 6)
    force: np.ndarray  # (n_psi, N, d): collocation's force variables; (n_psi, N, 0) shooting
    slack: np.ndarray  # (n_psi,): excess of the terminal energy over its cap (>= 0, penalised)
    size: int


@dataclass
class BuiltNLP:
    """IPOPT solvers for one :class:`Shape` (cold and warm start), layout, bound templates.

    The warm solver differs only in IPOPT's warm-start options (``warm_start_init_point``,
    small μ and bound pushes), which IPOPT fixes at construction; it takes the loop's last
    primal and dual solution. The far solver is the warm one with an adaptive μ, for a start
    that solved another problem (see :func:`solve`).
    """

    shape: Shape
    solver: ca.Function
    warm_solver: ca.Function
    layout: Layout
    lbg: np.ndarray
    ubg: np.ndarray
    energy_rows: np.ndarray  # rows of g holding E_j(T), one per ψ (upper bound set per solve)
    tau: np.ndarray  # the interval's points in (0, 1]: Radau's, or the sub-step ends
    build_time: float
    stop: IpoptStop  # every instance's iteration callback: CasADi holds no reference to it
    force_rows: np.ndarray  # shooting: rows of g holding N at each sub-step end (n_psi, N, d)
    far_solver: ca.Function  # the warm solver, μ adaptive (NLP_IPOPT_FAR_WARM_OPTIONS)


class IpoptStop(ca.Callback):
    """IPOPT's iteration callback: ask IPOPT to stop (``User_Requested_Stop``) once the job
    is exhausted, and :func:`solver.nlp.solve` then raises its reason; or once the plan's
    answer-by time has passed (:func:`solver.budget.overdue`), and ``solve`` then returns the
    last iterate as not converged (status BUDGET_STOP).

    One instance serves every solve of an NLP; it must live as long as the solver does.
    """

    def __init__(self, name: str, nx: int, ng: int, np_: int) -> None:
        ca.Callback.__init__(self)
        self._sizes = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "lam_p": np_, "f": 1}
        self.construct(name, {})

    def get_n_in(self) -> int:
        return int(ca.nlpsol_n_out())

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return str(ca.nlpsol_out(i))

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes.get(str(ca.nlpsol_out(i)), 0), 1)

    def eval(self, arg: Sequence[ca.DM]) -> list[float]:
        return [1.0 if budget.exhausted() or budget.overdue() else 0.0]


@functools.cache
def _rise() -> ca.Function:
    """Eq. 3's rise √(R² + Δr_t²) − R in units of e, and its slope (ρ = e/R)."""
    rt, rh = ca.SX.sym("rt"), ca.SX.sym("rho")
    rise_expr = rt * rt * rh / (ca.sqrt(1 + rh * rh * rt * rt) + 1)
    return ca.Function("rise", [rt, rh], [rise_expr, ca.jacobian(rise_expr, rt)])


@dataclass(frozen=True)
class _Law:
    """The NLP's smooth contact law in scaled units (the parameters' symbols, or numbers)."""

    f_lat: ca.SX
    kappa: ca.SX
    sin_a: ca.SX
    damp: ca.SX
    rho: ca.SX
    eps: ca.SX
    clear: ca.SX
    edge: ca.SX

    @staticmethod
    def of(p: ca.SX) -> _Law:
        """The law from the parameter vector's scalars (see ProblemData.vector)."""
        f_lat, kappa, sin_a, damp, rho, eps, _, clear, edge = (
            p[_P_MATRICES + i] for i in range(_P_SCALARS))
        return _Law(f_lat, kappa, sin_a, damp, rho, eps, clear, edge)

    def offset(self, y: ca.SX, yr: ca.SX, c: ca.SX, s: ca.SX
               ) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """Remaining offset ρ̃, its rate, and the push direction n of both laws, blended."""
        edge = self.edge
        ox, oy = c - y[0], s - y[1]
        rho_e = ca.sqrt(ox * ox + oy * oy + NLP_OFFSET_SMOOTHING**2)
        rate_e = -(ox * yr[0] + oy * yr[1]) / rho_e
        r_l, r_t = y[0] * c + y[1] * s, -y[0] * s + y[1] * c
        rl_rate, rt_rate = yr[0] * c + yr[1] * s, -yr[0] * s + yr[1] * c
        up, slope = _rise()(r_t, self.rho)
        rho_p = 1 - r_l + up
        rate_p = -rl_rate + slope * rt_rate
        return (edge * rho_e + (1 - edge) * rho_p, edge * rate_e + (1 - edge) * rate_p,
                edge * ox / rho_e + (1 - edge) * c, edge * oy / rho_e + (1 - edge) * s)

    def contact(self, zz: ca.SX, zr: ca.SX, y: ca.SX, yr: ca.SX, c: ca.SX, s: ca.SX
                ) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
        """Scaled normal force, lateral factor, push direction, penetration (force units)."""
        kappa, damp = self.kappa, self.damp
        r, r_rate, nx, ny = self.offset(y, yr, c, s)
        cone = kappa * (r - 1 + zz + damp * (r_rate + zr)) * self.sin_a
        wall = kappa * (r - self.clear + damp * r_rate)
        gap = cone - wall
        root = ca.sqrt(gap * gap + NLP_CORNER_SMOOTHING**2)
        wedge = 0.5 * (cone + wall - root + NLP_CORNER_SMOOTHING)  # >= min(cone, wall)
        on_cone = 0.5 * (1 - gap / root)
        factor = on_cone * self.f_lat + (1 - on_cone)
        eps = self.eps
        return 0.5 * (wedge + ca.sqrt(wedge * wedge + eps * eps)), factor, nx, ny, wedge


def graded_mesh(intervals: int, floor: float = 0.0) -> np.ndarray:
    """Relative interval lengths, mean 1: the first intervals are NLP_MESH_GRADING of the rest.

    The contact force starts at zero and must be built up by the z axis from rest; on a
    uniform mesh that rise costs about half an interval of full force (T 3.6 % long at 40
    intervals on the 1-DOF analytic case). Short first intervals make it cheap. ``floor``
    (relative to the other intervals) keeps them from getting shorter than what the cell can
    execute: detail finer than the servo period is lost in its samples.
    """
    mesh = np.ones(intervals)
    grading = [max(g, floor) for g in NLP_MESH_GRADING[: max(0, intervals - 4)]]
    mesh[: len(grading)] = np.minimum(grading, 1.0)
    return mesh * intervals / mesh.sum()


def _radau(d: int) -> tuple[np.ndarray, np.ndarray]:
    """Radau IIA points τ_1..τ_d in (0, 1] and derivative matrix C[r, c] = ℓ_r'(τ_c)."""
    tau = np.append(0.0, ca.collocation_points(d, "radau"))
    C = np.zeros((d + 1, d + 1))
    for r in range(d + 1):
        coeff = np.array([1.0])
        for m in range(d + 1):
            if m != r:
                coeff = np.convolve(coeff, [1.0, -tau[m]]) / (tau[r] - tau[m])
        dpoly = np.polyder(coeff)
        C[r] = np.polyval(dpoly, tau)
    return tau[1:], C


def _layout(shape: Shape) -> Layout:
    n, N, d = shape.psi_count, shape.intervals, shape.points
    counter = iter(range(10**9))

    def take(*dims: int) -> np.ndarray:
        size = int(np.prod(dims))
        return np.array([next(counter) for _ in range(size)]).reshape(dims)

    # Stage-wise ordering keeps the KKT matrix banded before any fill-reducing reordering.
    h = np.zeros(N, dtype=int)
    z = np.zeros((N + 1, 3), dtype=int)
    jerk = np.zeros(N, dtype=int)
    x_knot = np.zeros((n, N + 1, 6), dtype=int)
    x_col = np.zeros((n, N, d, 6), dtype=int)
    # collocation: the normal force at each point is a variable; shooting: a row of g
    force = np.zeros((n, N, d if shape.method == "collocation" else 0), dtype=int)
    z[0] = take(3)
    x_knot[:, 0, :] = take(n, 6)
    for k in range(N):
        h[k] = take(1)[0]
        jerk[k] = take(1)[0]
        for j in range(n):
            x_col[j, k] = take(d, 6)
            force[j, k] = take(force.shape[2])
        z[k + 1] = take(3)
        x_knot[:, k + 1, :] = x_col[:, k, d - 1, :]  # the last point is the interval's end
    slack = take(n)
    return Layout(h, z, jerk, x_knot, x_col, force, slack, next(counter))


@functools.cache
def _interval_function(d: int) -> ca.Function:
    """Collocation residuals and penetrations of one interval and one direction (Radau IIA of
    degree ``d``).

    (h, z-state[3] at the interval's start, jerk, X[6 x (d+1)] at the start and collocation
    points, N[d], ψ, p) -> (residuals[7d], wedge[d]). Built once and called per interval and
    direction, so the NLP's expression graph is assembled in C++ rather than traced in Python;
    the same function is what :func:`_local_derivatives` differentiates.
    """
    tau, Cmat = _radau(d)
    h, jk, psi = ca.SX.sym("h"), ca.SX.sym("jerk"), ca.SX.sym("psi")
    zs = ca.SX.sym("z", 3)
    X = ca.SX.sym("X", 6, d + 1)
    nf = ca.SX.sym("N", d)
    p = ca.SX.sym("p", _P_MATRICES + _P_SCALARS)
    A = ca.reshape(p[0:9], 3, 3)
    B = ca.reshape(p[9:18], 3, 3)
    Cm = ca.reshape(p[18:27], 3, 3)
    law = _Law.of(p)
    c, s = ca.cos(psi), ca.sin(psi)
    res, wedges = [], []
    for m in range(d):
        tm = tau[m] * h
        zz = zs[0] + zs[1] * tm + zs[2] * tm**2 / 2 + jk * tm**3 / 6
        zr = zs[1] + zs[2] * tm + jk * tm**2 / 2
        y, yr = X[0:3, m + 1], X[3:6, m + 1]
        # A typed start (the r = 0 term) rather than sum()'s int 0: same terms, same order.
        dX = sum((Cmat[r, m + 1] * X[:, r] for r in range(1, d + 1)), Cmat[0, m + 1] * X[:, 0])
        force, factor, nx, ny, wedge = law.contact(zz, zr, y, yr, c, s)
        load = ca.vertcat(nf[m] * factor * nx, nf[m] * factor * ny, 0)
        res += [dX[0:3] - h * yr, A @ dX[3:6] - h * (load - B @ yr - Cm @ y), nf[m] - force]
        wedges.append(wedge)
    return ca.Function("interval", [h, zs, jk, X, nf, psi, p],
                       [ca.vertcat(*res), ca.vertcat(*wedges)])


@functools.cache
def _local_derivatives(d: int) -> tuple[ca.Function, ca.Function, ca.Function]:
    """One interval and direction's rows (residuals[7d], then wedges[d]), their constraint
    Jacobian and their Lagrangian Hessian, with respect to its own 5 + 6(d + 1) + d variables
    v = (h, z-state, jerk, vec X, N).

    The NLP is separable by (interval, direction): every collocation and touch row depends on
    one such v only. Differentiating one copy and mapping it costs milliseconds, where CasADi's
    AD of the whole expanded graph took ~6 s of the 8x40 build (and a 1.9M-node Hessian).
    """
    interval = _interval_function(d)
    nv = 5 + 6 * (d + 1) + d
    v = ca.SX.sym("v", nv)
    psi = ca.SX.sym("psi")
    p = ca.SX.sym("p", _P_MATRICES + _P_SCALARS)
    res, wedge = interval(v[0], v[1:4], v[4], ca.reshape(v[5:5 + 6 * (d + 1)], 6, d + 1),
                          v[5 + 6 * (d + 1):], psi, p)
    return _compiled_derivatives("interval", ca.vertcat(res, wedge), v, psi, p)


def _compiled_derivatives(name: str, rows: ca.SX, v: ca.SX, const: ca.SX, p: ca.SX
                          ) -> tuple[ca.Function, ca.Function, ca.Function]:
    """``rows``, their Jacobian and the Hessian of their λ-weighted sum with respect to ``v``
    as compiled functions ``{name}_rows(v, const, p)``, ``{name}_jac(v, const, p)`` and
    ``{name}_hess(v, const, p, λ)`` (interpreted, the default's 640 sub-step rows took 10 ms
    of every IPOPT iteration, twice: g and the Jacobian's own g)."""
    lam = ca.SX.sym("lam", rows.numel())
    hess, _ = ca.hessian(ca.dot(lam, rows), v)
    jac = ca.jacobian(rows, v)
    # with its Jacobian: CasADi's IPOPT interface differentiates g once at construction
    return (cached_compiled(lambda o: ca.Function(f"{name}_rows", [v, const, p], [rows], o),
                            with_jacobian=True),
            cached_compiled(lambda o: ca.Function(f"{name}_jac", [v, const, p], [jac], o)),
            cached_compiled(lambda o: ca.Function(f"{name}_hess", [v, const, p, lam], [hess],
                                                  o)))


def fastest_mode(data: ProblemData) -> float:
    """Highest angular frequency of the scaled arm with the contact spring on, rad per unit of
    the time scale (what a time step must resolve)."""
    stiff = data.C + np.diag([data.kappa, data.kappa, 0.0])  # arm plus contact spring
    return float(np.sqrt(np.max(np.abs(np.linalg.eigvals(np.linalg.solve(data.A, stiff))))))


def shooting_substeps(data: ProblemData, intervals: int) -> int:
    """Sub-steps per interval for the shooting method over a nominal horizon of
    NLP_GUESS_HORIZON time units: at most SHOOTING_PHASE of the fastest mode ω per sub-step,
    and RK4's numerical damping of that mode over all K sub-steps, K (ωH/K)⁶/144, at most
    SHOOTING_AMPLITUDE_LOSS, rounded up to one of SHOOTING_SUBSTEPS (``InvalidParameter``
    beyond the largest: use more intervals or collocation)."""
    turn = fastest_mode(data) * NLP_GUESS_HORIZON  # phase of the fastest mode over the horizon
    steps = (turn**6 / (144.0 * SHOOTING_AMPLITUDE_LOSS)) ** 0.2
    need = max(1, math.ceil(turn / intervals / SHOOTING_PHASE), math.ceil(steps / intervals))
    # one of a few counts, so that few shapes are ever built (each build takes seconds)
    q = next((c for c in SHOOTING_SUBSTEPS if c >= need), need)
    if q > SHOOTING_MAX_SUBSTEPS:
        raise InvalidParameter(
            f"the contact is too stiff for {intervals} shooting intervals ({q} sub-steps per "
            f"interval, at most {SHOOTING_MAX_SUBSTEPS}): use more intervals or method "
            "collocation", field="intervals")
    return q


@functools.cache
def _substep_function() -> ca.Function:
    """Residuals and penetration of one shooting sub-step and one direction.

    (h, z-state[3] at the interval's start, jerk, x0[6], x1[6], (ψ, σ, φ), p) ->
    (rows[7], wedge): the first six rows are x1 less one classical Runge-Kutta step of the
    planning model (the same arm and contact law as :func:`_interval_function`) from x0 over
    φ·h, starting at σ·h into the interval; the seventh is the normal force at x1 (bounded by
    the NLP, not a variable: a force variable per sub-step took the default's cold solve from
    53 to 78 IPOPT iterations). Every sub-step of every shape is this one function (σ and φ
    are inputs), compiled once.
    """
    h, jk = ca.SX.sym("h"), ca.SX.sym("jerk")
    zs = ca.SX.sym("z", 3)
    x0, x1 = ca.SX.sym("x0", 6), ca.SX.sym("x1", 6)
    const = ca.SX.sym("c", 3)  # ψ, σ, φ
    p = ca.SX.sym("p", _P_MATRICES + _P_SCALARS)
    A = ca.reshape(p[0:9], 3, 3)
    B = ca.reshape(p[9:18], 3, 3)
    Cm = ca.reshape(p[18:27], 3, 3)
    a_inv = ca.inv(A)
    law = _Law.of(p)
    c, s = ca.cos(const[0]), ca.sin(const[0])
    t0, dt = const[1] * h, const[2] * h

    def axis(t: ca.SX) -> tuple[ca.SX, ca.SX]:
        return (zs[0] + zs[1] * t + zs[2] * t**2 / 2 + jk * t**3 / 6,
                zs[1] + zs[2] * t + jk * t**2 / 2)

    def rate(t: ca.SX, x: ca.SX) -> ca.SX:
        y, yr = x[0:3], x[3:6]
        force, factor, nx, ny, _ = law.contact(*axis(t), y, yr, c, s)
        load = ca.vertcat(force * factor * nx, force * factor * ny, 0)
        return ca.vertcat(yr, a_inv @ (load - B @ yr - Cm @ y))

    k1 = rate(t0, x0)
    k2 = rate(t0 + dt / 2, x0 + dt / 2 * k1)
    k3 = rate(t0 + dt / 2, x0 + dt / 2 * k2)
    k4 = rate(t0 + dt, x0 + dt * k3)
    step = x0 + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    force, _, _, _, wedge = law.contact(*axis(t0 + dt), x1[0:3], x1[3:6], c, s)
    return ca.Function("substep", [h, zs, jk, x0, x1, const, p],
                       [ca.vertcat(x1 - step, force), wedge])


@functools.cache
def _substep_derivatives() -> tuple[ca.Function, ca.Function, ca.Function]:
    """One sub-step and direction's rows (residuals[7], wedge), constraint Jacobian and
    Lagrangian Hessian with respect to its 17 variables v = (h, z-state, jerk, x0, x1) (see
    :func:`_local_derivatives`)."""
    fn = _substep_function()
    v = ca.SX.sym("v", 17)
    const = ca.SX.sym("c", 3)
    p = ca.SX.sym("p", _P_MATRICES + _P_SCALARS)
    res, wedge = fn(v[0], v[1:4], v[4], v[5:11], v[11:17], const, p)
    return _compiled_derivatives("substep", ca.vertcat(res, wedge), v, const, p)


def warm_cache() -> None:
    """Compile (or load) both methods' local derivatives now: what an image build runs so that
    its containers load them from the on-disk cache (solver.model.cached_compiled)."""
    _local_derivatives(NLP_COLLOCATION_DEGREE)
    _substep_derivatives()


def _assemble(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray,
              values: ca.MX, upper: bool) -> ca.MX:
    """The sparse matrix with entries ``values`` (MX, one per triplet) at (rows, cols), summed
    where triplets coincide; with ``upper`` only the triplets on or above the diagonal."""
    keep = np.flatnonzero(rows <= cols) if upper else np.arange(rows.size)
    nrow, ncol = shape
    sp, mapping = ca.Sparsity.triplet(nrow, ncol, rows[keep].tolist(), cols[keep].tolist(),
                                      True)
    scatter = ca.DM(ca.Sparsity.triplet(sp.nnz(), rows.size, list(mapping), keep.tolist()),
                    1.0)
    return ca.MX(sp, ca.mtimes(scatter, values))


def _assembled(local: tuple[ca.Function, ca.Function, ca.Function], w: ca.SX, pars: ca.SX,
               f: ca.SX, rest_g: ca.SX, rest_rows: np.ndarray, local_vars: np.ndarray,
               local_rows: np.ndarray, local_psi: np.ndarray, psi_offset: int,
               local_const: np.ndarray | None = None
               ) -> tuple[dict[str, ca.MX], ca.Function, ca.Function]:
    """The NLP and IPOPT's constraint Jacobian and (upper) Lagrangian Hessian, the rows of the
    (interval, direction) or (sub-step, direction) calls being one mapped call of ``local``'s
    rows function and its derivatives (:func:`_local_derivatives` or
    :func:`_substep_derivatives`), the few remaining rows ``rest_g`` (the z axis's cubic, the
    mesh links, the energy rows: rows ``rest_rows`` of g) and ``f`` CasADi expressions in
    ``w`` and ``pars`` differentiated by its AD.

    Mapped rather than inlined, the graph holds each call once instead of its expression: the
    shooting shape's 640 sub-steps took 8 s per IPOPT instance to construct inlined.
    ``local_vars`` (nv, calls) and ``local_rows`` (rows per call, calls) index w and g;
    ``local_psi`` (calls,) is each call's direction index, at ``psi_offset`` in the parameters;
    ``local_const`` (k, calls), if given, are numbers each call takes below its ψ.
    """
    rows_local, jac_local, hess_local = local
    calls = local_vars.shape[1]
    ng, nx = rest_rows.size + local_rows.size, w.numel()
    x = ca.MX.sym("x", nx)
    p = ca.MX.sym("p", pars.numel())
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
    V = ca.reshape(x[local_vars.ravel(order="F").tolist()], local_vars.shape[0], calls)
    psi = ca.reshape(p[(psi_offset + local_psi).tolist()], 1, calls)
    if local_const is not None:
        psi = ca.vertcat(psi, ca.DM(local_const))
    common = p[:_P_MATRICES + _P_SCALARS]
    L = ca.reshape(lam_g[local_rows.ravel(order="F").tolist()], local_rows.shape[0], calls)
    # g: the remaining rows, then the calls' columns, put in their rows' order
    position = np.empty(ng, dtype=int)
    position[rest_rows] = np.arange(rest_rows.size)
    position[local_rows.ravel(order="F")] = rest_rows.size + np.arange(local_rows.size)
    rest_fn = ca.Function("rest_g", [w, pars], [rest_g])
    g = ca.vertcat(rest_fn(x, p), ca.vec(rows_local.map(calls)(V, psi, common)))
    g = g[position.tolist()]
    nlp = {"x": x, "p": p, "f": ca.Function("f", [w, pars], [f])(x, p), "g": g}

    def triplets(pattern: ca.Sparsity, row_of: np.ndarray, col_of: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Global (row, col) of every call's nonzeros, in the mapped output's order."""
        r, c = (np.asarray(a) for a in pattern.get_triplet())
        return (row_of[r].ravel(order="F"), col_of[c].ravel(order="F"))

    # Jacobian: the calls' blocks, then the remaining rows (CasADi's AD: small expressions)
    jl = jac_local.map(calls)(V, psi, common)
    jr, jc = triplets(jac_local.sparsity_out(0), local_rows, local_vars)
    j_rest = ca.Function("rest_jac", [w, pars], [ca.jacobian(rest_g, w)])
    rr, rc = (np.asarray(a) for a in j_rest.sparsity_out(0).get_triplet())
    jac = _assemble((ng, nx), np.concatenate([jr, rest_rows[rr]]), np.concatenate([jc, rc]),
                    ca.vertcat(jl.nz[:], j_rest(x, p).nz[:]), upper=False)
    jac_g = ca.Function("nlp_jac_g", [x, p], [g, jac], ["x", "p"], ["g", "jac_g_x"])
    # Hessian: lam_f f and the remaining rows by AD, the calls' blocks mapped
    hl = hess_local.map(calls)(V, psi, common, L)
    hr, hc = triplets(hess_local.sparsity_out(0), local_vars, local_vars)
    sym_f, sym_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", rest_rows.size)
    h_rest_expr, _ = ca.hessian(sym_f * f + ca.dot(sym_g, rest_g), w)
    h_rest = ca.Function("rest_hess", [w, pars, sym_f, sym_g], [h_rest_expr])
    qr, qc = (np.asarray(a) for a in h_rest.sparsity_out(0).get_triplet())
    hess = _assemble((nx, nx), np.concatenate([hr, qr]), np.concatenate([hc, qc]),
                     ca.vertcat(hl.nz[:], h_rest(x, p, lam_f, lam_g[rest_rows.tolist()]).nz[:]),
                     upper=True)
    hess_lag = ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [hess],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    return nlp, jac_g, hess_lag


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


def _libc_function(name: str) -> Any | None:
    """A function of the process's C library (None where there is none of that name)."""
    try:
        return getattr(ctypes.CDLL(None), name)
    except (OSError, AttributeError):
        return None


@functools.cache
def keep_freed_memory() -> int:
    """Have the C allocator keep freed blocks up to MALLOC_KEEP_BYTES for reuse instead of
    returning them to the system (glibc's mallopt; elsewhere nothing is changed).

    IPOPT's MUMPS allocates its working space for every factorisation: by default each such
    block is mapped afresh and faulted in page by page (see MALLOC_KEEP_BYTES for what that
    cost). Process-wide, once; :func:`build` calls it. Returns the mmap threshold set, bytes:
    MALLOC_KEEP_BYTES, MALLOC_MMAP_FALLBACK where glibc refuses more (before 2.35), or 0
    where nothing was set. Blocks a thread's own arena cannot hold (~64 MiB) are mapped
    whatever the threshold: the worker processes solve on their main thread.
    """
    mallopt = _libc_function("mallopt")
    if mallopt is None:
        return 0
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    for size in (MALLOC_KEEP_BYTES, MALLOC_MMAP_FALLBACK):
        if mallopt(_M_MMAP_THRESHOLD, size):
            mallopt(_M_TRIM_THRESHOLD, max(size, MALLOC_KEEP_BYTES))
            return size
    return 0


def release_freed_memory() -> None:
    """Hand the free memory the allocator kept back to the system (glibc's malloc_trim;
    elsewhere nothing): after a job, so that a worker idles at its live memory rather than at
    its largest solve's. The next solve faults its working space in once, not once per
    factorisation."""
    trim = _libc_function("malloc_trim")
    if trim is not None:
        trim.argtypes = [ctypes.c_size_t]
        trim(0)


def build(shape: Shape) -> BuiltNLP:
    """Formulate and construct the IPOPT solver for ``shape`` (seconds; do it once)."""
    t0 = time.perf_counter()
    keep_freed_memory()
    n, N, d = shape.psi_count, shape.intervals, shape.points
    shooting = shape.method == "shooting"
    tau = np.arange(1, d + 1) / d if shooting else _radau(d)[0]
    lay = _layout(shape)
    w = ca.SX.sym("w", lay.size)
    p = ca.SX.sym("p", _P_MATRICES + _P_SCALARS)
    psi_par = ca.SX.sym("psi", n)
    mesh = ca.SX.sym("mesh", N)  # relative interval lengths (see graded_mesh)
    penalty = ca.SX.sym("energy_penalty")  # weight of the energy caps' ℓ1 penalty
    M_E = ca.reshape(p[27:36], 3, 3)
    K_E = ca.reshape(p[36:45], 3, 3)
    jerk_weight = p[_P_MATRICES + 6]

    rest: list[ca.SX] = []  # the rows outside the calls, and where they are in g
    rest_rows: list[np.ndarray] = []
    row_count = 0  # rows of g so far
    local_vars, res_rows, local_psi = [], [], []  # per (interval or sub-step, direction) call
    local_const: list[tuple[float, float]] = []  # shooting: each sub-step's (σ, φ)
    force_rows = np.zeros((n, N, d if shooting else 0), dtype=int)  # shooting: N's rows of g
    residuals = 7 if shooting else 7 * d  # rows per call before its touch rows (1 or d)

    def eq(expr: ca.SX) -> None:
        nonlocal row_count
        rest.append(expr)
        rest_rows.append(row_count + np.arange(int(expr.numel())))
        row_count += int(expr.numel())

    def local(variables: np.ndarray, j: int) -> None:
        """One (interval or sub-step, direction) call: its variables, residual rows, direction."""
        nonlocal row_count
        local_vars.append(variables)
        res_rows.append(row_count + np.arange(residuals))
        local_psi.append(j)
        row_count += residuals

    law = _Law.of(p)
    for k in range(N):
        h = w[lay.h[k]]
        z0, v0, a0 = (w[lay.z[k, i]] for i in range(3))
        jk = w[lay.jerk[k]]
        z1, v1, a1 = (w[lay.z[k + 1, i]] for i in range(3))
        # exact cubic propagation of the z axis
        eq(ca.vertcat(
            z1 - (z0 + v0 * h + a0 * h**2 / 2 + jk * h**3 / 6),
            v1 - (v0 + a0 * h + jk * h**2 / 2),
            a1 - (a0 + jk * h),
        ))
        if k + 1 < N:  # h_{k+1} / h_k = mesh_{k+1} / mesh_k: one degree of freedom, T
            eq(w[lay.h[k + 1]] * mesh[k] - h * mesh[k + 1])
        axis = np.concatenate([[lay.h[k]], lay.z[k], [lay.jerk[k]]])
        for j in range(n):
            if not shooting:
                local(np.concatenate([axis, lay.x_knot[j, k], lay.x_col[j, k].ravel(),
                                      lay.force[j, k]]), j)
                continue
            for m in range(d):  # one Runge-Kutta sub-step per call, from the state before it
                start = lay.x_knot[j, k] if m == 0 else lay.x_col[j, k, m - 1]
                force_rows[j, k, m] = row_count + 6
                local_const.append((m / d, 1 / d))
                local(np.concatenate([axis, start, lay.x_col[j, k, m]]), j)
    touch_start = row_count
    per_call = 1 if shooting else d  # touch rows per call
    row_count += len(res_rows) * per_call
    local_rows = np.hstack([np.array(res_rows),
                            touch_start + np.arange(len(res_rows) * per_call
                                                    ).reshape(-1, per_call)]).T
    energy_start = row_count
    for j in range(n):  # lateral energy at the horizon's end, bounded by the planner's cap
        c, s = ca.cos(psi_par[j]), ca.sin(psi_par[j])
        xe = w[lay.x_knot[j, N]]
        y, yr = xe[0:3], xe[3:6]
        r, _, _, _ = law.offset(y, ca.SX.zeros(3), c, s)
        pen = law.kappa * (r - law.clear)
        wall = 0.5 * (pen + ca.sqrt(pen * pen + law.eps**2)) / law.kappa  # >= max(0, ρ̃ − c̃)
        eq(0.5 * yr.T @ M_E @ yr + 0.5 * y.T @ K_E @ y + 0.5 * law.kappa * wall**2
           - w[lay.slack[j]])

    objective = ca.sum1(w[lay.h]) + jerk_weight * ca.sumsqr(w[lay.jerk]) / N + \
        penalty * ca.sum1(w[lay.slack])
    nlp, jac_g, hess_lag = _assembled(
        _substep_derivatives() if shooting else _local_derivatives(d), w,
        ca.vertcat(p, psi_par, mesh, penalty), objective, ca.vertcat(*rest),
        np.concatenate(rest_rows), np.array(local_vars).T, local_rows, np.array(local_psi),
        _P_MATRICES + _P_SCALARS, np.array(local_const).T if shooting else None)
    # asks IPOPT to stop once the job is out of time or unwanted (solver.budget)
    name = f"insertion_{n}x{N}" + (f"_shooting{d}" if shooting else "")
    stop = IpoptStop(f"{name}_stop", lay.size, int(nlp["g"].numel()),
                     int(nlp["p"].numel()))
    solver = ca.nlpsol(name, "ipopt", nlp,
                       {**NLP_IPOPT_OPTIONS, "jac_g": jac_g, "hess_lag": hess_lag,
                        "iteration_callback": stop})
    # the warm instance reuses the cold one's derivative functions
    shared = {key: solver.get_function(fn) for key, fn in (
        ("hess_lag", "nlp_hess_l"), ("jac_g", "nlp_jac_g"), ("grad_f", "nlp_grad_f"))}
    warm = ca.nlpsol(f"{name}_warm", "ipopt", nlp,
                     {**NLP_IPOPT_OPTIONS, **NLP_IPOPT_WARM_OPTIONS, **shared,
                      "iteration_callback": stop})
    far = ca.nlpsol(f"{name}_far", "ipopt", nlp,
                    {**NLP_IPOPT_OPTIONS, **NLP_IPOPT_WARM_OPTIONS, **NLP_IPOPT_FAR_WARM_OPTIONS,
                     **shared, "iteration_callback": stop})
    lbg = np.zeros(nlp["g"].numel())
    ubg = np.zeros(nlp["g"].numel())
    energy_rows = energy_start + np.arange(n)
    touch_rows = np.arange(touch_start, energy_start)
    lbg[touch_rows] = -NLP_CONTACT_SLACK
    ubg[touch_rows] = np.inf
    lbg[force_rows.ravel()] = -np.inf  # N >= 0 by its law; N <= N_max
    ubg[force_rows.ravel()] = 1.0
    lbg[energy_rows] = -np.inf
    ubg[energy_rows] = np.inf
    return BuiltNLP(shape, solver, warm, lay, lbg, ubg, energy_rows, tau,
                    time.perf_counter() - t0, stop, force_rows, far)


# SolverRecord.status of a solve IPOPT stopped at the plan's answer-by time (solver.budget):
# not one of IPOPT's own, and never a success
BUDGET_STOP = "Stopped_At_Time_Budget"

_BUILT: OrderedDict[Shape, BuiltNLP] = OrderedDict()  # most recently used last
_BUILT_LOCK = threading.Lock()


def get_nlp(shape: Shape) -> BuiltNLP:
    """The process-wide solver for ``shape``, built on first use (the NLP_SHAPE_CACHE most
    recently used are kept: each holds two IPOPT instances and their derivative graphs)."""
    with _BUILT_LOCK:
        nlp = _BUILT.pop(shape, None)
        if nlp is None:
            nlp = build(shape)
        _BUILT[shape] = nlp
        while len(_BUILT) > NLP_SHAPE_CACHE:
            _BUILT.popitem(last=False)
        return nlp


def built_shapes() -> list[Shape]:
    """The shapes built in this process, least recently used first."""
    with _BUILT_LOCK:
        return list(_BUILT)


def drop_shapes(keep: set[Shape]) -> list[Shape]:
    """Forget the built solvers of every shape not in ``keep`` (their memory is freed once
    nothing else holds them); the shapes dropped. An idle worker calls it (app.jobs.idle), so
    that one request of a large shape (16 x 160: ~1.5 GB) does not stay resident."""
    with _BUILT_LOCK:
        gone = [s for s in _BUILT if s not in keep]
        for s in gone:
            del _BUILT[s]
    return gone


@dataclass(frozen=True)
class SolverRecord:
    """How the NLP went (status, iterations, timings), like scipy's OdeResult."""

    name: str
    status: str
    success: bool
    iterations: int
    solve_time: float
    build_time: float
    message: str
    attempts: int = 1


@dataclass
class Solution:
    """A primal-dual point of the NLP and the request it solved (for warm starts)."""

    key: np.ndarray  # request's NLP parameters without ψ (nondimensional)
    psi: np.ndarray  # planning directions it ended with
    x: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray


def _bounds(nlp: BuiltNLP, data: ProblemData, mesh: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    lay = nlp.layout
    lbx = np.full(lay.size, -np.inf)
    ubx = np.full(lay.size, np.inf)
    N = nlp.shape.intervals
    h_nom = NLP_GUESS_HORIZON / N * mesh
    lbx[lay.h], ubx[lay.h] = 1e-3 * h_nom, 50.0 * h_nom
    lbx[lay.z[:, 1]], ubx[lay.z[:, 1]] = -data.v_max, data.v_max
    lbx[lay.z[:, 2]], ubx[lay.z[:, 2]] = -data.a_max, data.a_max
    lbx[lay.jerk], ubx[lay.jerk] = -data.j_max, data.j_max
    lbx[lay.z[0]] = ubx[lay.z[0]] = 0.0  # from rest at first contact
    lbx[lay.z[-1, 0]] = ubx[lay.z[-1, 0]] = data.z_final  # past the corner
    lbx[lay.z[-1, 1]] = 0.0  # still going down: the bore run follows
    # z̈(T) = 0: the bore run starts from a steady speed <= v_max (a ramp of z̈ to zero after T
    # could overshoot v_max)
    lbx[lay.z[-1, 2]] = ubx[lay.z[-1, 2]] = 0.0
    lbx[lay.x_knot[:, 0, :].ravel()] = ubx[lay.x_knot[:, 0, :].ravel()] = 0.0  # arm at rest
    lbx[lay.force.ravel()], ubx[lay.force.ravel()] = 0.0, 1.0  # 0 <= N <= N_max
    lbx[lay.slack] = 0.0
    return lbx, ubx


@functools.lru_cache(maxsize=NLP_SHAPE_CACHE)
def _guess_steps(n: int) -> ca.Function:
    """NLP_GUESS_CHUNK steps of the simulated guess over n directions, in one call.

    One step (semi-implicit Euler of the planning model, the z axis riding the contact; see
    :func:`_simulated_guess`) maps s = (t, z, ż, y[3n], ẏ[3n]) to the next s and the normal
    forces N[n] at s; parameters (ψ[n], p, dt, speed, rise, margin, z_final). Stepping in C++
    rather than a Python loop: the guess took 0.4 s of a cold default plan (~2900 steps).
    """
    psi = ca.SX.sym("psi", n)
    p = ca.SX.sym("p", _P_MATRICES + _P_SCALARS)
    dt, speed, rise, margin, z_final = (ca.SX.sym(k) for k in (
        "dt", "speed", "rise", "margin", "z_final"))
    state = ca.SX.sym("s", 3 + 6 * n)
    t, z, zr = state[0], state[1], state[2]
    y = ca.reshape(state[3:3 + 3 * n], 3, n)
    yr = ca.reshape(state[3 + 3 * n:], 3, n)
    A = ca.reshape(p[0:9], 3, 3)
    B = ca.reshape(p[9:18], 3, 3)
    Cm = ca.reshape(p[18:27], 3, 3)
    law = _Law.of(p)
    forces, y_new, yr_new, reach = [], [], [], []
    for j in range(n):
        c, s = ca.cos(psi[j]), ca.sin(psi[j])
        force, factor, nx, ny, _ = law.contact(z, zr, y[:, j], yr[:, j], c, s)
        load = ca.vertcat(force * factor * nx, force * factor * ny, 0)
        yr_j = yr[:, j] + dt * ca.solve(A, load - B @ yr[:, j] - Cm @ y[:, j])
        y_j = y[:, j] + dt * yr_j
        # the deepest contact after the arm's step (ż of the old step, as the NLP's guess had)
        r, _, _, _ = law.offset(y_j, yr_j, c, s)
        forces.append(force)
        y_new.append(y_j)
        yr_new.append(yr_j)
        reach.append(1 - r)
    ramp = ca.fmin(t / rise, 1.0)
    z_next = z + dt * speed * ramp * ramp * (3 - 2 * ramp)
    z_next = ca.fmin(ca.fmax(z_next, ca.mmax(ca.vertcat(*reach)) - margin), z_final)
    nxt = ca.vertcat(t + dt, z_next, (z_next - z) / dt, ca.vec(ca.horzcat(*y_new)),
                     ca.vec(ca.horzcat(*yr_new)))
    step = ca.Function("guess_step", [state, psi, p, dt, speed, rise, margin, z_final],
                       [nxt, ca.vertcat(*forces)])
    return step.mapaccum("guess_steps", NLP_GUESS_CHUNK)


def _simulated_guess(nlp: BuiltNLP, data: ProblemData, psi: np.ndarray, mesh: np.ndarray
                     ) -> np.ndarray:
    """A primal point from simulating the planning model itself (scaled units).

    The z axis ramps up to NLP_GUESS_SPEED (depth units per time unit) but never lags more
    than half the NLP's contact slack behind the deepest contact: the peg rides the chamfer
    as the NLP's touch rows ask, so the guess violates only the z-axis limits and the force
    bound, not the contact. Every arm state, force and interval length comes from that one
    simulation (semi-implicit Euler, NLP_GUESS_STEP of the fastest period). Measured on the
    default: 79 IPOPT iterations instead of 416 from a ramp with the arm following it.
    """
    lay = nlp.layout
    n = psi.size
    p = data.vector()
    dt = NLP_GUESS_STEP / max(fastest_mode(data), 1e-9)
    margin = 0.5 * NLP_CONTACT_SLACK / (data.kappa * data.sin_alpha)
    t_max = 50.0 * NLP_GUESS_HORIZON
    steps = _guess_steps(n)
    states, forces = [np.zeros((3 + 6 * n, 1))], []
    while states[-1][1, -1] < data.z_final and states[-1][0, -1] < t_max:
        budget.check()
        s, f = steps(states[-1][:, -1], psi, p, dt, NLP_GUESS_SPEED, NLP_GUESS_RISE, margin,
                     data.z_final)
        states.append(np.array(s))
        forces.append(np.array(f))
    S = np.concatenate(states, axis=1)  # (3 + 6n, 1 + steps)
    F = np.concatenate(forces, axis=1)  # (n, steps): at the state before each step
    # stop where the Python loop stopped: at the first state with z at the end or t past t_max
    done = np.flatnonzero((S[1] >= data.z_final) | (S[0] >= t_max))
    last = int(done[0]) if done.size else S.shape[1] - 1
    tt, zz = S[0, :last + 1], S[1, :last + 1]
    Y = S[3:3 + 3 * n, :last + 1].reshape(n, 3, -1, order="C")
    YR = S[3 + 3 * n:, :last + 1].reshape(n, 3, -1, order="C")
    # forces stored with each new state, the first state's as zero
    FF = np.concatenate([np.zeros((n, 1)), F[:, :last]], axis=1)
    h = tt[-1] / nlp.shape.intervals * mesh
    knots = np.concatenate([[0.0], np.cumsum(h)])
    w = np.zeros(lay.size)
    w[lay.h] = h
    zk = np.interp(knots, tt, zz)
    vk = np.gradient(zk, knots)
    vk[0] = 0.0
    ak = np.gradient(vk, knots)
    ak[0] = ak[-1] = 0.0
    w[lay.z[:, 0]], w[lay.z[:, 1]], w[lay.z[:, 2]] = zk, vk, ak
    w[lay.jerk] = np.diff(ak) / h
    t_col = knots[:-1, None] + np.outer(h, nlp.tau)  # (N, d)
    for j in range(n):
        for i in range(3):
            w[lay.x_col[j, ..., i]] = np.interp(t_col, tt, Y[j, i])
            w[lay.x_col[j, ..., 3 + i]] = np.interp(t_col, tt, YR[j, i])
        if lay.force.size:
            w[lay.force[j]] = np.interp(t_col, tt, FF[j])
    return w


def _feasible_slack(nlp: BuiltNLP, x0: np.ndarray, par: np.ndarray, cap: np.ndarray | None
                    ) -> np.ndarray:
    """Set the energy slacks of a primal point so that its energy rows hold."""
    if cap is None:
        return x0
    g = np.array(nlp.solver.oracle()(x=x0, p=par)["g"]).ravel()
    energy = g[nlp.energy_rows] + x0[nlp.layout.slack]
    x0 = x0.copy()
    x0[nlp.layout.slack] = np.maximum(energy - cap, 0.0)
    return x0


WarmStart = Literal["duals", "far", "primal"]  # how :func:`solve` starts from a solution


def solve(nlp: BuiltNLP, data: ProblemData, psi: np.ndarray, start: Solution | None = None,
          mesh: np.ndarray | None = None, energy_cap: np.ndarray | None = None, *,
          warm: WarmStart = "duals", energy_penalty: float = NLP_ENERGY_PENALTY
          ) -> tuple[Solution, SolverRecord]:
    """Solve one instance: cold from a simulation of the planning model, or warm from a
    neighbour's solution.

    Parameters
    ----------
    nlp : BuiltNLP
    data : ProblemData
        The request's numbers.
    psi : (psi_count,) rad
        Planning directions.
    start : Solution, optional
        Primal-dual point to warm-start from (same shape).
    mesh : (intervals,), optional
        Relative interval lengths (default :func:`graded_mesh`).
    energy_cap : (psi_count,), optional
        Upper bound on each scenario's lateral energy at the horizon's end, in units of
        e·N_max (default: none).
    warm : {"duals", "far", "primal"}
        How to start from ``start`` (ignored without one): from its primal and dual point
        (``"duals"``, monotone μ from 1e-6: NLP_IPOPT_WARM_OPTIONS; a repair of the loop's
        last solution); the same with an adaptive μ (``"far"``, NLP_IPOPT_FAR_WARM_OPTIONS:
        ``start`` solved another problem, a remembered neighbour's or one whose caps a damped
        arm's decay credit raised); or the cold instance (ordinary μ and bound pushes) from
        its primal point only, with the energy slacks reset to hold the new cap
        (``"primal"``; for a start that breaks a tightened bound).
    energy_penalty : float
        Weight of the caps' exact (ℓ1) penalty, time-scale units per unit of e·N_max. The cap
        holds wherever it can only if this exceeds the cap's multiplier, which grows with the
        contact stiffness (see :func:`energy_excess`).
    """
    if warm not in get_args(WarmStart):
        raise InvalidParameter(f"warm must be one of {get_args(WarmStart)}, not {warm!r}",
                               field="warm")
    psi = np.asarray(psi, dtype=float)
    if psi.shape != (nlp.shape.psi_count,):
        raise InvalidParameter(f"psi must have shape ({nlp.shape.psi_count},)", field="psi")
    mesh = graded_mesh(nlp.shape.intervals) if mesh is None else np.asarray(mesh, float)
    if mesh.shape != (nlp.shape.intervals,) or np.any(mesh <= 0):
        raise InvalidParameter("mesh must hold one positive length per interval", field="mesh")
    lbx, ubx = _bounds(nlp, data, mesh)
    ubg = nlp.ubg.copy()
    if energy_cap is not None:
        cap = np.asarray(energy_cap, dtype=float)
        if cap.shape != psi.shape:
            raise InvalidParameter(f"energy_cap must have shape {psi.shape}", field="energy_cap")
        ubg[nlp.energy_rows] = cap
    if not (math.isfinite(energy_penalty) and energy_penalty > 0):
        raise InvalidParameter("energy_penalty must be positive and finite",
                               field="energy_penalty")
    args = {"p": np.concatenate([data.vector(), psi, mesh, [energy_penalty]]),
            "lbx": lbx, "ubx": ubx,
            "lbg": nlp.lbg, "ubg": ubg}
    if start is not None and warm != "primal":
        solver, kind = (nlp.far_solver, "warm start, adaptive μ") if warm == "far" else \
            (nlp.warm_solver, "warm start")
        args.update(x0=np.clip(start.x, lbx, ubx), lam_g0=start.lam_g, lam_x0=start.lam_x)
    else:
        solver = nlp.solver
        kind = "cold start" if start is None else "cold start from the last point"
        guess = _simulated_guess(nlp, data, psi, mesh) if start is None else start.x
        x0 = np.clip(guess, lbx, ubx)
        cap_used = None if energy_cap is None else ubg[nlp.energy_rows]
        args.update(x0=_feasible_slack(nlp, x0, args["p"], cap_used))
    t0 = time.perf_counter()
    out = solver(**args)
    elapsed = time.perf_counter() - t0
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    stopped = ""
    if status == "User_Requested_Stop":
        budget.check()  # raises why IpoptStop stopped it
        if not budget.overdue():
            # IpoptStop failed (CasADi turns an exception in a callback into a warning and a
            # stop): never let that pass for the problem's own answer
            raise RuntimeError("IPOPT stopped at its iteration callback without a reason")
        status = BUDGET_STOP
        stopped = f", stopped at the plan's time budget of {budget.answer_seconds():.3g} s"
    success = bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level"
    # IPOPT relaxes every bound by its bound_relax_factor (1e-8): clip back, so that e.g. the
    # final ż >= 0 holds exactly (−1.4e-10 m/s once made the bore run refuse the plan)
    sol = Solution(data.vector(), psi.copy(), np.clip(np.array(out["x"]).ravel(), lbx, ubx),
                   np.array(out["lam_g"]).ravel(), np.array(out["lam_x"]).ravel())
    method = "Radau collocation" if nlp.shape.method == "collocation" else \
        f"multiple shooting, {nlp.shape.substeps} RK4 sub-step(s) per interval"
    rec = SolverRecord(name=f"ipopt/mumps ({method})", status=status, success=success,
                       iterations=int(stats.get("iter_count", -1)), solve_time=elapsed,
                       build_time=nlp.build_time, message=f"{status} ({kind}{stopped})")
    return sol, rec


def energy_excess(nlp: BuiltNLP, sol: Solution, energy_cap: np.ndarray) -> float:
    """Largest excess of a solution's terminal energy over its cap, relative to the cap.

    The caps are soft (an exact ℓ1 penalty keeps the NLP feasible when one cannot be met); a
    positive excess means the penalty was cheaper for the NLP than the cap.
    """
    cap = np.asarray(energy_cap, dtype=float)
    return float(np.max(sol.x[nlp.layout.slack] / np.maximum(cap, 1e-12)))


def point_forces(nlp: BuiltNLP, data: ProblemData, w: np.ndarray, psi: np.ndarray
                 ) -> np.ndarray:
    """The NLP's normal force at every point of every interval and direction, (n_psi, N, d),
    in units of its force bound: collocation's variables, or shooting's rows of g at ``w``."""
    lay = nlp.layout
    if lay.force.size:
        return np.asarray(w[lay.force])
    par = np.concatenate([data.vector(), psi, np.ones(nlp.shape.intervals), [1.0]])
    g = np.array(nlp.solver.oracle()(x=w, p=par)["g"]).ravel()  # mesh, penalty: not in N
    return g[nlp.force_rows]


def duration(nlp: BuiltNLP, sol: Solution, data: ProblemData) -> float:
    """T (s) of a solution."""
    return float(np.sum(sol.x[nlp.layout.h]) * data.time_scale)
