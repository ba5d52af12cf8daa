"""Melt pool measures and the surface temperature that schedules the LPV model.

Two measures of the fully molten region (fraction of fluid 1, H >= H_l):

* bounding box (:func:`melt_pool_sample`, the paper's definition): a particle
  stands for a dx-by-dx cell, so the box spans the cells, not only the centres:
  depth = (iz_max - iz_min + 1) dx and length = (ix_max - ix_min + 1) dx, 0 when
  nothing is fully molten. It moves in whole steps of dx.
* liquidus crossing (:func:`melt_pool_liquidus`): the same region, its bottom and
  side edges placed where the temperature, linear between a molten particle and
  its non-molten lattice neighbour, crosses the liquidus, its top edge the mean
  top face of the region's columns; continuous in time.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .thermal import FIXED, MAT_HL, POWDER, temperature


@nb.njit(cache=True)
def melt_pool_sample(H, mat, ix, iz, kind):
    """(depth cells, length cells, peak temperature K); T is monotone in H, so the
    peak temperature is T(max H)."""
    h_liquid = mat[MAT_HL]
    ixmin = 1 << 30
    ixmax = -(1 << 30)
    izmin = 1 << 30
    izmax = -(1 << 30)
    hmax = -1e300
    for i in range(H.shape[0]):
        if kind[i] == FIXED:
            continue
        hi = H[i]
        if hi > hmax:
            hmax = hi
        if hi >= h_liquid:
            if ix[i] < ixmin:
                ixmin = ix[i]
            if ix[i] > ixmax:
                ixmax = ix[i]
            if iz[i] < izmin:
                izmin = iz[i]
            if iz[i] > izmax:
                izmax = iz[i]
    tpeak = temperature(hmax, mat)
    if ixmax < ixmin:
        return 0, 0, tpeak
    return izmax - izmin + 1, ixmax - ixmin + 1, tpeak


@nb.njit(cache=True)
def part_surface(col_ptr, kind):
    """Index of the top-most particle of each column that is not loose powder (the
    surface of the part under the powder), -1 where a column has none."""
    ncol = col_ptr.shape[0] - 1
    out = np.full(ncol, -1, dtype=np.int64)
    for c in range(ncol):
        for p in range(col_ptr[c + 1] - 1, col_ptr[c] - 1, -1):
            if kind[p] != POWDER and kind[p] != FIXED:
                out[c] = p
                break
    return out


def surface_temperature(T: np.ndarray, col_ptr: np.ndarray, kind: np.ndarray,
                        columns: np.ndarray) -> float:
    """Mean temperature (K) of the part's top surface over the given columns.

    Exactly: for every lattice column in ``columns`` (bool per column), the
    top-most particle that is not loose powder (substrate or molten-and-resolidified
    metal); the mean of their temperatures.
    """
    idx = part_surface(col_ptr, kind)[columns]
    idx = idx[idx >= 0]
    if idx.size == 0:
        return float("nan")
    return float(T[idx].mean())


@nb.njit(cache=True)
def _crossing(t_out, t_in, t_thr):
    """Fraction (0..1) of the way from an outside particle (T < t_thr) to an inside one
    where the temperature, linear between the two centres, crosses ``t_thr``; 0.5 (the
    cell edge) when the outside neighbour is absent (NaN)."""
    if not (t_out == t_out):
        return 0.5
    return (t_thr - t_out) / (t_in - t_out)


@nb.njit(cache=True)
def melt_pool_liquidus(H, mat, h_thr, ix, iz, kind, z, z_origin, dx):
    """(depth cells, length cells) of the region with H >= ``h_thr``, sub-particle.

    The same region as :func:`melt_pool_sample` (``h_thr`` = the liquidus enthalpy,
    ``mat[MAT_HL]``), but its lower and side edges are where the temperature, linear between
    an inside particle and its outside lattice neighbour, crosses T(h_thr). The top
    edge is the free surface over the pool: the mean, over the columns the region
    reaches, of each column's highest inside top face (a particle at height z stands
    for the slab z +- dx/2; ``z`` (m) the particles' heights, ``z_origin`` (m) the
    height at which cell row 0 starts, ``dx`` (m) the cell size). Depth and length
    are thus continuous in time instead of moving in whole steps of dx. Floats in
    units of dx; (0, 0) when nothing is inside. A cell holding several particles
    (moving particles) takes the hottest one's temperature, and is inside when any
    of its free particles is.

    Why the mean and not the highest face: on the lattice every column top is a row
    face, and the highest of the pool's 10-20 columns follows the roughness of the
    part's top, whose statistics depend on the fraction of a row the recoat plane
    leaves above the part. That fraction alternates from layer to layer when the
    layer thickness is not a whole number of rows, and with the highest face the
    depth alternated with it in every seed (at dx = 10 um, 125 W, seeds 0-9: the top
    edge's pattern was 1.59 um RMS of the depth's 1.66 um, the molten area's 0.9 %;
    docs/plant.md). The mean face over the pool is the surface the rows stand for.
    """
    ixmin = 1 << 30
    ixmax = -(1 << 30)
    izmin = 1 << 30
    izmax = -(1 << 30)
    for i in range(H.shape[0]):
        if kind[i] != FIXED and H[i] >= h_thr:
            ixmin = min(ixmin, ix[i])
            ixmax = max(ixmax, ix[i])
            izmin = min(izmin, iz[i])
            izmax = max(izmax, iz[i])
    if ixmax < ixmin:
        return 0.0, 0.0
    # temperatures on the lattice window around the region, with a one-cell margin
    x0 = ixmin - 1
    z0 = izmin - 1
    nx = ixmax - ixmin + 3
    nz = izmax - izmin + 3
    tg = np.full((nx, nz), np.nan)
    inside = np.zeros((nx, nz), dtype=np.bool_)
    # each column's highest inside top face (in cells, window coordinates: cell b
    # spans b - 1/2 .. b + 1/2; a particle stands for a slab dx thick about its z)
    col_top = np.full(nx, -1e300)
    for i in range(H.shape[0]):
        a = ix[i] - x0
        b = iz[i] - z0
        if 0 <= a < nx and 0 <= b < nz:
            ti = temperature(H[i], mat)
            if not (tg[a, b] >= ti):  # NaN (empty cell) or cooler: the hottest decides
                tg[a, b] = ti
            if kind[i] != FIXED and H[i] >= h_thr:
                inside[a, b] = True
                face = (z[i] - z_origin) / dx - z0
                if face > col_top[a]:
                    col_top[a] = face
    t_thr = temperature(h_thr, mat)
    zlow = 1e300
    xlo = 1e300
    xhi = -1e300
    for a in range(1, nx - 1):
        for b in range(1, nz - 1):
            if not inside[a, b]:
                continue
            t_in = tg[a, b]
            if not inside[a, b - 1]:
                zlow = min(zlow, b - 1.0 + _crossing(tg[a, b - 1], t_in, t_thr))
            if not inside[a - 1, b]:
                xlo = min(xlo, a - 1.0 + _crossing(tg[a - 1, b], t_in, t_thr))
            if not inside[a + 1, b]:
                xhi = max(xhi, a + 1.0 - _crossing(tg[a + 1, b], t_in, t_thr))
    # the top edge: the mean over the region's columns of their highest inside face
    top = 0.0
    n_top = 0
    for a in range(1, nx - 1):
        if col_top[a] > -1e299:
            top += col_top[a]
            n_top += 1
    top /= n_top
    return top - zlow, xhi - xlo
