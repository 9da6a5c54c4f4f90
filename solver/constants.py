"""Named numerical constants: tolerances, scales, grid sizes, solver options.

One place, so that a tolerance is a decision made once and visible, not a literal in a loop.
"""

from __future__ import annotations

import math
from typing import Any

# --- Scaled units used inside integrators and the NLP (the public API is SI) -----------------
TIME_SCALE = 1e-3  # s: dynamics of interest are 1-100 ms
ANGLE_SCALE = 1e-3  # rad: joint deflections under contact forces are ~0.1-10 mrad
LENGTH_SCALE = 1e-3  # m: lateral deflections and insertion depths are ~1-500 µm

# --- Code generation ---------------------------------------------------------------------------
JIT_COMPILER_ENV = "SCARA_INSERT_JIT_COMPILER"  # C compiler for CasADi JIT; "none" disables it
JIT_FLAGS = ("-O2",)
# Folder of compiled NLP derivative libraries kept between processes (solver.model.cached_compiled);
# default: $XDG_CACHE_HOME/scara-insert/jit; "none": compile per process
JIT_CACHE_ENV = "SCARA_INSERT_JIT_CACHE"
# s: a cached library another build of the same function replaced (a new CasADi, a changed
# model) is deleted once no process has loaded it for this long (each load touches its file)
JIT_CACHE_MAX_AGE = 30 * 86400.0
# s: JIT files of a process that no longer runs are removed once untouched this long (a pid
# another namespace reuses, sharing the folder, may look dead while it runs)
JIT_SWEEP_AGE = 3600.0

# --- Parameter validation ---------------------------------------------------------------------
# |sin θ2| below this is a singular (stretched or folded) arm: J_H loses rank and the lateral
# compliance matrix blows up.
SINGULARITY_SIN_TOL = 1e-3
# A hole given by position (solver.kinematics) needs |sin θ2| at least this: within ~3° of a
# stretched or folded arm the lateral stiffness along one axis is ~1/400 of the default's.
HOLE_SIN_MARGIN = 0.05
# Smallest eigenvalue of M(θ0), relative to the largest, for the mass matrix to count as
# positive definite: below this the ODE is not an ODE.
MASS_MATRIX_REL_TOL = 1e-12
# Largest |c_i| (m) and |θ0_i| (rad) accepted: guards against unit slips (mm for m, deg for rad).
MAX_COM_OFFSET = 2.0
MAX_JOINT_ANGLE = 2.0 * math.pi
# Slowest natural frequency of the arm about θ0 accepted, Hz. Industrial SCARAs ring at
# 5-50 Hz (the default 13-29 Hz); below 1 Hz the numbers are a unit slip (N·mm/rad for
# N·m/rad, g·m² for kg·m²), and the verifier, which follows the bore for half the slowest
# period, would simulate minutes (measured: 1 N·m/rad joints 91 s, 1e-3 the 300 s limit).
MIN_NATURAL_FREQUENCY = 1.0
# Smallest misalignment e accepted, m: below a micrometre the chamfer has nothing to absorb
# that the contact's own compression (N_max/k_c: 3.5 µm at the defaults) does not, and the
# scaled problem degenerates (measured: 1e-14 m hit the 300 s limit, 5e-324 m an IPOPT error).
MIN_MISALIGNMENT = 1e-6
# Stiffest contact k_c accepted, N/m. Above it the verifier's bore certificate cannot pass and
# the answer takes minutes: measured on the default arm, 1e9 ran past 150 s and 1e10 hit the
# 300 s limit. Below it the answer is bounded (~1 min) and honest. Measured on the default arm:
# verified plans up to 5e7 N/m (3e7 and 5e7 used to end unverified: the NLP paid its energy
# penalty instead of meeting the cap, see NLP_ENERGY_PENALTY); 7e7 and 1e8 end `unverified`
# after 962 and 1,407 IPOPT iterations (135 and 232 s): the loop's calms never bring the bore's
# energy under the cap. (Not the certificate: its proven kinematic floor takes 4.7 % of the
# window between resting on the wall and pressing it at N_max at 1e8 N/m, where the old flat
# 1 % allowance took 73 %.)
MAX_CONTACT_STIFFNESS = 1e8

# --- Adaptive integration (CasADi cvodes, in scaled units) ------------------------------------
RESPONSE_RTOL = 1e-9
RESPONSE_ATOL = 1e-10  # in mrad and mrad/ms (1e-13 rad)
RESPONSE_MAX_STEPS = 200_000
# Step responses are integrated RESPONSE_BATCH directions and RESPONSE_CHUNK_STEPS grid steps per
# call: the one shape compiled for every request
RESPONSE_BATCH = 24
RESPONSE_CHUNK_STEPS = 400  # the default 401 samples: one call
RESPONSE_DEFAULT_SAMPLES = 401
# Default response horizon, in periods of the arm's lowest lateral natural frequency.
RESPONSE_DEFAULT_PERIODS = 1.0

# --- ψ study (paper Sect. V) --------------------------------------------------------------------
PSI_STUDY_COUNT = 72  # 5° steps over [0, 2π)
PAPER_PSI_GRID_DEG = (0.0, 22.5, 45.0, 67.5, 90.0, 112.5, 135.0, 157.5, 180.0)

# Smallest physically meaningful limits: below these a plan would take hours (or overflow).
MIN_Z_VELOCITY = 1e-6  # m/s
MIN_Z_ACCELERATION = 1e-3  # m/s²
MIN_Z_JERK = 1.0  # m/s³
MIN_CONTACT_FORCE = 1e-2  # N

