"""Lateral transient response of the compliant arm (paper Sect. IV) and the ψ study (Sect. V).

A lateral contact force in {H0}, either a step (magnitude, ψ) or a sampled time series
(linear between samples), drives Eq. 8 from rest. The ODE is integrated with CasADi's cvodes
(adaptive BDF) in scaled units. A step needs one call with an output grid (all ψ of a study in
one mapped call); a sampled series restarts at every sample so that no kink is stepped over.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from solver import budget
from solver.constants import (
    ANGLE_SCALE,
    RESPONSE_ATOL,
    RESPONSE_BATCH,
    RESPONSE_CHUNK_STEPS,
    RESPONSE_DEFAULT_PERIODS,
    RESPONSE_DEFAULT_SAMPLES,
    RESPONSE_MAX_STEPS,
    RESPONSE_RTOL,
    TIME_SCALE,
)
from solver.errors import InvalidParameter, NotConverged
from solver.geometry import compat_depth_law, wrap_angle
from solver.model import cached_jit, eliminated, get_model, integrated, linearize
from solver.params import ROBOT_PARAM_COUNT, Chamfer, RobotParams
from solver.profile import check_time_grid
from solver.vectorize import Vectorized


def _dae(steps_per_call: int) -> tuple[dict[str, ca.SX], np.ndarray]:
    """The scaled arm ODE over a normalised time s ∈ [0, 1] that spans ``h`` time units, as
    written (:func:`_integrator` eliminates its common subexpressions).

    Normalising time lets one integrator (built once) serve intervals of any length.
    Parameters: p_robot (23), F0 (2), F1 (2), h (in TIME_SCALE units); the force runs linearly
    from F0 at s = 0 to F1 at s = 1.
    """
    model = get_model()
    x = ca.SX.sym("x", 6)
    s = ca.SX.sym("s")
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    f0, f1, h = ca.SX.sym("f0", 2), ca.SX.sym("f1", 2), ca.SX.sym("h")
    ode = h * model.ode_scaled(x, f0 + (f1 - f0) * s, p)
    grid = np.linspace(0.0, 1.0, steps_per_call + 1)[1:]
    return {"x": x, "t": s, "p": ca.vertcat(p, f0, f1, h), "ode": ode}, grid


@functools.cache
def _integrator(steps_per_call: int, n_scenarios: int) -> ca.Function:
    """cvodes over [0, 1] with ``steps_per_call`` uniform outputs, mapped over scenarios.

    Called with two shapes only, (1, 1) and (RESPONSE_CHUNK_STEPS, RESPONSE_BATCH): no request
    makes the service compile another.
    """
    dae, grid = _dae(steps_per_call)
    dae = eliminated(dae)
    opts = {
        "reltol": RESPONSE_RTOL,
        "abstol": RESPONSE_ATOL,
        "max_num_steps": RESPONSE_MAX_STEPS,
        "show_eval_warnings": False,
    }
    integ = cached_jit(lambda jit: ca.integrator(f"lateral_{steps_per_call}", "cvodes", dae, 0.0,
                                                 grid, {**opts, **jit}))
    return integ if n_scenarios == 1 else integ.map(n_scenarios)


def prepare() -> None:
    """Build (or load, :func:`solver.model.cached_jit`) both integrators the step responses
    use, e.g. where an image is built, so that its containers load them."""
    _integrator(1, 1)
    _integrator(RESPONSE_CHUNK_STEPS, RESPONSE_BATCH)


def _run(integ: ca.Function, x0: np.ndarray, par: np.ndarray, t_start: float) -> np.ndarray:
    try:
        return integrated(integ, x0, par)
    except RuntimeError as exc:  # cvodes reports failure by raising
        raise NotConverged(
            f"lateral response integration failed after t = {t_start:.6g} s: {exc}",
            status="integrator_failed",
        ) from exc


def _to_si(out: np.ndarray) -> np.ndarray:
    out[..., 0:3] *= ANGLE_SCALE
    out[..., 3:6] *= ANGLE_SCALE / TIME_SCALE
    return out


def _integrate_steps(robot: RobotParams, t: np.ndarray, force: np.ndarray) -> np.ndarray:
    """Constant forces (n_s, 2) from rest on a uniform grid t; returns (n_s, n_t, 6), SI.

    RESPONSE_BATCH scenarios and RESPONSE_CHUNK_STEPS grid steps per integrator call (the grid
    padded at its end, the scenarios with copies), cvodes restarting between chunks: exact for
    a constant force, and one compiled integrator serves every request.
    """
    n_s, n_t = force.shape[0], t.size
    b, q = RESPONSE_BATCH, RESPONSE_CHUNK_STEPS
    integ = _integrator(q, b)
    chunks = -(-(n_t - 1) // q)
    step = (t[-1] - t[0]) / (n_t - 1)
    out = np.zeros((n_s, chunks * q + 1, 6))
    for i in range(0, n_s, b):
        f = force[i:i + b]
        m = f.shape[0]
        f = np.vstack([f, np.repeat(f[-1:], b - m, axis=0)])
        par = np.vstack([np.repeat(robot.vector()[:, None], b, axis=1), f.T, f.T,
                         np.full((1, b), q * step / TIME_SCALE)])
        x = np.zeros((6, b))
        for c in range(chunks):
            budget.check()
            xf = _run(integ, x, par, c * q * step).reshape(6, b, q)  # scenario-major
            out[i:i + m, 1 + c * q:1 + (c + 1) * q, :] = np.moveaxis(xf[:, :m, :], 0, -1)
            x = xf[:, :, -1]
    return _to_si(out[:, :n_t, :])


def _integrate_series(robot: RobotParams, t: np.ndarray, force: np.ndarray) -> np.ndarray:
    """A force (n_t, 2) linear between samples; one restart per interval; returns (n_t, 6)."""
    integ = _integrator(1, 1)
    p = robot.vector()
    x = np.zeros(6)
    out = np.zeros((t.size, 6))
    for k in range(t.size - 1):
        budget.check()
        par = np.concatenate([p, force[k], force[k + 1], [(t[k + 1] - t[k]) / TIME_SCALE]])
        x = _run(integ, x, par, float(t[k])).ravel()
        out[k + 1] = x
    return _to_si(out)


@dataclass(frozen=True)
class LateralResponse:
    """Response of the arm to one lateral force history, SI units, n samples.

    Attributes
    ----------
    t : (n,) s
    force : (n, 2) N
        Lateral force (F_x, F_y) in {H0}.
    psi : (n,) rad
        Direction of the force in {H0} (held over samples where the force is zero).
    dq, dqd : (n, 3) rad, rad/s
        Joint deflections Δθ and rates.
    tau : (n, 3) N·m
        Joint torques from the contact force (Eq. 10).
    dx, dy : (n,) m
        Exact hand-frame deflection in {H0} (Eq. 11's left-hand side).
    vx, vy : (n,) m/s
        Hand-frame deflection rates.
    dr, dr_rate : (n,) m, m/s
        Δr = |(Δx, Δy)| and Δṙ = |(Δẋ, Δẏ)| (Eq. 12).
    phi : (n,) rad
        Discrepancy angle between force and deflection, wrapped to (−π, π] (Eq. 6). Where
        Δr = 0 (the start) it is the limit value: the direction of the initial acceleration.
    dz_compat : (n,) m or None
        Insertion depth the deflection allows on the chamfer face, when a chamfer was given:
        Eq. 2-7 with R(t) = R under ``geometry="paper"``, (e − |e·u − d|)·tan α under
        ``"edge"`` (MODEL.md §2a).
    """

    t: np.ndarray
    force: np.ndarray
    psi: np.ndarray
    dq: np.ndarray
    dqd: np.ndarray
    tau: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    dr: np.ndarray
    dr_rate: np.ndarray
    phi: np.ndarray
    dz_compat: np.ndarray | None


def _force_direction(force: np.ndarray) -> np.ndarray:
    mag = np.hypot(force[:, 0], force[:, 1])
    psi = np.arctan2(force[:, 1], force[:, 0])
    nz = np.flatnonzero(mag > 0)
    if nz.size == 0:
        return np.zeros(len(force))
    # Hold the last defined direction over zero-force samples (the first one backwards).
    idx = np.maximum.accumulate(np.where(mag > 0, np.arange(len(force)), -1))
    idx[idx < 0] = nz[0]
    return psi[idx]


@functools.cache
def _pointwise_one() -> ca.Function:
    """Deflection, its rate, contact torque and deflection acceleration at one point."""
    model = get_model()
    dq, dqd = ca.SX.sym("dq", 3), ca.SX.sym("dqd", 3)
    force, p = ca.SX.sym("F", 2), ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ddq = model.forward_dynamics(dq, dqd, force, p)
    f = ca.Function("pointwise", [dq, dqd, force, p], [
        model.deflection(dq, p), model.deflection_rate(dq, dqd, p),
        model.contact_torque(dq, force, p), model.deflection_rate(dq, ddq, p)])
    return f


@functools.cache
def _pointwise() -> Vectorized:
    """:func:`_pointwise_one` at many points at once, by numpy (:mod:`solver.vectorize`;
    measured 0.16 s instead of 0.61 s for CasADi's map over the synthesis's 72 x 1201)."""
    return Vectorized(_pointwise_one())


def _assemble(robot: RobotParams, t: np.ndarray, force: np.ndarray, x: np.ndarray,
              chamfer: Chamfer | None) -> list[LateralResponse]:
    """Build responses from states x (n_s, n_t, 6) under forces (n_s, n_t, 2), all at once."""
    n_s, n_t = force.shape[0], t.size
    flat_x = x.reshape(-1, 6).T
    flat_f = force.reshape(-1, 2).T
    defl, rate, tau, acc = (v.T.reshape(n_s, n_t, -1) for v in _pointwise()(
        flat_x[0:3], flat_x[3:6], flat_f, robot.vector()))
    out = []
    for j in range(n_s):
        psi = _force_direction(force[j])
        dr = np.hypot(defl[j, :, 0], defl[j, :, 1])
        phi = wrap_angle(np.arctan2(defl[j, :, 1], defl[j, :, 0]) - psi)
        at_rest = dr == 0
        if np.any(at_rest):
            # Limit of φ as Δr → 0 from rest: the deflection grows along the initial acceleration.
            phi_acc = wrap_angle(np.arctan2(acc[j, :, 1], acc[j, :, 0]) - psi)
            defined = at_rest & (np.hypot(acc[j, :, 0], acc[j, :, 1]) > 0)
            phi[defined] = phi_acc[defined]
            undefined = at_rest & ~defined
            if np.all(undefined):
                phi[:] = 0.0
            elif np.any(undefined):
                phi[undefined] = phi[np.flatnonzero(~undefined)[0]]
        dz = None
        if chamfer is not None:
            dz = compat_depth_law(defl[j, :, 0], defl[j, :, 1], psi, chamfer.chamfer_angle,
                                  chamfer.radius, chamfer.misalignment, chamfer.geometry)
        out.append(LateralResponse(
            t=t, force=force[j], psi=psi, dq=x[j, :, 0:3], dqd=x[j, :, 3:6], tau=tau[j],
            dx=defl[j, :, 0], dy=defl[j, :, 1], vx=rate[j, :, 0], vy=rate[j, :, 1], dr=dr,
            dr_rate=np.hypot(rate[j, :, 0], rate[j, :, 1]), phi=phi, dz_compat=dz,
        ))
    return out


def default_horizon(robot: RobotParams) -> float:
    """Response horizon (s): RESPONSE_DEFAULT_PERIODS periods of the lowest natural frequency."""
    f_low = float(linearize(robot).natural_frequencies()[0])
    return RESPONSE_DEFAULT_PERIODS / f_low


def time_grid(robot: RobotParams, duration: float | None, samples: int) -> np.ndarray:
    """Uniform grid over [0, duration] s (default :func:`default_horizon`), ``samples`` points."""
    if duration is None:
        duration = default_horizon(robot)
    if not (math.isfinite(duration) and duration > 0):
        raise InvalidParameter("duration must be a finite number > 0 s", field="duration")
    if samples < 2:
        raise InvalidParameter("samples must be >= 2", field="samples")
    return np.linspace(0.0, duration, samples)


def force_response(robot: RobotParams, t: np.ndarray, force: np.ndarray,
                   chamfer: Chamfer | None = None) -> LateralResponse:
    """Response from rest to a sampled lateral force, linear between samples.

    Parameters
    ----------
    robot : RobotParams
    t : (n,) s
        Sample times, starting at 0 and strictly increasing.
    force : (n, 2) N
        (F_x, F_y) in {H0} at each sample.
    chamfer : Chamfer, optional
        When given, Δz_compat is computed (Eq. 2-7).
    """
    t = check_time_grid(t)
    force = np.asarray(force, dtype=float)
    if force.shape != (t.size, 2):
        raise InvalidParameter(f"force must have shape ({t.size}, 2), got {force.shape}",
                               field="force")
    if not np.all(np.isfinite(force)):
        raise InvalidParameter("force must be finite", field="force")
    linearize(robot)  # validates the configuration before integrating
    x = _integrate_series(robot, t, force)
    return _assemble(robot, t, force[None], x[None], chamfer)[0]


def step_responses(robot: RobotParams, magnitude: float, psis: Sequence[float] | np.ndarray,
                   *, duration: float | None = None, samples: int = RESPONSE_DEFAULT_SAMPLES,
                   chamfer: Chamfer | None = None) -> list[LateralResponse]:
    """Responses to a step lateral force of ``magnitude`` N along each ψ (rad) in {H0}.

    All directions are integrated together (one mapped cvodes call per interval).
    """
    magnitude = float(magnitude)
    if not (math.isfinite(magnitude) and magnitude > 0):
        raise InvalidParameter("force magnitude must be a finite number > 0 N",
                               field="magnitude")
    psis = np.atleast_1d(np.asarray(psis, dtype=float))
    if psis.ndim != 1 or psis.size == 0 or not np.all(np.isfinite(psis)):
        raise InvalidParameter("psi must be a non-empty 1-D array of finite angles (rad)",
                               field="psi")
    linearize(robot)
    t = time_grid(robot, duration, samples)
    u = np.stack([np.cos(psis), np.sin(psis)], axis=1)  # (n_psi, 2)
    x = _integrate_steps(robot, t, magnitude * u)
    force = np.repeat((magnitude * u)[:, None, :], t.size, axis=1)
    return _assemble(robot, t, force, x, chamfer)


def step_response(robot: RobotParams, magnitude: float, psi: float, **kwargs: object
                  ) -> LateralResponse:
    """Response to one step lateral force; see :func:`step_responses` for the arguments."""
    return step_responses(robot, magnitude, [psi], **kwargs)[0]  # type: ignore[arg-type]


@dataclass(frozen=True)
class PaperSynthesis:
    """The paper's Sect. V synthesis: the worst-case envelope of Δz_compat over ψ.

    Attributes
    ----------
    t, z : (n,) s, m
        Δz_paper(t) = min over ψ of Δz_compat(t), truncated where it reaches Δz_end (or at its
        first peak, whichever comes first). Starts at rest at 0.
    duration : s
        Time at which the profile reaches Δz_end (interpolated), or the time of the first peak
        when it never does (``complete`` is then False).
    complete : bool
        True if the envelope reaches Δz_end.
    worst_psi : rad
        The ψ attaining the minimum at the end of the profile.
    psi : (m,) rad
        The directions that were simulated.
    """

    t: np.ndarray
    z: np.ndarray
    duration: float
    complete: bool
    worst_psi: float
    psi: np.ndarray


def paper_synthesis(responses: Sequence[LateralResponse], end_depth: float) -> PaperSynthesis:
    """Worst-case envelope (paper Sect. V) from step responses that carry Δz_compat.

    Parameters
    ----------
    responses : sequence of LateralResponse
        Step responses on one time grid, each computed with a chamfer.
    end_depth : m
        Δz_end = e·tan α.
    """
    if not responses or any(r.dz_compat is None for r in responses):
        raise InvalidParameter("responses must be non-empty and carry dz_compat (give a chamfer)",
                               field="responses")
    t = responses[0].t
    dz = np.stack([r.dz_compat for r in responses if r.dz_compat is not None])
    envelope = dz.min(axis=0)
    arg = dz.argmin(axis=0)
    psis = np.array([r.psi[0] for r in responses])
    reached = np.flatnonzero(envelope >= end_depth)
    rising = np.diff(envelope) > 0
    falls = np.flatnonzero(~rising[1:] & rising[:-1]) + 1  # first local maximum
    peak = int(falls[0]) if falls.size else len(t) - 1
    if reached.size and reached[0] <= peak:
        k = int(reached[0])
        frac = (end_depth - envelope[k - 1]) / (envelope[k] - envelope[k - 1])
        t_end = float(t[k - 1] + frac * (t[k] - t[k - 1]))
        ts = np.append(t[:k], t_end)
        zs = np.append(envelope[:k], end_depth)
        return PaperSynthesis(ts, zs, t_end, True, float(psis[arg[k]]), psis)
    return PaperSynthesis(t[: peak + 1], envelope[: peak + 1], float(t[peak]), False,
                          float(psis[arg[peak]]), psis)
