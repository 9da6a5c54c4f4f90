"""The z axis on its own: piecewise-constant-jerk motions, S-curves, the run to the seated depth.

A :class:`Motion` is what the planner and the baselines hand to the cell before sampling: knots,
the state (z, ż, z̈) at each knot and a constant jerk between knots, so every piece is a cubic
that the quintic Hermite through (z, ż, z̈) samples at the knots reproduces exactly. The servo
planner's horizon is itself a run of servo samples: its pieces (the first ``hermite``) are the
quintic Hermite through their knots, which the cell runs as they are.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from solver.constants import MIN_SAMPLE_SPACING
from solver.errors import InfeasibleProblem
from solver.profile import Profile, first_crossing

_BISECTIONS = 100


@dataclass(frozen=True)
class Motion:
    """Piecewise-cubic z(t) (SI units).

    Attributes
    ----------
    knots : (n + 1,) s
        Strictly increasing, from 0.
    states : (n + 1, 3) m, m/s, m/s²
        (z, ż, z̈) at the knots.
    jerk : (n,) m/s³
        Constant jerk on each piece; on a Hermite piece its mean, (z̈₁ − z̈₀)/h.
    hermite : int
        The first ``hermite`` pieces are the quintic Hermite through their knots' states (a
        servo planner's samples), the others cubics of their jerk.
    """

    knots: np.ndarray
    states: np.ndarray
    jerk: np.ndarray
    hermite: int = 0

    @functools.cached_property
    def _prefix(self) -> Profile:
        """The Hermite pieces as the profile they are (their first knot at 0)."""
        k = self.hermite + 1
        return Profile(self.knots[:k], self.states[:k, 0], self.states[:k, 1],
                       self.states[:k, 2])

    @property
    def duration(self) -> float:
        """Last knot, s."""
        return float(self.knots[-1])

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(z, ż, z̈) at times t (s); after the last knot at constant speed, z̈ = 0."""
        t = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(self.knots, t, side="right") - 1, 0, self.jerk.size - 1)
        tau = t - self.knots[k]
        z0, v0, a0, j = (self.states[k, 0], self.states[k, 1], self.states[k, 2],
                         self.jerk[k])
        z = z0 + v0 * tau + a0 * tau**2 / 2 + j * tau**3 / 6
        v = v0 + a0 * tau + j * tau**2 / 2
        a = a0 + j * tau
        if self.hermite:
            inside = t <= self.knots[self.hermite]
            z[inside], v[inside], a[inside] = self._prefix.evaluate(t[inside])
        after = t > self.knots[-1]
        tail = t[after] - self.knots[-1]
        z[after] = self.states[-1, 0] + self.states[-1, 1] * tail
        v[after] = self.states[-1, 1]
        a[after] = 0.0
        return z, v, a

    def peak_speed(self) -> float:
        """Largest |ż| over the whole motion, exactly (m/s).

        ż is quadratic on a cubic piece, so besides the knots it has one candidate per piece:
        the vertex at τ = −z̈₀/j, where z̈ changes sign inside the piece. On a Hermite piece
        the candidates are the real roots of z̈, a cubic, inside it.
        """
        v0, a0, j = self.states[:-1, 1], self.states[:-1, 2], self.jerk
        h = np.diff(self.knots)
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(j != 0, -a0 / j, -1.0)
        inside = (tau > 0) & (tau < h)
        inside[:self.hermite] = False
        vertex = np.where(inside, v0 + a0 * tau + j * tau**2 / 2, 0.0)
        peak = max(np.max(np.abs(self.states[:, 1])), np.max(np.abs(vertex), initial=0.0))
        for k, c in enumerate(self._prefix.coefficients() if self.hermite else ()):
            roots = np.roots([20 * c[5], 12 * c[4], 6 * c[3], 2 * c[2]])
            for r in roots[np.isreal(roots)].real:
                if 0 < r < h[k]:
                    peak = max(peak, abs(float(np.polyval(
                        [5 * c[5], 4 * c[4], 3 * c[3], 2 * c[2], c[1]], r))))
        return float(peak)

    def dilated(self, factor: float) -> Motion:
        """The same path run ``factor`` (>= 1) times slower: z(t / factor).

        Speeds scale by 1/factor, accelerations by 1/factor², jerks by 1/factor³, so every
        z-axis limit the motion met still holds.
        """
        if not (math.isfinite(factor) and factor >= 1.0):
            raise ValueError(f"factor must be finite and >= 1, got {factor!r}")
        scale = np.array([1.0, 1.0 / factor, 1.0 / factor**2])
        return Motion(self.knots * factor, self.states * scale, self.jerk / factor**3,
                      self.hermite)

    def crossing_time(self, depth: float) -> float | None:
        """First knot-bracketed time (s) at which z reaches ``depth`` (m), None if it never
        does: bisection on the exact cubic between the knots around it (pieces of any length:
        :meth:`profile` refuses those shorter than a servo could run)."""
        return first_crossing(self.knots, self.states[:, 0], self.z_at, depth)

    def z_at(self, t: float) -> float:
        """z (m) at one time t (s): :meth:`evaluate`'s z, its arithmetic to the bit, without
        its overhead for arrays (the constant-speed search's bisections made ~670 calls of it
        per search, ~10 ms)."""
        if self.hermite and t <= self.knots[self.hermite]:
            return self._prefix.z_at(t)
        if t > self.knots[-1]:
            return float(self.states[-1, 0] + self.states[-1, 1] * np.float64(t - self.knots[-1]))
        k = min(max(int(np.searchsorted(self.knots, t, side="right")) - 1, 0),
                self.jerk.size - 1)
        tau = np.float64(t - self.knots[k])
        z0, v0, a0, j = self.states[k, 0], self.states[k, 1], self.states[k, 2], self.jerk[k]
        # tau * tau: evaluate()'s tau**2 on an array is numpy's square; on a number it is
        # pow, which differed in the last bit on 187 of 200k squares (found by review)
        return float(z0 + v0 * tau + a0 * (tau * tau) / 2 + j * tau**3 / 6)

    def profile(self) -> Profile:
        """The exact profile: samples at the knots (every piece is a cubic or a quintic
        Hermite through them)."""
        return Profile(self.knots, self.states[:, 0], self.states[:, 1], self.states[:, 2])

    def then(self, phases: list[tuple[float, float]]) -> Motion:
        """This motion followed by ``phases`` [(duration s, jerk m/s³)] (empty ones dropped)."""
        knots, states, jerk = list(self.knots), list(self.states), list(self.jerk)
        for dur, j in phases:
            if dur <= 0:
                continue
            z0, v0, a0 = states[-1]
            states.append(np.array([z0 + v0 * dur + a0 * dur**2 / 2 + j * dur**3 / 6,
                                    v0 + a0 * dur + j * dur**2 / 2, a0 + j * dur]))
            knots.append(knots[-1] + dur)
            jerk.append(j)
        return Motion(np.array(knots), np.array(states), np.array(jerk), self.hermite)


