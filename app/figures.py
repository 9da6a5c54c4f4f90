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
from solver.params import Chamfer, RobotParams
from solver.response import LateralResponse, step_response, step_responses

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
    rows = facts_rows(facts, chamfer)
    table = "| quantity | this model | paper |\n|---|---|---|\n" + "\n".join(
        f"| {a} | {b} | {c} |" for a, b, c in rows)
    (out / "facts.md").write_text(table + "\n", encoding="utf-8")
    (out / "facts.json").write_text(json.dumps(
        {a: {"model": b, "paper": c} for a, b, c in rows}, indent=2, ensure_ascii=False) + "\n",
        encoding="utf-8")
    paths += [out / "facts.md", out / "facts.json"]
    return paths, table
