"""The facts the paper states (Sect. IV-V), computed for any robot, with explicit definitions.

The paper reads its facts off figures; each needs a definition to be computed:

* φ(45°): the *static* discrepancy angle between a force along ψ = 45° and the deflection C·F.
* Largest φ: argmax over ψ of the static φ, both on a continuous grid and on the paper's 22.5°
  grid (the directions its Fig. 9 shows).
* Slowest response: the ψ whose step response Δr(t) (Eq. 12) is smallest in RMS over the
  horizon (the lowest curve of Fig. 9a).
* Worst case of the synthesis: the ψ whose compatible depth Δz_compat(t) (Eq. 4) reaches the
  least depth under a held bound force, i.e. the direction that limits how deep a step of the
  allowed force can take the peg (Fig. 10a). Reported beside it: the ψ binding the envelope at
  Δz_end for the given chamfer, which for small misalignments is set by inertia, not stiffness.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from solver.constants import DEFAULT_FORCE_BOUND, PAPER_PSI_GRID_DEG, PSI_STUDY_COUNT
from solver.model import Linearization, linearize
from solver.params import Chamfer, RobotParams
from solver.response import LateralResponse, PaperSynthesis, paper_synthesis, step_responses

_FINE_PSI_STEPS = 3600  # 0.05° over [0, π) for the continuous argmax of the static φ


def static_discrepancy(lin: Linearization, psi: np.ndarray | float) -> np.ndarray:
    """Static discrepancy angle φ(ψ) between a force along ψ and C·F, wrapped, rad."""
    psi = np.asarray(psi, dtype=float)
    d = lin.compliance @ np.stack([np.cos(psi), np.sin(psi)])
    return np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - psi)))


@dataclass(frozen=True)
class PaperFacts:
    """The paper's observations for one robot; angles in rad, times in s, depths in m."""

    phi_45: float
    largest_phi_psi: float
    largest_phi_psi_grid: float
    largest_phi: float
    slowest_psi: float
    depth_worst_psi: float
    depth_worst: float
    synthesis: PaperSynthesis
    natural_frequencies: np.ndarray
    principal_stiffnesses: np.ndarray
    stiff_axis: float


def default_study(robot: RobotParams, chamfer: Chamfer,
                  magnitude: float = DEFAULT_FORCE_BOUND) -> list[LateralResponse]:
    """Step responses for PSI_STUDY_COUNT directions over [0, 2π) on the default horizon."""
    psis = np.linspace(0.0, 2 * np.pi, PSI_STUDY_COUNT, endpoint=False)
    return step_responses(robot, magnitude, psis, chamfer=chamfer)


def paper_facts(robot: RobotParams, chamfer: Chamfer, *,
                study: Sequence[LateralResponse] | None = None,
                magnitude: float = DEFAULT_FORCE_BOUND) -> PaperFacts:
    """Compute :class:`PaperFacts`; ``study`` (step responses with Δz_compat) is made if absent."""
    lin = linearize(robot)
    fine = np.linspace(0.0, np.pi, _FINE_PSI_STEPS, endpoint=False)
    phi_fine = np.abs(static_discrepancy(lin, fine))
    grid = np.radians(PAPER_PSI_GRID_DEG)
    phi_grid = np.abs(static_discrepancy(lin, grid))
    if study is None:
        study = default_study(robot, chamfer, magnitude)
    psis = np.array([r.psi[0] for r in study])
    rms = np.array([math.sqrt(float(np.mean(r.dr**2))) for r in study])
    depth = np.array([float(np.max(r.dz_compat)) for r in study if r.dz_compat is not None])
    k_principal, axes = lin.principal_stiffnesses()
    return PaperFacts(
        phi_45=float(static_discrepancy(lin, math.radians(45.0))),
        largest_phi_psi=float(fine[np.argmax(phi_fine)]),
        largest_phi_psi_grid=float(grid[np.argmax(phi_grid)]),
        largest_phi=float(phi_fine.max()),
        slowest_psi=float(psis[np.argmin(rms)]),
        depth_worst_psi=float(psis[np.argmin(depth)]),
        depth_worst=float(depth.min()),
        synthesis=paper_synthesis(study, chamfer.end_depth),
        natural_frequencies=lin.natural_frequencies(),
        principal_stiffnesses=k_principal,
        stiff_axis=float(axes[0]),
    )