# Longest chamfer stage handled: real insertions take milliseconds to seconds; longer ones are
# unit slips, and would cost minutes of simulation.
MAX_STAGE_DURATION = 10.0  # s
# A profile handed in for verification: physically absurd samples are refused, not simulated
MIN_SAMPLE_SPACING = 1e-6  # s
MAX_PROFILE_DEPTH = 1.0  # m
MAX_PROFILE_SPEED = 10.0  # m/s
MAX_PROFILE_ACCELERATION = 1e4  # m/s²
PROFILE_CHECK_POINTS = 33  # per piece: where an interpolant is checked against the caps above

DEFAULT_SAMPLE_PERIOD = 1e-3  # s: servo period of the returned trajectory
CROSSING_BISECTIONS = 60  # halvings of a sample interval to locate a depth's first crossing

# --- Force bound ------------------------------------------------------------------------------
DEFAULT_FORCE_BOUND = 25.0 * math.sqrt(2.0)  # N: the paper's F = |(25, 25)| N

# --- Independent verification -----------------------------------------------------------------
VERIFY_PSI_COUNT = 72  # directions over [0, 2π), 5° apart; never the planning grid
# A stiff contact gives the maxima over ψ structure finer than 5°: at 2e7-1e8 N/m the bore bound
# is a sawtooth (1e8: teeth 6° apart, 0.5° wide at 90 %), and 72 directions left the verified
# maximum up to 0.6 % (2e7), 0.5 % (3e7), 2.2 % (5e7) and 1.4 % (1e8) under the largest of a
# 0.25° scan (the grid rotated through 20 offsets, on the default arm, constant speed 0.6 mm/s),
# 0.0 % at 1e7. Above this fastest mode in contact (Linearization.fastest_rate; the default arm
# at 1e7 N/m: 1281 1/s; undamped) the grid is made proportionally denser, in whole batches: then
# 0.01-0.06 %.
VERIFY_PSI_RATE = 1300.0  # 1/s
VERIFY_PSI_MAX_FACTOR = 4  # ... up to this many times the directions asked for (1e8 N/m: 3.3)
VERIFY_FORCE_TOLERANCE = 0.01  # a plan passes if its peak force <= N_max (1 + this)
VERIFY_CHUNK_PIECES = 8  # profile pieces per integrator call (selected in its right-hand side)
VERIFY_CHUNK_POINTS = 129  # force samples per chunk, both ends (8 pieces of 1 ms: 62.5 µs)
VERIFY_MAX_PIECE = 1e-3  # s: longer profile pieces are split, so samples are <= 62.5 µs apart
VERIFY_MAX_PIECES = 4096  # ... unless the window would then hold more pieces than this
# m: a profile may pass the seated depth by this much between samples (the default plan's
# quintic samples do by 17 nm); deeper is the hole's bottom, which the verifier does not model
VERIFY_SEATED_OVERSHOOT = 1e-6
VERIFY_BATCH = 24  # the grid's unit (see grid_count) and a screened trial's directions
# Directions per integrator call (verify._batches): as many as VERIFY_CALL_MAX, or fewer where
# the window is long, so that no call holds more direction-samples than one of VERIFY_BATCH
# directions did over the longest window (VERIFY_MAX_PIECES pieces): its memory stays as it was.
VERIFY_CALL_MAX = 4 * VERIFY_BATCH
VECTORIZE_BLOCK_POINTS = 16384  # points per block of solver.vectorize's numpy evaluation
VERIFY_RTOL = 1e-8
VERIFY_ATOL = 1e-10  # mrad and mrad/ms
VERIFY_MAX_STEPS = 500_000
# cvodes' method, chosen per request by how stiff the arm in contact is. Adams with fixed-point
# iteration needs no Jacobian and no linear solve per step; where no mode decays much faster
# than the motion is resolved it takes long steps. At rtol 1e-8 it was less accurate than BDF
# (peaks 4e-5 from a 1e-11 reference where BDF's were 1e-5), so it runs 10x tighter, which
# costs it little: measured on the default arm (the default plan and constant speeds, 1e6-1e8
# N/m, up to 1e3 N·s/m, 72 directions) BDF at 1e-8 within 1.4e-5 (peaks) and 3.3e-5 (bore
# bounds) of the reference, Adams at 1e-9 within 3.0e-5 and 3.5e-5, and 1.0-1.6x faster. With
# a stiff contact (1e5 N·s/m: fastest mode 1.6e4 1/s) Adams was 1.2x slower, at 1e6 N·s/m
# (1.6e5 1/s) 4x: BDF takes over above VERIFY_NONSTIFF_RATE.
VERIFY_NONSTIFF_RATE = 8e3  # 1/s: the fastest mode (Linearization.fastest_rate) for Adams
VERIFY_NONSTIFF_OPTIONS: dict[str, Any] = {"linear_multistep_method": "adams",
                                           "nonlinear_solver_iteration": "functional"}
VERIFY_NONSTIFF_TOL_FACTOR = 0.1  # Adams' rtol and atol, relative to VERIFY_RTOL and _ATOL
# Cost model of a verification, CPU-seconds on this project's reference machine (2 cores, the
# CI's): a fixed part, and a share per direction and per second of the chamfer window (first
# contact until z is past the corner for good), measured on constant-speed profiles of the
# default arm with 72 directions: 0.46-0.63 s per direction-second at windows of 0.2-2 s
# (refinement included), 1.0 at 0.05 s. A request whose estimate is over the budget is
# refused before it is queued (a 9.9 s dwell in the chamfer at 144 directions held a worker
# for 288 CPU-s and was answered 504 after 300 s).
VERIFY_COST_OVERHEAD = 1.0
VERIFY_COST_PER_DIRECTION_SECOND = 0.65
VERIFY_COST_BUDGET = 60.0
VERIFY_THREADS = 2  # integrator copies run at once, a thread each (verify._Lanes; CI has 2 cores)

