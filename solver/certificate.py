"""What happens after the chamfer: an energy certificate for the whole time the peg is in the bore.

Once z is past the corner (:meth:`solver.params.Chamfer.corner_depth`) only the bore wall can
touch the peg while the bound holds, and the wall force is horizontal, with its friction on the
z axis: nothing the z axis does still changes the lateral motion. The lateral system is then
autonomous and its energy

    E = ½ θ̇ᵀ M(θ) θ̇ + ½ Δθᵀ K Δθ + ½ k_c max(0, s)²,   s = ρ − c,

never grows (joint and contact damping only take energy out). The arm's springs hold the peg
against the wall (its rest position, d = 0, is the misaligned one), so the contact never ends,
and an undamped arm rings for ever. A bound on the force for all later time follows from E:
the spring energy of a lateral deflection d is at least ½ dᵀ C⁻¹ d (C = J_H K⁻¹ J_Hᵀ, the
static compliance; a hand rotation can only add energy), so every reachable state has

    V(o) = ½ (1 − η) dᵀ C⁻¹ d + ½ k_c max(0, ρ − c)² <= E.

V is convex in d (ρ is convex in d under both laws), and its minimum lies at the resting
contact, s* ≈ k (e − c) / k_c, well inside the bound; so the smallest V over {s >= s_max} is
attained on the curve s = s_max. If E is below that value, no later state has s >= s_max, and
the wall force k_c s stays below k_c s_max. With contact damping, |ṡ| <= |ḋ| is bounded by the
kinetic energy (at most E, since V >= 0), which bounds c_c ṡ too. η
(CERTIFICATE_NONLINEAR_MARGIN) covers the arm's second-order kinematics, which the compliance C
leaves out.
"""

from __future__ import annotations

import math

import numpy as np

from solver.constants import CERTIFICATE_CURVE_POINTS, CERTIFICATE_NONLINEAR_MARGIN
from solver.geometry import offset, tangential_rise
from solver.model import Linearization
from solver.params import Chamfer


def _curve(chamfer: Chamfer, psi: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Deflections d (2, m, n) on the curves of wall penetration s (m,) for directions ψ (m,)."""
    e, c = chamfer.misalignment, chamfer.clearance
    u = np.stack([np.cos(psi), np.sin(psi)])[:, :, None]  # (2, m, 1)
    w = np.stack([-u[1], u[0]])
    n = CERTIFICATE_CURVE_POINTS
    if chamfer.geometry == "edge":
        beta = np.linspace(-math.pi, math.pi, n, endpoint=False)  # o at angle ψ + β
        o = (c + s)[None, :, None] * (u * np.cos(beta) + w * np.sin(beta))
        return np.asarray(e * u - o)
    # paper: e − (Δr_l − rise(Δr_t)) = c + s, a curve parametrised by Δr_t
    r_t = np.linspace(-4.0 * e, 4.0 * e, n)[None, :]
    r_l = e - c - s[:, None] + tangential_rise(r_t, chamfer.radius)
    return np.asarray(u * r_l + w * r_t)


def _min_on_curve(stiffness: np.ndarray, chamfer: Chamfer, psi: np.ndarray, s: np.ndarray
                  ) -> np.ndarray:
    """min V over each curve s = const (one per ψ), refined around the best grid point, J."""
    d = _curve(chamfer, psi, s)
    rho, _, _ = offset(d[0], d[1], psi[:, None], chamfer.misalignment, chamfer.radius,
                       chamfer.geometry)
    wall = np.maximum(0.0, rho - chamfer.clearance)
    arm = 0.5 * (1 - CERTIFICATE_NONLINEAR_MARGIN) * np.einsum("imn,ij,jmn->mn", d, stiffness, d)
    v = arm + 0.5 * chamfer.contact_stiffness * wall**2
    k = np.argmin(v, axis=1)
    rows = np.arange(v.shape[0])
    # the curve is smooth and the grid fine: a parabola through three points refines the min
    lo, mid, hi = v[rows, k - 1], v[rows, k], v[rows, (k + 1) % v.shape[1]]
    curv = lo - 2 * mid + hi
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(curv > 0, mid - (hi - lo) ** 2 / (8 * curv), mid)


def bore_energy(lin: Linearization, chamfer: Chamfer, psi: np.ndarray, force: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Rest and safe energy levels (J) per direction ψ (rad) for a wall force ``force`` (N).

    Returns
    -------
    rest : (m,) J
        Lowest energy of any state (the peg resting on the wall).
    safe : (m,) J
        Lowest energy of a state whose wall force reaches ``force``: a bore state with less
        energy stays below that force for all later time (without contact damping).
    """
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    stiffness = np.linalg.inv(lin.compliance)
    s_max = np.full(psi.size, force / chamfer.contact_stiffness)
    rest = _min_on_curve(stiffness, chamfer, psi, _resting_contact(stiffness, chamfer, psi,
                                                                   float(s_max[0])))
    return rest, _min_on_curve(stiffness, chamfer, psi, s_max)


def _resting_contact(stiffness: np.ndarray, chamfer: Chamfer, psi: np.ndarray, upper: float
                     ) -> np.ndarray:
    """The wall penetration s* in [0, upper] of the lowest energy, per ψ (ternary search)."""
    lo, hi = np.zeros(psi.size), np.full(psi.size, upper)
    for _ in range(40):  # V_min(s) is unimodal in s
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        left = _min_on_curve(stiffness, chamfer, psi, m1) < _min_on_curve(stiffness, chamfer,
                                                                          psi, m2)
        hi, lo = np.where(left, m2, hi), np.where(left, lo, m1)
    return 0.5 * (lo + hi)


def force_after(lin: Linearization, chamfer: Chamfer, psi: np.ndarray, energy: np.ndarray
                ) -> np.ndarray:
    """Upper bound (N) on the wall force for all time after bore states of energy ``energy``.

    Per direction ψ (rad, (m,)) and energy (J, (m,)): the largest s with V_min(s) <= E, times
    k_c, plus c_c times the largest lateral speed the energy allows. inf where no bound is had.
    """
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    energy = np.atleast_1d(np.asarray(energy, dtype=float))
    stiffness = np.linalg.inv(lin.compliance)
    k_c = chamfer.contact_stiffness
    finite = np.isfinite(energy)
    e_safe = np.where(finite, energy, 0.0)
    # V_min(s) falls to the resting contact s* and rises after it: bisect above s*
    lo = _resting_contact(stiffness, chamfer, psi, chamfer.misalignment + chamfer.clearance)
    hi = np.full(psi.size, chamfer.misalignment + chamfer.clearance)
    beyond = _min_on_curve(stiffness, chamfer, psi, hi) <= e_safe  # no useful bound
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        below = _min_on_curve(stiffness, chamfer, psi, mid) <= e_safe
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    force = k_c * hi
    if chamfer.contact_damping > 0:
        # ½ θ̇ᵀMθ̇ >= ½ ḋᵀ G⁻¹ ḋ with the lateral mobility G = (J_H M⁻¹ J_Hᵀ)[:2, :2], and the
        # kinetic energy is at most E (V >= 0): |ṡ| <= |ḋ| <= √(2 E λ_max(G)).
        mobility = (lin.J_H @ np.linalg.solve(lin.M, lin.J_H.T))[:2, :2]
        speed = np.sqrt(2 * np.maximum(e_safe, 0.0) * float(np.max(np.linalg.eigvalsh(mobility))))
        force = force + chamfer.contact_damping * speed
    return np.where(finite & ~beyond, force, np.inf)
