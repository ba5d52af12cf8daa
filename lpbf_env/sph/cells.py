"""Neighbour search that follows moving particles: Verlet lists with a skin.

The lattice plant builds its CSR neighbour lists once per powder layer
(:mod:`.neighbors`). Moving particles reuse the same cell-list search with a
larger radius, 2h + skin, and keep the list until some particle has moved by
more than skin / 2 since the build - more precisely, until the two largest
displacements sum to more than the skin: a pair's distance has then shrunk by at
most that sum, so no pair can have come from outside 2h + skin to inside 2h, and
every kernel that tests r < 2h on the fly still sees all of its neighbours. (In a
melt pool few particles move fast and the walls not at all, so the sum of the two
largest is often well below twice the largest.) Kernels over a Verlet list therefore
always recompute distances and skip pairs with r >= 2h (the flow does it once per
evaluation, in the pass that records its pair cache: :func:`.surface.colour_range`).

The rebuild runs inside Numba (:func:`.neighbors.csr_from_positions`), so a
flow integrator can rebuild without returning to Python. The build is a
deterministic gather (sorted cell order, per-particle fill), so the same
positions give the same lists whatever the number of threads.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .kernels import SUPPORT
from .neighbors import csr_from_positions

DEFAULT_SKIN = 0.3
"""Skin in units of h. Larger skins rebuild less often but hold more pairs
(the list grows as ((2 + s) / 2)^2: 0.3 h adds about 32 % of pairs)."""


@nb.njit(cache=True)
def two_largest_displacements(x, z, x_ref, z_ref):
    """Sum of the two largest distances (m) of particles from their positions at the
    last build: the most by which any pair can have come closer."""
    d1 = 0.0
    d2 = 0.0
    for i in range(x.shape[0]):
        dx = x[i] - x_ref[i]
        dz = z[i] - z_ref[i]
        r2 = dx * dx + dz * dz
        if r2 > d2:
            if r2 > d1:
                d2 = d1
                d1 = r2
            else:
                d2 = r2
    return math.sqrt(d1) + math.sqrt(d2)


@nb.njit(cache=True)
def rebuild_if_needed(x, z, x_ref, z_ref, reach, skin, indptr, indices, force):
    """Return (indptr, indices, rebuilt) for the current positions: lists of radius
    ``reach`` + ``skin`` (m), ``reach`` the longest interaction (2h of the kernel).

    The lists are rebuilt when ``force`` or when the two largest displacements
    since the reference positions ``x_ref``, ``z_ref`` sum to more than ``skin``
    (m); the reference positions are then reset to the current ones (in place).
    The rows are sorted, so the kernels see the pairs within 2h in the same order
    whenever the list was built: results do not depend on the rebuild schedule.
    """
    if not force and two_largest_displacements(x, z, x_ref, z_ref) <= skin:
        return indptr, indices, False
    new_ptr, new_idx = csr_from_positions(x, z, reach + skin)
    x_ref[:] = x
    z_ref[:] = z
    return new_ptr, new_idx, True


class VerletList:
    """Verlet neighbour lists of a set of moving particles (radius 2h + skin, m).

    ``indptr`` / ``indices`` are CSR (self excluded, sorted); ``n_builds``
    counts rebuilds.
    """

    def __init__(self, x: np.ndarray, z: np.ndarray, h: float, skin: float | None = None):
        self.h = float(h)
        self.skin = float(DEFAULT_SKIN * h if skin is None else skin)
        self.x_ref = np.array(x, dtype=np.float64)
        self.z_ref = np.array(z, dtype=np.float64)
        self.indptr = np.zeros(self.x_ref.size + 1, dtype=np.int64)
        self.indices = np.zeros(0, dtype=np.int64)
        self.n_builds = 0
        self.update(x, z, force=True)

    def update(self, x: np.ndarray, z: np.ndarray, force: bool = False) -> bool:
        """Rebuild if needed for positions ``x``, ``z`` (m); True if rebuilt."""
        self.indptr, self.indices, rebuilt = rebuild_if_needed(
            x, z, self.x_ref, self.z_ref, SUPPORT * self.h, self.skin, self.indptr,
            self.indices, force)
        self.n_builds += int(rebuilt)
        return bool(rebuilt)
