"""The compliant-arm model against analytic cases and independent computations."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from solver.constants import (
    DEFAULT_FORCE_BOUND,
    JIT_CACHE_ENV,
    JIT_CACHE_MAX_AGE,
    JIT_COMPILER_ENV,
)
from solver.model import cached_compiled, get_model, jit_available, linearize
from solver.params import RobotParams
from solver.response import force_response, step_response


def planar_jacobian_numpy(robot: RobotParams) -> np.ndarray:
    """J_H(θ0) of a planar 3R arm written out by hand (independent of the CasADi model)."""
    l1, l2, l3 = robot.link_lengths
    t1, t2, t3 = robot.joint_angles
    a1, a12, a123 = t1, t1 + t2, t1 + t2 + t3
    Jp = np.array([
        [-l1 * np.sin(a1) - l2 * np.sin(a12) - l3 * np.sin(a123),
         -l2 * np.sin(a12) - l3 * np.sin(a123), -l3 * np.sin(a123)],
        [l1 * np.cos(a1) + l2 * np.cos(a12) + l3 * np.cos(a123),
         l2 * np.cos(a12) + l3 * np.cos(a123), l3 * np.cos(a123)],
    ])
    R = np.array([[np.cos(a123), -np.sin(a123)], [np.sin(a123), np.cos(a123)]])
    return np.vstack([R.T @ Jp, np.ones(3)])


def test_static_compliance_matches_numpy(robot: RobotParams) -> None:
    J = planar_jacobian_numpy(robot)
    C_np = (J @ np.linalg.inv(np.diag(robot.joint_stiffness)) @ J.T)[:2, :2]
    lin = linearize(robot)
    np.testing.assert_allclose(lin.J_H, J, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(lin.compliance, C_np, rtol=1e-12)


def test_static_equilibrium_of_nonlinear_model_is_compliance(robot: RobotParams) -> None:
    """Solve K Δθ = J_p(θ)ᵀ R0 F by Newton on the CasADi model; small F gives d = C·F."""
    model = get_model()
    p = robot.vector()
    F = np.array([0.3, -0.2])  # small: second-order terms negligible
    dq = np.zeros(3)
    K = np.diag(robot.joint_stiffness)
    for _ in range(20):
        r = K @ dq - np.array(model.contact_torque(dq, F, p)).ravel()
        dq = dq - np.linalg.solve(K, r)
    d = np.array(model.deflection(dq, p)).ravel()
    np.testing.assert_allclose(d, linearize(robot).compliance @ F, rtol=1e-4)


def test_damped_step_settles_to_static_deflection(robot: RobotParams) -> None:
    damped = robot.replace(joint_damping=(200.0, 100.0, 1.5))  # ζ ≈ 0.5 in every mode
    psi = math.radians(30.0)
    F = DEFAULT_FORCE_BOUND * np.array([math.cos(psi), math.sin(psi)])
    res = step_response(damped, DEFAULT_FORCE_BOUND, psi, duration=0.6, samples=601)
    expected = linearize(robot).compliance @ F
    np.testing.assert_allclose([res.dx[-1], res.dy[-1]], expected, rtol=5e-3)
    assert res.dr_rate[-1] < 1e-6 * res.dr_rate.max()  # at rest


def test_undamped_step_oscillates_and_conserves_energy(robot: RobotParams) -> None:
    psi = math.radians(60.0)
    res = step_response(robot, DEFAULT_FORCE_BOUND, psi, duration=0.2, samples=801)
    model = get_model()
    n = res.t.size
    E = np.array(model.energy.map(n)(res.dq.T, res.dqd.T, res.force.T,
                                     np.repeat(robot.vector()[:, None], n, axis=1))).ravel()
    kinetic_scale = np.max(np.abs(E - E[0])) + 0.5 * np.max(
        [res.dqd[k] @ np.array(model.mass_matrix(res.dq[k], robot.vector())) @ res.dqd[k]
         for k in range(n)])
    assert np.max(np.abs(E - E[0])) < 1e-6 * kinetic_scale
    # Oscillates about C·F: overshoots it, comes back below it.
    static = linearize(robot).compliance @ (DEFAULT_FORCE_BOUND * np.array(
        [math.cos(psi), math.sin(psi)]))
    r_static = np.linalg.norm(static)
    assert res.dr.max() > 1.5 * r_static
    assert res.dr[res.t > 0.02].min() < 0.5 * r_static


def test_exact_and_first_order_deflection_agree(robot: RobotParams) -> None:
    model = get_model()
    res = step_response(robot, DEFAULT_FORCE_BOUND, math.radians(45.0), samples=201)
    n = res.t.size
    lin = np.array(model.deflection_linear.map(n)(res.dq.T, np.repeat(
        robot.vector()[:, None], n, axis=1))).T
    err = np.hypot(lin[:, 0] - res.dx, lin[:, 1] - res.dy)
    assert np.max(err) <= 0.01 * np.max(res.dr)


def test_the_closed_form_dynamics_solve_lagranges_equations_of_the_written_energy(
        robot: RobotParams) -> None:
    """forward_dynamics (the planar chain's closed form in absolute angles) against the
    Lagrangian M(θ) and V(θ, θ̇) that CasADi differentiates from the links' kinetic energy as
    written, and the contact torque J_p(θ)ᵀ R0 F: M θ̈ + V + K Δθ + D θ̇ = τ on random arms
    (every length, mass and inertia scaled by up to e^±1.5; link 3's length and centre of mass,
    the payload and the joint damping drawn, as the default's are zero; any pose; every third
    arm without a payload) and random states, to 1e-12 of the largest term."""
    model = get_model()
    rng = np.random.default_rng(11)
    base = robot.vector()
    worst = 0.0
    for trial in range(300):
        p = base * np.exp(rng.uniform(-1.5, 1.5, base.size))
        p[2], p[8] = rng.uniform(0.0, 0.3), rng.uniform(-0.1, 0.3)  # link 3: length, centre
        p[12:14] = rng.uniform(0.0, 5.0), rng.uniform(0.0, 0.05)  # payload kg, kg·m²
        p[17:20] = rng.uniform(0.0, 1e3, 3)  # joint damping, N·m·s/rad
        p[20:23] = rng.uniform(-math.pi, math.pi, 3)  # θ0: any pose
        if trial % 3 == 0:
            p[12:14] = 0.0  # no payload
        dq, dqd = rng.normal(0.0, 0.1, 3), rng.normal(0.0, 3.0, 3)
        force = rng.normal(0.0, 50.0, 2)
        ddq = np.array(model.forward_dynamics(dq, dqd, force, p)).ravel()
        M = np.array(model.mass_matrix(dq, p))
        V = np.array(model.bias(dq, dqd, p)).ravel()
        tau = np.array(model.contact_torque(dq, force, p)).ravel()
        spring, damper = p[14:17] * dq, p[17:20] * dqd
        terms = np.abs(np.concatenate([M @ ddq, V, spring, damper, tau]))
        residual = M @ ddq + V + spring + damper - tau
        worst = max(worst, float(np.max(np.abs(residual)) / np.max(terms)))
    assert worst < 1e-12


def test_one_link_reduction_matches_spring_mass() -> None:
    """Link 1 alone: J1 θ̈ + k1 θ = τ, θ(t) = τ/k1 (1 − cos ωt), ω = √(k1/J1)."""
    m1, c1, I1, k1 = 6.0, 0.2, 0.08, 5e3
    one = RobotParams(
        link_lengths=(0.4, 0.25, 0.0), link_masses=(m1, 0.0, 0.0), link_com=(c1, 0.1, 0.0),
        # links 2 and 3 massless; a sliver of inertia keeps M(θ) invertible, stiff springs keep
        # them rigid, and a force along link 2 puts no torque on joint 2.
        link_inertias=(I1, 1e-9, 1e-9), joint_stiffness=(k1, 1e4, 1e4),
        joint_angles=(0.0, math.radians(90.0), 0.0),
    )
    J1 = I1 + m1 * c1**2
    omega = math.sqrt(k1 / J1)
    psi = 0.0  # {H0} is aligned with link 2 (θ3 = 0), so ψ = 0 is along link 2
    F = 2.0
    tau1 = F * 0.4  # lever of link 1 normal to a force along link 2 (link 2 ⟂ link 1)
    t = np.linspace(0.0, 4 * math.pi / omega, 801)
    res = force_response(one, t, np.tile([F * math.cos(psi), F * math.sin(psi)], (t.size, 1)))
    expected = tau1 / k1 * (1 - np.cos(omega * t))
    np.testing.assert_allclose(res.dq[:, 0], expected, atol=2e-3 * np.max(expected))


def test_fastest_rate_is_the_highest_mode_with_and_without_contact(robot: RobotParams) -> None:
    """Undamped, the fastest |λ| is 2π times the highest natural frequency; a contact spring
    k on both lateral hand axes adds J_lᵀ k J_l to the joint stiffness; a large damper c
    alone gives an overdamped mode decaying near c over the hand's effective mass."""
    lin = linearize(robot.replace(joint_damping=(0.0, 0.0, 0.0)))
    assert lin.fastest_rate() == pytest.approx(2 * math.pi * lin.natural_frequencies()[-1],
                                               rel=1e-9)
    k = 1e7
    J = lin.lateral_jacobian
    stiff = replace(lin, K=lin.K + k * J.T @ J)
    assert lin.fastest_rate(contact_stiffness=k) == pytest.approx(
        2 * math.pi * stiff.natural_frequencies()[-1], rel=1e-9)
    # the fast mode of a damper c on the hand's xy decays at c times the largest eigenvalue
    # of J_l M⁻¹ J_lᵀ (the hand's inverse lateral mass); the springs are negligible beside it
    c = 1e6
    expected = c * np.max(np.linalg.eigvalsh(J @ np.linalg.solve(lin.M, J.T)))
    assert lin.fastest_rate(contact_damping=c) == pytest.approx(expected, rel=1e-3)


def test_natural_frequencies_and_stiffness_of_default_robot(robot: RobotParams) -> None:
    """MODEL.md §4: lateral natural frequencies ≈ 13, 27, 29 Hz; stiffnesses ≈ 275, 73 N/mm."""
    lin = linearize(robot)
    np.testing.assert_allclose(lin.natural_frequencies(), [13.0, 27.0, 29.0], atol=0.6)
    k, _ = lin.principal_stiffnesses()
    np.testing.assert_allclose(k / 1e3, [275.0, 73.0], rtol=0.01)


@pytest.mark.parametrize("psi_deg", [0.0, 90.0, 210.0])
def test_step_response_sampled_force_agrees_with_step(robot: RobotParams, psi_deg: float) -> None:
    """Two integration routes (one grid call vs restart per sample) give the same response."""
    psi = math.radians(psi_deg)
    a = step_response(robot, 20.0, psi, duration=0.03, samples=61)
    b = force_response(robot, a.t, a.force)
    np.testing.assert_allclose(b.dq, a.dq, rtol=1e-6, atol=1e-6 * np.abs(a.dq).max())


def test_the_damped_preset_is_two_percent_in_each_free_mode() -> None:
    """ibm7545-damped: the default arm with joint damping of 2 % of critical in each of its
    three free-arm modes, from the eigenvalues of the linearised state matrix (its damping is
    not proportional, so no modal formula gives it), and nothing else changed."""
    from solver.params import PRESETS, ibm7545, ibm7545_damped

    damped, plain = ibm7545_damped(), ibm7545()
    assert PRESETS["ibm7545-damped"] is ibm7545_damped
    assert damped.replace(joint_damping=(0.0, 0.0, 0.0)) == plain
    lin = linearize(damped)
    n = 3
    A = np.block([[np.zeros((n, n)), np.eye(n)],
                  [-np.linalg.solve(lin.M, lin.K), -np.linalg.solve(lin.M, lin.D)]])
    lam = np.linalg.eigvals(A)
    lam = lam[lam.imag > 0]
    lam = lam[np.argsort(np.abs(lam))]
    np.testing.assert_allclose(-lam.real / np.abs(lam), 0.02, rtol=1e-3)
    np.testing.assert_allclose(np.abs(lam) / (2 * np.pi), linearize(plain).natural_frequencies(),
                               rtol=1e-3)


def test_the_jit_cache_drops_replaced_libraries_nobody_loaded_for_a_month(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """cached_compiled keeps the library it loads (and touches it), deletes the same function's
    other builds untouched for JIT_CACHE_MAX_AGE, and leaves recent ones, other functions'
    and foreign files alone."""
    if not jit_available():
        pytest.skip("no C compiler: nothing is cached")
    folder = tmp_path
    monkeypatch.setenv(JIT_CACHE_ENV, str(folder))
    old = time.time() - 2 * JIT_CACHE_MAX_AGE
    files = {k: folder / f for k, f in {
        "stale": "prune_probe_" + "0" * 20 + ".so",  # a replaced build, a month unused
        "recent": "prune_probe_" + "1" * 20 + ".so",  # another build in use elsewhere
        "other": "prune_probe_jac_" + "2" * 20 + ".so",  # another function
        "foreign": "prune_probe_notes.so",  # not a cache name
    }.items()}
    for key, path in files.items():
        path.write_bytes(b"")
        if key != "recent":
            os.utime(path, (old, old))
    x = ca.SX.sym("x")
    fn = cached_compiled(lambda o: ca.Function("prune_probe", [x], [2 * x], o))
    assert float(fn(3.0)) == 6.0
    assert not files["stale"].exists()
    assert all(files[k].exists() for k in ("recent", "other", "foreign"))
    loaded = [p for p in folder.glob("prune_probe_*.so") if p not in files.values()]
    assert len(loaded) == 1 and loaded[0].stat().st_mtime > old + JIT_CACHE_MAX_AGE
    # a library loaded again is touched: an old mtime becomes now, and it is never pruned
    os.utime(loaded[0], (old, old))
    cached_compiled(lambda o: ca.Function("prune_probe", [x], [2 * x], o))
    assert loaded[0].exists() and loaded[0].stat().st_mtime > old + JIT_CACHE_MAX_AGE


_SPRING = """
import json, math
import casadi as ca
from solver.model import cached_jit
x, t = ca.SX.sym("x", 2), ca.SX.sym("t")
omega = 2 * math.pi * 5.0  # rad/s: a 5 Hz spring-mass
integ = cached_jit(lambda jit: ca.integrator("spring_probe", "cvodes",
    {"x": x, "t": t, "ode": ca.vertcat(x[1], -omega**2 * x[0])}, 0.0, [0.01, 0.05, 0.13],
    {"reltol": 1e-10, "abstol": 1e-12, **jit}))
print(json.dumps(ca.DM(integ(x0=[1.0, 0.0])["xf"]).full().tolist()))
"""


def _counting_compiler(tmp_path: Path) -> tuple[Path, Path]:
    """A wrapper around the JIT's C compiler that logs each call (one line) to a file; the
    test is skipped without a compiler. Returns (the log, the wrapper)."""
    if not jit_available():
        pytest.skip("no C compiler: nothing is compiled")
    compiler = shutil.which(os.environ.get(JIT_COMPILER_ENV, "gcc"))
    assert compiler is not None
    calls = tmp_path / "calls"
    wrapper = tmp_path / "cc"
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> {calls}\nexec {compiler} "$@"\n')
    wrapper.chmod(0o755)
    return calls, wrapper


def test_a_jit_compiled_integrator_is_compiled_once_per_machine(tmp_path: Path) -> None:
    """cached_jit: the first process compiles the integrator into the cache and saves it
    linked to that library; the next loads it without calling the compiler, and integrates
    the same numbers (a 1-DOF spring-mass from rest at x0 = 1: x(t) = cos ωt). A damaged
    file, or one whose library is gone, is built and written again; a compiler that fails
    leaves the function interpreted (the same numbers to the tolerance) and nothing saved."""
    calls, wrapper = _counting_compiler(tmp_path)
    cache = tmp_path / "cache"
    env = {**os.environ, JIT_CACHE_ENV: str(cache), JIT_COMPILER_ENV: str(wrapper)}

    def run() -> tuple[np.ndarray, int]:
        calls.write_text("")
        out = subprocess.run([sys.executable, "-c", _SPRING], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return np.array(json.loads(out.stdout.strip().splitlines()[-1])), \
            len(calls.read_text().splitlines())

    # two processes at once on an empty cache: one compiles, the other waits and loads it
    calls.write_text("")
    both = [subprocess.Popen([sys.executable, "-c", _SPRING], cwd=tmp_path, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in both]
    assert all(p.returncode == 0 for p in both), [err[-2000:] for _, err in outs]
    once = len(calls.read_text().splitlines())
    assert len(list(cache.glob("spring_probe_*.lib*"))) == 1
    shutil.rmtree(cache)
    first, compiles = run()
    assert compiles == once  # the second process compiled nothing
    assert [json.loads(o.strip().splitlines()[-1]) for o, _ in outs] == [first.tolist()] * 2
    omega = 2 * np.pi * 5.0
    np.testing.assert_allclose(first[0], np.cos(omega * np.array([0.01, 0.05, 0.13])),
                               atol=1e-7)
    saved = list(cache.glob("spring_probe_*.casadi"))
    assert compiles > 0 and len(saved) == 1
    again, compiles = run()
    assert compiles == 0
    np.testing.assert_array_equal(again, first)  # the same machine code
    libraries = list(cache.glob("spring_probe_*.lib*/*.so"))
    assert len(libraries) == 1  # what the saved function links to, in the cache
    saved[0].write_bytes(saved[0].read_bytes()[:1000])  # damaged: cut short
    rebuilt, compiles = run()
    assert compiles > 0
    np.testing.assert_array_equal(rebuilt, first)
    assert run()[1] == 0  # written whole again
    for library in cache.glob("spring_probe_*.lib*/*.so"):
        library.unlink()  # its library gone (pruned, say)
    again, compiles = run()
    assert compiles > 0
    np.testing.assert_array_equal(again, first)
    # a compiler that fails: interpreted, and nothing kept
    shutil.rmtree(cache)
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> {calls}\nexit 1\n')
    interpreted, compiles = run()
    assert compiles > 0
    np.testing.assert_allclose(interpreted, first, rtol=1e-6, atol=1e-9)
    assert not list(cache.glob("spring_probe_*.casadi"))
    assert not list(cache.glob("spring_probe_*.lib*"))  # (its builders' lock file stays)


def test_the_jit_cache_drops_saved_integrators_libraries_and_writes_nobody_used_for_a_month(
        tmp_path: Path) -> None:
    """cached_jit's leftovers: a library folder or an unfinished write of a function that no
    load touched for JIT_CACHE_MAX_AGE is deleted; recent ones, other functions' and foreign
    names are left alone."""
    from solver.model import _LEFTOVERS, _prune

    old = time.time() - 2 * JIT_CACHE_MAX_AGE
    digest = "a" * 20
    stale_lib, recent_lib = tmp_path / f"probe_{digest}.libx1", tmp_path / f"probe_{digest}.liby2"
    for lib in (stale_lib, recent_lib):
        lib.mkdir()
        (lib / "tmp_casadi_compiler_shellX.so").write_bytes(b"")
    stale_write = tmp_path / f"probe_{digest}.k3j.tmp"
    stale_lock = tmp_path / f"probe_{digest}.lock"
    other = tmp_path / f"probe_other_{digest}.libz"  # another function's name
    foreign = tmp_path / "probe_notes.lib"
    for path in (stale_write, stale_lock, foreign):
        path.write_bytes(b"")
    other.mkdir()
    for path in (stale_lib, stale_write, stale_lock, other, foreign):
        os.utime(path, (old, old))
    keep = tmp_path / f"probe_{digest}.casadi"
    keep.write_bytes(b"")
    _prune(str(tmp_path), "probe", str(keep), ".casadi", _LEFTOVERS)
    assert not stale_lib.exists() and not stale_write.exists() and not stale_lock.exists()
    assert recent_lib.exists() and keep.exists() and foreign.exists()
    assert other.exists()  # "probe_other_..." is not probe's: its rest is not a digest


_SPRING_COPIES = """
import json, math
import casadi as ca
from solver.model import cached_jit_copies
x, t = ca.SX.sym("x", 2), ca.SX.sym("t")
omega = 2 * math.pi * 5.0  # rad/s: a 5 Hz spring-mass, as _SPRING
copies = cached_jit_copies(lambda jit: ca.integrator("spring_probe", "cvodes",
    {"x": x, "t": t, "ode": ca.vertcat(x[1], -omega**2 * x[0])}, 0.0, [0.01, 0.05, 0.13],
    {"reltol": 1e-10, "abstol": 1e-12, **jit}), 3)
print(json.dumps([len(copies), len({id(c) for c in copies})]
                 + [ca.DM(c(x0=[1.0, 0.0])["xf"]).full().tolist() for c in copies]))
"""


def test_copies_of_a_cached_integrator_are_loaded_not_compiled_again(tmp_path: Path) -> None:
    """cached_jit_copies (the verifier's lanes): with the JIT cache, the extra copies are
    loaded from its file (the compiler runs as often as for one) and integrate the same
    numbers; without it, there is one copy (a second would be compiled again)."""
    calls, wrapper = _counting_compiler(tmp_path)

    def run(script: str, cache: str) -> tuple[list[object], int]:
        calls.write_text("")
        env = {**os.environ, JIT_CACHE_ENV: cache, JIT_COMPILER_ENV: str(wrapper)}
        out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1]), \
            len(calls.read_text().splitlines())

    one, compiles_one = run(_SPRING, str(tmp_path / "a"))
    three, compiles_three = run(_SPRING_COPIES, str(tmp_path / "b"))
    assert three[:2] == [3, 3] and compiles_three == compiles_one > 0
    assert three[2:] == [one] * 3
    alone, _ = run(_SPRING_COPIES, "none")
    assert alone[:2] == [1, 1] and alone[2:] == [one]


def test_buffered_calls_refuse_what_an_ordinary_call_would_not_read() -> None:
    """solver.model.buffered_call: an ordinary call's values for 2-D arguments, a column given
    as a vector, and a map's argument given once; a 1-D argument of more than the rows (read
    row-major it would have been wrong numbers) and a 3-D one are refused, naming the input."""
    import casadi as ca

    from solver.model import buffered_call

    x, k = ca.SX.sym("x", 2), ca.SX.sym("k")
    f = ca.Function("f", [x, k], [k * x], ["x", "k"], ["y"]).map(3)
    xs = np.arange(6.0).reshape(2, 3)
    want = np.array(f(xs, 2.0))
    np.testing.assert_array_equal(buffered_call(f, xs, np.array([[2.0]]))[0], want)
    np.testing.assert_array_equal(buffered_call(f, xs, 2.0)[0], want)
    np.testing.assert_array_equal(buffered_call(f, k=2.0, x=xs)[0], want)
    np.testing.assert_array_equal(buffered_call(f, xs[:, :1], 2.0)[0],
                                  np.array(f(xs[:, :1], 2.0)))
    with pytest.raises(ValueError, match="input x"):
        buffered_call(f, np.arange(6.0), 2.0)
    with pytest.raises(ValueError, match="input x"):
        buffered_call(f, np.arange(12.0).reshape(2, 3, 2), 2.0)
    with pytest.raises(ValueError, match="input x"):
        buffered_call(f, np.arange(4.0).reshape(2, 2), 2.0)  # 2 columns do not repeat to 3
    with pytest.raises(ValueError, match="do not match"):
        buffered_call(f, xs, x=xs)
