"""What happens after the chamfer: an energy certificate for the whole time the peg is in the bore.

Once z is past the corner (:meth:`solver.params.Chamfer.corner_depth`) only the bore wall can
touch the peg while the bound holds, and the wall force is horizontal, with its friction on the
z axis: nothing the z axis does still changes the lateral motion. The lateral system is then
autonomous and its energy

    E = ½ θ̇ᵀ M(θ) θ̇ + ½ Δθᵀ K Δθ + ½ k_c max(0, s)²,   s = ρ − c,

never grows (joint and contact damping only take energy out). The arm's springs pull the peg
toward the wall (its rest position, d = 0, is the misaligned one), but the peg bounces on it:
the contact opens and closes (on the default arm at ~115 Hz, open 36-64 % of the time at the
worst directions; measured outside), and an undamped arm rings for ever. The bound needs no
lasting contact, since it holds for every state of energy E. A bound on the force for all
later time follows from E:
the spring energy of a lateral deflection d is at least ½ dᵀ C⁻¹ d (C = J_H K⁻¹ J_Hᵀ, the
static compliance; a hand rotation can only add energy), so every reachable state has

    V(o) = f(|d|_C) + ½ k_c max(0, ρ − c)² <= E,   |d|_C = √(dᵀ C⁻¹ d).

f(δ) <= ½ δ² is the spring energy's proven floor at the *exact* deflection d
(:func:`spring_energy_floor`): the arm's second-order kinematics (the exact deflection is not
J_H Δθ) take at most a share 2bδ of it, b from the link lengths and joint stiffnesses; about
0.06 % at the default's bore deflections. f is increasing and convex, so V is convex in d (ρ
is convex in d under both laws), and its minimum lies at the resting contact,
s* ≈ k (e − c) / k_c, well inside the bound; so the smallest V over {s >= s_max} is attained on
the curve s = s_max. If E is below that value, no later state has s >= s_max, and the wall force
k_c s stays below k_c s_max. With contact damping, |ṡ| <= |ḋ| is bounded by the kinetic energy
(at most E, since V >= 0), which bounds c_c ṡ too. (This replaced a flat allowance of 1 % of
the arm's energy, which was not proven and, at stiff walls, took most of the narrow window
between resting on the wall and pressing it at N_max.)
"""

from __future__ import annotations

import functools
import math

import numpy as np

from solver.constants import (
    CERTIFICATE_CACHE,
    CERTIFICATE_CURVE_ALLOWANCE,
    CERTIFICATE_CURVE_POINTS,
    CERTIFICATE_MAX_STEPS,
    CERTIFICATE_SEARCH_STEPS,
)
from solver.errors import InvalidParameter
from solver.geometry import tangential_rise
from solver.model import Linearization
from solver.params import Chamfer


def _arm_on_curve(stiffness: np.ndarray, chamfer: Chamfer, psi: np.ndarray, s: np.ndarray
                  ) -> np.ndarray:
    """½ dᵀ C⁻¹ d (J) at the curve points of wall penetration s (m,), directions ψ (m,): (m, n).

    The curve of all deflections d with ρ(d) = c + s: under ``"edge"`` the circle of radius c + s
    about e·u (o = e·u − d at angle ψ + β); under ``"paper"`` Δr_l = e − c − s + rise(Δr_t),
    parametrised by Δr_t. d = a·u + b·w (w ⟂ u), so dᵀ C⁻¹ d = a² q_uu + 2ab q_uw + b² q_ww.
    """
    return _ArmCurves(stiffness, chamfer, psi).at(s)


