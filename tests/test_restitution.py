"""Contact damping as restitution (solver.certificate.restitution): a 1-DOF impact under the
contact law's own form, integrated finely, against the closed form; energy never grows."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from solver.certificate import restitution
from solver.errors import InvalidParameter

K, M, V = 1e7, 0.8, 0.01  # N/m (the default contact), kg (of the order of the hand's), m/s


def _impact(k: float, c: float, m: float, v: float, steps_per_period: int = 4000
            ) -> tuple[float, np.ndarray]:
    """Exit speed and the energy ½ m ṗ² + ½ k max(p, 0)² along one impact: RK4 of
    m p̈ = −[p > 0] max(k p + c ṗ, 0) from p = 0, ṗ = v, until p < 0 again."""
    def acc(p: float, pd: float) -> float:
        return -max(k * p + c * pd, 0.0) / m if p > 0 else 0.0

    h = 2 * math.pi * math.sqrt(m / k) / steps_per_period
    p, pd = 0.0, v
    energy = []
    for _ in range(10 * steps_per_period):
        k1p, k1v = pd, acc(p, pd)
        k2p, k2v = pd + h / 2 * k1v, acc(p + h / 2 * k1p, pd + h / 2 * k1v)
        k3p, k3v = pd + h / 2 * k2v, acc(p + h / 2 * k2p, pd + h / 2 * k2v)
        k4p, k4v = pd + h * k3v, acc(p + h * k3p, pd + h * k3v)
        p += h / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
        pd += h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        energy.append(0.5 * m * pd**2 + 0.5 * k * max(p, 0.0) ** 2)
        if p < 0:
            return abs(pd) / v, np.array(energy)
    raise AssertionError("the mass never left the contact")


@pytest.mark.parametrize("zeta", [0.0, 0.01, 0.05, 0.2, 0.5, 0.8])
def test_the_closed_form_is_the_law_integrated(zeta: float) -> None:
    c = 2 * zeta * math.sqrt(K * M)
    numeric, energy = _impact(K, c, M, V)
    assert restitution(K, c, M) == pytest.approx(numeric, abs=2e-4)
    # energy never grows (to the integrator's round-off), and is kept without damping
    assert np.all(np.diff(energy) <= 1e-12 * energy[0])
    if zeta == 0:
        assert restitution(K, c, M) == 1.0 and energy[-1] == pytest.approx(energy[0], rel=1e-9)


def test_restitution_falls_with_damping_and_does_not_depend_on_the_speed() -> None:
    es = [restitution(K, 2 * z * math.sqrt(K * M), M) for z in (0.0, 0.02, 0.1, 0.3, 0.6)]
    assert all(a > b for a, b in itertools.pairwise(es))
    # a linear law: the same e at any impact speed (checked by integration at two speeds)
    c = 2 * 0.1 * math.sqrt(K * M)
    assert _impact(K, c, M, 1e-3)[0] == pytest.approx(_impact(K, c, M, 0.1)[0], abs=1e-6)
    # small ζ: e ≈ exp(−πζ) (the textbook value for a weakly damped spring)
    c = 2 * 0.01 * math.sqrt(K * M)
    assert restitution(K, c, M) == pytest.approx(math.exp(-math.pi * 0.01), rel=2e-3)


@pytest.mark.parametrize(("k", "c", "m"), [(0.0, 1.0, 1.0), (1e7, -1.0, 1.0),
                                           (1e7, 1.0, 0.0), (1e7, 1e9, 1.0),
                                           (math.nan, 1.0, 1.0)])
def test_impossible_contacts_are_refused(k: float, c: float, m: float) -> None:
    with pytest.raises(InvalidParameter):
        restitution(k, c, m)
