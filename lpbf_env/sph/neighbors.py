"""Cell-list neighbour search producing CSR neighbour lists.

The lists are rebuilt only when particles are added (powder deposition); in
the thermal fidelity particles do not move, so the pair coefficients of the
conduction operator are computed once per build (see :mod:`.thermal`). Moving
particles use the same search through :mod:`.cells` (Verlet lists with a skin).
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _cell_sort(x, z, cell, xmin, zmin):
    n = x.shape[0]
    nx = 0
    nz = 0
    for i in range(n):
        cx = int((x[i] - xmin) / cell)
        cz = int((z[i] - zmin) / cell)
        if cx + 1 > nx:
            nx = cx + 1
        if cz + 1 > nz:
            nz = cz + 1
    cid = np.empty(n, dtype=np.int64)
    for i in range(n):
        cid[i] = int((x[i] - xmin) / cell) * nz + int((z[i] - zmin) / cell)
    order = np.argsort(cid, kind="mergesort")
    start = np.full(nx * nz + 1, 0, dtype=np.int64)
    for i in range(n):
        start[cid[i] + 1] += 1
    for c in range(nx * nz):
        start[c + 1] += start[c]
    return order, start, nx, nz


@nb.njit(cache=True, inline="always")
def _search_row(i, x, z, r2, cell, xmin, zmin, order, start, nx, nz, out, p, write):
    """The binned particles within sqrt(r2) (m) of particle ``i``, self excluded, in
    cell order: written to ``out[p:]`` when ``write``; returns p + their count."""
    cx = int((x[i] - xmin) / cell)
    cz = int((z[i] - zmin) / cell)
    for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
        for az in range(max(cz - 1, 0), min(cz + 2, nz)):
            b = ax * nz + az
            for k in range(start[b], start[b + 1]):
                j = order[k]
                if j != i:
                    dx = x[i] - x[j]
                    dz = z[i] - z[j]
                    if dx * dx + dz * dz < r2:
                        if write:
                            out[p] = j
                        p += 1
    return p


@nb.njit(cache=True, parallel=True)
def _count(x, z, radius, cell, xmin, zmin, order, start, nx, nz):
    n = x.shape[0]
    counts = np.zeros(n, dtype=np.int64)
    none = np.zeros(0, dtype=np.int64)
    for i in nb.prange(n):
        counts[i] = _search_row(i, x, z, radius * radius, cell, xmin, zmin, order, start,
                                nx, nz, none, 0, False)
    return counts


@nb.njit(cache=True, parallel=True)
def _fill(x, z, radius, cell, xmin, zmin, order, start, nx, nz, indptr, indices):
    for i in nb.prange(x.shape[0]):
        p = _search_row(i, x, z, radius * radius, cell, xmin, zmin, order, start, nx, nz,
                        indices, indptr[i], True)
        # sorted columns keep the gather in the conduction kernel monotone in memory
        indices[indptr[i]:p].sort()


@nb.njit(cache=True)
def csr_from_positions(x, z, radius):
    """Numba entry of :func:`build_csr` (callable from other kernels; needs n >= 1)."""
    cell = radius
    xmin = x.min() - 1e-3 * cell
    zmin = z.min() - 1e-3 * cell
    order, start, nx, nz = _cell_sort(x, z, cell, xmin, zmin)
    counts = _count(x, z, radius, cell, xmin, zmin, order, start, nx, nz)
    indptr = np.zeros(x.shape[0] + 1, dtype=np.int64)
    indptr[1:] = np.cumsum(counts)
    indices = np.empty(indptr[-1], dtype=np.int64)
    _fill(x, z, radius, cell, xmin, zmin, order, start, nx, nz, indptr, indices)
    return indptr, indices


@nb.njit(cache=True, parallel=True)
def update_rows(x, z, radius, indptr, indices, payload, perm, dirty, moved):
    """CSR lists after particles were permuted and some of them moved, searching only
    the rows that can have changed.

    ``perm`` maps new labels to old (the particles now at ``x``, ``z`` were
    ``perm[i]`` in ``indptr``/``indices``); ``dirty`` (bool, new labels) marks the rows
    to search again among all particles; the other rows keep their entries,
    relabelled and sorted, each with its float ``payload`` entry (dirty rows get 0).
    That is exact as long as no particle outside ``dirty`` has a ``moved`` particle
    within ``radius`` (m), before or after the motion: the caller's dirty set is
    everything within reach of what moved. Returns (indptr, indices, payload, ok);
    ``ok`` is False when a moved particle's new row holds a clean particle, i.e.
    the premise failed and the lists must be built from scratch.
    """
    n = x.shape[0]
    inv = np.empty(n, dtype=np.int64)
    # the labels the permutation changes lie in [lo, hi] (a melt pool's particles change
    # columns or pass each other: a short range); a clean row's other entries keep theirs
    lo = n
    hi = -1
    for i in range(n):
        inv[perm[i]] = i
        if perm[i] != i:
            lo = min(lo, i)
            hi = max(hi, i)
    # cells over the dirty rows' bounding box plus the radius; only particles inside
    # can be their neighbours
    xmin = np.inf
    xmax = -np.inf
    zmin = np.inf
    zmax = -np.inf
    nd = 0
    for i in range(n):
        if dirty[i]:
            nd += 1
            xmin = min(xmin, x[i])
            xmax = max(xmax, x[i])
            zmin = min(zmin, z[i])
            zmax = max(zmax, z[i])
    cell = radius
    xmin -= radius * 1.001
    zmin -= radius * 1.001
    xmax += radius
    zmax += radius
    inside = (x >= xmin) & (x <= xmax) & (z >= zmin) & (z <= zmax)
    cand = np.flatnonzero(inside) if nd > 0 else np.zeros(0, dtype=np.int64)
    nc = cand.shape[0]
    order, start, nx, nz = _cell_sort(x[cand], z[cand], cell, xmin, zmin)
    for k in range(nc):  # cell order -> particle label
        order[k] = cand[order[k]]
    counts = np.empty(n, dtype=np.int64)
    r2 = radius * radius
    none = np.zeros(0, dtype=np.int64)
    for i in nb.prange(n):
        if dirty[i]:
            counts[i] = _search_row(i, x, z, r2, cell, xmin, zmin, order, start, nx, nz, none,
                                    0, False)
        else:
            counts[i] = indptr[perm[i] + 1] - indptr[perm[i]]
    new_ptr = np.zeros(n + 1, dtype=np.int64)
    new_ptr[1:] = np.cumsum(counts)
    new_idx = np.empty(new_ptr[-1], dtype=np.int64)
    new_pay = np.zeros(new_ptr[-1], dtype=np.float64)
    bad = np.zeros(n, dtype=np.bool_)
    # the rows that can change: the dirty ones, the relabelled block [lo, hi] and the rows
    # holding a label of the block (its neighbours: the graph is symmetric). The rows
    # before and after are the old ones, at the same labels, shifted in the arrays:
    # copied whole instead of entry by entry
    a0 = n
    a1 = -1
    for i in range(n):
        if dirty[i]:
            a0 = min(a0, i)
            a1 = max(a1, i)
    if hi >= lo:
        a0 = min(a0, lo)
        a1 = max(a1, hi)
        for q in range(indptr[lo], indptr[hi + 1]):
            a0 = min(a0, indices[q])
            a1 = max(a1, indices[q])
    if a1 < a0:  # nothing moved or changed: the old lists
        a0 = n
        a1 = n - 1
    head = indptr[a0]  # the rows before a0 are unchanged and unshifted
    new_idx[:head] = indices[:head]
    new_pay[:head] = payload[:head]
    tail_old = indptr[a1 + 1]
    tail_new = new_ptr[a1 + 1]
    m = indptr[n] - tail_old
    new_idx[tail_new:tail_new + m] = indices[tail_old:tail_old + m]
    new_pay[tail_new:tail_new + m] = payload[tail_old:tail_old + m]
    for i in nb.prange(a0, a1 + 1):
        p0 = new_ptr[i]
        p1 = new_ptr[i + 1]
        if not dirty[i]:
            q = indptr[perm[i]]
            relabelled = False
            for p in range(p0, p1):
                j = indices[q]
                if lo <= j <= hi:
                    j = inv[j]
                    relabelled = True
                new_idx[p] = j
                new_pay[p] = payload[q]
                q += 1
            if not relabelled:  # still sorted
                continue
            # insertion sort carrying the payload: rows are short, mostly in order
            for a in range(p0 + 1, p1):
                ka = new_idx[a]
                va = new_pay[a]
                b = a - 1
                while b >= p0 and new_idx[b] > ka:
                    new_idx[b + 1] = new_idx[b]
                    new_pay[b + 1] = new_pay[b]
                    b -= 1
                new_idx[b + 1] = ka
                new_pay[b + 1] = va
            continue
        _search_row(i, x, z, r2, cell, xmin, zmin, order, start, nx, nz, new_idx, p0, True)
        new_idx[p0:p1].sort()
        if moved[i]:
            for p in range(p0, p1):
                if not dirty[new_idx[p]]:
                    bad[i] = True
    return new_ptr, new_idx, new_pay, not np.any(bad)


def build_csr(x: np.ndarray, z: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Neighbours of every particle within ``radius`` (m), self excluded.

    Returns ``(indptr, indices)`` in CSR form (int64): the neighbours of ``i``
    are ``indices[indptr[i]:indptr[i + 1]]``, sorted. The graph is symmetric.
    Works for any positions (lattice or moving particles).
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    z = np.ascontiguousarray(z, dtype=np.float64)
    if x.size == 0:
        return np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return csr_from_positions(x, z, float(radius))
