"""Time integration of the flow: second-order predictor-corrector, divergence guard.

The equations are in :mod:`.fluid` and :mod:`.surface`; this module only
advances them. One step of dt (the midpoint predictor-corrector of WCSPH,
e.g. Monaghan 1989, J. Comput. Phys. 82:1; PySPH's ``WCSPHStep``):

1. evaluate the rates R^n at the state S^n (:func:`evaluate`);
2. predictor: v* = (v^n + dt/2 a^n) / (1 + dt/2 D), r* = r^n + dt/2 v^n,
   rho* = rho^n + dt/2 drho^n;
3. evaluate R* at S*;
4. corrector: v^{n+1} = (v^n + dt a*) / (1 + dt D), r^{n+1} = r^n + dt v*,
   rho^{n+1} = rho^n + dt drho*, H^{n+1} = H^n + dt q* + damping heat.

D is the Carman-Kozeny damping of the mushy zone, implicit so that it is
stable at any D; the work of the damping force over the step,
dt D v^{n+1} . (v^n + v^{n+1}) / 2 per unit mass, is added to H, so that damping,
like viscosity, converts kinetic energy into heat (in the stiff limit dt D >> 1 the
provisional kinetic energy 1/2 |v^n + dt a*|^2 would overcount it by dt D / 2).
Temperatures (for sigma(T) and the Marangoni force) and fractions of fluid are
held over a call: the flow runs in sub-steps of a thermal step, whose kernels
update H, T and f (:mod:`.coupling`, docs/thermofluid.md).

The Verlet lists (:mod:`.cells`) are rebuilt inside the loop when the two
largest displacements since the last build exceed the skin. After every step the state is checked: a
non-finite value, a speed above ``v_cap``, a density off rho0 by more than
``rho_tol`` (relative) or a particle outside ``bounds`` stops the run, and the
caller raises :class:`.stability.StabilityError` naming the limit, the step
and the particle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .cells import DEFAULT_SKIN, rebuild_if_needed
from .fluid import (
    FLUID,
    FP_C0,
    FP_CSF,
    FP_DSIG,
    FP_DX,
    FP_GX,
    FP_GZ,
    FP_H,
    FP_MFA,
    FP_MFB,
    FP_MFH,
    FP_MU,
    FP_NTH,
    FP_RHO0,
    FP_SHIFT,
    FP_SIG0,
    WALL,
    FluidParams,
    damping_rate,
    dynamic_density_range,
    elastic_energy,
    pressure_of,
    rates_range,
    volumes_and_pressure,
    wall_state_range,
)
from .kernels import SUPPORT
from .mean_field import cohesion_range, virial_pressure
from .stability import StabilityError, binding_limit, flow_dt_limits
from .surface import (
    colour_range,
    curvature_range,
    normals_range,
    pair_kernel,
    pair_kernel_constants,
)

OK, NONFINITE, TOO_FAST, DENSITY, ESCAPED = 0, 1, 2, 3, 4
_WHAT = {NONFINITE: "a non-finite position, velocity or density",
         TOO_FAST: "a speed (m/s) above the cap",
         DENSITY: "a density (kg/m^3) off rho0 by more than the tolerance",
         ESCAPED: "a position outside the domain"}

# energy ledger entries (J per metre out of plane, ``FlowState.energy``), accumulated over
# corrector steps: heat of the viscous and diffusion terms, damping heat, work of the surface
# forces, work of the wall pressures
E_VISCOUS, E_DAMPING, E_SURFACE_WORK, E_WALL_WORK = range(4)
N_ENERGY = 4


PARALLEL_MIN = 1000
"""Particles from which the passes of an evaluation run threaded, one range of
particles of equal cost per Numba thread, when Numba has more than one thread;
smaller sets (or one thread) run the same per-particle code serially, where the
launch of a threaded loop costs more than it saves (docs/thermofluid.md)."""

# relative cost of a wall particle in the two passes, per list entry against a fluid one
# (estimates for the split among threads: a wall's row holds only its fluid neighbours,
# :func:`walls_see_fluid`, each a pair to compute in the first pass, and the second pass
# has nothing to do for it)
_WALL_COST_A, _WALL_COST_B = 1.0, 0.05

# rows of the per-particle ledger of a corrector step (summed serially, in particle order)
_L_HEAT, _L_DAMP, _L_SURF, _L_WALL, _L_A2 = range(5)
_N_ROWS = 5

# what the second pass of an evaluation does after the rates (:func:`_rates_and_update`)
_RATES_ONLY, _PREDICT, _CORRECT = range(3)

# An evaluation's arrays travel in tuples (Numba passes them by reference):
#   state S = (x, z, u, w, rho, vol, p)
#   geometry G = (ug, wg, c, gcx, gcz, nx, nz, gtx, gtz, kappa, rd, cohx, cohz): ghost
#       velocities, kernel sum, grad c, normals, grad T, curvature, dynamic density, the
#       mean-field cohesion's pair sums
#   flags F = (reliable, member)
#   pair cache P = (pair_end, pair_j) and pair_f (see surface.colour_range)
#   rates R = (drho, au, aw, sx, sz, q, pw, damp)


@nb.njit(cache=True)
def _surface_and_walls(lo, hi, select, marangoni, S, mass, phase, T, indptr, indices, fp, G, F,
                       P, pair_f, cptr, cidx):
    """First pass of an evaluation over the particles ``lo`` to ``hi`` - 1 of the state S:
    ghost velocities and diagnostic pressure of the walls (p and rho written into S); for the
    particles with ``select`` set, the kernel sum, colour gradient and, if
    ``marangoni``, the corrected grad T in one neighbour loop that also records the
    pair cache, then the normals, all over the rows ``indptr``/``indices`` (every
    neighbour within 2h); for the fluid, the mean-field cohesion's pair sums
    (:func:`.mean_field.cohesion_range`) over the rows ``cptr``/``cidx``, which reach 2H.
    Each particle writes only its own entries."""
    x, z, u, w, rho, vol, p = S
    ug, wg, c, gcx, gcz, nx, nz, gtx, gtz, kappa, rd, cohx, cohz = G
    reliable, member = F
    pair_end, pair_j = P
    h = fp[FP_H]
    wall_state_range(lo, hi, x, z, u, w, rho, p, phase, indptr, indices, fp, ug, wg)
    dynamic_density_range(lo, hi, x, z, rho, phase, fp, rd)
    colour_range(lo, hi, select, x, z, vol, T, marangoni, indptr, indices, h, c, gcx, gcz, gtx,
                 gtz, pair_end, pair_j, pair_f)
    normals_range(lo, hi, select, gcx, gcz, h, fp[FP_NTH], nx, nz, reliable)
    if fp[FP_MFA] != 0.0:
        cohesion_range(lo, hi, member, x, z, mass, cptr, cidx, fp[FP_MFH], fp[FP_MFB],
                       cohx, cohz)


@nb.njit(cache=True)
def _predict(lo, hi, dt, B, S, mass, phase, fof, fp, R):
    """Predictor of the particles ``lo`` to ``hi`` - 1: S = S* from B = S^n and its rates
    (walls keep their entries of S; their p and rho are set by the next first pass)."""
    bx, bz, bu, bw, brho, bvol, bp = B
    x, z, u, w, rho, vol, p = S
    drho, au, aw, sx, sz, q, pw, damp = R
    for i in range(lo, hi):
        if phase[i] != FLUID:
            continue
        damp[i] = damping_rate(fof[i], brho[i], fp)
        s2 = 1.0 / (1.0 + 0.5 * dt * damp[i])
        u[i] = (bu[i] + 0.5 * dt * au[i]) * s2
        w[i] = (bw[i] + 0.5 * dt * aw[i]) * s2
        x[i] = bx[i] + 0.5 * dt * bu[i]
        z[i] = bz[i] + 0.5 * dt * bw[i]
        rho[i] = brho[i] + 0.5 * dt * drho[i]
        vol[i] = mass[i] / rho[i]
        p[i] = pressure_of(rho[i], fp)


@nb.njit(cache=True)
def _shift(i, x, z, vol, c, nx, nz, reliable, indptr, pair_end, pair_j, pair_f, fp, speed, dt):
    """Particle shift (m) of fluid particle i (delta-plus SPH: Sun, Colagrossi, Marrone and
    Zhang 2017, Comput. Methods Appl. Mech. Eng. 315:25, with the local speed of Lind, Xu,
    Stansby and Rogers 2012, J. Comput. Phys. 231:1499, in place of the global one):
    dr = -A h |v| dt sum_j (1 + R (W_ij / W(dx))^4) V_j grad_i W_ij, R = 0.2, towards an
    even spacing (the R term pushes apart the closest pairs, against the pairing of the
    tensile instability); where c < 0.95 (the free surface and the row below it) with a
    reliable normal n, only its part along the surface, (I - n n) dr, so that the surface
    is not pulled in; at most 0.1 h per step."""
    h = fp[FP_H]
    inv_h, cw, cf = pair_kernel_constants(h)
    w_dx, _ = pair_kernel(fp[FP_DX] * fp[FP_DX], inv_h, cw, cf)
    sx = 0.0
    sz = 0.0
    xi = x[i]
    zi = z[i]
    for m in range(indptr[i], pair_end[i]):
        j = nb.uint64(pair_j[m])  # unsigned: no wraparound test
        dx = xi - x[j]
        dz = zi - z[j]
        wij, _ = pair_kernel(dx * dx + dz * dz, inv_h, cw, cf)
        a = wij / w_dx
        a2 = a * a
        f = (1.0 + 0.2 * a2 * a2) * vol[j] * pair_f[m]  # x r_ij: V_j grad_i W_ij, weighted
        sx += f * dx
        sz += f * dz
    d = -fp[FP_SHIFT] * h * speed * dt
    ddx = d * sx
    ddz = d * sz
    if c[i] < 0.95 and reliable[i] != 0:
        t = ddx * nx[i] + ddz * nz[i]
        ddx -= t * nx[i]
        ddz -= t * nz[i]
    m2 = ddx * ddx + ddz * ddz
    cap = 0.1 * h
    if m2 > cap * cap:
        f = cap / math.sqrt(m2)
        ddx *= f
        ddz *= f
    return ddx, ddz


@nb.njit(cache=True)
def _correct(lo, hi, dt, E, B, mass, phase, H, fp, R, ledger, G, F, indptr, P, pair_f):
    """Corrector of the particles ``lo`` to ``hi`` - 1: B = S^n to S^{n+1} in place with
    the rates R at E = S*, H and the per-particle ledger entries; walls take their
    extrapolated density of E (a diagnostic). With ``fp[FP_SHIFT]`` > 0 each fluid
    particle's new position is then shifted (:func:`_shift`, from E's neighbours, kernel
    sum and normals in ``G``, ``F`` and the pair cache ``P``, ``pair_f``)."""
    x, z, u, w, rho, vol, p = E
    bx, bz, bu, bw, brho, bvol, bp = B
    drho, au, aw, sx, sz, q, pw, damp = R
    shifting = fp[FP_SHIFT] > 0.0
    for i in range(lo, hi):
        if phase[i] != FLUID:
            brho[i] = rho[i]
            continue
        ledger[_L_A2, i] = au[i] * au[i] + aw[i] * aw[i]
        ut = bu[i] + dt * au[i]
        wt = bw[i] + dt * aw[i]
        s1 = 1.0 / (1.0 + dt * damp[i])
        un = ut * s1
        wn = wt * s1
        # work of the implicit damping force -D v^{n+1} over the step's mean velocity
        dheat = 0.5 * dt * damp[i] * (un * (bu[i] + un) + wn * (bw[i] + wn))
        bx[i] += dt * u[i]
        bz[i] += dt * w[i]
        if shifting:
            ddx, ddz = _shift(i, x, z, vol, G[2], G[5], G[6], F[0], indptr, P[0], P[1], pair_f,
                              fp, math.sqrt(un * un + wn * wn), dt)
            bx[i] += ddx
            bz[i] += ddz
        brho[i] += dt * drho[i]
        bu[i] = un
        bw[i] = wn
        H[i] += dt * q[i] + dheat
        ledger[_L_HEAT, i] = mass[i] * dt * q[i]
        ledger[_L_DAMP, i] = mass[i] * dheat
        ledger[_L_SURF, i] = mass[i] * dt * (sx[i] * u[i] + sz[i] * w[i])
        ledger[_L_WALL, i] = mass[i] * dt * pw[i]
        bvol[i] = mass[i] / brho[i]
        bp[i] = pressure_of(brho[i], fp)


@nb.njit(cache=True)
def _rates_and_update(lo, hi, mode, dt, E, B, S, mass, phase, T, fof, H, indptr, indices, fp, G,
                      F, P, pair_f, R, ledger):
    """Second pass over the particles ``lo`` to ``hi`` - 1: curvature (needs the
    neighbours' normals of the first pass), rates R at the state E and, by ``mode``,
    nothing (``_RATES_ONLY``), the predictor from B = E into S (``_PREDICT``) or the
    corrector of B in place (``_CORRECT``, with the per-particle ledger entries). A
    particle reads its neighbours only in E and writes only its own entries of R, S or B,
    so the pass is a race-free gather."""
    x, z, u, w, rho, vol, p = E
    ug, wg, c, gcx, gcz, nx, nz, gtx, gtz, kappa, rd, cohx, cohz = G
    reliable, member = F
    pair_end, pair_j = P
    drho, au, aw, sx, sz, q, pw, damp = R
    if fp[FP_CSF] != 0.0:  # only the CSF's normal part needs the curvature
        curvature_range(lo, hi, x, z, vol, nx, nz, reliable, member, indptr, pair_end, pair_j,
                        pair_f, kappa)
    rates_range(lo, hi, x, z, u, w, rho, rd, p, vol, mass, phase, ug, wg, T, gcx, gcz, nx, nz,
                reliable, kappa, gtx, gtz, cohx, cohz, indptr, pair_end, pair_j, pair_f, fp,
                drho, au, aw, sx, sz, q, pw)
    if mode == _PREDICT:
        _predict(lo, hi, dt, B, S, mass, phase, fof, fp, R)
    elif mode == _CORRECT:
        _correct(lo, hi, dt, E, B, mass, phase, H, fp, R, ledger, G, F, indptr, P, pair_f)


@nb.njit(cache=True, parallel=True)
def _surface_and_walls_threaded(bounds, select, marangoni, S, mass, phase, T, indptr, indices,
                                fp, G, F, P, pair_f, cptr, cidx):
    """:func:`_surface_and_walls` over the chunks ``bounds`` in parallel."""
    for t in nb.prange(bounds.shape[0] - 1):
        _surface_and_walls(bounds[t], bounds[t + 1], select, marangoni, S, mass, phase, T,
                           indptr, indices, fp, G, F, P, pair_f, cptr, cidx)


@nb.njit(cache=True, parallel=True)
def _rates_and_update_threaded(bounds, mode, dt, E, B, S, mass, phase, T, fof, H, indptr, indices,
                               fp, G, F, P, pair_f, R, ledger):
    """:func:`_rates_and_update` over the chunks ``bounds`` in parallel."""
    for t in nb.prange(bounds.shape[0] - 1):
        _rates_and_update(bounds[t], bounds[t + 1], mode, dt, E, B, S, mass, phase, T, fof, H,
                          indptr, indices, fp, G, F, P, pair_f, R, ledger)


@nb.njit(cache=True, parallel=True)
def _thread_count():
    """Numba's current number of threads, from inside a threaded loop (the jitted
    ``numba.get_num_threads`` cannot be cached; ``get_thread_id`` can)."""
    ids = np.zeros(64, dtype=np.int64)
    for k in nb.prange(64):
        ids[k] = nb.get_thread_id()
    return ids.max() + 1


@nb.njit(cache=True)
def _chunks(indptr, phase, n_chunks, wall_weight):
    """Boundaries (n_chunks + 1) splitting the particles into ranges of about equal
    cost, a fluid particle costing its list length and a wall ``wall_weight`` times
    its list length (a pass's threads then finish together whatever the order of the
    particles)."""
    n = phase.shape[0]
    total = 0.0
    for i in range(n):
        total += (indptr[i + 1] - indptr[i]) * (1.0 if phase[i] == FLUID else wall_weight)
    bounds = np.full(n_chunks + 1, n, dtype=np.int64)
    bounds[0] = 0
    acc = 0.0
    t = 1
    for i in range(n):
        if t >= n_chunks:
            break
        acc += (indptr[i + 1] - indptr[i]) * (1.0 if phase[i] == FLUID else wall_weight)
        while t < n_chunks and acc >= total * t / n_chunks:
            bounds[t] = i + 1
            t += 1
    return bounds


@nb.njit(cache=True)
def walls_see_fluid(indptr, indices, phase):
    """The Verlet list with each wall's row cut to its fluid neighbours (in their order;
    the fluid rows whole): (indptr, indices). A wall enters an evaluation only through
    its fluid neighbours (its ghost velocity and pressure, :func:`.fluid.wall_state_range`),
    and a melt pool's set is mostly walls, whose full rows the first pass would otherwise
    read for nothing; the sums run over the same pairs in the same order, so the results
    are those of the full list bit for bit."""
    n = phase.shape[0]
    ptr = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        k = indptr[i + 1] - indptr[i]
        if phase[i] != FLUID:
            k = 0
            for q in range(indptr[i], indptr[i + 1]):
                if phase[indices[q]] == FLUID:
                    k += 1
        ptr[i + 1] = ptr[i] + k
    idx = np.empty(ptr[n], dtype=np.int64)
    for i in range(n):
        m = ptr[i]
        wall = phase[i] != FLUID
        for q in range(indptr[i], indptr[i + 1]):
            j = indices[q]
            if wall and phase[j] != FLUID:
                continue
            idx[m] = j
            m += 1
    return ptr, idx


@nb.njit(cache=True)
def near_rows(indptr, indices, x, z, radius):
    """The rows of ``indptr``/``indices`` cut to the neighbours closer than ``radius`` (m)
    at the positions ``x``, ``z``, in their order: (indptr, indices). With the positions
    the list was built at and ``radius`` = 2h + skin + dt v_cap, the cut rows hold every
    pair that can come within 2h before the list's next rebuild, at the corrected positions
    (the skin test) and at the predictor's, half a step of at most v_cap further on; so the
    passes that reach only 2h read them instead of rows that reach the cohesion's 2H, over
    the same pairs in the same order: bit for bit the sums of the full rows."""
    n = indptr.shape[0] - 1
    r2 = radius * radius
    ptr = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        k = 0
        for q in range(indptr[i], indptr[i + 1]):
            j = indices[q]
            ex = x[i] - x[j]
            ez = z[i] - z[j]
            if ex * ex + ez * ez < r2:
                k += 1
        ptr[i + 1] = ptr[i] + k
    idx = np.empty(ptr[n], dtype=np.int64)
    for i in range(n):
        m = ptr[i]
        for q in range(indptr[i], indptr[i + 1]):
            j = indices[q]
            ex = x[i] - x[j]
            ez = z[i] - z[j]
            if ex * ex + ez * ez < r2:
                idx[m] = j
                m += 1
    return ptr, idx


@nb.njit(cache=True)
def _evaluation_rows(indptr, indices, phase, x_ref, z_ref, near, fp, n_threads):
    """The rows the evaluations read, from the Verlet list built at ``x_ref``, ``z_ref``:
    the walls' rows cut to their fluid neighbours (``lptr``/``lidx``, reaching the
    cohesion's 2H), those cut to ``near`` (m, :func:`near_rows`: ``nptr``/``nidx``), and
    each pass's chunks over ``n_threads`` threads. The first pass costs a particle its
    2H rows when it sums the cohesion, its 2h rows otherwise; the second its 2h rows.
    Returns (lptr, lidx, nptr, nidx, bounds_a, bounds_b)."""
    lptr, lidx = walls_see_fluid(indptr, indices, phase)
    nptr, nidx = near_rows(lptr, lidx, x_ref, z_ref, near)
    bounds_a = _chunks(lptr if fp[FP_MFA] != 0.0 else nptr, phase, n_threads, _WALL_COST_A)
    bounds_b = _chunks(nptr, phase, n_threads, _WALL_COST_B)
    return lptr, lidx, nptr, nidx, bounds_a, bounds_b


@nb.njit(cache=True)
def _evaluate_into(threaded, bounds_a, bounds_b, select, mode, dt, marangoni, E, B, S, mass,
                   phase, T, fof, H, indptr, indices, fp, G, F, P, pair_f, R, ledger, cptr,
                   cidx):
    """Both passes of one evaluation at the state E (volumes and fluid pressures of E
    already set), serial or threaded; the cohesion's pair sums over ``cptr``/``cidx``, the
    rest over ``indptr``/``indices`` (:func:`_surface_and_walls`)."""
    if threaded:
        _surface_and_walls_threaded(bounds_a, select, marangoni, E, mass, phase, T, indptr,
                                    indices, fp, G, F, P, pair_f, cptr, cidx)
        _rates_and_update_threaded(bounds_b, mode, dt, E, B, S, mass, phase, T, fof, H, indptr,
                                   indices, fp, G, F, P, pair_f, R, ledger)
    else:
        n = phase.shape[0]
        _surface_and_walls(0, n, select, marangoni, E, mass, phase, T, indptr, indices, fp, G,
                           F, P, pair_f, cptr, cidx)
        _rates_and_update(0, n, mode, dt, E, B, S, mass, phase, T, fof, H, indptr, indices, fp,
                          G, F, P, pair_f, R, ledger)


@nb.njit(cache=True)
def evaluate(x, z, u, w, rho, mass, phase, T, indptr, indices, fp, marangoni, vol, p, ug, wg,
             c, gcx, gcz, nx, nz, reliable, member, kappa, gtx, gtz, drho, au, aw, ast_x, ast_z,
             q, pw):
    """All right-hand sides at the given state (work arrays filled in place; walls get
    their diagnostic p and rho, written into ``p`` and ``rho``, and every particle its
    surface geometry)."""
    n = x.shape[0]
    volumes_and_pressure(rho, mass, phase, fp, vol, p)
    n_threads = _thread_count() if n >= PARALLEL_MIN else 1
    threaded = n_threads > 1
    bounds_a = _chunks(indptr, phase, n_threads, _WALL_COST_A)
    bounds_b = _chunks(indptr, phase, n_threads, _WALL_COST_B)
    S = (x, z, u, w, rho, vol, p)
    G = (ug, wg, c, gcx, gcz, nx, nz, gtx, gtz, kappa, np.zeros(n), np.zeros(n), np.zeros(n))
    P = (np.zeros(n, dtype=np.int64), np.zeros(indices.shape[0], dtype=np.int64))
    R = (drho, au, aw, ast_x, ast_z, q, pw, np.zeros(n))
    every = np.ones(n, dtype=np.int8)  # the surface geometry of the walls too
    _evaluate_into(threaded, bounds_a, bounds_b, every, _RATES_ONLY, 0.0, marangoni, S, S, S,
                   mass, phase, T, vol, vol, indptr, indices, fp, G, (reliable, member), P,
                   np.zeros(indices.shape[0]), R, np.zeros((_N_ROWS, 0)), indptr, indices)


@nb.njit(cache=True)
def _check(x, z, u, w, rho, phase, rho0, v_cap, rho_tol, bounds):
    for i in range(x.shape[0]):
        if phase[i] != FLUID:
            continue
        if not (np.isfinite(x[i]) and np.isfinite(z[i]) and np.isfinite(u[i])
                and np.isfinite(w[i]) and np.isfinite(rho[i])):
            return NONFINITE, i
        if u[i] * u[i] + w[i] * w[i] > v_cap * v_cap:
            return TOO_FAST, i
        if abs(rho[i] / rho0 - 1.0) > rho_tol:
            return DENSITY, i
        if x[i] < bounds[0] or x[i] > bounds[1] or z[i] < bounds[2] or z[i] > bounds[3]:
            return ESCAPED, i
    return OK, -1


@nb.njit(cache=True)
def advance(x, z, u, w, rho, H, mass, phase, T, fof, fp, dt, n_steps, skin, x_ref, z_ref,
            indptr, indices, v_cap, rho_tol, bounds, energy, reach):
    """Advance the fluid particles ``n_steps`` predictor-corrector steps of ``dt`` (s).

    The passes that reach only 2h read the Verlet rows cut to 2h + skin
    (:func:`near_rows`), the mean-field cohesion the whole rows, which reach its 2H.

    Returns (status, particle, steps done, indptr, indices, rebuilds, a_max m/s^2,
    v_max m/s); ``energy`` accumulates the ledger (J/m): heat of the viscous and
    diffusion terms, damping heat, work of the surface forces, work of the wall
    pressures.

    A step is four passes over the particles, each a gather per particle (threaded
    from :data:`PARALLEL_MIN` particles when Numba has more than one thread; no
    array is allocated in the loop unless the Verlet list is rebuilt): surface and walls at
    S^n, rates and
    predictor into S*, surface and walls at S*, rates and corrector of S^n in place;
    the ledger is summed serially in particle order, so the result does not depend
    on the number of threads.
    """
    n = x.shape[0]
    marangoni = fp[FP_DSIG] != 0.0
    vol = np.zeros(n)
    p = np.zeros(n)
    volumes_and_pressure(rho, mass, phase, fp, vol, p)
    S0 = (x, z, u, w, rho, vol, p)
    S1 = (x.copy(), z.copy(), u.copy(), w.copy(), rho.copy(), vol.copy(), p.copy())
    G = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
         np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
         np.zeros(n))
    member = np.zeros(n, dtype=np.int8)
    for i in range(n):
        member[i] = 1 if phase[i] == FLUID else 0
    F = (np.zeros(n, dtype=np.int8), member)
    R = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
         np.zeros(n), np.zeros(n))
    ledger = np.zeros((_N_ROWS, n))
    # the evaluations read the list with the walls' rows cut to their fluid neighbours,
    # and the passes that reach 2h those rows cut to 2h + skin + dt v_cap at the positions
    # the list was built at: the skin test bounds the corrected positions, and the
    # predictor's lie up to dt / 2 |v| (|v| <= v_cap, checked every step) further on
    near = SUPPORT * fp[FP_H] + skin + dt * v_cap
    n_threads = _thread_count() if n >= PARALLEL_MIN else 1
    threaded = n_threads > 1
    lptr, lidx, nptr, nidx, bounds_a, bounds_b = _evaluation_rows(
        indptr, indices, phase, x_ref, z_ref, near, fp, n_threads)
    P = (np.zeros(n, dtype=np.int64), np.zeros(nidx.shape[0], dtype=np.int64))
    pair_f = np.zeros(nidx.shape[0])
    rebuilds = 0
    a_max = 0.0
    for s in range(n_steps):
        _evaluate_into(threaded, bounds_a, bounds_b, member, _PREDICT, dt, marangoni, S0, S0, S1,
                       mass, phase, T, fof, H, nptr, nidx, fp, G, F, P, pair_f, R, ledger, lptr,
                       lidx)
        _evaluate_into(threaded, bounds_a, bounds_b, member, _CORRECT, dt, marangoni, S1, S0, S1,
                       mass, phase, T, fof, H, nptr, nidx, fp, G, F, P, pair_f, R, ledger, lptr,
                       lidx)
        a_max = 0.0
        for i in range(n):
            if phase[i] != FLUID:
                continue
            if ledger[_L_A2, i] > a_max:
                a_max = ledger[_L_A2, i]
            energy[E_VISCOUS] += ledger[_L_HEAT, i]
            energy[E_DAMPING] += ledger[_L_DAMP, i]
            energy[E_SURFACE_WORK] += ledger[_L_SURF, i]
            energy[E_WALL_WORK] += ledger[_L_WALL, i]
        status, bad = _check(x, z, u, w, rho, phase, fp[FP_RHO0], v_cap, rho_tol, bounds)
        if status != OK:
            return status, bad, s + 1, indptr, indices, rebuilds, math.sqrt(a_max), 0.0
        indptr, indices, rebuilt = rebuild_if_needed(x, z, x_ref, z_ref, reach, skin, indptr,
                                                     indices, False)
        if rebuilt:  # the only allocations inside the loop: the new lists and their cache
            rebuilds += 1
            lptr, lidx, nptr, nidx, bounds_a, bounds_b = _evaluation_rows(
                indptr, indices, phase, x_ref, z_ref, near, fp, n_threads)
            P = (P[0], np.zeros(nidx.shape[0], dtype=np.int64))
            pair_f = np.zeros(nidx.shape[0])
    v2 = 0.0
    for i in range(n):
        if phase[i] == FLUID:
            v2 = max(v2, u[i] * u[i] + w[i] * w[i])
    return OK, -1, n_steps, indptr, indices, rebuilds, math.sqrt(a_max), math.sqrt(v2)


@nb.njit(cache=True)
def mechanical_energy(x, z, u, w, rho, mass, phase, fp):
    """(kinetic, gravitational potential -m g.r, compression) energy of the fluid, J/m."""
    ke = 0.0
    pe = 0.0
    el = 0.0
    for i in range(x.shape[0]):
        if phase[i] != FLUID:
            continue
        ke += 0.5 * mass[i] * (u[i] * u[i] + w[i] * w[i])
        pe -= mass[i] * (fp[FP_GX] * x[i] + fp[FP_GZ] * z[i])
        el += mass[i] * elastic_energy(rho[i], fp)
    return ke, pe, el


@dataclass
class FlowState:
    """Particles of a flow problem (SI, extensive quantities per metre out of plane).

    ``phase`` is :data:`.fluid.FLUID` (moves) or :data:`.fluid.WALL` (static);
    ``T`` (K) and ``fof`` (-) are inputs held over a call of :func:`run`; ``H``
    (J/kg) receives the viscous and damping heat.
    """

    x: np.ndarray
    z: np.ndarray
    mass: np.ndarray
    phase: np.ndarray
    dx: float
    h: float
    params: FluidParams
    u: np.ndarray | None = None
    w: np.ndarray | None = None
    rho: np.ndarray | None = None
    T: np.ndarray | None = None
    fof: np.ndarray | None = None
    H: np.ndarray | None = None
    skin: float | None = None
    bounds: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        n = self.x.size
        # own copies: the integrator moves the particles in place
        self.x = np.array(self.x, dtype=np.float64)
        self.z = np.array(self.z, dtype=np.float64)
        self.mass = np.array(self.mass, dtype=np.float64)
        self.phase = np.array(self.phase, dtype=np.int8)
        for name, default in (("u", 0.0), ("w", 0.0), ("rho", self.params.density),
                              ("T", self.params.surface_tension_temperature), ("fof", 1.0),
                              ("H", 0.0)):
            v = getattr(self, name)
            setattr(self, name, np.full(n, default) if v is None
                    else np.ascontiguousarray(v, dtype=np.float64).copy())
        self.fp = self.params.array(self.dx, self.h)
        self.skin = DEFAULT_SKIN * self.h if self.skin is None else float(self.skin)
        if self.bounds is None:
            pad = 10.0 * self.h
            self.bounds = (self.x.min() - pad, self.x.max() + pad, self.z.min() - pad,
                           self.z.max() + pad)
        self.x_ref = self.x.copy()
        self.z_ref = self.z.copy()
        self.indptr = np.zeros(n + 1, dtype=np.int64)
        self.indices = np.zeros(0, dtype=np.int64)
        # the lists reach the longest interaction (2h, or 2H of the mean-field cohesion)
        self.reach = self.params.list_radius(self.h, self.dx)
        self.indptr, self.indices, _ = rebuild_if_needed(
            self.x, self.z, self.x_ref, self.z_ref, self.reach, self.skin, self.indptr,
            self.indices, True)
        self.energy = np.zeros(N_ENERGY)
        self.time = 0.0
        self.steps = 0
        self.rebuilds = 1
        self.a_max = 0.0
        self.v_max = 0.0
        self.steps_by_limit: dict[str, int] = {}

    @property
    def fluid(self) -> np.ndarray:
        """Boolean mask of the fluid particles."""
        return self.phase == FLUID

    def mechanical_energy(self) -> tuple[float, float, float]:
        """(kinetic, gravitational, compression) energy of the fluid, J/m."""
        return mechanical_energy(self.x, self.z, self.u, self.w, self.rho, self.mass, self.phase,
                                 self.fp)

    def fields(self, mechanical_pressure: bool = True) -> dict:
        """Pressure (Pa; ``p_mech`` the mechanical pressure of the Laplace law: the
        equation of state's plus the mean-field pair force's virial,
        :func:`.mean_field.virial_pressure`, which vanishes on a uniform liquid), kernel sum c (-),
        normals, reliability and curvature (1/m) of the current state (one evaluation of
        the equations; walls get their diagnostic pressure, extrapolated from the fluid).
        ``mechanical_pressure=False`` leaves ``p_mech`` out (the virial is a diagnostic
        summed pair by pair in Python: the costliest part of a call)."""
        n = self.x.size
        out = {k: np.zeros(n) for k in ("vol", "p", "ug", "wg", "c", "gcx", "gcz", "nx", "nz",
                                        "kappa", "gtx", "gtz", "drho", "au", "aw", "sx", "sz",
                                        "q", "pw")}
        reliable = np.zeros(n, dtype=np.int8)
        member = (self.phase == FLUID).astype(np.int8)
        rho = self.rho.copy()
        evaluate(self.x, self.z, self.u, self.w, rho, self.mass, self.phase, self.T, self.indptr,
                 self.indices, self.fp, self.fp[FP_DSIG] != 0.0, out["vol"], out["p"], out["ug"],
                 out["wg"], out["c"], out["gcx"], out["gcz"], out["nx"], out["nz"], reliable,
                 member, out["kappa"], out["gtx"], out["gtz"], out["drho"], out["au"], out["aw"],
                 out["sx"], out["sz"], out["q"], out["pw"])
        out["reliable"] = reliable.astype(bool)
        out["rho"] = rho
        if not mechanical_pressure:
            return out
        out["p_mech"] = out["p"].copy()
        if self.fp[FP_MFA] != 0.0:
            out["p_mech"] += virial_pressure(self.x, self.z, self.mass, out["vol"],
                                             self.fp[FP_MFA], self.fp[FP_MFH], self.fp[FP_MFB])
        return out

    def prime(self) -> None:
        """Set ``a_max`` (m/s^2) from the accelerations of the current state: the force
        limit needs them before the first step (:func:`run` does this at step 0)."""
        f = self.fields(mechanical_pressure=False)
        fl = self.fluid
        self.a_max = float(np.sqrt(np.max(f["au"][fl] ** 2 + f["aw"][fl] ** 2))) if fl.any() \
            else 0.0

    def limits(self) -> dict[str, float]:
        """Flow time-step limits (s) of the current state (:func:`.stability.flow_dt_limits`)."""
        fp = self.fp
        return flow_dt_limits(self.h, fp[FP_C0], self.v_max, fp[FP_MU] / fp[FP_RHO0], fp[FP_RHO0],
                              abs(fp[FP_SIG0]), self.a_max)


def run(state: FlowState, t_end: float, safety: float = 1.0, chunk: int = 20,
        v_cap: float | None = None, rho_tol: float = 0.1, dt: float | None = None) -> FlowState:
    """Advance ``state`` by ``t_end`` (s) in chunks of at most ``chunk`` steps, the step
    chosen before each chunk as ``safety`` x the binding flow limit (or the forced ``dt``).

    Raises :class:`.stability.StabilityError` naming the step, the binding limit and the
    particle if the divergence guard trips (speed cap ``v_cap``, default c0).
    """
    fp = state.fp
    v_cap = fp[FP_C0] if v_cap is None else v_cap
    bounds = np.asarray(state.bounds, dtype=np.float64)
    t_goal = state.time + t_end
    if state.steps == 0:
        state.prime()
    while state.time < t_goal * (1.0 - 1e-12):
        name, limit = binding_limit(state.limits())
        step = safety * limit if dt is None else dt
        n = max(1, min(chunk, math.ceil((t_goal - state.time) / step)))
        step = min(step, (t_goal - state.time) / n)
        status, bad, done, state.indptr, state.indices, rb, a_max, v_max = advance(
            state.x, state.z, state.u, state.w, state.rho, state.H, state.mass, state.phase,
            state.T, state.fof, fp, step, n, state.skin, state.x_ref, state.z_ref, state.indptr,
            state.indices, v_cap, rho_tol, bounds, state.energy, state.reach)
        state.rebuilds += rb
        state.steps += done
        state.time += done * step
        state.steps_by_limit[name] = state.steps_by_limit.get(name, 0) + done
        if status != OK:
            raise StabilityError(
                f"flow diverged at step {state.steps} (t = {state.time:.6e} s): particle {bad} "
                f"at (x, z) = ({state.x[bad] * 1e6:.2f}, {state.z[bad] * 1e6:.2f}) um has "
                f"{_WHAT[status]}; time step dt = {step:.4e} s against the binding "
                f"{name} limit {limit:.4e} s (ratio {step / limit:.2f})")
        state.a_max = a_max
        state.v_max = v_max
    return state


__all__ = ["FLUID", "WALL", "FlowState", "run", "advance", "evaluate", "mechanical_energy"]
