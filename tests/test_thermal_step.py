"""The thermal step's fused pass: conduction and the next step's properties in one pass over
the particles give what the two separate passes give, bit for bit."""

from __future__ import annotations

import numpy as np

from lpbf_env.config import MaterialConfig
from lpbf_env.sph.neighbors import build_csr
from lpbf_env.sph.thermal import (
    FIXED,
    POWDER,
    SOLID,
    conduction_and_properties,
    conduction_update,
    enthalpy,
    material_array,
    pair_coefficients,
    update_properties,
)


def _scene(seed: int = 0):
    """A jittered block of particles: fixed base, solid, and powder around the solidus
    (some of it melts in the step, so kinds change)."""
    rng = np.random.default_rng(seed)
    dx, h = 1e-5, 1.3e-5
    ix, iz = np.meshgrid(np.arange(30), np.arange(12), indexing="ij")
    x = (ix.ravel() + 0.5 + rng.uniform(-0.1, 0.1, ix.size)) * dx
    z = (iz.ravel() + 0.5 + rng.uniform(-0.1, 0.1, ix.size)) * dx
    kind = np.where(iz.ravel() < 2, FIXED, np.where(iz.ravel() < 7, SOLID, POWDER)).astype(np.int8)
    mat = material_array(MaterialConfig(), 293.0)
    T = np.where(kind == POWDER, rng.uniform(1500.0, 1800.0, x.size),
                 rng.uniform(293.0, 2500.0, x.size))
    H = np.array([enthalpy(t, mat) for t in T])
    indptr, indices = build_csr(x, z, 2 * h)
    G = pair_coefficients(x, z, np.full(x.size, dx * dx), indptr, indices, h)
    mass = np.full(x.size, 7900.0 * dx * dx)
    grain = np.where(kind == POWDER, np.arange(x.size) // 3, -1).astype(np.int32)
    return indptr, indices, G, mass, kind, grain, mat, H


def test_fused_pass_equals_the_two_passes():
    indptr, indices, G, mass, kind, grain, mat, H = _scene()
    n = H.size
    T, k = np.zeros(n), np.zeros(n)
    update_properties(H, kind, mat, T, k)
    dt = 2e-6
    # two passes: conduction, then the properties of the new H
    H2, kind2, T2, k2 = H.copy(), kind.copy(), T.copy(), k.copy()
    conduction_update(indptr, indices, G, T2, k2, mass, kind2, grain, mat, dt, H2)
    update_properties(H2, kind2, mat, T2, k2)
    # one pass into the next step's arrays
    H1, Tn, kn, kindn = H.copy(), np.zeros(n), np.zeros(n), kind.copy()
    conduction_and_properties(indptr, indices, G, T, k, mass, kind, grain, mat, dt, H1, Tn, kn,
                              kindn)
    assert np.any(kind2 != kind)  # powder melted: the kinds changed in the step
    assert np.any(H2 != H)
    assert np.array_equal(H1, H2)
    assert np.array_equal(Tn, T2) and np.array_equal(kn, k2) and np.array_equal(kindn, kind2)
    # and the pass read only this step's properties (the inputs are untouched)
    T0, k0 = np.zeros(n), np.zeros(n)
    update_properties(H, kind.copy(), mat, T0, k0)
    assert np.array_equal(T, T0) and np.array_equal(k, k0)