# --- Optimal control NLP ------------------------------------------------------------------------
NLP_COLLOCATION_DEGREE = 3  # Radau IIA, order 5, stiffly accurate
NLP_SMOOTHING = 1e-2  # ε of smax, in units of N_max: over-estimates N by ≤ 0.5 % of the bound
# ε of the smooth min of cone and wall (units of N_max): over-estimates N by ≤ ε/2 = 0.125 %
NLP_CORNER_SMOOTHING = 2e-2
# ε_o of the edge law's |o| ≈ √(|o|² + ε_o²) (units of e): smooth where the peg crosses the
# hole axis; over-states ρ, so over-states the force, by at most this (0.05 µm at the default)
NLP_OFFSET_SMOOTHING = 1e-3
# The peg never leaves the chamfer (or the wall) by more than this penetration in force units
# (N_max): where the force is nearly zero anyway, z rides at the contact instead of lagging
# anywhere below it. That costs nothing (riding at the contact is the deepest z there is) and
# removes the flat directions a lost contact gives the NLP (IPOPT needed 500+ iterations).
NLP_CONTACT_SLACK = 0.02
# Exact (ℓ1) penalty on the terminal energy's excess over its cap, per unit of e·N_max, in units
# of the time scale: the first solve's weight. The cap holds only where this exceeds the cap's
# multiplier, which grows with the contact stiffness: at 5e7 N/m the default arm's NLP kept a 4 %
# excess at 3 directions through 6 ever lower caps (unverified), met every cap at 1e4. A weight
# of 1e4 from the start conditions the NLP badly (robustness case 2: 78 -> 640 iterations), so
# the planner raises it only when a solve paid it (PLAN_PENALTY_GROWTH).
NLP_ENERGY_PENALTY = 100.0
NLP_JERK_REGULARISATION = 1e-6  # weight of mean squared scaled jerk (see ProblemData)
NLP_MESH_GRADING = (0.125, 0.25, 0.5)  # first intervals, relative to the rest (force rise)
NLP_DEFAULT_PSI_COUNT = 8  # planning directions over [0, π) (mirror-symmetric to [π, 2π))
NLP_DEFAULT_INTERVALS = 40
# How the NLP discretises the arm inside an interval (solver.nlp.Shape): Radau collocation, or
# multiple shooting with one classical Runge-Kutta step per sub-step, each sub-step's end state
# a variable. Measured on the default 8 x 40 cold solve (benchmarks/bench_methods.py, one run):
# collocation 110 IPOPT iterations, shooting at 2 sub-steps 58, each 5-40 % cheaper on the
# robustness cases (docs/methods.md holds the table).
NLP_METHODS = ("collocation", "shooting")
# What a plan asks for: one of NLP_METHODS, or "auto" (the default): shooting where
# PLAN_AUTO_SUBSTEPS sub-steps resolve the contact (the default arm and most softer ones),
# else collocation, whose three points per interval then cost less than shooting's sub-steps
# (measured, benchmarks/bench_methods.py: shooting 2.0-2.4x faster at 2 sub-steps, 0.61x at 4).
PLAN_METHODS = ("auto", *NLP_METHODS, "servo")  # servo: solver.servo, no NLP
NLP_DEFAULT_METHOD = "auto"
PLAN_AUTO_SUBSTEPS = 2
# Shooting sub-steps per interval (solver.nlp.shooting_substeps), at the nominal horizon
# (NLP_GUESS_HORIZON time units): each advances the arm's fastest mode in contact
# (solver.nlp.fastest_mode) by at most SHOOTING_PHASE rad (the classical RK4 step is stable to
# 2.83), and all of them together lose at most SHOOTING_AMPLITUDE_LOSS of that mode's
# amplitude to RK4's numerical damping (1 − φ⁶/144 per step of phase φ). The phase alone is
# not enough: one step per interval (φ ≈ 1 on a stiff contact) lost ~25 % of the ringing over
# the horizon, the NLP's terminal energy was that much too low, and the bore failed seven
# times (robustness 5a case 2, 3e7 N/m, where collocation passes after three calms).
SHOOTING_PHASE = 1.0
SHOOTING_AMPLITUDE_LOSS = 0.01
# The sub-step counts a plan may use, the fewest that meet both rules rounded up to one of
# them: each count is an NLP shape of its own, built on first use (17.7 s for the default
# 8 x 40 at 2; measured), so a worker builds at most these few. The default arm needs 2 (its
# amplitude loss at 1 would be 16 %; bench 5b case 1 needs 1, 5a case 2 needs 4).
SHOOTING_SUBSTEPS = (2, 4, 8)
SHOOTING_MAX_SUBSTEPS = SHOOTING_SUBSTEPS[-1]
NLP_IPOPT_OPTIONS: dict[str, Any] = {
    # the NLP is an MX graph of mapped per-call functions (solver.nlp._assembled): expanding it
    # would inline every call again (the shooting shape's 640 sub-steps: 8 s per instance)
    "expand": False,
    # no multipliers of the parameters (nothing uses them): their gradient would need the
    # compiled per-call functions' own derivatives
    "calc_lam_p": False,
    "print_time": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-7,
    "ipopt.acceptable_tol": 1e-5,
    # the soft landing in the bore takes a cold solve 450-600 iterations (measured: a cold
    # jerk-limited default plan needed 577 over two solves and failed at 500)
    "ipopt.max_iter": 1000,
    # monotone μ from a small start (adaptive: the same iterations, each dearer because of its
    # extra oracle solves; again in stop 53, six fresh plans 469 against 464); the far
    # instance's μ is adaptive (NLP_IPOPT_FAR_WARM_OPTIONS)
    "ipopt.mu_strategy": "monotone",
    "ipopt.mu_init": 1e-3,
    "ipopt.linear_solver": "mumps",
    # AMD ordering: the KKT matrix is laid out stage-wise (banded); measured on the default
    # cold solve, 2.6-2.9 s against 3.4 s for MUMPS's automatic choice (METIS, PORD, QAMD,
    # SCOTCH: 3.3-3.6 s); same iterates
    "ipopt.mumps_pivot_order": 0,
    # The variables are nondimensional already; MUMPS's own scaling and permuting scaling
    # made each factorisation ~8x slower here (measured: 15 iterations 6.8 s -> 0.63 s).
    "ipopt.mumps_scaling": 0,
    "ipopt.mumps_permuting_scaling": 0,
    # IPOPT's default bound_push / bound_frac (0.01) stay. 0.1 took fewer iterations over
    # whole plans (default and 6 robustness cases 1247 -> 1119, 8 further random cases 1445 ->
    # 1246, same T), but the bounded property test's stiff random case 2389 instead of 877,
    # ending not_converged after 153 s instead of unverified after 89 s; 0.05 and 0.3 were
    # worse on the robustness cases too (1378, 5859).
}
# Warm start from a solution's primal and dual point: 13-27 iterations instead of 40-60 for
# stiffness changed by 5-20 % (measured on the default 8x40 shape, on neighbours, before they ran
# the far instance). μ from 1e-5 took 26 % fewer iterations on ten neighbours of the default and
# robustness cases 0-3 (x1.05, x0.95), but the exchange and tightening re-solves of a stiff random
# case (the bounded property test's second) 2141 instead of 877, ending not_converged after 124 s
# instead of unverified after 70 s. This instance makes the loop's repairs (exchange, tighten,
# relax) from its last solution; a start that solved another problem runs the far one
# (NLP_IPOPT_FAR_WARM_OPTIONS).
NLP_IPOPT_WARM_OPTIONS: dict[str, Any] = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_init": 1e-6,
    "ipopt.warm_start_bound_push": 1e-9,
    "ipopt.warm_start_mult_bound_push": 1e-9,
    "ipopt.warm_start_slack_bound_push": 1e-9,
}
# A start that solved another problem: a remembered neighbour's solution (solver.plan.Planner's
# memory), or a damped arm's verified plan whose caps the bore's decay credit has just raised
# (solver.plan.decay_credit). Its μ is adaptive (IPOPT's quality function, each iteration), from
# the warm instance's 1e-6 and bound pushes. Held at a monotone 1e-6, the iterate of a neighbour
# whose force bound binds on other sub-steps followed a barrier path that close to the bounds, and
# the fraction to the boundary cut its steps to 3-50 % (the default, joints x1.05: 13 of its 21
# iterations; adaptive 15). Measured on 39 neighbours (one joint x0.92 / x1.08 of the default and
# robustness cases 0-4, the default at misalignments 49-51 µm), whole warm plans from a growing
# memory, adaptive on every warm start: 1006 -> 725 iterations, 0.72x the time in two runs, the
# same T on all (one 25.410 -> 25.409 ms); adaptive on the neighbour's start and the damped relax
# only (as now), 742 iterations and the same T and status as before on all 39 (0.83x and 0.95x the
# time in two runs). But on the loop's repairs it changed a hard plan's path: bench_plan's
# feasible suite row 19 (seed 4) ended unverified after 8 attempts instead of optimal at 46.991 ms
# (its first tightening's re-solve 112 iterations against 312, to another point); so the repairs
# keep the monotone μ. The damped re-solve had an instance of its own from a monotone μ = 1e-4
# (bound pushes 1e-6): on the damped preset and four variants (friction 0.2, misalignment x0.8,
# contact 2e7 N/m, joint damping x2) 34, 34, 24, 73, 33 iterations (74, 56, 45, 122, 63 from
# 1e-6), this one 31, 36, 23, 87, 24, the same T but the contact of 2e7 N/m's (the re-solve's
# 27.629 against 27.642 ms; the whole plan's 27.259 against 27.269). IPOPT's other adaptive
# settings (globalisation never-monotone or by the KKT error, 4 section steps, bound pushes 1e-6)
# took 729-780 iterations on the 39.
NLP_IPOPT_FAR_WARM_OPTIONS: dict[str, Any] = {
    "ipopt.mu_strategy": "adaptive",
}
# glibc's malloc serves blocks up to this size from the heap and keeps this much freed memory
# before it trims (solver.nlp.keep_freed_memory): by default MUMPS's working space (tens of MB
# for the default shape, IPOPT's 1000 % over MUMPS's estimate) is a fresh mmap per
# factorisation, faulted in page by page, then unmapped. Measured: system time 1.2 -> 0.5 s of
# the default cold solve, 4.3 -> 3.6 s wall; 16 x 160: 171 -> 155 s, peak RSS +4 %; the same
# iterates. (A smaller mumps_mem_percent, 100, did as well on the default shape but took the
# 16 x 160 solve from 171 to 216 s.) A worker hands what it keeps back after each job
# (solver.nlp.release_freed_memory), so it idles at its live memory, not its largest solve's.
MALLOC_KEEP_BYTES = 1 << 30
MALLOC_MMAP_FALLBACK = 32 << 20  # the largest mmap threshold glibc < 2.35 accepts
NLP_GUESS_HORIZON = 4.0  # nominal duration for the interval bounds, in time-scale units
# Cold start: the planning model simulated with z ramping (over NLP_GUESS_RISE time units) to
# NLP_GUESS_SPEED (depth units e·tan α per time unit, i.e. reaching Δz_end in ~6.7 lower bounds
# at constant speed) while riding the contact; step NLP_GUESS_STEP / ω_max
NLP_GUESS_SPEED = 0.15
NLP_GUESS_RISE = 0.3
NLP_GUESS_STEP = 0.02
NLP_GUESS_CHUNK = 512  # guess steps per call (the default's guess takes ~2900)
NLP_WARM_MEMORY = 16  # solutions remembered per shape for nearest-neighbour warm starts
# A request warm-starts from the nearest remembered solution only within this distance (the
# planner's distance of their NLP parameters, solver.plan._key_distance: each matrix's change
# relative to its size), and then also takes what that plan's loop learned: the working force
# bound, the energy margin and the caps' penalty. Measured (IPOPT iterations, warm / cold): joint
# stiffness x1.05 is 0.03 away (default 42 / 111, case 1 18 / 57, case 0 76 / 186 with 1 solve
# instead of 3); x1.2 0.12 and N_max x1.2 0.16 (79 / 49, 121 / 97, 153 / 189, 120 / 93: no gain);
# x0.7, x1.5 and e x1.3 0.24-0.31 (150 / 94, 1424 / 1020, 233 / 166). (Those iteration counts are
# from the entry-by-entry distance this replaced, 0.10, 0.36-0.41 and 0.6-0.8 there, which put
# neighbours that differ in one joint 1.1-2.0 away: solver.plan._key_distance.) One joint of the
# default changed by 2-10 % is 0.004-0.04 away: eight such neighbours, planned from the default's
# memory against cold, took 19-78 IPOPT iterations against 49-109 and 1.0-4.1 s against 1.8-5.1 s
# (joint 1 x0.90 and x0.91: 78 / 67 and 57 / 53 iterations, one of them 4 % slower), the same T
# but one (+0.19 %); eight more (one near enough before too), 10-101 against 10-105, the same T,
# two of them (joint 1 x0.93 and x1.09) 3 % and 10 % slower. With an adaptive μ
# (NLP_IPOPT_FAR_WARM_OPTIONS; measured with it on every warm start) farther starts take fewer
# iterations than cold ones: 36 neighbours of the default and robustness cases 0-4 (all joints
# x1.1, x1.2, x0.85, link masses x1.15, N_max x1.15, e x1.1; 0.016-0.18 away), each from its
# base's memory alone, 74 s against 130 s planned cold, 30 of the 32 within 0.13 in fewer
# iterations. But 24 of them lie beyond 0.06, and five of those ended in slower local optima than
# cold (+0.15 … +2.03 %, one faster, −4.8 %): the limit stays, since a plan's T should not depend
# on what the worker planned before by more than its neighbours already make it (within 0.06:
# +1.49 %, −0.57 %, −1.56 % on three of eight).
PLAN_WARM_DISTANCE = 0.06
NLP_SHAPE_CACHE = 4  # NLP shapes (psi_count x intervals) kept built per process, LRU