def _quadratic_form(stiffness: np.ndarray, psi: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """C⁻¹ in each direction's frame (u, w): q_uu, q_uw, q_ww, (m,) each, N/m."""
    u = np.stack([np.cos(psi), np.sin(psi)])  # (2, m)
    w = np.stack([-u[1], u[0]])
    return (np.einsum("im,ij,jm->m", u, stiffness, u),
            np.einsum("im,ij,jm->m", u, stiffness, w),
            np.einsum("im,ij,jm->m", w, stiffness, w))


class _ArmCurves:
    """:func:`_arm_on_curve` for one arm, part and direction set at many s: what does not
    depend on s (C⁻¹ in each direction's frame, the curve's parameter and its sines and
    cosines) is computed once. A search asks for one ψ set at up to ~60 radii. The arithmetic
    that depends on s is the direct form's, in its order, so the values are the same to the
    bit (tests/test_verify.py).

    (An expansion of the energy as a polynomial in the radius took 4 array operations a
    radius instead of 13, the same energies to 1e-15 relative, and a third of force_after's
    time; it moved the servo method's plans by up to 3.8 % (that method's path depends on
    rounding: docs/methods.md), so it was not kept. The direct form loses digits of e − r
    where the curve passes through d = 0: 4e-9 relative there, of an energy near zero.)
    """

    def __init__(self, stiffness: np.ndarray, chamfer: Chamfer, psi: np.ndarray) -> None:
        self.stiffness = stiffness
        self.root = _stiffness_root(stiffness)  # once, not at each of a search's radii
        self.chamfer = chamfer
        self._q = tuple(q[:, None] for q in _quadratic_form(stiffness, psi))
        n = CERTIFICATE_CURVE_POINTS
        if chamfer.geometry == "edge":
            beta = np.linspace(-math.pi, math.pi, n, endpoint=False)[None, :]
            self._cos, self._sin = np.cos(beta), np.sin(beta)
        else:
            self._b = np.linspace(-4.0 * chamfer.misalignment, 4.0 * chamfer.misalignment,
                                  n)[None, :]
            self._rise = tangential_rise(self._b, chamfer.radius)

    def at(self, s: np.ndarray) -> np.ndarray:
        """½ dᵀ C⁻¹ d (J) at the curve points of wall penetration s (m,): (m, n)."""
        e = self.chamfer.misalignment
        q_uu, q_uw, q_ww = self._q
        r = (self.chamfer.clearance + s)[:, None]
        if self.chamfer.geometry == "edge":
            a, b = e - r * self._cos, -r * self._sin
        else:
            a, b = e - r + self._rise, self._b
        return np.asarray(0.5 * (a * a * q_uu + 2 * a * b * q_uw + b * b * q_ww))


def spring_energy_floor(linear: np.ndarray, stiffness: np.ndarray, curvature: float
                        ) -> np.ndarray:
    """Proven floor f(δ) of the arm's spring energy S = ½ Δθᵀ K Δθ (J) over all joint
    deflections whose *exact* peg deflection d has the linear model's energy
    ``linear`` = ½ δ², δ = |d|_C = √(dᵀ C⁻¹ d) (any shape).

    ``stiffness`` is C⁻¹ (2, 2), N/m; ``curvature`` is h = Σᵢ ℓᵢ Σ_{j≤i} 1/k_j, m/J
    (:attr:`solver.model.Linearization.kinematic_curvature`).

    Proof. With g(t) the peg position at θ0 + tΔθ, R0ᵀ(g(1) − g(0)) = J Δθ + r (J the first two
    rows of J_H(θ0)) and r = R0ᵀ∫₀¹ (1 − t) g''(t) dt. The peg is Σᵢ ℓᵢ u(αᵢ) with αᵢ the
    cumulative joint angles, so g'' = −Σᵢ ℓᵢ σᵢ² u(αᵢ(t)), σᵢ = Σ_{j≤i} Δθ_j, and by
    Cauchy–Schwarz σᵢ² <= (Σ_{j≤i} 1/k_j)(Σ_{j≤i} k_j Δθ_j²) <= (Σ_{j≤i} 1/k_j) 2S: |r| <= h S.
    The least spring energy of a first-order deflection J Δθ = d − r is ½ |d − r|²_C (the
    minimum-K-norm solution, C = J K⁻¹ Jᵀ), so √(2S) >= |d − r|_C >= δ − √λ_max(C⁻¹) h S.
    With x = √(2S) and b = √λ_max(C⁻¹) h / 2, x + b x² >= δ; the left side grows with x, so
    x >= x* = 2δ / (1 + √(1 + 4bδ)) and S >= f(δ) = ½ x*². f is increasing and convex
    (f'' = x*'/(1 + 2b x*)² > 0): the least f over a curve is f at the curve's least δ.
    """
    return _floor(linear, _stiffness_root(stiffness), curvature)


def _stiffness_root(stiffness: np.ndarray) -> float:
    """√λ_max(C⁻¹) of :func:`spring_energy_floor` (√(N/m))."""
    return math.sqrt(float(np.max(np.linalg.eigvalsh(stiffness))))


def _floor(linear: np.ndarray, root: float, curvature: float) -> np.ndarray:
    """:func:`spring_energy_floor` with ``root`` = :func:`_stiffness_root` of its stiffness."""
    b = 0.5 * root * curvature
    delta = np.sqrt(2.0 * np.maximum(linear, 0.0))
    x = 2.0 * delta / (1.0 + np.sqrt(1.0 + 4.0 * b * delta))
    return np.asarray(0.5 * x * x)


def _min_on_curve(curves: _ArmCurves, s: np.ndarray, curvature: float | None) -> np.ndarray:
    """min V over each curve s = const (one per ψ), refined around the best grid point, J.

    On the curve ρ = c + s exactly, so the wall's share is ½ k_c max(0, s)² and only the arm's
    varies along it: its proven floor (:func:`spring_energy_floor`) at the curve's least linear
    energy, less CERTIFICATE_CURVE_ALLOWANCE for the grid. ``curvature`` None: the linear
    model's own energy (no floor, no allowance).
    """
    arm = curves.at(s)
    k = np.argmin(arm, axis=1)
    rows = np.arange(arm.shape[0])
    # the curve is smooth and the grid fine: a parabola through three points refines the min
    lo, mid, hi = arm[rows, k - 1], arm[rows, k], arm[rows, (k + 1) % arm.shape[1]]
    curv = lo - 2 * mid + hi
    with np.errstate(invalid="ignore", divide="ignore"):
        low = np.where(curv > 0, mid - (hi - lo) ** 2 / (8 * curv), mid)
    if curvature is not None:
        low = _floor(low, curves.root, curvature) * \
            (1 - CERTIFICATE_CURVE_ALLOWANCE)
    return np.asarray(low + 0.5 * curves.chamfer.contact_stiffness * np.maximum(s, 0.0) ** 2)


def bore_energy(lin: Linearization, chamfer: Chamfer, psi: np.ndarray, force: float, *,
                model_rest: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Rest and safe energy levels (J) per direction ψ (rad) for a wall force ``force`` (N).

    Returns
    -------
    rest : (m,) J
        Lowest energy of any state (the peg resting on the wall), as the certificate counts it
        (the arm's share its proven floor); with ``model_rest``, the linear model's own lowest
        energy: the floor of the planning NLP's terminal energy.
    safe : (m,) J
        Lowest energy of a state whose wall force reaches ``force``: a bore state with less
        energy stays below that force for all later time (without contact damping).
    """
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    stiffness = np.linalg.inv(lin.compliance)
    h = lin.kinematic_curvature
    s_max = np.full(psi.size, force / chamfer.contact_stiffness)
    resting = 0.5 * np.add(*_resting_contact(stiffness, h, chamfer, psi, float(s_max[0])))
    curves = _ArmCurves(stiffness, chamfer, psi)
    rest = _min_on_curve(curves, resting, None if model_rest else h)
    return rest, _min_on_curve(curves, s_max, h)


def _resting_contact(stiffness: np.ndarray, curvature: float, chamfer: Chamfer,
                     psi: np.ndarray, upper: float) -> tuple[np.ndarray, np.ndarray]:
    """A bracket (lo, hi) of the wall penetration s* in [0, upper] of the lowest energy, per ψ
    (golden-section search; the same arm, part and directions are searched once: a
    verification's grid and every search trial on the same arm share them)."""
    lo, hi = _cached_resting(stiffness.tobytes(), curvature, chamfer, psi.tobytes(), upper)
    return lo.copy(), hi.copy()


@functools.lru_cache(maxsize=CERTIFICATE_CACHE)
def _cached_resting(stiffness: bytes, curvature: float, chamfer: Chamfer, psi: bytes,
                    upper: float) -> tuple[np.ndarray, np.ndarray]:
    return _golden(np.frombuffer(stiffness).reshape(2, 2), curvature, chamfer,
                   np.frombuffer(psi), upper)


def _golden(stiffness: np.ndarray, curvature: float, chamfer: Chamfer, psi: np.ndarray,
            upper: float) -> tuple[np.ndarray, np.ndarray]:
    curves = _ArmCurves(stiffness, chamfer, psi)
    lo, hi = np.zeros(psi.size), np.full(psi.size, upper)
    ratio = (math.sqrt(5) - 1) / 2  # golden section: one new evaluation per step
    m1, m2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    v1, v2 = (_min_on_curve(curves, m, curvature) for m in (m1, m2))
    for _ in range(CERTIFICATE_SEARCH_STEPS):  # V_min(s) is unimodal in s
        left = v1 < v2  # the minimum is in [lo, m2]
        hi, lo = np.where(left, m2, hi), np.where(left, lo, m1)
        m_new = np.where(left, hi - ratio * (hi - lo), lo + ratio * (hi - lo))
        v_new = _min_on_curve(curves, m_new, curvature)
        m1, v1, m2, v2 = (np.where(left, m_new, m2), np.where(left, v_new, v2),
                          np.where(left, m1, m_new), np.where(left, v1, v_new))
        m1, m2, v1, v2 = (np.minimum(m1, m2), np.maximum(m1, m2),
                          np.where(m1 <= m2, v1, v2), np.where(m1 <= m2, v2, v1))
    return lo, hi


def force_after(lin: Linearization, chamfer: Chamfer, psi: np.ndarray, energy: np.ndarray
                ) -> np.ndarray:
    """Upper bound (N) on the wall force for all time after bore states of energy ``energy``.

    Per direction ψ (rad, (m,)) and energy (J, (m,)): the largest s with V_min(s) <= E, times
    k_c, plus c_c times the largest lateral speed the energy allows. inf where no bound is had.
    """
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    energy = np.atleast_1d(np.asarray(energy, dtype=float))
    stiffness = np.linalg.inv(lin.compliance)
    h = lin.kinematic_curvature
    k_c = chamfer.contact_stiffness
    finite = np.isfinite(energy)
    e_safe = np.where(finite, energy, 0.0)
    # V_min(s) falls to the resting contact s* and rises after it: bisect above s*
    # from the bracket's upper end, at or above s*: a bisection from below s* could end
    # below it, under-stating the bound
    span = chamfer.misalignment + chamfer.clearance
    lo = _resting_contact(stiffness, h, chamfer, psi, span)[1]
    hi = np.full(psi.size, span)
    curves = _ArmCurves(stiffness, chamfer, psi)
    f_lo = _min_on_curve(curves, lo, h) - e_safe
    f_hi = _min_on_curve(curves, hi, h) - e_safe
    beyond = f_hi <= 0  # no useful bound
    # The crossing V_min(s) = E is bracketed by [lo, hi] (V_min(lo) <= E < V_min(hi)) and
    # found by false position with the Illinois rule: superlinear on a smooth V_min, and the
    # bracket, whose upper end is the bound, never loses the crossing. A step that would
    # leave the bracket, or a lower end already above E (at rest), bisects instead.
    tol = span * 0.5**CERTIFICATE_SEARCH_STEPS
    side = np.zeros(psi.size)  # which end the last step moved: -1 lo, +1 hi
    searched = finite & ~beyond  # the others are inf whatever the bracket
    for _ in range(CERTIFICATE_MAX_STEPS):
        open_ = (hi - lo > tol) & searched
        if not np.any(open_):
            break
        with np.errstate(invalid="ignore", divide="ignore"):
            mid = hi - f_hi * (hi - lo) / (f_hi - f_lo)
        bad = ~((mid > lo) & (mid < hi)) | (f_lo > 0)
        mid = np.where(bad, 0.5 * (lo + hi), mid)
        # a step that lands within tol/2 of an end is moved to tol/2 inside it: the bracket
        # then closes from that side, not by ever smaller false-position steps
        mid = np.clip(mid, lo + 0.5 * tol, hi - 0.5 * tol)
        mid = np.where(open_, mid, hi)
        f_mid = _min_on_curve(curves, mid, h) - e_safe
        below = (f_mid <= 0) & open_
        above = (f_mid > 0) & open_
        # Illinois: an end kept twice in a row has its value halved
        f_hi = np.where(below & (side == -1), 0.5 * f_hi, f_hi)
        f_lo = np.where(above & (side == 1), 0.5 * f_lo, f_lo)
        lo, f_lo = np.where(below, mid, lo), np.where(below, f_mid, f_lo)
        hi, f_hi = np.where(above, mid, hi), np.where(above, f_mid, f_hi)
        side = np.where(below, -1, np.where(above, 1, side))
    force = k_c * hi
    if chamfer.contact_damping > 0:
        # ½ θ̇ᵀMθ̇ >= ½ ḋᵀ G⁻¹ ḋ with the lateral mobility G = (J_H M⁻¹ J_Hᵀ)[:2, :2], and the
        # kinetic energy is at most E (V >= 0): |ṡ| <= |ḋ| <= √(2 E λ_max(G)).
        mobility = (lin.J_H @ np.linalg.solve(lin.M, lin.J_H.T))[:2, :2]
        speed = np.sqrt(2 * np.maximum(e_safe, 0.0) * float(np.max(np.linalg.eigvalsh(mobility))))
        force = force + chamfer.contact_damping * speed
    return np.where(finite & ~beyond, force, np.inf)


def restitution(stiffness: float, damping: float, mass: float) -> float:
    """Coefficient of restitution of one impact under the contact law, e = |v_out| / v_in.

    The law pushes with max(0, k_c p + c_c ṗ) while the penetration p > 0
    (:func:`solver.verify.contact_force_expr`): on a mass m it is a damped oscillator
    m p̈ + c ṗ + k p = 0 from p = 0, ṗ = v_in, until the force reaches zero (it cannot pull),
    after which m flies off at the speed it has then. With ω₀ = √(k/m), ζ = c / (2√(k m)) and
    ω_d = ω₀√(1 − ζ²) (ζ < 1), the force is zero first at tan(ω_d t*) = −2ζ√(1 − ζ²) / (1 − 2ζ²),
    and e = e^{−ζω₀t*} |cos ω_d t* − ζ/√(1 − ζ²) sin ω_d t*|. Without damping e = 1 (the
    force ends at p = 0 with ṗ = −v_in). ζ ≥ 1 (overdamped) is refused: no real part is.

    Parameters
    ----------
    stiffness : N/m
    damping : N·s/m
    mass : kg
        The effective mass the contact meets, e.g. 1 / (uᵀ M_H⁻¹ u) of the hand along the
        contact normal u, for an impact short against the arm's own periods.
    """
    if not (stiffness > 0 and mass > 0 and damping >= 0 and
            all(map(math.isfinite, (stiffness, damping, mass)))):
        raise InvalidParameter("restitution needs stiffness > 0, mass > 0, damping >= 0",
                               field="damping")
    zeta = damping / (2 * math.sqrt(stiffness * mass))
    if zeta >= 1:
        raise InvalidParameter(f"the contact is overdamped (ζ = {zeta:.3g} >= 1)",
                               field="damping")
    w0 = math.sqrt(stiffness / mass)
    root = math.sqrt(1 - zeta * zeta)
    phase = math.atan2(2 * zeta * root, 2 * zeta * zeta - 1)  # ω_d t* in (0, π]
    return math.exp(-zeta * w0 * phase / (w0 * root)) * abs(
        math.cos(phase) - zeta / root * math.sin(phase))
