"""Named numerical constants: tolerances, scales, grid sizes, solver options.

One place, so that a tolerance is a decision made once and visible, not a literal in a loop.
"""

from __future__ import annotations

import math

# --- Scaled units used inside integrators and the NLP (the public API is SI) -----------------
TIME_SCALE = 1e-3  # s: dynamics of interest are 1-100 ms
ANGLE_SCALE = 1e-3  # rad: joint deflections under contact forces are ~0.1-10 mrad
LENGTH_SCALE = 1e-3  # m: lateral deflections and insertion depths are ~1-500 µm

# --- Parameter validation ---------------------------------------------------------------------
# |sin θ2| below this is a singular (stretched or folded) arm: J_H loses rank and the lateral
# compliance matrix blows up.
SINGULARITY_SIN_TOL = 1e-3
# Smallest eigenvalue of M(θ0), relative to the largest, for the mass matrix to count as
# positive definite: below this the ODE is not an ODE.
MASS_MATRIX_REL_TOL = 1e-12
# Largest |c_i| (m) and |θ0_i| (rad) accepted: guards against unit slips (mm for m, deg for rad).
MAX_COM_OFFSET = 2.0
MAX_JOINT_ANGLE = 2.0 * math.pi

# --- Adaptive integration (CasADi cvodes, in scaled units) ------------------------------------
RESPONSE_RTOL = 1e-9
RESPONSE_ATOL = 1e-10  # in mrad and mrad/ms (1e-13 rad)
RESPONSE_MAX_STEPS = 200_000
RESPONSE_DEFAULT_SAMPLES = 401
# Default response horizon, in periods of the arm's lowest lateral natural frequency.
RESPONSE_DEFAULT_PERIODS = 1.0

# --- ψ study (paper Sect. V) --------------------------------------------------------------------
PSI_STUDY_COUNT = 72  # 5° steps over [0, 2π)
PAPER_PSI_GRID_DEG = (0.0, 22.5, 45.0, 67.5, 90.0, 112.5, 135.0, 157.5, 180.0)

# --- Force bound ------------------------------------------------------------------------------
DEFAULT_FORCE_BOUND = 25.0 * math.sqrt(2.0)  # N: the paper's F = |(25, 25)| N