# --- Planning model (solver.planning_model) -----------------------------------------------------
# A sub-step advances the arm's fastest mode in contact by at most this phase (rad): the force
# is a first-order-hold input corrected once per sub-step, whose error grows like its cube.
PLANNING_SUBSTEP_PHASE = 0.25
PLANNING_MAX_SUBSTEPS = 64  # per servo period; a longer period is refused for that contact
PLANNING_HORIZON_CACHE = 16  # horizon functions (q, law, periods, directions) kept built
PLANNING_EXPM_TERMS = 20  # Taylor terms of exp(A) once scaled to norm <= 1/2 (exact to 1e-25)

# --- Servo-sample planner (solver.servo) ----------------------------------------------------------
# The servo method plans on this many times the request's directions over [0, π): it has no
# exchange loop, and 8 directions let the bore certificate fail between them (issue 29's
# outside prototype needed 16).
SERVO_PSI_FACTOR = 2
# The first solve's working force bound, a share of the limit: the planning model's peak (the
# linearised arm) ran 1.4-2.5 % under the verifier's on the rows that needed a tightening (the
# default, bench 5b cases 0 and 3), and each tightening is a whole search and verification
# more. Measured on the default and bench 5b cases 0-4 (one run beside 1.0): the worst chamfer
# T against the NLP's 1.02 (1.11 at 1.0), the six plans 46 s (41 s).
SERVO_FIRST_BOUND = 0.985
SERVO_TOLERANCE = 1e-4  # relative shortfall of the corner, and excess over an axis limit
# Relative excess over the working force bound or an energy cap that a solution may keep. The
# model's lateral force jumps where a node passes from the cone (F = N (sin α − μ cos α)) to
# the wall (F = N): there a jerk step of 2e-6 moved an end energy by 0.6 % of its cap (a warm
# start on the default arm with all joints x1.05 stalled at 0.26 % over, 1e-4 allowed). The
# caps keep PLAN_ENERGY_MARGIN below the certificate's level and the verifier judges the plan.
SERVO_ROW_TOLERANCE = 5e-3
# The energy rows' share: the caps sit PLAN_ENERGY_MARGIN (12 %) below the certificate's level,
# so 2 % over a cap is still 10 % under it, and the verifier judges the bore. At 5e-3 every
# start stalled 1.2-1.6 % over a cap on bench 5b case 2 at 32 periods (the NLP's horizon) and
# the search ended at 34; at 2 % it reached 30 from two of four starts.
SERVO_ENERGY_TOLERANCE = 2e-2
SERVO_MERIT_WEIGHT = 10.0  # penalty on the relative violation against the depth (in corners)
SERVO_REGULARISATION = 1e-3  # QP Hessian floor per scaled jerk: keeps steps unique and smooth
SERVO_ROW_REACH = 0.5  # force rows kept in a QP: within this share of the bound of reaching it
SERVO_ROW_NEIGHBOURS = 2  # ... and within this many nodes of a local maximum in time
SERVO_QP_ROW_BUCKET = 128  # QP row counts rounded up to this (one built QP per bucket)
SERVO_TRUST_RADIUS = 0.5  # first trust radius, scaled jerk (1 = the jerk that reaches the corner)
SERVO_TRUST_MAX = 10.0
SERVO_TRUST_MIN = 1e-6  # a step or radius below this ends a solve
SERVO_TRUST_GROWTH = 2.0
SERVO_TRUST_SHRINK = 0.3  # a rejected step's length times this is the next radius
SERVO_ACCEPT_RATIO = 0.1  # a step is taken when the merit gains this share of the predicted
SERVO_EXPAND_RATIO = 0.75  # ... and the region grows when it gains this share
SERVO_EXPAND_REACH = 0.9  # ... with a step this close to the region's edge
SERVO_CONVERGED_GAIN = 1e-7  # a feasible iterate whose QP predicts less gain (corners) is done
# The model's rows are aimed at this share of SERVO_ROW_TOLERANCE: inside what the merit
# accepts, with room for the linearisation's error
SERVO_ROW_AIM = 0.5
SERVO_QP_CACHE = 16  # built QPs (variables x row bucket) kept per process, LRU
SERVO_QP_PRIMAL_TOL = 1e-9  # DAQP's primal feasibility tolerance (its default left rows 6e-4 over)
# A period count whose force sensitivities would take more than this is not planned (the QP's
# matrix is as large): 128 directions x 400 periods x 6 sub-steps would be 1 GB
SERVO_MAX_SENSITIVITY_BYTES = 256 * 2**20
# QPs per solve of a number of periods. Measured on the default arm (16 directions): 6-12 to
# the corner from rest; probes one period short of the minimum stall at the cap
SERVO_MAX_ITERATIONS = 60
SERVO_PROBE_ITERATIONS = 12
SERVO_POLISH_ROUNDS = 3  # polishes of the fewest periods' motion toward an earlier chamfer end
SERVO_POLISH_ITERATIONS = 30  # QPs per polish (at 12, bench 5b case 2 ended 0.7 ms later)
SERVO_POLISH_EXTRA = 1  # ... and of this many periods more
SERVO_MAX_PERIODS = 400  # periods of the chamfer stage's horizon, at most
SERVO_GROWTH = 1.25  # periods grow by this while a solve does not reach the corner
SERVO_WARM_STEPS = 3  # ... by one at a time for this many, from a start that reached it before
# A servo request warm-starts from the nearest remembered servo plan within this distance of
# their requests' numbers (solver.params.relative_distance, entry by entry). Some are zero in the
# default (the payload and joint damping among them), and a change from zero counts 1 there, as
# near-zero entries of the NLP's key did (PLAN_WARM_DISTANCE): not re-measured for the servo
# method, which is opt-in.
SERVO_WARM_DISTANCE = 0.25
# A cold plan's first guess of its periods: this times the lower bound on T (default arm:
# lower bound 7.02 ms, fewest periods 26)
SERVO_GUESS_FACTOR = 3.7

