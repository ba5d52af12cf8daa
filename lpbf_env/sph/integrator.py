"""Time integration of the thermal equations: forward Euler on the enthalpy.

One call of :func:`advance` runs a stretch of constant laser power (a control
segment of the scan, or the cooling phase) entirely inside Numba, so the
Python overhead is per segment, not per step. Each step:

1. T, k <- H                     (:func:`.thermal.update_properties`)
2. base-plate flux bookkeeping   (:func:`.thermal.fixed_boundary_power`)
3. H += dt * conduction          (:func:`.thermal.conduction_update`)
4. H += dt * laser source        (:func:`.thermal.laser_deposit`, beam at mid-step)
5. H -= dt * surface losses      (:func:`.thermal.surface_losses`)

All right-hand sides use the temperatures of the start of the step. Steps 3 and 1 of
the next step share one pass over the particles
(:func:`.thermal.conduction_and_properties`, into a second set of T, k and kind that
the next step then reads), and only the particles the source and the losses change
afterwards (the columns under the beam, the columns' top particles) are recomputed:
the same values as two passes, bit for bit, at one pass. Every
``check_every`` steps, and once more on the state a call returns, the temperatures
are checked (finite, not below ``t_lo``, not above ``t_hi``); the first offending
particle stops the run and is returned to the caller, which raises
:class:`.stability.StabilityError`.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .melt_pool import melt_pool_sample
from .thermal import (
    FIXED,
    beam_columns,
    conduction_and_properties,
    fixed_boundary_power,
    laser_deposit,
    surface_losses,
    update_properties,
    update_properties_range,
)

OK, NONFINITE, TOO_COLD, TOO_HOT = 0, 1, 2, 3

# entries of the energy array :func:`advance` accumulates (J per metre out of plane): the laser
# input, the surface losses (radiation and convection), the outflow into the base plate
E_LASER, E_LOSSES, E_BASE_PLATE = range(3)
N_ENERGY = 3


@nb.njit(cache=True)
def _check(T, kind, t_lo, t_hi):
    for i in range(T.shape[0]):
        if kind[i] == FIXED:
            continue
        Ti = T[i]
        if not np.isfinite(Ti):
            return NONFINITE, i
        if Ti < t_lo:
            return TOO_COLD, i
        if Ti > t_hi:
            return TOO_HOT, i
    return OK, -1


@nb.njit(cache=True)
def advance(H, T, k, kind, grain, mass, z, ix, iz, indptr, indices, G, fixed_idx, top_idx, col_x,
            col_ptr, mat, dt, n_steps, t0, x_laser0, speed, line_power, beam_radius, beta, dx,
            emissivity, h_conv, t_amb, trace_stride, step0, trace, trace_pos, t_lo, t_hi,
            check_every, energy, fresh=False):
    """Advance ``n_steps`` steps of ``dt`` (s) at constant absorbed ``line_power`` (W/m).

    ``trace`` (n, 5) receives rows (t s, depth cells, length cells, peak T K, beam x m)
    every ``trace_stride`` global steps from row ``trace_pos``; on return T, k and kind
    are those of the final H (the next step's properties); ``energy``
    (:data:`N_ENERGY`,) accumulates laser input, surface losses and base-plate outflow (J/m; entries
    :data:`E_LASER`, :data:`E_LOSSES`, :data:`E_BASE_PLATE`).
    ``fresh``: T, k and kind are already those of H (a call that follows one that
    returned them, where only particles whose properties the caller updated changed H);
    the first pass over every particle is then skipped, which changes nothing (the
    properties are a function of H and the kind, and applying them twice gives the
    same). Returns (status, particle, global step at failure, new trace_pos).
    """
    if n_steps <= 0:
        return OK, -1, step0, trace_pos
    # this step's properties (Ta, ka, kinda) and the next step's (Tb, kb, kindb): the
    # caller's arrays and a scratch set, swapped after every step
    Ta, ka, kinda = T, k, kind
    Tb, kb, kindb = np.empty_like(T), np.empty_like(k), kind.copy()
    swapped = False
    if not fresh:
        update_properties(H, kind, mat, T, k)
    for s in range(n_steps):
        gstep = step0 + s
        t = t0 + s * dt
        if check_every > 0 and gstep % check_every == 0:
            status, bad = _check(Ta, kinda, t_lo, t_hi)
            if status != OK:
                _into_callers(swapped, Ta, ka, kinda, T, k, kind)
                return status, bad, gstep, trace_pos
        energy[E_BASE_PLATE] += dt * fixed_boundary_power(fixed_idx, indptr, indices, G, Ta,
                                                          ka, kinda, mat)
        conduction_and_properties(indptr, indices, G, Ta, ka, mass, kinda, grain, mat, dt, H,
                                  Tb, kb, kindb)
        xl = x_laser0 + speed * (s + 0.5) * dt
        energy[E_LASER] += dt * laser_deposit(xl, line_power, beam_radius, beta, dx, col_x,
                                              col_ptr, z, kinda, mass, dt, H)
        energy[E_LOSSES] += dt * surface_losses(top_idx, Ta, mass, dx, emissivity, h_conv,
                                                t_amb, dt, H)
        # the particles the source and the losses changed after the pass
        if line_power > 0.0:
            c_lo, c_hi = beam_columns(xl, beam_radius, col_x)
            if c_hi > c_lo:
                update_properties_range(col_ptr[c_lo], col_ptr[c_hi], H, kinda, mat, Tb, kb,
                                        kindb)
        for q in range(top_idx.shape[0]):
            i = top_idx[q]
            update_properties_range(i, i + 1, H, kinda, mat, Tb, kb, kindb)
        Ta, Tb = Tb, Ta
        ka, kb = kb, ka
        kinda, kindb = kindb, kinda
        swapped = not swapped
        if trace_stride > 0 and (gstep + 1) % trace_stride == 0 and trace_pos < trace.shape[0]:
            d, l, tp = melt_pool_sample(H, mat, ix, iz, kinda)
            trace[trace_pos, 0] = t + dt
            trace[trace_pos, 1] = d
            trace[trace_pos, 2] = l
            trace[trace_pos, 3] = tp
            trace[trace_pos, 4] = x_laser0 + speed * (s + 1) * dt
            trace_pos += 1
    _into_callers(swapped, Ta, ka, kinda, T, k, kind)
    # the state the call returns is checked too: a run shorter than ``check_every``, or
    # one whose last steps fall between two checks, would otherwise hand on a
    # non-finite field unnoticed
    if check_every > 0:
        status, bad = _check(T, kind, t_lo, t_hi)
        if status != OK:
            return status, bad, step0 + n_steps, trace_pos
    return OK, -1, step0 + n_steps, trace_pos


@nb.njit(cache=True)
def _into_callers(swapped, Ta, ka, kinda, T, k, kind):
    # the last properties computed (of the final H), into the caller's arrays
    if swapped:
        T[:] = Ta
        k[:] = ka
        kind[:] = kinda


def advance_set(parts, mat, dt, n_steps, t0, x0, speed, line_power, beam_radius, beta,
                emissivity, h_conv, t_amb, trace_stride, step0, trace, trace_pos, t_lo, t_hi,
                check_every, energy, z_laser=None, fresh=False):
    """:func:`advance` on the arrays of a :class:`.particles.ParticleSet` (same arguments
    and return value, with the particle state and derived structures taken from ``parts``).
    ``z_laser`` (m, per particle): the heights the laser measures its Beer-Lambert
    depth from (default the particles' z; moving particles pass their metal heights,
    :meth:`.thermofluid.MovingParticleSet._heights`). ``fresh``: see :func:`advance`."""
    return advance(
        parts.H, parts.T, parts.k, parts.kind, parts.grain, parts.mass,
        parts.z if z_laser is None else z_laser, parts.ix, parts.iz,
        parts.indptr, parts.indices, parts.G, parts.fixed_idx, parts.top_idx, parts.col_x,
        parts.col_ptr, mat, dt, n_steps, t0, x0, speed, line_power, beam_radius, beta,
        parts.dx, emissivity, h_conv, t_amb, trace_stride, step0, trace, trace_pos, t_lo, t_hi,
        check_every, energy, fresh)
