"""Symbolic CasADi model of a compliant planar 3R SCARA arm (paper Eq. 8-11).

The model is built once per process (:func:`get_model`) as named CasADi Functions of the
joint deflection Δθ = θ − θ0, its rate, and the robot parameter vector ``p`` (23 numbers,
:meth:`solver.params.RobotParams.vector`). One compiled model therefore serves every robot.

Conventions
-----------
* Absolute link angles are q1 = θ1, q12 = θ1 + θ2, q123 = θ1 + θ2 + θ3.
* The hand frame {H} sits at the peg point and turns with q123. {H0} is {H} at θ0. A contact
  force is fixed in the world (the chamfer does not turn with the hand), so it is given in {H0}
  and mapped to joint torques by τ = J_p(θ)ᵀ R(q123⁰) F. This is Eq. 10 with J_H(t) to first
  order (the paper finds J_H almost constant) and keeps the undamped arm exactly conservative.
* Hand-frame deflection (Δx, Δy) = R(q123⁰)ᵀ (p(θ) − p(θ0)) exactly; J_H(θ0)Δθ to first order
  (Eq. 11).
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import functools
import glob
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import casadi as ca
import numpy as np

from solver.constants import (
    ANGLE_SCALE,
    JIT_CACHE_ENV,
    JIT_CACHE_MAX_AGE,
    JIT_COMPILER_ENV,
    JIT_FLAGS,
    JIT_SWEEP_AGE,
    MASS_MATRIX_REL_TOL,
    MIN_NATURAL_FREQUENCY,
    SINGULARITY_SIN_TOL,
    TIME_SCALE,
)
from solver.errors import InvalidParameter, SingularConfiguration
from solver.params import ROBOT_PARAM_COUNT, RobotParams


def _rot(angle: ca.SX) -> ca.SX:
    c, s = ca.cos(angle), ca.sin(angle)
    return ca.vertcat(ca.horzcat(c, -s), ca.horzcat(s, c))


def _unit(angle: ca.SX) -> ca.SX:
    return ca.vertcat(ca.cos(angle), ca.sin(angle))


@dataclass(frozen=True)
class RobotModel:
    """Named CasADi Functions of the compliant arm. Shapes are CasADi (column) shapes.

    Attributes
    ----------
    mass_matrix : Function (dq[3], p[23]) -> M[3x3]
        Joint-space inertia matrix M(θ), kg·m².
    bias : Function (dq[3], dqd[3], p[23]) -> V[3]
        Centrifugal and Coriolis torques V(θ, θ̇), N·m.
    peg_position : Function (dq[3], p[23]) -> pos[2]
        Peg point in the base frame, m.
    hand_jacobian : Function (dq[3], p[23]) -> J_H[3x3]
        Maps θ̇ to (ẋ_H, ẏ_H, ω) with velocities expressed in the current hand frame {H}.
    deflection : Function (dq[3], p[23]) -> d[2]
        Exact hand-frame deflection R0ᵀ (p(θ) − p(θ0)) in {H0}, m.
    deflection_linear : Function (dq[3], p[23]) -> d[2]
        First-order deflection, the first two rows of J_H(θ0) Δθ (Eq. 11), m.
    deflection_rate : Function (dq[3], dqd[3], p[23]) -> v[2]
        R0ᵀ J_p(θ) θ̇ in {H0}, m/s.
    contact_torque : Function (dq[3], F[2], p[23]) -> tau[3]
        τ = J_p(θ)ᵀ R0 F for a world-fixed force F given in {H0} (Eq. 10), N·m.
    forward_dynamics : Function (dq[3], dqd[3], F[2], p[23]) -> ddq[3]
        θ̈ from M θ̈ + V + K Δθ + D θ̇ = τ (Eq. 8-9 with optional joint damping), rad/s²: the
        planar chain's closed form of the same equations (:func:`_chain_dynamics`).
    energy : Function (dq[3], dqd[3], F[2], p[23]) -> E
        Kinetic + spring energy − work of the constant world-fixed force F, J. Conserved when
        D = 0 and F is constant.
    ode_scaled : Function (x[6], F[2], p[23]) -> xdot[6]
        The same dynamics for integrators, with x = (Δθ / ANGLE_SCALE, θ̇·TIME_SCALE/ANGLE_SCALE)
        and time in units of TIME_SCALE.
    """

    mass_matrix: ca.Function
    bias: ca.Function
    peg_position: ca.Function
    hand_jacobian: ca.Function
    deflection: ca.Function
    deflection_linear: ca.Function
    deflection_rate: ca.Function
    contact_torque: ca.Function
    forward_dynamics: ca.Function
    energy: ca.Function
    ode_scaled: ca.Function


def _chain_dynamics(dq: ca.SX, dqd: ca.SX, F: ca.SX, p: ca.SX) -> ca.SX:
    """θ̈ (rad/s²) of M θ̈ + V + K Δθ + D θ̇ = J_p(θ)ᵀ R0 F, in the planar chain's closed form.

    In absolute angles φ_j = θ1 + … + θj the kinetic energy of the links and the payload is
    ½ Σ a_jk cos(φj − φk) φ̇j φ̇k, with a_jk = Σ over mass points of m L_j L_k (L: a point's
    lever arm on link j) plus the inertias on the diagonal, and Lagrange's equations are
    Σ_k a_jk [cos(φj − φk) φ̈k + sin(φj − φk) φ̇k²] = Q_j: a 3 × 3 solve and no Coriolis
    products. Joint torques τ map to Q by differences (τ = Tᵀ Q, φ = T θ), the peg force by
    ∂peg/∂φj = l_j u⊥(φj). This is the same M and V as :attr:`RobotModel.mass_matrix` and
    ``bias`` (which differentiate the links' kinetic energy as written; tests/test_model.py
    holds the two to 1e-12), in a quarter of the operations: the verifier's integrators
    evaluate it ~1,300 times per direction, and the written form, with every joint's
    Coriolis term expanded from the Jacobians and a symbolic 3 × 3 QR, was 916 instructions
    to this one's 253 (issue 29).
    """
    ell, m, c, inertia = p[0:3], p[3:6], p[6:9], p[9:12]
    m_pay, i_pay = p[12], p[13]
    k, d, q0 = p[14:17], p[17:20], p[20:23]
    theta = q0 + dq
    phi = [theta[0], theta[0] + theta[1], theta[0] + theta[1] + theta[2]]
    phi_rate = [dqd[0], dqd[0] + dqd[1], dqd[0] + dqd[1] + dqd[2]]
    # each mass point and its lever arm on links 1..3 (None: it does not move with that link)
    points = [(m[0], (c[0], None, None)), (m[1], (ell[0], c[1], None)),
              (m[2], (ell[0], ell[1], c[2])), (m_pay, (ell[0], ell[1], ell[2]))]
    extra = [inertia[0], inertia[1], inertia[2] + i_pay]
    cos = [ca.cos(f) for f in phi]
    sin = [ca.sin(f) for f in phi]
    A = ca.SX(3, 3)
    B = ca.SX(3, 1)
    for j in range(3):
        for i in range(3):
            a = ca.SX(0)
            for mass, arm in points:
                arm_j, arm_i = arm[j], arm[i]
                if arm_j is not None and arm_i is not None:
                    a += mass * arm_j * arm_i
            if i == j:
                A[j, j] = a + extra[j]
                continue
            A[j, i] = a * (cos[j] * cos[i] + sin[j] * sin[i])  # a_ji cos(φj − φi)
            B[j] += a * (sin[j] * cos[i] - cos[j] * sin[i]) * phi_rate[i] ** 2
    tau = -k * dq - d * dqd
    Q = ca.vertcat(tau[0] - tau[1], tau[1] - tau[2], tau[2])
    force = _rot(q0[0] + q0[1] + q0[2]) @ F  # world frame
    for j in range(3):
        Q[j] += ell[j] * (cos[j] * force[1] - sin[j] * force[0])
    phi_acc = ca.solve(A, Q - B)
    return ca.vertcat(phi_acc[0], phi_acc[1] - phi_acc[0], phi_acc[2] - phi_acc[1])


def _build() -> RobotModel:
    dq = ca.SX.sym("dq", 3)
    dqd = ca.SX.sym("dqd", 3)
    F = ca.SX.sym("F", 2)
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ell, m, c, inertia = p[0:3], p[3:6], p[6:9], p[9:12]
    m_pay, i_pay = p[12], p[13]
    k, q0 = p[14:17], p[20:23]

    def geometry(theta: ca.SX) -> tuple[ca.SX, list[ca.SX], list[ca.SX]]:
        a1 = theta[0]
        a12 = theta[0] + theta[1]
        a123 = theta[0] + theta[1] + theta[2]
        j2 = ell[0] * _unit(a1)
        j3 = j2 + ell[1] * _unit(a12)
        peg = j3 + ell[2] * _unit(a123)
        coms = [c[0] * _unit(a1), j2 + c[1] * _unit(a12), j3 + c[2] * _unit(a123)]
        return peg, coms, [a1, a12, a123]

    theta = q0 + dq
    peg, coms, angles = geometry(theta)
    peg0, _, angles0 = geometry(q0)

    # Inertia matrix from the kinetic energy of three rigid links and a point payload.
    M = ca.SX.zeros(3, 3)
    for i in range(3):
        Jc = ca.jacobian(coms[i], dq)
        Jw = ca.jacobian(angles[i], dq)
        M += m[i] * (Jc.T @ Jc) + inertia[i] * (Jw.T @ Jw)
    Jp = ca.jacobian(peg, dq)
    Jw3 = ca.jacobian(angles[2], dq)
    M += m_pay * (Jp.T @ Jp) + i_pay * (Jw3.T @ Jw3)
    M = 0.5 * (M + M.T)

    # V = Ṁ θ̇ − ½ ∂(θ̇ᵀ M θ̇)/∂θ  (Lagrange's equations; θ = θ0 + Δθ so ∂/∂θ = ∂/∂Δθ).
    kinetic = 0.5 * dqd.T @ M @ dqd
    V = ca.jacobian(M @ dqd, dq) @ dqd - ca.gradient(kinetic, dq)

    R0 = _rot(angles0[2])
    R = _rot(angles[2])
    J_H = ca.vertcat(R.T @ Jp, Jw3)
    Jp0 = ca.substitute(Jp, dq, ca.SX.zeros(3))

    defl = R0.T @ (peg - peg0)
    defl_lin = R0.T @ Jp0 @ dq
    defl_rate = R0.T @ Jp @ dqd
    tau = Jp.T @ (R0 @ F)

    ddq = _chain_dynamics(dq, dqd, F, p)  # M θ̈ + V = τ − K Δθ − D θ̇, in closed form
    energy = kinetic + 0.5 * ca.dot(k, dq * dq) - ca.dot(R0 @ F, peg - peg0)

    # Scaled ODE: x = (Δθ/Θ, θ̇ T/Θ), τ = t/T, so dx/dτ = (x_rate, θ̈ T²/Θ).
    x = ca.SX.sym("x", 6)
    ang, rate = x[0:3] * ANGLE_SCALE, x[3:6] * (ANGLE_SCALE / TIME_SCALE)
    ddq_x = ca.substitute(ddq, ca.vertcat(dq, dqd), ca.vertcat(ang, rate))
    xdot = ca.vertcat(x[3:6], ddq_x * (TIME_SCALE**2 / ANGLE_SCALE))

    return RobotModel(
        mass_matrix=ca.Function("mass_matrix", [dq, p], [M], ["dq", "p"], ["M"]),
        bias=ca.Function("bias", [dq, dqd, p], [V], ["dq", "dqd", "p"], ["V"]),
        peg_position=ca.Function("peg_position", [dq, p], [peg], ["dq", "p"], ["pos"]),
        hand_jacobian=ca.Function("hand_jacobian", [dq, p], [J_H], ["dq", "p"], ["J_H"]),
        deflection=ca.Function("deflection", [dq, p], [defl], ["dq", "p"], ["d"]),
        deflection_linear=ca.Function(
            "deflection_linear", [dq, p], [defl_lin], ["dq", "p"], ["d"]
        ),
        deflection_rate=ca.Function(
            "deflection_rate", [dq, dqd, p], [defl_rate], ["dq", "dqd", "p"], ["v"]
        ),
        contact_torque=ca.Function("contact_torque", [dq, F, p], [tau], ["dq", "F", "p"], ["tau"]),
        forward_dynamics=ca.Function(
            "forward_dynamics", [dq, dqd, F, p], [ddq], ["dq", "dqd", "F", "p"], ["ddq"]
        ),
        energy=ca.Function("energy", [dq, dqd, F, p], [energy], ["dq", "dqd", "F", "p"], ["E"]),
        ode_scaled=ca.Function("ode_scaled", [x, F, p], [xdot], ["x", "F", "p"], ["xdot"]),
    )


_JIT_FOLDER = "scara_insert_jit_"  # + pid + "_" + random: a process's objects and libraries
_JIT_SOURCE = "scara_jit_"  # + pid + "_" + random + ".c": its generated sources
_MKDTEMP_CHARS = 8  # the random part of a tempfile.mkdtemp name


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError, ValueError):  # not ours to signal, or no pid at all
        return True
    return True


def _stale(path: str) -> bool:
    """Owned by this user and untouched for JIT_SWEEP_AGE: what another user's process, or one
    in another pid namespace sharing the folder, is using is left alone."""
    st = os.stat(path)
    return st.st_uid == os.getuid() and time.time() - st.st_mtime > JIT_SWEEP_AGE


def _sweep(cwd: str, tmp: str) -> None:
    """Remove the JIT files of processes that no longer run: sources ``scara_jit_<pid>_*.c``
    in ``cwd`` and folders ``scara_insert_jit_<pid>_*`` in ``tmp`` (a process killed before
    its exit handlers left them; every process's folder outlived its exit handlers), if they
    are this user's and older than JIT_SWEEP_AGE. Folders named without a pid (older versions:
    the prefix and mkdtemp's 8 characters) are removed only where empty. Best effort: what
    cannot be removed stays."""
    for path in glob.glob(os.path.join(cwd, f"{_JIT_SOURCE}*_*.c")):
        head = os.path.basename(path)[len(_JIT_SOURCE):].split("_", 1)[0]
        with contextlib.suppress(OSError):
            if head.isdigit() and not _alive(int(head)) and _stale(path):
                os.remove(path)
    for path in glob.glob(os.path.join(tmp, f"{_JIT_FOLDER}*")):
        rest = os.path.basename(path)[len(_JIT_FOLDER):]
        head = rest.split("_", 1)[0]
        with contextlib.suppress(OSError):
            if not _stale(path):
                continue
            if len(rest) == _MKDTEMP_CHARS:
                os.rmdir(path)  # only if empty
            elif head.isdigit() and not _alive(int(head)):
                shutil.rmtree(path)


def _compiler() -> str | None:
    """The C compiler JIT_COMPILER_ENV names (default gcc), or None: "none", or not on the
    PATH."""
    compiler = os.environ.get(JIT_COMPILER_ENV, "gcc")
    return None if compiler == "none" or shutil.which(compiler) is None else compiler


@functools.cache
def jit_options() -> dict[str, Any]:
    """CasADi options that compile generated functions with the system C compiler.

    JIT makes integrator right-hand sides about 9x faster (measured; the SX virtual machine
    interprets every operation). Without a C compiler (a slim container), or without a
    writable working directory, the interpreted path is used: same results, slower.

    CasADi writes the generated C source of an integrator's functions to the working directory
    (it ignores ``directory`` there); objects and libraries go to a private temporary folder.
    The sources and the folder carry this process's id. The sources are removed when it
    exits; what a process that was killed left (and the folder, which CasADi empties only
    after exit handlers ran) is removed by the next process that compiles (:func:`_sweep`).
    """
    compiler = _compiler()
    if compiler is None:
        return {}
    cwd = os.getcwd()
    if not os.access(cwd, os.W_OK):
        return {}
    with contextlib.suppress(Exception):  # housekeeping never stops a build
        _sweep(cwd, tempfile.gettempdir())
    try:
        folder = tempfile.mkdtemp(prefix=f"{_JIT_FOLDER}{os.getpid()}_")
    except OSError:
        return {}
    name = f"{_JIT_SOURCE}{os.getpid()}_"

    def cleanup() -> None:  # the folder itself CasADi empties when its functions are freed
        for leftover in glob.glob(os.path.join(cwd, glob.escape(name) + "*")):
            with contextlib.suppress(OSError):
                os.remove(leftover)

    atexit.register(cleanup)
    return {"jit": True, "compiler": "shell", "jit_name": name,
            "jit_options": {"compiler": compiler, "flags": list(JIT_FLAGS), "verbose": False,
                            "directory": folder}}


def jit_available() -> bool:
    """Whether :func:`compiled` compiles (a compiler, a writable working directory, and no
    failure so far in this process) rather than running functions interpreted."""
    return bool(jit_options()) and not _JIT_FAILURES


_T = TypeVar("_T")
_JIT_FAILURES: list[str] = []  # the compiler's first error, once it has failed in this process


def compiled(make: Callable[[dict[str, Any]], _T]) -> _T:
    """``make(jit_options())``, or ``make({})`` (interpreted) where there is no compiler or the
    compiler fails: one that is on the PATH but cannot build or load a library (no libc6-dev,
    a temporary directory mounted noexec) would otherwise stop every solver from being built.
    The interpreted functions give the same results, slower; after a first failure nothing
    else is compiled, with one RuntimeWarning naming the error."""
    options = {} if _JIT_FAILURES else jit_options()
    if not options:
        return make({})
    try:
        return make(options)
    except RuntimeError as exc:
        made = make({})  # an error that is not the compiler's is raised here, as it is
        if not _JIT_FAILURES:
            warnings.warn("JIT compilation failed; CasADi functions run interpreted "
                          f"(set {JIT_COMPILER_ENV}=none to skip it): {str(exc)[-300:]}",
                          RuntimeWarning, stacklevel=2)
        _JIT_FAILURES.append(str(exc))
        return made


# cached_jit's files: a serialized Function, the folder of the library it links to, a file
# being written, and the lock its builders take
_SAVED, _LIBS, _SCRATCH, _LOCK = ".casadi", ".lib", ".tmp", ".lock"
_JIT_SERIALIZE = "link"  # in the hash too: a file saved another way is never loaded as this
# what else cached_jit leaves beside a saved function, for _prune: its library folders
# (touched by every load), unfinished writes and its builders' lock
_LEFTOVERS = (re.escape(_LIBS) + r"\w+", r"\.\w+" + re.escape(_SCRATCH), re.escape(_LOCK))


def cache_folder() -> str | None:
    """Where compiled functions are kept between processes (JIT_CACHE_ENV, else the user's
    cache directory), created if need be; None where it cannot be written."""
    folder = os.environ.get(JIT_CACHE_ENV) or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
        "scara-insert", "jit")
    if folder == "none":
        return None
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return None
    return folder if os.access(folder, os.W_OK) else None


def cached_compiled(make: Callable[[dict[str, Any]], ca.Function],
                    with_jacobian: bool = False) -> ca.Function:
    """The function ``make(options)`` builds, compiled to a shared library kept on disk and
    named by a hash of its C source, the compiler, its flags and CasADi's version: the first
    process on a machine compiles it (the shooting method's sub-step Hessian takes ~30 s),
    every later one loads it in milliseconds. ``with_jacobian`` puts its Jacobian in the same
    library (CasADi's ``jac_`` name), so that expressions calling it can be differentiated
    (once, and only to first order: a loaded library has no further derivatives).

    Where there is no compiler, no writable cache or the compiler fails, this is
    :func:`compiled` (JIT per process, or interpreted). The library is written under a
    temporary name and renamed, so processes compiling the same function at once never load
    a partial one.
    """
    compiler = _compiler()
    folder = cache_folder()
    if _JIT_FAILURES or compiler is None or folder is None:
        return compiled(make)
    fn = make({})
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    if with_jacobian:
        gen.add(fn.jacobian())
    source = gen.dump()
    digest = _digest(source, compiler)
    library = os.path.join(folder, f"{fn.name()}_{digest}.so")
    if not os.path.exists(library):
        with tempfile.TemporaryDirectory(dir=folder) as scratch:
            src = os.path.join(scratch, f"{fn.name()}.c")
            with open(src, "w") as out:
                out.write(source)
            built = os.path.join(scratch, "lib.so")
            run = subprocess.run([compiler, *JIT_FLAGS, "-fPIC", "-shared", src, "-o", built,
                                  "-lm"], capture_output=True, text=True, check=False)
            if run.returncode != 0:
                warnings.warn(f"compiling {fn.name()} into the cache failed (it is compiled "
                              f"per process, or interpreted): {run.stderr[-300:]}",
                              RuntimeWarning, stacklevel=2)
                return compiled(make)
            os.replace(built, library)
        _prune(folder, fn.name(), library)
    with contextlib.suppress(OSError):  # a library another user owns still loads
        os.utime(library)  # in use: _prune keeps it
    return ca.external(fn.name(), library)


def cached_jit_copies(make: Callable[[dict[str, Any]], ca.Function], count: int
                      ) -> tuple[ca.Function, ...]:
    """:func:`cached_jit`'s function and up to ``count`` − 1 more copies of it, each with
    memory of its own (for threads, which contend for one function's memory): loaded again
    from the saved file, linked to the same library, so nothing is compiled again. Where
    there is no saved file (no compiler, no writable cache, JIT failed) there is one copy
    only: deserializing a function compiled without the cache compiles it again (CasADi's
    ``jit_serialize`` "source")."""
    fn, path = _cached_jit(make)
    if path is None or count <= 1:
        return (fn,)
    try:
        return (fn, *(ca.Function.load(path) for _ in range(count - 1)))
    except RuntimeError:  # removed or damaged meanwhile: the one copy still serves
        return (fn,)


def cached_jit(make: Callable[[dict[str, Any]], ca.Function]) -> ca.Function:
    """``make(options)`` as :func:`compiled` builds it, JIT-compiled once per machine: the
    first process compiles it into a folder of its own in the JIT cache, keeps the library
    there and saves the function beside it, linked to that library (CasADi's
    ``jit_serialize`` "link" and :meth:`casadi.Function.save`), under a hash of its
    interpreted form (``make({})`` serialized), the compiler, its flags and CasADi's version.
    One process builds it at a time: another that finds it building waits on its lock and
    loads what it saved. Every later process loads it: the same machine code, so the same
    results. For functions that are compiled whole, such as integrators: an integrator built
    over a :func:`cached_compiled` right-hand side calls it through a wrapper and verified
    13-24 % slower (measured). A new worker's verifier integrators: 0.33 s loaded, 8.6 s compiled
    (benchmarks/bench_startup.py). ("embed" was tried first: a load writes the embedded
    library back to the absolute path it was compiled at, a temporary folder of the
    compiling process, or reuses whatever file is there.)

    Where there is no compiler or no writable cache, or JIT has failed, this is
    :func:`compiled`. A saved function whose library does not load (damaged, or pruned) is
    built and saved again.
    """
    return _cached_jit(make)[0]


def _cached_jit(make: Callable[[dict[str, Any]], ca.Function]
                ) -> tuple[ca.Function, str | None]:
    """:func:`cached_jit`, and the file it is saved in (None: not saved)."""
    compiler = _compiler()
    folder = cache_folder()
    if _JIT_FAILURES or compiler is None or folder is None or not jit_options():
        return compiled(make), None
    plain = make({})
    digest = _digest(plain.serialize(), compiler, _JIT_SERIALIZE)
    stem = f"{plain.name()}_{digest}"
    path = os.path.join(folder, stem + _SAVED)
    fn = _load_saved(path, folder, stem)
    if fn is not None:
        return fn, path
    # one build per machine: a process that finds another building this function waits for it
    # and loads what it saved (the lock goes with a process that dies)
    with open(os.path.join(folder, stem + _LOCK), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        fn = _load_saved(path, folder, stem)
        if fn is not None:
            return fn, path
        for stale in _libraries(folder, stem):
            shutil.rmtree(stale, ignore_errors=True)  # what a file that no longer loads linked
        libs = tempfile.mkdtemp(prefix=stem + _LIBS, dir=folder)  # this build's, kept

        def build(jit: dict[str, Any]) -> ca.Function:
            if not jit:  # the interpreted fallback
                return make(jit)
            return make({**jit, "jit_serialize": _JIT_SERIALIZE, "jit_options": {
                **jit["jit_options"], "directory": libs, "cleanup": False}})

        fn = compiled(build)
        if _JIT_FAILURES:  # interpreted: nothing to keep
            shutil.rmtree(libs, ignore_errors=True)
            return fn, None
        handle, scratch = tempfile.mkstemp(prefix=stem + ".", suffix=_SCRATCH, dir=folder)
        os.close(handle)
        try:
            fn.save(scratch)
            os.replace(scratch, path)  # whole or not at all, for a process loading it now
        except (OSError, RuntimeError):
            with contextlib.suppress(OSError):
                os.remove(scratch)
            saved = None
        else:
            saved = path
    _prune(folder, plain.name(), path, _SAVED, _LEFTOVERS)
    return fn, saved


def _load_saved(path: str, folder: str, stem: str) -> ca.Function | None:
    """The function :func:`cached_jit` saved at ``path``, its files touched (in use: _prune
    keeps them); None if there is none, or it does not load (damaged, its library gone)."""
    if not os.path.exists(path):
        return None
    try:
        fn = ca.Function.load(path)
    except RuntimeError:
        return None
    for used in [path, *_libraries(folder, stem)]:
        with contextlib.suppress(OSError):  # another user's files still load
            os.utime(used)
    return fn


def _libraries(folder: str, stem: str) -> list[str]:
    """The library folders :func:`cached_jit` built for ``stem`` (name and digest)."""
    return glob.glob(os.path.join(glob.escape(folder), glob.escape(stem) + _LIBS + "*"))


def _digest(source: str, compiler: str, *more: str) -> str:
    """The JIT cache's name for ``source`` (C source, or a function's serialized form)
    compiled by ``compiler`` with JIT_FLAGS under this CasADi version, and ``more``."""
    return hashlib.sha256("\0".join([source, compiler, *JIT_FLAGS, ca.CasadiMeta.version(),
                                      *more]).encode()).hexdigest()[:20]


def _prune(folder: str, name: str, keep: str, suffix: str = ".so",
           leftovers: tuple[str, ...] = ()) -> None:
    """Delete the cached files (``suffix``) of function ``name`` other than ``keep``, and its
    ``leftovers`` (regular expressions of what may follow a digest), that no process has
    touched for JIT_CACHE_MAX_AGE (a running process that has a library loaded keeps its
    mapping: deleting a file does not unmap it)."""
    cutoff = time.time() - JIT_CACHE_MAX_AGE
    # another function whose name extends this one's, or a name not ours, does not match
    ours = re.compile(rf"[0-9a-f]{{20}}({'|'.join([re.escape(suffix), *leftovers])})")
    for path in glob.glob(os.path.join(glob.escape(folder), f"{glob.escape(name)}_*")):
        if path == keep or not ours.fullmatch(os.path.basename(path)[len(name) + 1:]):
            continue
        with contextlib.suppress(OSError):
            if os.path.getmtime(path) < cutoff:
                if os.path.isdir(path):
                    shutil.rmtree(path)
                else:
                    os.remove(path)


def eliminated(dae: dict[str, ca.SX]) -> dict[str, ca.SX]:
    """``dae`` with its right-hand side's common subexpressions eliminated (``casadi.cse``),
    as the integrators compile it: the model writes each joint's sine and cosine many times
    (the verifier's chunk ODE 42 times, 16 after this), and gcc must call sin and cos as often
    as they are written (they set errno). tests/test_vectorize.py holds each ODE built this
    way to the written one, to the bit."""
    return {**dae, "ode": ca.cse(dae["ode"])}


@functools.cache
def get_model() -> RobotModel:
    """Return the process-wide model, building it on first use (≈ tens of ms)."""
    return _build()


@dataclass(frozen=True)
class Linearization:
    """The arm linearised about θ0, numerically, SI units.

    Attributes
    ----------
    M : (3, 3) kg·m²
        Inertia matrix M(θ0).
    K : (3, 3) N·m/rad
        diag(k).
    D : (3, 3) N·m·s/rad
        diag(d).
    J_H : (3, 3)
        Hand Jacobian at θ0 (rows: ẋ_H, ẏ_H in m/rad; ω in rad/rad).
    compliance : (2, 2) m/N
        Static lateral compliance C, the upper 2x2 block of J_H K⁻¹ J_Hᵀ.
    kinematic_curvature : m/J
        h = Σᵢ ℓᵢ Σ_{j≤i} 1/k_j: the exact deflection of the peg differs from the first-order
        one by at most h·S, S = ½ Δθᵀ K Δθ the spring energy (see
        :func:`solver.certificate.spring_energy_floor` for the proof).
    """

    M: np.ndarray
    K: np.ndarray
    D: np.ndarray
    J_H: np.ndarray
    compliance: np.ndarray
    kinematic_curvature: float

    @property
    def lateral_jacobian(self) -> np.ndarray:
        """The first two rows of J_H(θ0), shape (2, 3), m/rad."""
        return self.J_H[:2, :]

    def natural_frequencies(self) -> np.ndarray:
        """Undamped natural frequencies of the arm about θ0, ascending, shape (3,), Hz."""
        L = np.linalg.cholesky(self.M)
        Linv = np.linalg.inv(L)
        w2 = np.linalg.eigvalsh(Linv @ self.K @ Linv.T)
        return np.sqrt(np.maximum(w2, 0.0)) / (2 * np.pi)

    def fastest_rate(self, contact_stiffness: float = 0.0, contact_damping: float = 0.0
                     ) -> float:
        """Largest |λ| of the arm's state matrix about θ0 (1/s), with a spring of
        ``contact_stiffness`` (N/m) and a damper of ``contact_damping`` (N·s/m) on each lateral
        hand axis: how fast the fastest mode of the arm in contact moves or decays.

        Without contact or damping it is the highest natural frequency, 2π·f_max.
        """
        J = self.lateral_jacobian
        K = self.K + contact_stiffness * J.T @ J
        D = self.D + contact_damping * J.T @ J
        n = self.M.shape[0]
        A = np.block([[np.zeros((n, n)), np.eye(n)],
                      [-np.linalg.solve(self.M, K), -np.linalg.solve(self.M, D)]])
        return float(np.max(np.abs(np.linalg.eigvals(A))))

    def principal_stiffnesses(self) -> tuple[np.ndarray, np.ndarray]:
        """Principal lateral stiffnesses (N/m, descending); axes in {H0}, rad in (−π/2, π/2]."""
        k, vecs = np.linalg.eigh(np.linalg.inv(self.compliance))
        order = np.argsort(k)[::-1]
        angle = np.arctan2(vecs[1, order], vecs[0, order])
        # An axis has no sign: report it in (−π/2, π/2].
        return k[order], np.pi / 2 - np.mod(np.pi / 2 - angle, np.pi)

    def static_deflection(self, force: np.ndarray) -> np.ndarray:
        """Static hand deflection C·F for forces F in {H0}, shape (2,) or (2, n), m."""
        return self.compliance @ np.asarray(force, dtype=float)


def linearize(robot: RobotParams) -> Linearization:
    """Evaluate the model at θ0 and check that the configuration is usable.

    Raises
    ------
    SingularConfiguration
        If sin θ2 ≈ 0 (arm stretched or folded): J_H is rank-deficient.
    InvalidParameter
        If M(θ0) is not positive definite (e.g. a joint with no inertia behind it), or the
        slowest natural frequency is below MIN_NATURAL_FREQUENCY (a unit slip).
    """
    sin2 = float(np.sin(robot.joint_angles[1]))
    if abs(sin2) < SINGULARITY_SIN_TOL:
        raise SingularConfiguration(
            f"singular configuration: |sin(joint_angles[1])| = {abs(sin2):.2e} < "
            f"{SINGULARITY_SIN_TOL}: the arm is stretched or folded, J_H is rank-deficient "
            "and the lateral compliance is unbounded",
            field="joint_angles[1]",
        )
    model = get_model()
    p = robot.vector()
    zero = np.zeros(3)
    M = np.array(model.mass_matrix(zero, p))
    eig = np.linalg.eigvalsh(M)
    if eig[0] <= MASS_MATRIX_REL_TOL * eig[-1]:
        raise InvalidParameter(
            "mass matrix M(θ0) is not positive definite (smallest eigenvalue "
            f"{eig[0]:.3e} kg·m²): every joint needs mass or inertia behind it",
            field="link_inertias",
        )
    J_H = np.array(model.hand_jacobian(zero, p))
    K = np.diag(robot.joint_stiffness)
    C = (J_H @ np.linalg.solve(K, J_H.T))[:2, :2]
    flex = np.cumsum(1.0 / np.asarray(robot.joint_stiffness))  # Σ_{j≤i} 1/k_j
    lin = Linearization(M=M, K=K, D=np.diag(robot.joint_damping), J_H=J_H, compliance=C,
                        kinematic_curvature=float(np.dot(robot.link_lengths, flex)))
    slowest = float(lin.natural_frequencies()[0])
    if not slowest >= MIN_NATURAL_FREQUENCY:
        raise InvalidParameter(
            f"the arm's slowest natural frequency about θ0 is {slowest:.3g} Hz, below "
            f"{MIN_NATURAL_FREQUENCY:g} Hz: no robot arm is that soft (check the units: joint "
            "stiffness in N·m/rad, masses in kg, inertias in kg·m²)",
            field="joint_stiffness",
        )
    return lin


_Spec = tuple[list[str], list[tuple[int, int]], list[tuple[int, int]]]
_IO: dict[int, tuple[ca.Function, _Spec]] = {}
_IO_MAX = 512  # functions whose inputs and outputs are remembered (the verifier's maps: tens)
_IO_LOCK = threading.Lock()  # the verifier's lanes miss at once when a new map size appears


def _io(f: ca.Function) -> _Spec:
    """``f``'s input names, input and output sizes, each checked dense once: asking CasADi
    costs ~10 µs an input or output, 0.17 ms of every integrator call (7 of each). Held by
    the function's id with the function itself, so that the id is not another's."""
    held = _IO.get(id(f))
    if held is not None and held[0] is f:
        return held[1]
    for kind, count, sparsity in (("input", f.n_in(), f.sparsity_in),
                                  ("output", f.n_out(), f.sparsity_out)):
        for i in range(count):
            if not sparsity(i).is_dense():
                name = f.name_in(i) if kind == "input" else str(i)
                raise ValueError(f"{f.name()}: {kind} {name} is not dense")
    spec: _Spec = (list(f.name_in()),
                   [(int(f.size_in(i)[0]), int(f.size_in(i)[1])) for i in range(f.n_in())],
                   [(int(f.size_out(i)[0]), int(f.size_out(i)[1])) for i in range(f.n_out())])
    with _IO_LOCK:  # two threads evicting the same oldest entry: a KeyError (found by review)
        while len(_IO) >= _IO_MAX:
            _IO.pop(next(iter(_IO)))
        _IO[id(f)] = (f, spec)
    return spec


def buffered_call(f: ca.Function, *args: np.ndarray | float, **named: np.ndarray | float
                  ) -> list[np.ndarray]:
    """``f`` evaluated on dense numpy arguments, its dense outputs as numpy arrays (each of
    ``f.size_out(i)``): ``args`` are its first inputs in order, ``named`` others by name, and
    inputs not given are zero (an integrator's z0, u and adjoint seeds).

    Through CasADi's FunctionBuffer, numpy's memory bound to the call, with no DM in between.
    A call with numpy arguments converts them to DM and its outputs back element by element,
    with the interpreter's lock held: a DM of 14,000 numbers took 1.3 ms to convert, 0.4 of a
    planning-model sensitivity simulation's time; a 24-direction verifier chunk took 22.9 ms
    instead of 20.1 on one lane and 25.8 instead of 21.1 on two (they waited for each other's
    conversions). A buffer per call, so that concurrent calls share no memory (18 µs to make).
    An argument is 2-D, or 1-D (or a number) of exactly the input's rows (a column); a map's
    unmapped argument may be given once: it is repeated across the copies, as a DM call does.
    Anything else is refused, never reshaped (a 1-D array of twice the rows would have been
    read row-major, and a 3-D one past its end). A call that fails raises CasADi's
    RuntimeError with its reason (an integrator's CVODES flag): CasADi 3.8's buffer call raises
    it itself; where a call only sets the buffer's flag, it is run again the ordinary way.
    """
    names, sizes_in, sizes_out = _io(f)
    buf: Any  # (its stub asks for a size beside the buffer; the binding takes the buffer alone)
    buf, run = f.buffer()
    given = dict(zip(names, args, strict=False))
    unknown = set(named) - set(names)
    if len(args) > len(names) or unknown or set(given) & set(named):
        raise ValueError(f"{f.name()}: arguments do not match its inputs {names}")
    given.update(named)
    keep = []  # the bound arrays live until the call returns
    for i, (name, (rows, cols)) in enumerate(zip(names, sizes_in, strict=True)):
        arr = np.asarray(given.get(name, np.zeros((rows, cols))), dtype=float)
        if arr.ndim > 2 or (arr.ndim < 2 and arr.size != rows):
            raise ValueError(f"{f.name()}: input {name} has shape {arr.shape}: give "
                             f"({rows}, {cols}), a repeated part of it, or {rows} values")
        arr = arr.reshape(rows, 1) if arr.ndim < 2 else arr
        if rows * cols == 0:
            arr = np.zeros((rows, cols))
        elif arr.shape[0] != rows or arr.shape[1] == 0 or cols % arr.shape[1]:
            raise ValueError(f"{f.name()}: input {name} has shape {arr.shape}, not "
                             f"({rows}, {cols}) or a repeated part of it")
        flat = np.ascontiguousarray(np.tile(arr, (1, cols // max(arr.shape[1], 1)))
                                    .ravel(order="F"))
        keep.append(flat)
        buf.set_arg(i, flat.data)
    outs = []
    for i, size in enumerate(sizes_out):
        out = np.zeros(size[::-1])  # transposed: filled column-major
        buf.set_res(i, out.reshape(-1).data)
        outs.append(out)
    run()
    if buf.ret() != 0:  # pragma: no cover - CasADi 3.8 raises in run() itself
        f(**given)  # raises CasADi's RuntimeError, with the reason
        raise RuntimeError(f"{f.name()} failed to evaluate")
    return [o.T for o in outs]


def integrated(f: ca.Function, x0: np.ndarray, par: np.ndarray) -> np.ndarray:
    """An integrator's (or a map of one's) ``xf`` for ``x0`` and ``p``, the other inputs
    zero: ``np.array(f(x0=x0, p=par)["xf"])`` through :func:`buffered_call`."""
    return buffered_call(f, x0=x0, p=par)[f.index_out("xf")]
