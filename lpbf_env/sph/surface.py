"""Free surface of an arbitrary particle set: colour field, normals, curvature.

There is no gas phase: the metal (liquid and solid particles alike) is the
only phase, and the free surface is where its kernel sum is truncated.

Colour field and normal
    c_i = V_i W(0) + sum_j V_j W_ij   (about 1 inside, about 0.5 on a flat surface)
    g_i = sum_j V_j grad_i W_ij       (grad c; zero inside, points into the metal)
    n_i = -g_i / |g_i|                (outward unit normal)
The normal is *reliable* where |g_i| h >= ``normal_threshold`` (Morris 2000,
Int. J. Numer. Meth. Fluids 33:333: curvature and surface forces only from
particles with reliable normals, else the force is noise). A particle is on
the free surface where c_i < ``surface_threshold``.

Curvature
    kappa_i = div n, from the reliable fluid neighbours only, as the
    derivative of n along the surface tangent with a one-dimensional
    kernel-gradient correction (see :func:`curvature`). Convex bodies have
    kappa > 0 (a disc of radius R: kappa = 1 / R).

Surface delta
    The continuum CSF force (Brackbill, Kothe and Zemach 1992) is
    f = (-sigma kappa n + grad_s sigma) delta_s with integral of delta_s across
    the surface equal to 1. With particles only on the metal side the sampled
    |grad c| integrates to less than 1 (the outer half of the kernel ramp lies
    outside the metal), so delta_i = |g_i| / S with S = sum over the rows of a
    flat lattice surface of |g| dx (counting the rows with reliable normals,
    the only ones that carry the force): on a flat surface the discrete
    integral of delta is 1 by construction. :func:`.lattice.flat_surface_constant`
    computes S for the kernel and h / dx used.

Gradient of a scalar (temperature, for the Marangoni force) uses the
first-order kernel-gradient correction (Bonet and Lok 1999, CMAME 180:97)
over all neighbours, grad f_i = A_i^-1 sum_j V_j (f_j - f_i) grad_i W_ij with
A_i = sum_j V_j grad_i W_ij (x) (r_j - r_i): exact for linear fields on any
neighbour set, the truncated support at a surface included.

All kernels gather per particle over a CSR (or Verlet) list and skip pairs at
r >= 2h, so they run on Verlet lists with a skin; the ``*_range`` forms work on
a range of particles (each writes only its own entries), which the flow
integrator runs serially or in threads with the same result bit for bit.
:func:`colour_range` also records the pair cache (neighbours within 2h and
(dW/dr) / r) that :func:`curvature_range` and the flow rates read.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .kernels import SUPPORT, wendland_w

NORMAL_THRESHOLD = 0.1
"""|grad c| h above which a normal is reliable (-). On a flat lattice surface at
h = 1.3 dx the outer rows have |grad c| h of 0.59, 0.045 and 0 (see
:func:`.lattice.flat_surface_profile`): the threshold keeps the outer row, with margin for
the disorder of moving particles."""

SURFACE_THRESHOLD = 0.9
"""Kernel sum below which a particle lies on the free surface (-); 1.01 inside and
0.79 in the outer row of a flat lattice surface at h = 1.3 dx."""


@nb.njit(cache=True, inline="always")
def pair_kernel_constants(h):
    """(1 / h, 7 / (4 pi h^2), -35 / (4 pi h^4)) of :func:`pair_kernel` for h (m)."""
    return 1.0 / h, 7.0 / (4.0 * math.pi * h * h), -35.0 / (4.0 * math.pi * h * h * h * h)


@nb.njit(cache=True, inline="always")
def pair_kernel(r2, inv_h, cw, cf):
    """(W, F) of a pair at squared distance ``r2`` < (2h)^2 (m^2): the Wendland C2 kernel
    of :mod:`.kernels`, W = cw a^4 (2 q + 1) (1/m^2), and F = (dW/dr) / r = cf a^3
    (1/m^4), with q = r / h and a = 1 - q / 2, from one square root and no division
    (dW/dr = -35 / (4 pi h^3) q a^3 and q / r = 1 / h); the constants come from
    :func:`pair_kernel_constants`. Equal to :func:`.kernels.wendland_w` and
    :func:`.kernels.wendland_dwdr` / r to round-off (tests/test_fluid.py); the flow's
    neighbour passes need both values of every pair, which the two separate calls
    compute with three divisions."""
    q = math.sqrt(r2) * inv_h
    a = 1.0 - 0.5 * q
    a3 = a * a * a
    return cw * a3 * a * (2.0 * q + 1.0), cf * a3


@nb.njit(cache=True)
def colour_range(lo, hi, select, x, z, vol, f, with_gradient, indptr, indices, h, c, gx, gz,
                 gfx, gfz, pair_end, pair_j, pair_f):
    """Kernel sum c (-), colour gradient g (1/m) and, if ``with_gradient``, the
    corrected gradient of ``f`` (units of f per m) of the particles ``lo`` to ``hi`` - 1
    with ``select`` set, in one pass over each particle's (Verlet) neighbours; the same
    pass records the *pair cache* of these particles for the later passes of the
    evaluation: the neighbours within 2h (skin pairs dropped) packed at the start of
    the particle's slots of the list, ``pair_j[indptr[i]:pair_end[i]]``, with
    ``pair_f`` = (dW/dr) / r (1/m^4), so that grad_i W_ij = pair_f r_ij.

    The correction matrix A_i = sum_j V_j grad_i W_ij (x) (r_j - r_i) is the identity
    inside; where it is nearly singular (det A < 0.05) the raw sum is kept. Each particle
    writes only its own entries (a gather: any split of the range gives the same result).
    """
    r_cut2 = (SUPPORT * h) ** 2
    w0 = wendland_w(0.0, h)
    inv_h, cw, cf = pair_kernel_constants(h)
    for i in range(lo, hi):
        if select[i] == 0:
            continue
        xi = x[i]
        zi = z[i]
        fi = f[i]
        ci = vol[i] * w0
        sx = 0.0
        sz = 0.0
        a00 = 0.0
        a01 = 0.0
        a11 = 0.0
        s0 = 0.0
        s1 = 0.0
        m = indptr[i]
        for p in range(indptr[i], indptr[i + 1]):
            j = nb.uint64(indices[p])  # unsigned: no wraparound test
            dx = xi - x[j]
            dz = zi - z[j]
            r2 = dx * dx + dz * dz
            if r2 >= r_cut2 or r2 == 0.0:
                continue
            wij, fr = pair_kernel(r2, inv_h, cw, cf)
            pair_j[m] = j
            pair_f[m] = fr
            m += 1
            vj = vol[j]
            ci += vj * wij
            wx = vj * fr * dx
            wz = vj * fr * dz
            sx += wx
            sz += wz
            if with_gradient:
                a00 -= wx * dx
                a01 -= wx * dz  # A is symmetric: A_10 = A_01
                a11 -= wz * dz
                df = f[j] - fi
                s0 += df * wx
                s1 += df * wz
        pair_end[i] = m
        c[i] = ci
        gx[i] = sx
        gz[i] = sz
        if with_gradient:
            det = a00 * a11 - a01 * a01
            if det > 0.05:  # A is the identity inside; a near-singular set keeps the raw sum
                gfx[i] = (a11 * s0 - a01 * s1) / det
                gfz[i] = (a00 * s1 - a01 * s0) / det
            else:
                gfx[i] = s0
                gfz[i] = s1


@nb.njit(cache=True)
def pair_cache(x, z, vol, indptr, indices, h):
    """(pair_end, pair_j, pair_f) of every particle (see :func:`colour_range`)."""
    n = x.shape[0]
    c = np.empty(n)
    gx = np.empty(n)
    gz = np.empty(n)
    pair_end = np.empty(n, dtype=np.int64)
    pair_j = np.empty(indices.shape[0], dtype=np.int64)
    pair_f = np.empty(indices.shape[0])
    colour_range(0, n, np.ones(n, dtype=np.int8), x, z, vol, vol, False, indptr, indices, h,
                 c, gx, gz, gx, gz, pair_end, pair_j, pair_f)
    return pair_end, pair_j, pair_f


@nb.njit(cache=True)
def colour_gradient(x, z, vol, indptr, indices, h, c, gx, gz):
    """Kernel sum c (-) and its gradient g = grad c (1/m) of every particle."""
    n = x.shape[0]
    colour_range(0, n, np.ones(n, dtype=np.int8), x, z, vol, vol, False, indptr, indices, h,
                 c, gx, gz, gx, gz, np.empty(n, dtype=np.int64),
                 np.empty(indices.shape[0], dtype=np.int64), np.empty(indices.shape[0]))


@nb.njit(cache=True)
def normals_range(lo, hi, select, gx, gz, h, threshold, nx, nz, reliable):
    """Outward unit normal n = -g / |g| of the particles ``lo`` to ``hi`` - 1 with
    ``select`` set, where |g| h >= ``threshold`` (reliable = 1), else n = 0 and
    reliable = 0."""
    for i in range(lo, hi):
        if select[i] == 0:
            continue
        mag = math.sqrt(gx[i] * gx[i] + gz[i] * gz[i])
        if mag * h >= threshold and mag > 0.0:
            nx[i] = -gx[i] / mag
            nz[i] = -gz[i] / mag
            reliable[i] = 1
        else:
            nx[i] = 0.0
            nz[i] = 0.0
            reliable[i] = 0


@nb.njit(cache=True)
def unit_normals(gx, gz, h, threshold, nx, nz, reliable):
    """Outward unit normal n = -g / |g| where |g| h >= ``threshold`` (reliable = 1),
    else n = 0 and reliable = 0."""
    n = gx.shape[0]
    normals_range(0, n, np.ones(n, dtype=np.int8), gx, gz, h, threshold, nx, nz, reliable)


@nb.njit(cache=True)
def curvature_range(lo, hi, x, z, vol, nx, nz, reliable, member, indptr, pair_end, pair_j,
                    pair_f, kappa):
    """:func:`curvature` of the particles ``lo`` to ``hi`` - 1 over their pair cache
    (:func:`colour_range`)."""
    for i in range(lo, hi):
        kappa[i] = 0.0
        if reliable[i] == 0 or member[i] == 0:
            continue
        xi = x[i]
        zi = z[i]
        tx = -nz[i]
        tz = nx[i]
        num = 0.0
        den = 0.0
        for m in range(indptr[i], pair_end[i]):
            j = nb.uint64(pair_j[m])  # unsigned: no wraparound test
            if reliable[j] == 0 or member[j] == 0:
                continue
            dx = xi - x[j]
            dz = zi - z[j]
            f = vol[j] * pair_f[m]
            tw = f * (tx * dx + tz * dz)  # V_j t . grad_i W_ij
            num += ((nx[j] - nx[i]) * tx + (nz[j] - nz[i]) * tz) * tw
            den -= (tx * dx + tz * dz) * tw  # (r_j - r_i) . t = -(r_i - r_j) . t
        if den > 0.0:
            kappa[i] = num / den


@nb.njit(cache=True)
def curvature(x, z, vol, nx, nz, reliable, member, indptr, indices, h, kappa):
    """kappa = div n (1/m) at every particle with a reliable normal and ``member``
    set (the fluid), 0 elsewhere.

    A unit normal field extended along the normal has d n_n / d n = 0, so
    div n is the derivative of n along the tangent t_i = (-n_z, n_x):
    kappa_i = sum_j V_j ((n_j - n_i) . t_i) (t_i . grad_i W_ij)
              / sum_j V_j ((r_j - r_i) . t_i) (t_i . grad_i W_ij),
    over the reliable ``member`` neighbours: the kernel-gradient correction
    restricted to the tangent, exact for n_j - n_i linear in r_j - r_i, and well
    posed on a single chain of surface particles (where the full 2x2 correction
    matrix of Bonet and Lok is singular).
    """
    pair_end, pair_j, pair_f = pair_cache(x, z, vol, indptr, indices, h)
    curvature_range(0, x.shape[0], x, z, vol, nx, nz, reliable, member, indptr, pair_end,
                    pair_j, pair_f, kappa)


@nb.njit(cache=True)
def corrected_gradient(x, z, vol, f, indptr, indices, h, out_x, out_z):
    """grad f (units of f per m) with the first-order correction, every particle."""
    n = x.shape[0]
    c = np.empty(n)
    gx = np.empty(n)
    gz = np.empty(n)
    colour_range(0, n, np.ones(n, dtype=np.int8), x, z, vol, f, True, indptr, indices, h, c,
                 gx, gz, out_x, out_z, np.empty(n, dtype=np.int64),
                 np.empty(indices.shape[0], dtype=np.int64), np.empty(indices.shape[0]))

