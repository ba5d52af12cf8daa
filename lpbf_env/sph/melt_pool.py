"""Melt pool measures and the surface temperature that schedules the LPV model.

Depth and length are those of the bounding box of the particles whose fraction
of fluid is 1 (the paper's definition). A particle stands for a dx-by-dx cell,
so the box spans the cells, not only the centres:
depth = (iz_max - iz_min + 1) dx and length = (ix_max - ix_min + 1) dx, 0 when
nothing is fully molten.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .thermal import FIXED, POWDER, temperature


@nb.njit(cache=True)
def melt_pool_sample(H, mat, ix, iz, kind):
    """(depth cells, length cells, peak temperature K); T is monotone in H, so the
    peak temperature is T(max H)."""
    h_liquid = mat[8]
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
