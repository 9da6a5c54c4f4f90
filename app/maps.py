"""The workspace map: a grid batch's rows drawn as heat maps over the robot's base frame (PNG)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np

from schemas.batch import BatchRow, GridIn

# error codes of a hole the arm cannot reach, and of one it reaches but cannot insert at
UNREACHABLE = {"unreachable_hole", "singular_configuration"}
INFEASIBLE = {"misalignment_too_large", "self_locking_chamfer", "infeasible_problem",
              "insertion_too_slow"}


def _axis(lo: float, hi: float, n: int) -> np.ndarray:
    return np.array([(lo + hi) / 2]) if n == 1 else np.linspace(lo, hi, n)


def _edges(centres: np.ndarray, lo: float, hi: float) -> np.ndarray:
    if centres.size == 1:
        half = max((hi - lo) / 2, 0.01)
        return np.array([centres[0] - half, centres[0] + half])
    mid = (centres[:-1] + centres[1:]) / 2
    step = centres[1] - centres[0]
    return np.concatenate([[centres[0] - step / 2], mid, [centres[-1] + step / 2]])


def map_layers(rows: list[BatchRow], grid: GridIn) -> dict[str, np.ndarray]:
    """Per grid cell (y rows, x columns): chamfer T (ms), speed-up over the best constant
    speed, force margin (1 − max(peak, bore bound)/bound, %) of verified plans (NaN elsewhere),
    and the cell's kind: 0 verified plan, 1 unreachable, 2 infeasible, 3 other (an error, or
    a plan that is not verified)."""
    nx, ny = grid.x[2], grid.y[2]
    out = {name: np.full((ny, nx), np.nan) for name in ("T", "speedup", "margin")}
    kind = np.full((ny, nx), 3, dtype=int)
    for r in rows:
        j, i = divmod(r.k, nx)
        if r.error is not None:
            kind[j, i] = 1 if r.error.error in UNREACHABLE else \
                2 if r.error.error in INFEASIBLE else 3
            continue
        if r.status not in ("optimal", "constant_speed") or r.duration is None:
            continue
        kind[j, i] = 0
        out["T"][j, i] = r.duration * 1e3
        if r.speedup is not None:
            out["speedup"][j, i] = r.speedup
        peak = max(r.peak_contact_force or 0.0, r.bore_force_bound or 0.0)
        if r.force_bound:
            out["margin"][j, i] = (1 - peak / r.force_bound) * 100
    out["kind"] = kind.astype(float)
    return out


def workspace_map(rows: list[BatchRow], grid: GridIn, annulus: tuple[float, float],
                  path: Path, title: str) -> Path:
    """Draw the map of a grid batch to ``path`` (PNG): chamfer T, speed-up and force margin,
    with unreachable (grey) and infeasible (red x) cells marked and the reachable annulus
    (m, the inverse kinematics' margins included) dashed."""
    layers = map_layers(rows, grid)
    xs, ys = _axis(*grid.x), _axis(*grid.y)
    ex, ey = _edges(xs, grid.x[0], grid.x[1]), _edges(ys, grid.y[0], grid.y[1])
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4), sharey=True)
    panels = (("T", "chamfer stage T [ms]", "viridis_r"),
              ("speedup", "speed-up over the best constant speed", "magma"),
              ("margin", "force margin 1 − peak/bound [%]", "cividis"))
    kind = layers["kind"]
    gx, gy = np.meshgrid(xs, ys)
    t = np.linspace(0, 2 * math.pi, 200)
    for ax, (key, label, cmap) in zip(axes, panels, strict=True):
        data = np.ma.masked_invalid(layers[key])
        mesh = ax.pcolormesh(ex, ey, data, cmap=cmap, shading="flat")
        if data.count():
            fig.colorbar(mesh, ax=ax, shrink=0.85)
        ax.pcolormesh(ex, ey, np.ma.masked_where(kind != 1, kind), cmap="Greys", vmin=0,
                      vmax=3, shading="flat", alpha=0.35)
        ax.scatter(gx[kind == 2], gy[kind == 2], marker="x", color="tab:red", s=28,
                   label="infeasible (misalignment too large)")
        ax.scatter(gx[kind == 3], gy[kind == 3], marker="o", facecolors="none",
                   edgecolors="tab:orange", s=28, label="not verified / other error")
        for radius in annulus:
            ax.plot(radius * np.cos(t), radius * np.sin(t), "k--", lw=0.8)
        ax.plot(0, 0, "k+", ms=10)
        ax.set_title(label)
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal")
        ax.set_xlim(ex[0], ex[-1])
        ax.set_ylim(ey[0], ey[-1])
    axes[0].set_ylabel("y [m]")
    handles, labels = axes[0].get_legend_handles_labels()
    handles.append(plt.Rectangle((0, 0), 1, 1, color="grey", alpha=0.35))
    labels.append("unreachable")
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    fig.legend(handles, labels, loc="lower center", ncol=3, frameon=False,
               bbox_to_anchor=(0.5, 0.0))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