# --- Bounds and diagnosis -----------------------------------------------------------------------
STATIC_CHECK_PSI_COUNT = 720  # 0.5° over [0, 2π) for the static feasibility check
BOUND_TIME_STEPS = 20_001  # samples of the impulse response over 4 slowest periods

# --- Planner ------------------------------------------------------------------------------------
# First solve plus re-solves (exchange of ψ, tightening, calming). The default arm with a
# misalignment of 65 µm (x1.3) needs 7: calm, calm, 3 exchanges, tighten, then a verified plan
# (T 43.8 ms, 73 s); at 6 it ended unverified. The robustness suite needs at most 6.
PLAN_MAX_ATTEMPTS = 8
PLAN_MAX_EXCHANGES = 3  # after these, only tighten: the worst ψ can wander between slots
# (the servo loop's moves count the same way, and apart)
PLAN_EXCHANGE_MIN_GAP = 0.035  # rad (2°): a worst ψ closer than this to a planning ψ is not
# exchanged in; the bound is tightened instead (the servo loop first moves that ψ onto it)
PLAN_TIGHTEN_MARGIN = 0.005  # extra relative margin when tightening after a failed check
# The NLP caps each direction's lateral energy at the horizon's end at the rest level plus
# (1 − this) of the way to the bore certificate's safe level; a failed certificate shrinks the
# remaining share by PLAN_ENERGY_SHRINK. Measured on the default and 6 robustness cases: at a
# margin of 0.12 the first solve verified in 4 of 7 (0.3 used to be eased to 0.12 by a
# second, relaxed solve in those, for the same T within 0.21 %); a failed certificate moves the
# margin to ~0.3, where the planner used to start.
PLAN_ENERGY_MARGIN = 0.12
PLAN_ENERGY_SHRINK = 0.8
# ... by at most that: a bore bound over the limit by a share x shrinks it by PLAN_CALM_GAIN · x,
# at least PLAN_CALM_MIN_STEP (solver.plan.calmed). A full step for a 0.04 % excess took
# robustness case 4's bore bound from 88.92 to 83.37 N against 88.88, and its T from 32.91 to
# 33.50 ms; in proportion, 14 rows of bench_laws lost nothing and three gained 1.8-4.9 % in T,
# two of them a solve fewer (a step of 20x the excess took out ~6x it there).
PLAN_CALM_GAIN = 20.0
PLAN_CALM_MIN_STEP = 0.02
# A failed certificate after a solve that left an energy above its cap by more than this share
# of the cap raises the penalty by PLAN_PENALTY_GROWTH (up to PLAN_PENALTY_MAX) instead of
# lowering the cap
PLAN_CAP_EXCESS = 1e-3
PLAN_PENALTY_GROWTH = 10.0
PLAN_PENALTY_MAX = 1e5
# A verified plan whose peak and bore bound both stay this far below the limit is planned once
# more with the NLP's margins eased (the force bound raised by the measured room, at most
# PLAN_RELAX_FORCE; the energy margin times PLAN_RELAX_ENERGY, unless failed certificates
# raised it above PLAN_ENERGY_MARGIN); the faster verified plan wins.
# (At 3 % the default's re-solve, 3.1 % below in the bore, gained nothing and doubled its time.)
PLAN_RELAX_SLACK = 0.05
PLAN_RELAX_FORCE = 0.15
PLAN_RELAX_ENERGY = 0.4
# A damped arm's energy caps are credited with the share of the entry energy its bore's
# windows took out (solver.plan.decay_credit) up to this factor of the way up to the safe
# level (the damped default's was 1.176)
PLAN_CREDIT_MAX = 2.0

