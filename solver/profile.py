"""Insertion profiles z(t): piecewise polynomials, sampling at a servo period.

z is the insertion depth below first contact (positive down, m), t the time from first contact
(s). A profile is given by samples (t_k, z_k) and optionally the velocity and acceleration at
the same samples; between samples it is the Hermite polynomial of matching order (quintic with
z, ż, z̈; cubic with z, ż; linear with z alone, which is how a position-mode servo interpolates).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from solver.constants import (
    CROSSING_BISECTIONS,
    MAX_PROFILE_ACCELERATION,
    MAX_PROFILE_DEPTH,
    MAX_PROFILE_SPEED,
    MAX_STAGE_DURATION,
    MIN_SAMPLE_SPACING,
    PROFILE_CHECK_POINTS,
)
from solver.errors import InvalidParameter

QUINTIC = np.array([  # rows: coefficients of s^0..s^5 for z0, v0 h, a0 h², z1, v1 h, a1 h²
    [1, 0, 0, -10, 15, -6],
    [0, 1, 0, -6, 8, -3],
    [0, 0, 0.5, -1.5, 1.5, -0.5],
    [0, 0, 0, 10, -15, 6],
    [0, 0, 0, -4, 7, -3],
    [0, 0, 0, 0.5, -1, 0.5],
])
_CUBIC = np.array([  # rows: z0, v0 h, z1, v1 h -> coefficients of s^0..s^3
    [1, 0, -3, 2],
    [0, 1, -2, 1],
    [0, 0, 3, -2],
    [0, 0, -1, 1],
])
POLY_ORDER = 6  # coefficients per piece (quintic)
_POWERS = np.arange(POLY_ORDER)  # exponents of a piece's coefficients


def _vector(name: str, value: object, n: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 or (n is not None and arr.size != n):
        want = f"{n} entries" if n is not None else "a 1-D array"
        raise InvalidParameter(f"{name} must be {want}, got shape {arr.shape}", field=name)
    if not np.all(np.isfinite(arr)):
        raise InvalidParameter(f"{name} must contain finite numbers only", field=name)
    return arr


def check_time_grid(t: object, name: str = "t") -> np.ndarray:
    """A 1-D array of finite times (s) that starts at 0 and increases strictly, n >= 2."""
    grid = _vector(name, t)
    if grid.size < 2:
        raise InvalidParameter(f"{name} must have at least 2 samples", field=name)
    if grid[0] != 0.0:
        raise InvalidParameter(f"{name} must start at 0 s (first contact)", field=name)
    if np.any(np.diff(grid) <= 0):
        raise InvalidParameter(f"{name} must increase strictly", field=name)
    return grid


@dataclass(frozen=True)
class Profile:
    """Sampled insertion profile, SI units.

    Parameters
    ----------
    t : (n,) s
        Sample times; start at 0 (first contact), strictly increasing, n >= 2.
    z : (n,) m
        Depth below first contact; z[0] must be 0.
    v, a : (n,) m/s, m/s², optional
        Velocity and acceleration at the samples (a requires v).
    """

    t: np.ndarray
    z: np.ndarray
    v: np.ndarray | None = None
    a: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = check_time_grid(self.t)
        if np.min(np.diff(t)) < MIN_SAMPLE_SPACING:
            raise InvalidParameter(f"t must be spaced at least {MIN_SAMPLE_SPACING:g} s apart "
                                   "(no servo runs faster)", field="t")
        if t[-1] > MAX_STAGE_DURATION:
            raise InvalidParameter(f"t must end within {MAX_STAGE_DURATION:g} s (the chamfer "
                                   "stage takes milliseconds to seconds)", field="t")
        z = _vector("z", self.z, t.size)
        if abs(z[0]) > 1e-12:
            raise InvalidParameter("z must start at 0 m (depth below first contact)", field="z")
        v = None if self.v is None else _vector("z_velocity", self.v, t.size)
        a = None if self.a is None else _vector("z_acceleration", self.a, t.size)
        if a is not None and v is None:
            raise InvalidParameter("z_acceleration needs z_velocity", field="z_acceleration")
        for name, arr, cap, unit in (("z", z, MAX_PROFILE_DEPTH, "m"),
                                     ("z_velocity", v, MAX_PROFILE_SPEED, "m/s"),
                                     ("z_acceleration", a, MAX_PROFILE_ACCELERATION, "m/s²")):
            if arr is not None and np.max(np.abs(arr)) > cap:
                raise InvalidParameter(f"{name} must stay within ±{cap:g} {unit} (an insertion "
                                       "axis, not a unit slip)", field=name)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "v", v)
        object.__setattr__(self, "a", a)
        if v is not None:
            self._check_between_samples("z_acceleration" if a is not None else "z_velocity")

    def _check_between_samples(self, field: str) -> None:
        """The interpolant, not just the samples, within the caps (PROFILE_CHECK_POINTS per
        piece). A quintic through samples that are each within them can still leave them:
        a last sample's z̈ of 1e4 m/s² made the verified motion plunge 29.8 km between the
        last two samples (found by an attack on the service)."""
        s = np.linspace(0.0, 1.0, PROFILE_CHECK_POINTS)
        tt = (self.t[:-1, None] + np.diff(self.t)[:, None] * s[None, :]).ravel()
        values = self.evaluate(tt)
        for name, arr, cap, unit in zip(
                ("z", "ż", "z̈"), values,
                (MAX_PROFILE_DEPTH, MAX_PROFILE_SPEED, MAX_PROFILE_ACCELERATION),
                ("m", "m/s", "m/s²"), strict=True):
            worst = int(np.argmax(np.abs(arr)))
            if not abs(arr[worst]) <= cap:
                k = worst // PROFILE_CHECK_POINTS
                raise InvalidParameter(
                    f"between t[{k}] and t[{k + 1}] the interpolated profile (quintic or cubic "
                    f"Hermite through the samples) reaches {name} = {arr[worst]:.4g} {unit}, "
                    f"beyond ±{cap:g} {unit}: the samples' derivatives do not fit their "
                    "positions", field=field)

    @property
    def duration(self) -> float:
        """Last sample time, s."""
        return float(self.t[-1])

    def coefficients(self) -> np.ndarray:
        """Per-interval polynomial coefficients in local time τ = t − t_k (s).

        Returns
        -------
        (n − 1, POLY_ORDER) array, read-only
            Row k holds c_0..c_5 with z(t) = Σ c_i τ^i on [t_k, t_{k+1}].
        """
        return self._coefficients

    @functools.cached_property
    def _coefficients(self) -> np.ndarray:
        # computed once per profile: evaluate() is called point by point (a crossing's
        # bisection: 60 calls), and each rebuilt them for every piece
        h = np.diff(self.t)
        z0, z1 = self.z[:-1], self.z[1:]
        if self.v is None:
            s_coef = np.zeros((h.size, POLY_ORDER))
            s_coef[:, 0], s_coef[:, 1] = z0, z1 - z0
        elif self.a is None:
            basis = np.stack([z0, self.v[:-1] * h, z1, self.v[1:] * h], axis=1)
            s_coef = np.zeros((h.size, POLY_ORDER))
            s_coef[:, :4] = basis @ _CUBIC
        else:
            basis = np.stack([z0, self.v[:-1] * h, self.a[:-1] * h**2,
                              z1, self.v[1:] * h, self.a[1:] * h**2], axis=1)
            s_coef = basis @ QUINTIC
        out = s_coef / h[:, None] ** np.arange(POLY_ORDER)  # s = τ/h
        out.setflags(write=False)
        return out

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(z, ż, z̈) at times t (s); beyond the last sample the last piece is extended."""
        t = np.asarray(t, dtype=float)
        coef = self.coefficients()
        k = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, coef.shape[0] - 1)
        tau = t - self.t[k]
        c = coef[k]
        powers = np.arange(POLY_ORDER)
        z = np.sum(c * tau[..., None] ** powers, axis=-1)
        v = np.sum(c[..., 1:] * powers[1:] * tau[..., None] ** (powers[1:] - 1), axis=-1)
        a = np.sum(c[..., 2:] * (powers[2:] * (powers[2:] - 1)) *
                   tau[..., None] ** (powers[2:] - 2), axis=-1)
        return z, v, a

    def z_at(self, t: float) -> float:
        """z (m) at one time t (s): :meth:`evaluate`'s z, its arithmetic to the bit, without
        its overhead for arrays (77 µs a call; a verification bisects a crossing with 60 and
        the bore's entry with 50)."""
        coef = self.coefficients()
        k = min(max(int(np.searchsorted(self.t, t, side="right")) - 1, 0), coef.shape[0] - 1)
        return float(np.sum(coef[k] * np.float64(t - self.t[k]) ** _POWERS))

    def crossing_time(self, depth: float) -> float | None:
        """First time (s) at which z reaches ``depth``, or None if it never does."""
        return first_crossing(self.t, self.z, self.z_at, depth)


def first_crossing(t: np.ndarray, z: np.ndarray, z_at: Callable[[float], float], depth: float
                   ) -> float | None:
    """First time (s) at which z reaches ``depth`` (m): the first sample at or past it, then
    bisection of ``z_at`` (z between the samples) back to the one before; None if none is."""
    above = np.flatnonzero(z >= depth)
    if above.size == 0:
        return None
    k = int(above[0])
    if k == 0:
        return 0.0
    lo, hi = float(t[k - 1]), float(t[k])
    for _ in range(CROSSING_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if z_at(mid) >= depth:
            hi = mid
        else:
            lo = mid
    return hi


def servo_samples(duration: float, period: float) -> np.ndarray:
    """Servo sample times 0, dt, …, n·dt with n = ceil(duration/dt) (rounded up), s."""
    if not (math.isfinite(period) and period > 0):
        raise InvalidParameter("sample_period must be a finite number > 0 s",
                               field="sample_period")
    n = max(1, math.ceil(duration / period - 1e-9))
    return np.arange(n + 1) * period
