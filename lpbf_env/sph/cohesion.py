"""Surface tension as a pairwise force between particles (cohesion and adhesion).

The continuum surface force (CSF, :mod:`.surface`) needs a free surface that
the kernel resolves on both sides of the liquid. On a powder bed it does not:
a molten grain touches the part or its neighbours over a kernel width, the
wall pressure there pushes the drop off, and the colour-function force, which
sees the solid as part of the same metal, has nothing at the contact to hold
it (measured at dx = 7 um: a molten 40 um grain on a flat wall lifts off at
0.19 m/s after 30 us; on the bed, molten fragments are thrown out of the
domain within the first layer; tests/test_thermofluid.py).

Here the normal part of surface tension is a pairwise central force
(Tartakovsky and Meakin 2005, Phys. Rev. E 72:026301; Tartakovsky and
Panchenko 2016, J. Comput. Phys. 305:1119), acting between a fluid particle i
and every neighbour j, fluid (cohesion) or wall (adhesion):

    a_i = (1 / m_i) sum_j s phi(r_ij / 2h) (r_i - r_j) / r_ij,
    phi(q) = cos(3 pi q / 2) for q < 1, 0 beyond

(computed in the pair loop of :func:`.fluid.rates_range`), repulsive for
r < 2h / 3 and attractive beyond. Pairs of fluid particles exert equal and
opposite forces, so a free drop keeps its momentum exactly; with adhesion equal
to cohesion the liquid wets its own solid (contact angle 0, liquid metal on the
same alloy) and is held by it. The strength s (N/m) is sigma / K with K the
surface tension one unit of s produces on a flat lattice surface, from the
virial of the pairs (:func:`tension_per_strength`; 2.71 at h = 1.3 dx). The
force uses sigma at the liquidus; the temperature dependence of sigma enters
through the Marangoni term of :mod:`.fluid` (the tangential CSF term), so it
is not counted twice.

Energy: the force is conservative (a pair potential); its work on the fluid is
booked with the other surface forces (``E_SURFACE_WORK`` of :mod:`.flow`), so
the ledger kinetic + potential + compression + heat - surface work - wall work
still closes.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np


@lru_cache(maxsize=64)  # pure, and a lattice sum of a few thousand pairs
def tension_per_strength(h_over_dx: float) -> float:
    """K = sigma / s (-) of the pair force on a flat lattice surface (spacing dx, kernel
    support 2h): the virial (Kirkwood-Buff) of the pairs across and along the surface,

        sigma = -(1 / dx) sum_{i in a column} sum_j 1/2 s phi(r_ij / 2h) (x_ij^2 - z_ij^2) / r_ij,

    which vanishes in the bulk (isotropy) and is set by the bonds the surface cuts.
    It counts the pair force alone: the SPH pressure near the surface adds its own
    anisotropy, so the tension a drop shows may differ from sigma. Not yet checked
    by a dynamic measurement: a Laplace fit p = p_bulk + sigma / R on free drops of
    35-75 um (dx = 7 um) was dominated by the uniform compression the pair force
    causes and by the pressure noise (at s = 0.3 N/m: p_bulk = 2.5e5 Pa, fitted sigma
    -0.24 N/m against the 0.81 N/m expected), so it could not confirm K."""
    rc = 2.0 * h_over_dx
    reach = int(math.ceil(rc)) + 1
    rows = 4 * reach
    xj = np.arange(-reach, reach + 1, dtype=float)
    total = 0.0
    for zi in range(rows):
        for zj in range(rows + reach):
            dz = float(zj - zi)
            r = np.hypot(xj, dz)
            use = (r > 0) & (r < rc)
            total += 0.5 * float(np.sum(np.cos(1.5 * math.pi * r[use] / rc)
                                        * (xj[use] ** 2 - dz ** 2) / r[use]))
    return -total


def pair_strength(sigma: float, h_over_dx: float) -> float:
    """Pair strength s (N/m) that gives surface tension ``sigma`` (N/m) by
    :func:`tension_per_strength`."""
    return sigma / tension_per_strength(h_over_dx)