# Speeds tried for the constant-speed floor (Planner.floor), each one baseline bracket below
# the last: the baseline's exact profile passes, its servo samples may not.
PLAN_FLOOR_TRIALS = 4
PLAN_MIN_BUDGET = 0.1  # s: a time budget the build or the lock used up still gets a short solve

# --- Baselines ----------------------------------------------------------------------------------
BASELINE_HORIZON_FACTOR = 3.0  # synthesis step simulation, in durations of the optimal plan
BASELINE_SPEED_RTOL = 0.01  # the search stops when the safe/unsafe speeds are 1 % apart
BASELINE_MAX_EVALUATIONS = 24  # verifier runs per baseline search at most
# A search trial whose uniform ψ grid passes is refined at once only when its score is within
# this of the limit, where the refinement can flip it (measured on the default and robustness
# cases 0-5: it raised near-limit trials' scores by 0-1.3 %, against a 1 % bracket); a pass
# further below is refined only if it ends as the answer.
BASELINE_REFINE_NEAR = 0.05
# A gap between two failing speeds above the bracket is tried at its middle when both scores
# are within this of the limit (robustness case 4: a pass island at 89.9-98 ms between
# failures of score 1.084 and 1.011; its constant speed had been reported 15 % slower)
BASELINE_ISLAND_SCORE = 0.1
# Such gaps tried per search, the widest first: every gap of a slowly rising score (case 3)
# took all 24 trials; 2 probes cost ~0.7 s where no island is
BASELINE_ISLAND_PROBES = 2
# The constant-speed search's first trial is this much above the planning model's crossing
# speed (solver.baselines.predicted_constant_speed), on an undamped arm:
# measured on the default arm and robustness cases 0-5, the model's speed was 0.906-1.000 of
# the verified answer, never above it (why it is low was not measured; on the default with
# joint 2's stiffness x0.95 it was 1.023 of it, above). On a damped arm the model's bore has no
# windows: it was 9 % low, and it is not used.
BASELINE_MODEL_SPREAD = 0.04
BASELINE_MODEL_DIRECTIONS = 16  # planning-model directions over [0, π) for that prediction
# What a process remembers of its searches (solver.baselines.SpeedMemory): per answered
# request whose bracket closed, the verified answer and its last trial's scores per grid
# direction. A request within BASELINE_MEMORY_DISTANCE of a remembered one
# (solver.baselines.speed_key: every number of the request by its change relative to its size,
# the 2-norm over them; 0.05 is one number changed by ~10 %) starts its search
# BASELINE_MEMORY_SPREAD above that one's answer, screened by its scores, without the model's
# prediction (half the bracket: a failure there, on the screened directions, and the next
# trial just below the crossing close it). Neighbours' answers differed by up to 3.8 %
# (benchmarks/bench_speed_memory.py: the default, the damped preset and robustness cases 0-4,
# joint 1 x1.05 and x1.1, joint 2 x0.95, joint 3 x1.02). Starting from the model's prediction
# times the neighbour's answer over its prediction instead was worse: the model's crossing
# moved by 8 % between misalignments 0.7 % apart (it is not monotone in the speed), 0.64x the
# time without memory on the undamped rows where this start takes about half.
BASELINE_MEMORY = 32
BASELINE_MEMORY_DISTANCE = 0.1
BASELINE_MEMORY_SPREAD = 0.45 * BASELINE_SPEED_RTOL
BASELINE_MODEL_RTOL = 5e-3  # its crossing speed, relative
BASELINE_MODEL_TRIALS = 16  # model simulations for it, at most
BASELINE_MODEL_FIRST = 0.1  # its first speed, a share of v_max
BASELINE_MODEL_STEP = 2.0  # its bracketing steps, a factor in speed
BASELINE_MODEL_GUARD = 0.05  # a false-position trial keeps this share of the bracket from its ends
SYNTHESIS_SAMPLES = 1201  # step-response samples over the synthesis horizon
SYNTHESIS_PIECES = 48  # pieces of the resampled synthesis profile handed to the verifier

