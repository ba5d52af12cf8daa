"""Surface tension as a mean-field (van der Waals) cohesion with a background pressure.

Every pair of metal particles (fluid-fluid cohesion and fluid-wall adhesion)
attracts through the energy

    E = -a sum_i sum_{j != i} m_i m_j W_H(r_ij),

W_H the Wendland C2 kernel of :mod:`.kernels` with its own length H (support 2H),
so the fluid particle i is accelerated by

    a_i = 2 a sum_j m_j grad_i W_H(r_ij)   (the sum: :func:`cohesion_range`)

(grad_i W points from i towards j). The pairs are equal and opposite, so a free
drop keeps its momentum, and the force derives from a potential, so its work is
an exchange with E (booked as surface work by :mod:`.flow`). In a uniform liquid
of density rho this attraction is the mean-field pressure -a rho^2; the equation
of state carries the constant background pressure p_b = a rho0^2
(:func:`.fluid.pressure_of`), so that the liquid at rest density is not
compressed (a pair force without such a term compresses it). Where the liquid
ends, the background pressure, spread by the kernel h, and the attraction, spread
by H, no longer cancel: for H > h their difference is a tension, that of the
continuum theory of a flat interface,

    sigma = 2 a rho0^2 int_0^inf r^2 W_H(r) dr = 2 a rho0^2 H / (3 pi)

(the integral of the 2D Wendland C2 kernel, 4/21 x 7 H / (4 pi)). With H = h the two
cancel pair by pair and nothing moves; H = 2 dx (the default,
``FluidParams.cohesion_range``) relaxes a square to a disc with the Laplace
pressure (docs/thermofluid.md). Walls attract like liquid of the same mass
(adhesion equal to cohesion: liquid metal wetting its own alloy, contact angle 0).

The mechanical pressure of the liquid, the one the Laplace law is about, is the
equation of state's minus the mean-field part, p - a rho^2 (:func:`mechanical_pressure`).
Only the normal part of surface tension comes from this force; sigma(T) enters
through the Marangoni (tangential CSF) term of :mod:`.fluid`.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .kernels import SUPPORT

DEFAULT_RANGE = 2.0
"""H / dx of the cohesion kernel: H = 2 dx (support 4 dx) relaxes the Laplace square
(docs/thermofluid.md; H = h cancels the background pressure pair by pair)."""


@nb.njit(cache=True)
def cohesion_range(lo, hi, select, x, z, mass, indptr, indices, length, cx, cz):
    """sum_j m_j grad_i W_H(r_ij) (kg/m^4 per metre out of plane) of the particles ``lo``
    to ``hi`` - 1 with ``select`` set, into ``cx``, ``cz``: the attraction's sum before its
    strength 2a (:func:`.fluid.rates_range` applies that). Over the Verlet rows (every
    metal neighbour within 2H = 2 ``length``, walls included). With the Wendland C2
    kernel, grad_i W_H = -35 / (4 pi H^4) (1 - r / 2H)^3 r_ij, so each pair costs one
    square root and no division; a gather (each particle writes its own entries)."""
    cut2 = (SUPPORT * length) ** 2
    inv2 = 0.5 / length
    coef = 35.0 / (4.0 * math.pi * length ** 4)  # grad_i W_H = -coef a^3 r_ij, a = 1 - r/2H
    for i in range(lo, hi):
        if select[i] == 0:
            continue
        xi = x[i]
        zi = z[i]
        sx = 0.0
        sz = 0.0
        for m in range(indptr[i], indptr[i + 1]):
            j = nb.uint64(indices[m])  # unsigned: no wraparound test
            ex = xi - x[j]
            ez = zi - z[j]
            r2 = ex * ex + ez * ez
            if 0.0 < r2 < cut2:
                a = 1.0 - math.sqrt(r2) * inv2
                f = mass[j] * a * a * a
                sx += f * ex
                sz += f * ez
        cx[i] = -coef * sx
        cz[i] = -coef * sz


def strength(sigma: float, rho0: float, length: float) -> float:
    """a (m^5 / (kg s^2)) that gives the surface tension ``sigma`` (N/m) with a cohesion
    kernel of length ``length`` = H (m) in a liquid of rest density ``rho0`` (kg/m^3):
    a = 3 pi sigma / (2 rho0^2 H)."""
    if length <= 0 or rho0 <= 0:
        raise ValueError("the cohesion length and the density must be positive")
    return 3.0 * math.pi * sigma / (2.0 * rho0 * rho0 * length)


def background_pressure(sigma: float, length: float) -> float:
    """p_b = a rho0^2 = 3 pi sigma / (2 H) (Pa), the bulk pressure of the attraction that
    the equation of state carries."""
    return 3.0 * math.pi * sigma / (2.0 * length)


def mechanical_pressure(p: np.ndarray, rho: np.ndarray, a: float) -> np.ndarray:
    """p - a rho^2 (Pa): the equation of state's pressure ``p`` (Pa) less the mean-field
    attraction of a uniform liquid of density ``rho`` (kg/m^3)."""
    return np.asarray(p) - a * np.asarray(rho) ** 2


def cohesion_energy(x: np.ndarray, z: np.ndarray, mass: np.ndarray, moving: np.ndarray,
                    a: float, length: float, gradient_norm: float = 1.0) -> float:
    """Potential energy (J/m) of the attraction, -2 a' sum_pairs m_i m_j W_H(r_ij) over the
    pairs with at least one ``moving`` (fluid) particle (the pairs of two walls are
    constant), a' = ``gradient_norm`` x a the strength the force uses (the flow
    divides it by the lattice gradient constant, :func:`.lattice.lattice_gradient_constant`).
    Positions in m, masses in kg/m, ``length`` = H in m."""
    from scipy.spatial import cKDTree

    from .kernels import SUPPORT, wendland_w

    pts = np.column_stack([x, z])
    pairs = cKDTree(pts).query_pairs(SUPPORT * length, output_type="ndarray")
    if pairs.size == 0:
        return 0.0
    i, j = pairs[:, 0], pairs[:, 1]
    keep = moving[i] | moving[j]
    i, j = i[keep], j[keep]
    r = np.hypot(x[i] - x[j], z[i] - z[j])
    w = np.array([wendland_w(float(v), length) for v in r])
    return float(-2.0 * gradient_norm * a * np.sum(mass[i] * mass[j] * w))