def at_rest() -> Motion:
    """The empty motion at z = 0, at rest (a starting point for :meth:`Motion.then`)."""
    return Motion(np.zeros(1), np.zeros((1, 3)), np.zeros(0))


def velocity_change(v_from: float, v_to: float, a_max: float, j_max: float
                    ) -> list[tuple[float, float]]:
    """Jerk-limited, time-optimal change of speed with z̈ = 0 at both ends (phases)."""
    dv = v_to - v_from
    if dv == 0:
        return []
    sign = 1.0 if dv > 0 else -1.0
    dv = abs(dv)
    if dv >= a_max**2 / j_max:  # trapezoidal acceleration
        t_j, t_h = a_max / j_max, dv / a_max - a_max / j_max
    else:  # triangular
        t_j, t_h = math.sqrt(dv / j_max), 0.0
    return [(t_j, sign * j_max), (t_h, 0.0), (t_j, -sign * j_max)]


def _span(phases: list[tuple[float, float]], v_from: float, v_to: float) -> float:
    """Distance (m) of a symmetric velocity change: the mean speed times its duration."""
    return 0.5 * (v_from + v_to) * sum(d for d, _ in phases)


def run_to_rest(start: Motion, depth: float, v_max: float, a_max: float, j_max: float
                ) -> Motion:
    """``start`` followed by the fastest S-curve that ends at rest at ``depth`` (m).

    From the end state (z0, v0, a0): the acceleration is first brought to zero at full jerk,
    then the speed goes up to the largest v <= v_max from which a jerk-limited stop still ends
    at ``depth``, cruises, and stops. That is the time-optimal rest-to-rest S-curve; from a
    moving start it is within the first jerk ramp of optimal.

    Raises
    ------
    InfeasibleProblem
        The axis cannot stop by ``depth`` (field ``insertion_depth``).
    """
    a0 = float(start.states[-1, 2])
    ramp = [(abs(a0) / j_max, -math.copysign(j_max, a0))] if a0 != 0 else []
    first = start.then(ramp)
    z1, v1 = float(first.states[-1, 0]), float(first.states[-1, 1])
    if not 0.0 <= v1 <= v_max * (1 + 1e-9):
        raise InfeasibleProblem(
            f"the bore run would start at {v1:.4g} m/s, outside [0, {v_max:.4g}] m/s",
            field="max_z_velocity")
    remaining = depth - z1

    def needed(v: float) -> float:
        return _span(velocity_change(v1, v, a_max, j_max), v1, v) + \
            _span(velocity_change(v, 0.0, a_max, j_max), v, 0.0)

    if needed(v1) > remaining * (1 + 1e-12):
        raise InfeasibleProblem(
            f"the z axis cannot stop by the seated depth: it is {remaining * 1e3:.4g} mm past "
            f"the chamfer's end state and needs {needed(v1) * 1e3:.4g} mm to stop",
            field="insertion_depth")
    lo, hi = v1, max(v1, v_max)
    if needed(hi) <= remaining:
        lo = hi
    for _ in range(_BISECTIONS if lo < hi else 0):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if needed(mid) <= remaining else (lo, mid)
    v = lo
    if v > v1 and math.sqrt((v - v1) / j_max) < MIN_SAMPLE_SPACING:
        # a speed-up whose jerk phases are shorter than any servo period (the NLP ends a hair
        # below v_max: 2e-9 m/s made two 0.2 µs pieces, which no profile accepts): cruise at
        # v1 instead, slower by that hair
        v = v1
    cruise = (remaining - needed(v)) / v if v > 0 else 0.0
    phases = [*velocity_change(v1, v, a_max, j_max), (cruise, 0.0),
              *velocity_change(v, 0.0, a_max, j_max)]
    out = first.then(phases)
    states = out.states.copy()
    states[-1] = (depth, 0.0, 0.0)  # remove round-off: the plan ends exactly at rest
    return Motion(out.knots, states, out.jerk, out.hermite)


def effective_jerk(max_z_jerk: float | None, a_max: float, sample_period: float) -> float:
    """The jerk bound used: the limit, or a_max per servo period when there is none (m/s³)."""
    return max_z_jerk if max_z_jerk is not None else a_max / sample_period