# --- Contact geometry and the bore stage (MODEL.md §2a) -----------------------------------------
# The bore's energy certificate counts the arm's spring energy at its proven floor
# (solver.certificate.spring_energy_floor), less this share for the curve's grid minimum: 512
# points and a parabola are at most 9.2e-8 above 16384 points (measured on the default arm, 1e7
# and 1e8 N/m, both laws; tests/test_verify.py checks that the certificate stays below the fine
# grid), taken 100x. (Before, a flat, unproven 1 % of the arm's energy stood for both.)
CERTIFICATE_CURVE_ALLOWANCE = 1e-5
# Points on the curve s = s_max searched for the lowest energy, refined by a parabola. The
# arm's energy along it is a degree-2 trigonometric polynomial (edge) or as smooth (paper): 512
# points agree with 2048 to 7e-8 relative (measured, rest and safe levels and force bounds, both
# laws), inside CERTIFICATE_CURVE_ALLOWANCE, at a third of the cost of 2048.
CERTIFICATE_CURVE_POINTS = 512
# Golden-section and bisection steps on the wall penetration s (range e + c): 0.618^30 and 2^-30
# of ~0.1 mm are 5e-11 and 1e-13 m (0.5 mN and 1 µN of wall force at 1e7 N/m). The bisection
# starts from the golden bracket's upper end and keeps its own upper end, so the bound stays one
# (at rest it is over-stated by up to the first). 40 steps were a fifth of a verification.
CERTIFICATE_SEARCH_STEPS = 30
# The bound's search is false position (Illinois) on that bracket, to the bisection's final
# width: 9-17 steps instead of 30 (measured: the default's and robustness cases' arms, both laws,
# energies from 1 % of the way from rest to the safe level to twice it); at the rest level itself
# it bisects. It ends after this many at most (wherever it stops, its upper end is a bound)
CERTIFICATE_MAX_STEPS = 30
# Resting-contact searches kept per process (keyed by arm, part and directions): a
# verification's grid, and every search trial and planning attempt on the same arm, repeat it
CERTIFICATE_CACHE = 64
# Where the energy certificate at the bore's entry does not pass (solver.verify), the bore is
# simulated after z passes the corner in windows of this many periods of the slowest lateral
# mode, the certificate taken at each one's end; the contact histories always show the windows.
VERIFY_SETTLE_PERIODS = 0.5
VERIFY_BORE_POINTS = 1001  # force samples over each bore window
# Where damping takes energy out, the window is continued, a window of VERIFY_SETTLE_PERIODS at a
# time, until the certificate at its end is within VERIFY_BORE_CLOSE of the force simulated so
# far (then the bound is the simulated one, to that margin) and the bound is within the limit
# (or the simulated force itself is over it), or the energy falls by less than
# VERIFY_BORE_MIN_DECAY over a window (an undamped arm: the certificate cannot come down), or
# after VERIFY_BORE_MAX_WINDOWS windows (0.5 s on the default arm): each window's bound,
# max(simulated sup so far, certificate at its end), holds for all time, and the least is kept.
VERIFY_BORE_CLOSE = 0.03
VERIFY_BORE_MIN_DECAY = 1e-3
VERIFY_BORE_MAX_WINDOWS = 13
# On a damped arm the windows are simulated wherever the entry's certificate is above this share
# of the limit (not only where it fails), so that the bore bound a plan reports, and the room a
# planner sees in it, is the simulated force rather than the certificate's
VERIFY_BORE_SHARE = 0.9
# A damped bore's bound from simulated windows above this share of the limit is said to be
# sampled over ψ, not bounded between directions: its wall force has teeth ~0.3° wide, and
# against 0.05° scans of 14 damped profiles the verifier's bound was up to 1.2 % of the limit
# under the scan's (docs/contact.md, "Between the sampled directions")
VERIFY_DAMPED_SAMPLED_SHARE = 0.98
# sampled local maxima of at least this share of a direction's largest are searched between
# samples (a corner of N(t) can hide between them: measured 0.25 % at 62.5 µs spacing)
VERIFY_PEAK_CANDIDATE_SHARE = 0.5
VERIFY_REFINE_RESOLUTION = math.radians(0.1)  # continuous-ψ maximum located to this
VERIFY_REFINE_FIRST_SPACING = math.radians(1.0)  # first refinement round's spacing
VERIFY_REFINE_POINTS = 6  # new directions per local maximum per later refinement round
# After the first round, three directions this far apart about the vertex of the parabola
# through each interior maximum's best sample and its neighbours (solver.verify._vertex_round):
# a smooth maximum is then located in one round of three, not two of six
VERIFY_REFINE_VERTEX_STEP = VERIFY_REFINE_RESOLUTION / 2
VERIFY_REFINE_SHARE = 0.9  # grid maxima at least this share of the largest are refined
# A maximum is located when its samples either side, at the last round's spacing, are within
# this of it: at 1e8 N/m a tooth's top was 0.3 % above the best sample 0.1° from it
VERIFY_REFINE_VALUE_RTOL = 2e-4
VERIFY_REFINE_FLOOR = VERIFY_REFINE_RESOLUTION / 100  # no bracket narrower (about 4 more rounds)
# Besides each bracket's best sample, at most this many other local maxima among the samples
# are followed into the next round, the most promising first (noise on a flat top is no maximum)
VERIFY_REFINE_EXTRA_TRACKS = 12
# After each refinement round, a maximum further below the largest of its kind (peak force or
# bore bound) than this share scaled by the new bracket over the grid's is dropped: an optimal
# plan's peaks and bounds are nearly equal at every planning direction, so up to 32 maxima pass
# the share (robustness case 4: 352 directions, 238 with the drop).
