"""PNG figures that correspond to the paper's Figs. 5-10, and the facts table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np

from solver.constants import DEFAULT_FORCE_BOUND, PAPER_PSI_GRID_DEG
from solver.facts import PaperFacts, default_study, paper_facts
from solver.geometry import compat_depth_law
from solver.params import Chamfer, Limits, RobotParams
from solver.plan import plan
from solver.profile import Profile
from solver.response import LateralResponse, step_response, step_responses
from solver.verify import force_histories, verify

MS, MM, MRAD = 1e3, 1e3, 1e3
_PAPER_PSI = 45.0  # the paper's Sect. IV example: F_x = F_y = 25 N


def _grid(fig: plt.Figure) -> None:
    for ax in fig.axes:
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("time t [ms]")
    fig.tight_layout()


def _save(fig: plt.Figure, out: Path, name: str) -> Path:
    path = out / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig5(r: LateralResponse, out: Path) -> Path:
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    t = r.t * MS
    ax[0].plot(t, r.force[:, 0], label="$F_x$")
    ax[0].plot(t, r.force[:, 1], "--", label="$F_y$")
    ax[0].set_ylabel("contact force in {H} [N]")
    ax[0].set_title(f"Fig. 5: step contact force (ψ = {_PAPER_PSI:g}°) and joint torques")
    for i, style in enumerate(("-", "--", ":")):
        ax[1].plot(t, r.tau[:, i], style, label=f"$τ_{i + 1}$")
    ax[1].set_ylabel("joint torque [N·m]")
    for a in ax:
        a.legend()
    _grid(fig)
    return _save(fig, out, "fig05_force_and_torques.png")


def fig6(r: LateralResponse, out: Path) -> Path:
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    t = r.t * MS
    for i, style in enumerate(("-", "--", ":")):
        ax[0].plot(t, r.dq[:, i] * MRAD, style, label=f"$Δθ_{i + 1}$")
        ax[1].plot(t, r.dqd[:, i], style, label=f"$Δ\\dot θ_{i + 1}$")
    ax[0].set_ylabel("joint deflection [mrad]")
    ax[0].set_title("Fig. 6: joint angular deflections and their rates")
    ax[1].set_ylabel("joint rate [rad/s]")
    for a in ax:
        a.legend()
    _grid(fig)
    return _save(fig, out, "fig06_joint_deflections.png")


def fig7(r: LateralResponse, out: Path) -> Path:
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    t = r.t * MS
    ax[0].plot(t, r.dx * MM, label="Δx")
    ax[0].plot(t, r.dy * MM, "--", label="Δy")
    ax[0].set_ylabel("hand deflection in {H} [mm]")
    ax[0].set_title("Fig. 7: end-effector x and y deflections and their rates")
    ax[1].plot(t, r.vx * MM, label="Δẋ")
    ax[1].plot(t, r.vy * MM, "--", label="Δẏ")
    ax[1].set_ylabel("deflection rate [mm/s]")
    for a in ax:
        a.legend()
    _grid(fig)
    return _save(fig, out, "fig07_hand_deflections.png")


def fig8(r: LateralResponse, facts: PaperFacts, out: Path) -> Path:
    fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    t = r.t * MS
    ax[0].plot(t, r.dr * MM)
    ax[0].set_ylabel("Δr [mm]")
    ax[0].set_title("Fig. 8: total deflection, its rate, and discrepancy angle φ")
    ax[1].plot(t, r.dr_rate * MM)
    ax[1].set_ylabel("Δṙ [mm/s]")
    ax[2].plot(t, np.degrees(r.phi), label="φ(t)")
    ax[2].axhline(math.degrees(facts.phi_45), color="k", ls=":",
                  label=f"static φ = {math.degrees(facts.phi_45):.1f}°")
    ax[2].set_ylabel("φ [deg]")
    ax[2].legend()
    _grid(fig)
    return _save(fig, out, "fig08_total_deflection_and_phi.png")


def fig9(rs: list[LateralResponse], out: Path) -> Path:
    fig, ax = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    for r in rs:
        t = r.t * MS
        lab = f"ψ = {math.degrees(r.psi[0]):g}°"
        ax[0].plot(t, r.dr * MM, label=lab)
        ax[1].plot(t, r.dr_rate * MM, label=lab)
        ax[2].plot(t, np.degrees(r.phi), label=lab)
    ax[0].set_ylabel("Δr [mm]")
    ax[0].set_title(f"Fig. 9: responses to a {DEFAULT_FORCE_BOUND:.2f} N step for several ψ")
    ax[1].set_ylabel("Δṙ [mm/s]")
    ax[2].set_ylabel("φ [deg]")
    ax[0].legend(fontsize=7, ncol=3)
    _grid(fig)
    return _save(fig, out, "fig09_psi_comparison.png")


def fig10(rs: list[LateralResponse], facts: PaperFacts, chamfer: Chamfer, out: Path) -> Path:
    syn = facts.synthesis
    fig, ax = plt.subplots(3, 1, figsize=(7, 9), sharex=False)
    t_max = syn.duration * MS * 1.6
    for r in rs:
        keep = r.t * MS <= t_max
        assert r.dz_compat is not None
        ax[0].plot(r.t[keep] * MS, r.dz_compat[keep] * MM, label=f"ψ = {math.degrees(r.psi[0]):g}°")
    ax[0].plot(syn.t * MS, syn.z * MM, "k", lw=2.5, alpha=0.6, label="envelope (all ψ)")
    ax[0].axhline(chamfer.end_depth * MM, color="gray", ls=":", label="$Δz_{end}$ = e·tan α")
    ax[0].set_ylabel("compatible depth $Δz$ [mm]")
    ax[0].set_title("Fig. 10: worst cases and the synthesised insertion Δz(t)")
    ax[0].legend(fontsize=7)
    ax[0].set_xlabel("time t [ms]")
    # the synthesis and its numerical derivatives, as the paper computes them
    t_s, z_s = syn.t, syn.z
    v = np.gradient(z_s, t_s)
    a = np.gradient(v, t_s)
    ax[1].plot(t_s * MS, z_s * MM, label="Δz(t)")
    ax[1].set_ylabel("Δz [mm]")
    ax1b = ax[1].twinx()
    ax1b.plot(t_s * MS, v * MM, "C1--", label="ż(t)")
    ax1b.set_ylabel("ż [mm/s]")
    ax[1].set_xlabel("time t [ms]")
    ax[1].legend(loc="upper left")
    ax1b.legend(loc="lower right")
    ax[2].plot(t_s * MS, a, "C2")
    ax[2].set_ylabel("z̈ [m/s²]")
    ax[2].set_xlabel("time t [ms]")
    for axis in ax:
        axis.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save(fig, out, "fig10_synthesis.png")


PLAN_BEFORE_EDGE_LAW = Path(__file__).parent / "data" / "plan_before_edge_law.json"


def plan_before_edge_law() -> tuple[Profile, Chamfer]:
    """The default plan the product returned before the edge law, and the part it was for.

    Planned and verified (35.53 N, "optimal") under the paper's law up to Δz_end only, with no
    clearance (T = 9.04 ms, 1 ms samples); recorded from that version of the code.
    """
    raw = json.loads(PLAN_BEFORE_EDGE_LAW.read_text(encoding="utf-8"))
    profile = Profile(np.array(raw["t"]), np.array(raw["z"]), np.array(raw["z_velocity"]),
                      np.array(raw["z_acceleration"]))
    return profile, Chamfer(clearance=0.0, insertion_depth=float(profile.z[-1]))


def _laws_column(robot: RobotParams, profile: Profile, part: Chamfer, ax: np.ndarray,
                 title: str) -> str:
    """Depth allowed and force predicted by both laws along ``profile`` (edge-worst ψ)."""
    limits = Limits()
    edge = verify(robot, part.replace(geometry="edge"), limits, profile)
    paper = verify(robot, part.replace(geometry="paper"), limits, profile)
    psi = edge.worst_psi
    laws = (("paper", "C0", "paper (R(t) = R)"), ("edge", "C3", "edge"))
    hist = {law: force_histories(robot, part.replace(geometry=law), limits, profile,
                                 np.array([psi])) for law, _, _ in laws}
    # the histories run through the bore window
    t_stop = min(float(hist["edge"].t[-1]),
                 max(3 * edge.chamfer_time, edge.chamfer_time + 0.01)) * MS
    for law, style, name in laws:
        case = part.replace(geometry=law)
        h = hist[law]
        keep = h.t * MS <= t_stop
        d = h.deflection[0][keep]
        allowed = compat_depth_law(d[:, 0], d[:, 1], psi, case.chamfer_angle, case.radius,
                                   case.misalignment, law)
        ax[0].plot(h.t[keep] * MS, allowed * MM * 1e3, style, label=f"allowed, {name}")
        ax[1].plot(h.t[keep] * MS, h.normal[0][keep], style, label=name)
    t = np.linspace(0.0, t_stop / MS, 600)
    z = np.interp(t, profile.t, profile.z) if t[-1] > profile.duration else \
        profile.evaluate(t)[0]
    ax[0].plot(t * MS, z * MM * 1e3, "k", lw=2, alpha=0.7, label="z(t) of the plan")
    ax[0].axhline(part.end_depth * MM * 1e3, color="gray", ls=":", label="$Δz_{end}$")
    ax[0].set_ylabel("depth [µm]")
    ax[0].set_ylim(0.0, 2.5 * part.end_depth * MM * 1e3)  # the chamfer; z runs on past it
    ax[0].set_title(f"{title}\nψ = {math.degrees(psi):.1f}° (worst under the edge law)",
                    fontsize=9)
    ax[1].axhline(limits.max_contact_force, color="k", ls="--", label="bound")
    ax[1].set_ylabel("normal contact force [N]")
    for a in ax:
        a.legend(fontsize=7)
    return (f"{title}: peak {paper.peak:.2f} N under the paper's law, {edge.peak:.2f} N under "
            f"the edge law ({'passes' if edge.passed else 'fails'})")


def fig11(robot: RobotParams, out: Path) -> tuple[Path, str]:
    """Along two plans, the depth each contact law allows and the force each predicts.

    Left: the plan made under the paper's law before the edge law existed (no clearance).
    Right: today's default plan, made and verified under the edge law (default part).
    """
    fig, ax = plt.subplots(2, 2, figsize=(12, 7.5))
    before, part = plan_before_edge_law()
    notes = [_laws_column(robot, before, part, ax[:, 0],
                          "the plan made under the paper's law (c = 0)")]
    today = plan(robot, Chamfer(), Limits())
    notes.append(_laws_column(robot, today.profile, Chamfer(), ax[:, 1],
                              "today's default plan (edge law, c = 10 µm)"))
    _grid(fig)
    return _save(fig, out, "fig11_contact_laws.png"), "fig11: " + "; ".join(notes)


def facts_rows(facts: PaperFacts, chamfer: Chamfer) -> list[tuple[str, str, str]]:
    """(quantity, model value, paper's statement) rows of the facts table."""
    deg = math.degrees
    syn = facts.synthesis
    f = facts.natural_frequencies
    k = facts.principal_stiffnesses
    return [
        ("static φ at ψ = 45°", f"{deg(facts.phi_45):.1f}°", "φ ≈ 30° (Fig. 8c)"),
        ("ψ of largest static φ (paper's 22.5° grid)",
         f"{deg(facts.largest_phi_psi_grid):g}° (φ = {deg(facts.largest_phi):.1f}°; "
         f"continuous argmax {deg(facts.largest_phi_psi):.1f}°)", "near 22.5° or 157.5° (Fig. 9c)"),
        ("ψ of slowest response (smallest RMS Δr)", f"{deg(facts.slowest_psi):g}°",
         "near 0° or 180° (Fig. 9a)"),
        ("worst-case ψ (least depth under the bound force)",
         f"{deg(facts.depth_worst_psi):g}° (reaches {facts.depth_worst * 1e3:.3f} mm)",
         "near 0° or 180° (Fig. 10a)"),
        ("ψ binding the synthesis at Δz_end",
         f"{deg(syn.worst_psi):g}° (e = {chamfer.misalignment * 1e3:g} mm)", "(not stated)"),
        ("synthesis duration to Δz_end", f"{syn.duration * 1e3:.2f} ms"
         + ("" if syn.complete else " (never reaches Δz_end)"), "(Fig. 10c-d)"),
        ("lateral natural frequencies", ", ".join(f"{x:.1f}" for x in f) + " Hz",
         "(MODEL.md: ≈ 13, 27, 29 Hz)"),
        ("principal lateral stiffnesses", f"{k[0] / 1e3:.0f}, {k[1] / 1e3:.0f} N/mm "
         f"(stiff axis at {deg(facts.stiff_axis):.1f}° in {{H}})", "(MODEL.md: ≈ 275, 73 N/mm)"),
    ]


def reproduce(robot: RobotParams, chamfer: Chamfer, out: Path) -> tuple[list[Path], str]:
    """Write the figures and ``facts.md`` / ``facts.json`` into ``out``; return paths and table."""
    out.mkdir(parents=True, exist_ok=True)
    r45 = step_response(robot, DEFAULT_FORCE_BOUND, math.radians(_PAPER_PSI), chamfer=chamfer)
    study = default_study(robot, chamfer)
    facts = paper_facts(robot, chamfer, study=study)
    grid = step_responses(robot, DEFAULT_FORCE_BOUND, np.radians(PAPER_PSI_GRID_DEG),
                          chamfer=chamfer)
    worst = step_responses(robot, DEFAULT_FORCE_BOUND, np.radians([0.0, 22.5, 157.5, 180.0]),
                           chamfer=chamfer, samples=2001, duration=float(r45.t[-1]))
    paths = [fig5(r45, out), fig6(r45, out), fig7(r45, out), fig8(r45, facts, out),
             fig9(grid, out), fig10(worst, facts, chamfer, out)]
    laws, note = fig11(robot, out)
    paths.append(laws)
    rows = facts_rows(facts, chamfer)
    table = ("Figs. 5-10 and the facts use the paper's own contact law (part.geometry = "
             "\"paper\", no clearance); fig11 compares it with the exact edge law.\n\n"
             "| quantity | this model | paper |\n|---|---|---|\n" + "\n".join(
                 f"| {a} | {b} | {c} |" for a, b, c in rows) + f"\n\n{note}")
    (out / "facts.md").write_text(table + "\n", encoding="utf-8")
    (out / "facts.json").write_text(json.dumps(
        {a: {"model": b, "paper": c} for a, b, c in rows}, indent=2, ensure_ascii=False) + "\n",
        encoding="utf-8")
    paths += [out / "facts.md", out / "facts.json"]
    return paths, table
