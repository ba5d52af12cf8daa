"""Rainfall DEM of a powder layer: rigid, frictionless discs falling onto the part.

The paper's powder module ("Powder Layer Generation Module"): grains created
above the part fall under gravity onto the previous, solidified track; every
grain is one rigid body; grain-grain and grain-part contacts are a non-linear
Hertzian spring-dashpot without friction; the module runs for 1 s so that the
bed settles; grains leaving the substrate's side walls are deleted. This module
builds that bed once, for every fidelity: :func:`settle_layer` returns a
:class:`Bed` of discs (centres and radii, m). The thermal fidelity turns the
bed's metal above each lattice column into consolidated-equivalent rows
(:func:`lpbf_env.sph.powder.bed_rows`); the thermo-fluid fidelity fills the
discs with SPH particles.

Model (SI units)
----------------
* Grains are circles in the plane with the mass and the contact law of the
  sphere of the same diameter (the usual 2D choice, docs/physics.md): m = rho pi d^3 / 6.
* Normal contact (Hertz, sphere on sphere), overlap delta = r_i + r_j - |x_i - x_j|:

      F_n = k delta^(3/2) - alpha sqrt(m* k) delta^(1/4) v_n,   k = (4/3) E* sqrt(R*),

  R* = r_i r_j / (r_i + r_j), m* = m_i m_j / (m_i + m_j), v_n the normal
  relative velocity (positive when separating), E* = E / (2 (1 - nu^2)) for two
  grains of the same material (Johnson, *Contact Mechanics*, 1985).
  The damping is the form of Tsuji, Tanaka and Ishida 1992 (Powder Technol.
  71:239), whose restitution e does not depend on the impact speed; its
  coefficient follows from e by the closed form of Antypov and Elliott 2011
  (EPL 94:50004):

      alpha = sqrt(5) (-ln e) / sqrt(pi^2 + ln^2 e).

  The force is not clipped at zero (the closed form is for the unclipped law);
  the pull it allows at the very end of a contact vanishes with delta^(1/4).
* The part (top of the part and of the substrate as it stands after the previous
  layer, *not* a flat line) is the set of its exposed surface particles, discs
  of diameter dx at their lattice positions, fixed. A grain touches them with
  its rim: the outer ones of the SPH particles (diameter dx) that fill it on a
  lattice, stretched to touch its circle (:func:`.grains.grain_particles`), each contact
  with the same Hertz law (m* = grain mass). This is the paper's grain, a rigid
  body made of SPH particles, on the paper's particle-made substrate: the bumps
  of both hold a grain where it lands, where a smooth frictionless disc on a
  flat substrate would slide on until it left through a side wall.
* No friction (the paper): every contact force is normal to its pair. Grain-grain
  contacts are between the smooth discs (central, no torque); rim contacts are
  off-centre, so they turn the grain (moment of inertia of the sphere, 2/5 m r^2).
* Side walls at x = 0 and x = L (the substrate's ends). The paper deletes the
  grains that leave them; with frictionless grains on a part whose ends are
  not levelled by a melt flow (the thermal fidelity), that empties the ends of
  the part layer after layer (:mod:`lpbf_env.sph.powder`). By default
  (``PowderConfig.side_walls="hold"``, ``closed_box=True`` here) the walls hold
  the bed instead, as the powder around the part does on a machine: a plane
  with the Hertz law of a sphere on a plane and the same damping.
  ``side_walls="delete"`` is the paper's reading: a grain whose centre leaves
  [0, L] is deleted.
* A softened modulus E_eff = ``stiffness_scale`` x E (standard DEM practice,
  it lengthens the contact time and so the time step). Ten times stiffer
  (1e-4 E to 1e-3 E) changes the bulk packing of a poured bed by 0.5 % (mean
  of 4 seeds) and the area fraction of the first layer on the plant's 2 mm
  substrate by 0.4 % (mean of 8 seeds, standard error of the difference
  0.8 %; ``tests/test_dem.py -m slow``).
* Time step: dt = t_c / ``contact_steps``, t_c the Hertz contact time
  2.87 (m*^2 / (R* E*^2 v))^(1/5) (Johnson 1985) of the stiffest pair (a rim
  particle with the grain's effective mass at the longest lever arm, or two
  grains) at the largest impact speed of the fall, v = sqrt(2 g H) with H the
  highest drop; ``contact_steps = 20`` (docs/physics.md: 1/20-1/50 of t_c).
  Integration: velocity Verlet, the damping evaluated at the half-step velocity.
  Cost per step: the grains are kept sorted along x (an insertion sort of the
  previous order, linear), grain pairs are found by a sweep of that order and
  surface particles by a walk along the sorted surface; a rim particle is
  tested against a surface particle only if its distance from the grain's
  centre lets it reach it.
* Settling: the run stops when the translational kinetic energy per grain falls
  below ``ke_tolerance`` x m g d (d, m: mean grain diameter and mass); spin is left
  out because a frictionless disc resting on other discs feels no torque and keeps
  any spin it had, without moving the bed. Checked every
  ``CHECK_EVERY`` steps once the highest grain has had the time to fall to the
  part, or at ``settle_time`` (the paper's 1 s), which raises
  :class:`SettlingError`.

Rainfall and layer height
-------------------------
Grains are created at seeded random, non-overlapping positions in a cloud above
the part (area fraction 0.4), at rest. Their number fills the gap between the
part and the recoat plane at the random close packing of discs,
N = ceil(0.84 A_gap / a_grain), A_gap = int max(z_plane - z_surface(x), 0) dx
(0.84: O'Hern, Silbert, Liu and Nagel 2003, PRE 68:011306), over the whole
track, low ends included: with walls that hold, frictionless grains flow into
every low of the part, so a low part top is refilled. After settling the
recoater (a blade at the recoat plane) removes every grain whose centre lies
above the plane: a blade cannot hold back a grain that stands mostly above it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from ..config import PowderConfig
from .grains import rim_particles

GRAVITY = 9.80665
"""Standard gravity, m/s^2 (CGPM 1901, exact)."""

RCP_2D = 0.84
"""Random close packing area fraction of discs, the fill rule of the rainfall
(O'Hern, Silbert, Liu and Nagel 2003, PRE 68:011306: 0.84 for bidisperse discs)."""

CLOUD_FRACTION = 0.4
"""Area fraction of the grain cloud at creation (dilute, so grains fall apart)."""

CHECK_EVERY = 200
"""Steps between two checks of the settling criterion."""

CHUNK_WORK = 2_000_000
"""Grain-steps per Numba call of the settling (a fraction of a second): Ctrl-C is handled
between two calls."""

OK, SETTLED, NOT_SETTLED, DIVERGED = 0, 1, 2, 3


class SettlingError(RuntimeError):
    """The bed did not settle within ``settle_time``; no layer was built."""


def restitution_damping(e: float) -> float:
    """alpha (-) of the Tsuji damping for a restitution e in (0, 1] (Antypov and Elliott 2011)."""
    if not 0.0 < e <= 1.0:
        raise ValueError(f"restitution={e} must be in (0, 1]")
    if e == 1.0:
        return 0.0
    le = math.log(e)
    return math.sqrt(5.0) * (-le) / math.sqrt(math.pi ** 2 + le * le)


def effective_modulus(cfg: PowderConfig) -> float:
    """E* (Pa) of a contact between two bodies of the powder's material, softened."""
    return cfg.stiffness_scale * cfg.youngs_modulus / (2.0 * (1.0 - cfg.poisson_ratio ** 2))


def hertz_contact_time(m_eff: float, r_eff: float, e_eff: float, v: float) -> float:
    """Duration (s) of an undamped Hertz impact at speed ``v`` (m/s):
    2.87 (m*^2 / (R* E*^2 v))^(1/5) (Johnson 1985)."""
    return 2.87 * (m_eff ** 2 / (r_eff * e_eff ** 2 * v)) ** 0.2


def verlet_dt_limit(m_eff: float, r_eff: float, e_eff: float, v: float,
                    alpha: float = 0.0) -> float:
    """Computed stability limit (s) of the velocity-Verlet step on a Hertz impact at ``v``
    (m/s), with the Tsuji damping ``alpha`` (-, :func:`restitution_damping`).

    The contact linearised where it is stiffest: omega_max^2 = (dF/d delta) / m* at the
    largest overlap of the undamped impact, delta_max = (5 m* v^2 / (4 k))^(2/5),
    F = k delta^(3/2), k = 4/3 E* sqrt(R*), dF/d delta = 1.5 k sqrt(delta). Undamped,
    Verlet is stable for omega dt < 2 (Hairer, Lubich and Wanner 2003, Acta Numerica
    12:399). The damping force alpha sqrt(m* k) delta^(1/4) v_n is a damping ratio
    zeta = alpha / (2 sqrt(1.5)) on that oscillator, and with the damping taken at the
    half-step velocity (as :func:`_run_chunk` does) the eigenvalues of one step stay in
    the unit circle for omega dt < 2 (sqrt(1 + zeta^2) - zeta): 0.823 of the undamped
    bound at the plant's e = 0.5. The plant's step t_c / 20 is 0.122 of it (t_c is
    2.02 x the undamped bound, whatever m*, R*, E* and v)."""
    k = 4.0 / 3.0 * e_eff * math.sqrt(r_eff)
    delta = (5.0 * m_eff * v * v / (4.0 * k)) ** 0.4
    zeta = alpha / (2.0 * math.sqrt(1.5))
    return (2.0 * (math.sqrt(1.0 + zeta * zeta) - zeta)
            / math.sqrt(1.5 * k * math.sqrt(delta) / m_eff))


@dataclass
class Bed:
    """A settled powder layer: discs in the plane of the slice. SI units.

    Attributes:
        x, z: centres, m (x along the track from the substrate's left end, z up
            from the substrate's top), float64 (n,).
        radius: m, float64 (n,).
        layer: index of the print layer each grain belongs to, int (n,).
        theta, omega: orientation (rad) of each grain's particle pattern
            (:func:`.grains.grain_particles`) and angular velocity (rad/s).
        stats: what the settling did (grains rained, deleted at the walls,
            removed by the recoater, steps, simulated time, dt, contacts,
            kinetic energy per grain at the end, largest overlap, wall time).
    """

    x: np.ndarray
    z: np.ndarray
    radius: np.ndarray
    layer: np.ndarray
    theta: np.ndarray = field(default_factory=lambda: np.zeros(0))
    omega: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stats: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    @property
    def centres(self) -> np.ndarray:
        """(n, 2) array of (x, z) centres, m."""
        return np.column_stack([self.x, self.z])

    def area(self) -> float:
        """Metal area of the bed per metre out of plane, m^2 (sum of pi r^2)."""
        return float(np.sum(np.pi * self.radius ** 2))

    def max_overlap(self) -> float:
        """Largest grain-grain overlap (m)."""
        return float(_max_pair_overlap(self.x, self.z, self.radius))


# --------------------------------------------------------------------------- surface
def exposed_surface(col_x: np.ndarray, col_top: np.ndarray, dx: float) -> tuple:
    """Exposed surface particles of a lattice part.

    ``col_x`` (m): centres of the columns; ``col_top`` (m): z of the centre of
    the top particle of every column. A column exposes its top particle and, on
    its sides, every particle above the lower of its neighbours' tops. Returns
    (x, z, r) of those particles, sorted by x (m).
    """
    n = col_x.size
    left = np.concatenate([[col_top[0]], col_top[:-1]])
    right = np.concatenate([col_top[1:], [col_top[-1]]])
    low = np.minimum(np.minimum(left, right), col_top)
    count = np.rint((col_top - low) / dx).astype(np.int64) + 1
    xs = np.repeat(col_x, count)
    offs = np.concatenate([np.arange(c) for c in count]) if n else np.zeros(0)
    zs = np.repeat(col_top, count) - offs * dx
    return xs, zs, np.full(xs.size, 0.5 * dx)


# --------------------------------------------------------------------------- kernels
@nb.njit(cache=True)
def _max_pair_overlap(x, z, r):
    best = 0.0
    n = x.shape[0]
    order = np.argsort(x)
    rmax = r.max() if n else 0.0
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            if x[j] - x[i] > r[i] + rmax:
                break
            d = math.hypot(x[i] - x[j], z[i] - z[j])
            ov = r[i] + r[j] - d
            if ov > best:
                best = ov
    return best


@nb.njit(cache=True)
def _sort_order(x, order):
    """Bring ``order`` (a permutation) to the ascending order of x, in place, by
    insertion sort: O(n) for the nearly sorted order of the previous step. Ties keep
    their previous order, so the result does not depend on the sort's history for
    distinct x."""
    for a in range(1, order.shape[0]):
        k = order[a]
        xk = x[k]
        b = a - 1
        while b >= 0 and x[order[b]] > xk:
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = k


@nb.njit(cache=True)
def _forces(x, z, vx, vz, th, om, r, m, alive, rim_ptr, rim_bx, rim_bz, a_rim, sx, sz, sr,
            estar, alpha, g, walls, x_lo, x_hi, fx, fz, tq, order, wx, wz, rim_r):
    """Gravity and contact forces (N) and torques (N m) on every grain, gathered per grain.

    Grain-grain: smooth discs. Grain-surface: the grain's rim particles (radius
    ``a_rim``, body-frame offsets ``rim_bx, rim_bz`` (m) in rows ``rim_ptr[i]:rim_ptr[i+1]``,
    turned by ``th[i]``) against the surface particles. With ``walls`` the planes
    x = x_lo and x = x_hi push back with the Hertz law of a sphere on a plane (walls
    that hold the bed; otherwise :func:`_run` deletes grains leaving). ``order``: a permutation of
    the grains, sorted here by x (kept between calls, so the sort is linear);
    ``wx, wz``: scratch of the longest rim; ``rim_r``: distance (m) of every rim
    particle from its grain's centre, each grain's rim sorted by it, farthest
    first, so the rim loop stops at the first particle too close to the centre to
    reach the surface particle. Grains are visited in x order, so the
    first surface particle within a grain's reach is found by a short walk from the
    previous grain's. Returns (contacts, largest overlap m, elastic energy J).
    """
    n = x.shape[0]
    _sort_order(x, order)
    rmax = 0.0
    for i in range(n):
        if alive[i] and r[i] > rmax:
            rmax = r[i]
    srmax = sr.max() if sr.shape[0] else 0.0
    ns = sx.shape[0]
    lo = 0
    contacts = 0
    max_ov = 0.0
    e_el = 0.0
    for a0 in range(n):
        i = order[a0]
        fx[i] = 0.0
        fz[i] = 0.0
        tq[i] = 0.0
        if not alive[i]:
            continue
        fz[i] = -m[i] * g
        # grain-grain: sweep the x-sorted list both ways
        for direction in (-1, 1):
            b = a0 + direction
            while 0 <= b < n:
                j = order[b]
                if abs(x[j] - x[i]) > r[i] + rmax:
                    break
                b += direction
                if not alive[j]:
                    continue
                ddx = x[i] - x[j]
                ddz = z[i] - z[j]
                d = math.sqrt(ddx * ddx + ddz * ddz)
                ov = r[i] + r[j] - d
                if ov <= 0.0 or d == 0.0:
                    continue
                nx = ddx / d
                nz = ddz / d
                reff = r[i] * r[j] / (r[i] + r[j])
                meff = m[i] * m[j] / (m[i] + m[j])
                k = 4.0 / 3.0 * estar * math.sqrt(reff)
                vn = (vx[i] - vx[j]) * nx + (vz[i] - vz[j]) * nz
                sq = math.sqrt(ov)
                f = k * ov * sq - alpha * math.sqrt(meff * k * sq) * vn
                fx[i] += f * nx
                fz[i] += f * nz
                if j > i:
                    contacts += 1
                    e_el += 0.4 * k * ov * ov * sq
                if ov > max_ov:
                    max_ov = ov
        if walls:
            for side in (-1.0, 1.0):
                ov = r[i] - (x[i] - x_lo) if side < 0 else r[i] - (x_hi - x[i])
                if ov > 0.0:
                    k = 4.0 / 3.0 * estar * math.sqrt(r[i])
                    sq = math.sqrt(ov)
                    f = k * ov * sq + alpha * math.sqrt(m[i] * k * sq) * side * vx[i]
                    fx[i] -= side * f
                    contacts += 1
                    e_el += 0.4 * k * ov * ov * sq
        # grain-surface: the rim particles against every surface particle within reach
        # x[i] - r[i] - srmax need not grow with a0 (radii differ): step back if needed
        left = x[i] - r[i] - srmax
        while lo > 0 and sx[lo - 1] >= left:
            lo -= 1
        while lo < ns and sx[lo] < left:
            lo += 1
        turned = False
        for s in range(lo, ns):
            if sx[s] > x[i] + r[i] + srmax:
                break
            cx = sx[s] - x[i]
            cz = sz[s] - z[i]
            dc2 = cx * cx + cz * cz
            if dc2 >= (r[i] + sr[s]) ** 2:
                continue
            reach = a_rim + sr[s]
            near = math.sqrt(dc2) - reach  # |p| <= near: the rim particle cannot touch
            if not turned:  # world-frame rim offsets, once per grain and step
                cth = math.cos(th[i])
                sth = math.sin(th[i])
                for q in range(rim_ptr[i], rim_ptr[i + 1]):
                    wx[q - rim_ptr[i]] = cth * rim_bx[q] - sth * rim_bz[q]
                    wz[q - rim_ptr[i]] = sth * rim_bx[q] + cth * rim_bz[q]
                turned = True
            for q in range(rim_ptr[i + 1] - rim_ptr[i]):
                if rim_r[rim_ptr[i] + q] <= near:
                    break
                px = wx[q]
                pz = wz[q]
                ddx = px - cx
                ddz = pz - cz
                d2 = ddx * ddx + ddz * ddz
                if d2 >= reach * reach or d2 == 0.0:
                    continue
                d = math.sqrt(d2)
                ov = a_rim + sr[s] - d
                nx = ddx / d
                nz = ddz / d
                reff = a_rim * sr[s] / (a_rim + sr[s])
                k = 4.0 / 3.0 * estar * math.sqrt(reff)
                # velocity of the rim particle: v + omega x p
                vpx = vx[i] - om[i] * pz
                vpz = vz[i] + om[i] * px
                vn = vpx * nx + vpz * nz
                sq = math.sqrt(ov)
                f = k * ov * sq - alpha * math.sqrt(m[i] * k * sq) * vn
                fx[i] += f * nx
                fz[i] += f * nz
                tq[i] += px * f * nz - pz * f * nx
                contacts += 1
                e_el += 0.4 * k * ov * ov * sq
                if ov > max_ov:
                    max_ov = ov
    return contacts, max_ov, e_el


@nb.njit(cache=True)
def _sorted_rims(rim_ptr, rim_bx, rim_bz):
    """Every grain's rim sorted by distance from the centre, farthest first (see
    :func:`_forces`): copies of (bx, bz) and the distances (m)."""
    rim_r = np.sqrt(rim_bx * rim_bx + rim_bz * rim_bz)
    rim_bx = rim_bx.copy()
    rim_bz = rim_bz.copy()
    for i in range(rim_ptr.shape[0] - 1):
        a, b = rim_ptr[i], rim_ptr[i + 1]
        perm = np.argsort(-rim_r[a:b], kind="mergesort") + a
        rim_bx[a:b] = rim_bx[perm]
        rim_bz[a:b] = rim_bz[perm]
        rim_r[a:b] = rim_r[perm]
    return rim_bx, rim_bz, rim_r


@nb.njit(cache=True)
def _run_chunk(x, z, vx, vz, th, om, r, m, inertia, alive, rim_ptr, rim_bx, rim_bz, a_rim, sx,
               sz, sr, estar, alpha, g, dt, step, step_end, guard_steps, ke_tol, ke_max, walls,
               x_lo, x_hi, hist, fx, fz, tq, order, wx, wz, rim_r, contacts, max_ov, ke,
               deleted, ke_lost):
    """Velocity-Verlet steps ``step`` .. ``step_end`` of :func:`_run` (forces ``fx, fz,
    tq`` of the current state given, and left for the next chunk). Returns (status:
    OK to go on, SETTLED, or DIVERGED on a non-finite kinetic energy or one that, with
    the kinetic energy ``ke_lost`` (J) the deleted grains carried out, exceeds
    ``ke_max`` (J, all grains); step, contacts, ke, max overlap, deleted, ke_lost)."""
    n = x.shape[0]
    while step < step_end:
        for i in range(n):
            if alive[i]:
                vx[i] += 0.5 * dt * fx[i] / m[i]
                vz[i] += 0.5 * dt * fz[i] / m[i]
                om[i] += 0.5 * dt * tq[i] / inertia[i]
                x[i] += dt * vx[i]
                z[i] += dt * vz[i]
                th[i] += dt * om[i]
                if not walls and (x[i] < x_lo or x[i] > x_hi):
                    alive[i] = False
                    deleted += 1
                    ke_lost += 0.5 * m[i] * (vx[i] * vx[i] + vz[i] * vz[i])
        contacts, max_ov, e_el = _forces(x, z, vx, vz, th, om, r, m, alive, rim_ptr, rim_bx,
                                         rim_bz, a_rim, sx, sz, sr, estar, alpha, g, walls,
                                         x_lo, x_hi, fx, fz, tq, order, wx, wz, rim_r)
        for i in range(n):
            if alive[i]:
                vx[i] += 0.5 * dt * fx[i] / m[i]
                vz[i] += 0.5 * dt * fz[i] / m[i]
                om[i] += 0.5 * dt * tq[i] / inertia[i]
        step += 1
        if step - 1 < hist.shape[0]:
            hist[step - 1, 0] = step * dt
            hist[step - 1, 1] = z[0]
            hist[step - 1, 2] = vz[0]
            hist[step - 1, 3] = x[0]
            hist[step - 1, 4] = vx[0]
            hist[step - 1, 5] = e_el
        if step % CHECK_EVERY == 0:
            ke = 0.0
            na = 0
            for i in range(n):
                if alive[i]:
                    ke += 0.5 * m[i] * (vx[i] * vx[i] + vz[i] * vz[i])
                    na += 1
            if not np.isfinite(ke) or ke + ke_lost > ke_max:
                return DIVERGED, step, contacts, ke / max(na, 1), max_ov, deleted, ke_lost
            ke = ke / max(na, 1)
            if step >= guard_steps and ke < ke_tol:
                return SETTLED, step, contacts, ke, max_ov, deleted, ke_lost
    return OK, step, contacts, ke, max_ov, deleted, ke_lost


def _run(x, z, vx, vz, th, om, r, m, inertia, alive, rim_ptr, rim_bx, rim_bz, a_rim, sx, sz, sr,
         estar, alpha, g, dt, max_steps, guard_steps, ke_tol, walls, x_lo, x_hi, hist,
         ke_max=math.inf):
    """Velocity-Verlet DEM until settled or ``max_steps``.

    ``ke_max`` (J): the divergence guard, the largest translational kinetic energy of all
    grains together that the run may reach (the contacts only dissipate and the walls
    store no energy, so the kinetic energy cannot exceed the potential energy the grains
    started with; the kinetic energy a deleted grain carries out counts); above it, or on a
    non-finite value, the run stops with DIVERGED. Checked every ``CHECK_EVERY`` steps and
    on the last step.

    ``hist`` (k, 6), if k > 0, records per step for grain 0: t, z, vz, x, vx,
    elastic energy (J). Returns (status, steps, contacts, ke per grain J,
    max overlap m, deleted at the walls). Runs in Numba calls of about
    ``CHUNK_WORK`` grain-steps (the state carries over exactly, forces included), so
    that Ctrl-C (``KeyboardInterrupt``) is handled between two of them.
    """
    n = x.shape[0]
    fx = np.zeros(n)
    fz = np.zeros(n)
    tq = np.zeros(n)
    order = np.argsort(x)
    nrim = int(np.max(np.diff(rim_ptr))) if n else 0
    wx = np.empty(nrim)
    wz = np.empty(nrim)
    rim_bx, rim_bz, rim_r = _sorted_rims(rim_ptr, rim_bx, rim_bz)
    contacts, max_ov, _ = _forces(x, z, vx, vz, th, om, r, m, alive, rim_ptr, rim_bx, rim_bz,
                                  a_rim, sx, sz, sr, estar, alpha, g, walls, x_lo, x_hi,
                                  fx, fz, tq, order, wx, wz, rim_r)
    deleted = 0
    ke = 0.0
    step = 0
    per_call = max(CHECK_EVERY, int(CHUNK_WORK / max(1, n)) // CHECK_EVERY * CHECK_EVERY)
    ke_lost = 0.0
    while step < max_steps:
        status, step, contacts, ke, max_ov, deleted, ke_lost = _run_chunk(
            x, z, vx, vz, th, om, r, m, inertia, alive, rim_ptr, rim_bx, rim_bz, a_rim, sx, sz,
            sr, estar, alpha, g, dt, step, min(max_steps, step + per_call), guard_steps, ke_tol,
            ke_max, walls, x_lo, x_hi, hist, fx, fz, tq, order, wx, wz, rim_r, contacts, max_ov,
            ke, deleted, ke_lost)
        if status != OK:
            return status, step, contacts, ke, max_ov, deleted
    # the last step, whatever CHECK_EVERY: a short run must not end unchecked
    live = alive.astype(bool)
    ke_all = float(np.sum(0.5 * m[live] * (vx[live] ** 2 + vz[live] ** 2)))
    ke = ke_all / max(int(live.sum()), 1)
    if not np.isfinite(ke_all) or ke_all + ke_lost > ke_max:
        return DIVERGED, step, contacts, ke, max_ov, deleted
    return NOT_SETTLED, step, contacts, ke, max_ov, deleted


# --------------------------------------------------------------------------- rainfall
def _rim_tables(radii: np.ndarray, dx: float) -> tuple:
    """CSR of the rim particles of every grain (rim_ptr, bx, bz), one pattern per radius."""
    cache: dict = {}
    parts = []
    for rad in radii:
        key = float(rad)
        if key not in cache:
            cache[key] = rim_particles(key, dx)
        parts.append(cache[key])
    ptr = np.zeros(len(parts) + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([p.shape[0] for p in parts])
    allp = np.concatenate(parts) if parts else np.zeros((0, 2))
    return ptr, np.ascontiguousarray(allp[:, 0]), np.ascontiguousarray(allp[:, 1])


def grain_diameters(rng: np.random.Generator, n: int, cfg: PowderConfig) -> np.ndarray:
    """n grain diameters (m): ``grain_diameter``, or a normal law of relative standard
    deviation ``diameter_std`` truncated at +-2 standard deviations."""
    d0 = cfg.grain_diameter
    if cfg.diameter_std <= 0.0:
        return np.full(n, d0)
    out = np.empty(0)
    while out.size < n:
        draw = rng.normal(1.0, cfg.diameter_std, 2 * n)
        draw = draw[np.abs(draw - 1.0) <= 2.0 * cfg.diameter_std]
        out = np.concatenate([out, draw])
    return d0 * out[:n]


def _surface_height(xq, sx, sz, sr):
    """Top of the surface particles (m) at each query x (m): max over particles of the
    disc top, the grid of columns being dense enough for the grain-count rule."""
    order = np.argsort(sx)
    sx, sz, sr = sx[order], sz[order], sr[order]
    idx = np.clip(np.searchsorted(sx, xq), 0, sx.size - 1)
    out = np.full(xq.shape, -np.inf)
    for shift in (-1, 0, 1):
        j = np.clip(idx + shift, 0, sx.size - 1)
        out = np.maximum(out, sz[j] + sr[j])
    return out


def _rain(rng, n, diam, x_lo, x_hi, z_base):
    """Random sequential placement of n discs in a box above z_base (m)."""
    r = 0.5 * diam
    width = x_hi - x_lo
    height = max(2.0 * diam.max(), np.sum(np.pi * r ** 2) / (CLOUD_FRACTION * width))
    x = np.empty(n)
    z = np.empty(n)
    placed = 0
    tries = 0
    while placed < n:
        tries += 1
        if tries > 2000 * n:
            height *= 1.5  # too dense for random placement: give the cloud more room
            tries = 0
        xi = rng.uniform(x_lo + r[placed], x_hi - r[placed])
        zi = z_base + r[placed] + rng.uniform(0.0, height)
        if placed:
            d2 = (x[:placed] - xi) ** 2 + (z[:placed] - zi) ** 2
            if np.any(d2 < (r[:placed] + r[placed]) ** 2):
                continue
        x[placed], z[placed] = xi, zi
        placed += 1
    return x, z


def settle_layer(rng: np.random.Generator, surface_x: np.ndarray, surface_z: np.ndarray,
                 surface_r: np.ndarray, recoat_level: float, track_length: float,
                 cfg: PowderConfig, density: float, particle_spacing: float, layer: int = 0,
                 closed_box: bool = False, record: int = 0,
                 max_steps: int | None = None, dt: float | None = None) -> Bed:
    """Rain, settle and recoat one powder layer.

    Args:
        rng: the plant's generator (positions and diameters are drawn from it).
        surface_x, surface_z, surface_r: the part's exposed surface particles,
            centres and radii (m), e.g. from :func:`exposed_surface`.
        recoat_level: z (m) of the recoat plane.
        track_length: L (m): the side walls stand at x = 0 and x = L.
        cfg: the powder configuration (grain size, contact law, settling).
        density: kg/m^3 of the grains.
        particle_spacing: dx (m) of the SPH particles a grain is made of; its rim
            particles (radius dx/2) make its contact with the part.
        layer: print layer index stored with every grain.
        closed_box: side walls that push grains back instead of deleting them
            (the plant's default, ``PowderConfig.side_walls="hold"``); False:
            grains whose centre leaves [0, L] are deleted (the paper's reading).
        record: steps of grain-0 history to keep in ``stats["history"]`` (tests).
        max_steps: cap on the DEM steps ``settle_time`` may take (default
            :attr:`lpbf_env.budget.WorkLimits.max_dem_steps` of the default limits);
            above it a ``ValueError`` naming the fields is raised before any step.
        dt: a forced DEM step (s) in place of t_c / ``contact_steps`` (verification
            of the step's limit, :mod:`lpbf_env.sph.verification.step_limits`).

    Returns:
        the settled :class:`Bed` (grains below the recoat plane, inside the walls).

    Raises:
        ValueError: on a recoat plane at or below the part everywhere (no room for
            powder), non-physical contact parameters, or a step bound over ``max_steps``.
        SettlingError: if the bed does not settle within ``cfg.settle_time``.
        StabilityError: if the run diverges: the grains' kinetic energy becomes
            non-finite or exceeds the potential energy they were rained with.
    """
    import time

    t_wall = time.perf_counter()
    t_cpu = time.process_time()
    sx = np.ascontiguousarray(surface_x, dtype=np.float64)
    sz = np.ascontiguousarray(surface_z, dtype=np.float64)
    sr = np.ascontiguousarray(surface_r, dtype=np.float64)
    order = np.argsort(sx, kind="stable")
    sx, sz, sr = sx[order], sz[order], sr[order]
    # grain count: fill the gap under the recoat plane at random close packing
    xq = np.linspace(0.0, track_length, 2001)
    top = _surface_height(xq, sx, sz, sr)
    gap = np.clip(recoat_level - top, 0.0, None)
    a_gap = float(np.sum(0.5 * (gap[1:] + gap[:-1]) * np.diff(xq)))
    if a_gap <= 0.0:
        raise ValueError(f"recoat plane z = {recoat_level} m lies at or below the part "
                         "everywhere: no room for a powder layer")
    a_grain = np.pi * (0.5 * cfg.grain_diameter) ** 2 * (1.0 + cfg.diameter_std ** 2)
    n = int(math.ceil(RCP_2D * a_gap / a_grain))
    diam = grain_diameters(rng, n, cfg)
    r = 0.5 * diam
    m = density * np.pi * diam ** 3 / 6.0
    z_base = float(top.max()) + 0.05 * cfg.grain_diameter
    x, z = _rain(rng, n, diam, 0.0, track_length, z_base)
    th = rng.uniform(0.0, 2.0 * np.pi, n)
    vx = np.zeros(n)
    vz = np.zeros(n)
    om = np.zeros(n)
    alive = np.ones(n, dtype=np.bool_)
    inertia = 0.4 * m * r ** 2  # the sphere's, as its mass
    a_rim = 0.5 * particle_spacing
    rim_ptr, rim_bx, rim_bz = _rim_tables(r, particle_spacing)

    estar = effective_modulus(cfg)
    alpha = restitution_damping(cfg.restitution)
    drop = float(z.max() - top.min())
    v_imp = math.sqrt(2.0 * GRAVITY * max(drop, cfg.grain_diameter))
    rmin = float(r.min())
    mmin = float(m.min())
    # stiffest pairs: a rim particle of the smallest grain against the smallest surface
    # particle, with the grain's effective mass at the longest lever (rotation), and
    # two of the smallest grains
    lever = (rmin - a_rim) ** 2 / (0.4 * rmin ** 2)
    a_s = float(sr.min())
    tc = min(hertz_contact_time(mmin / (1.0 + lever), a_rim * a_s / (a_rim + a_s), estar, v_imp),
             hertz_contact_time(0.5 * mmin, 0.5 * rmin, estar, v_imp))
    if dt is None:
        dt = tc / cfg.contact_steps
    elif not (isinstance(dt, float) and math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt={dt!r} must be a positive finite float (s)")
    if max_steps is None:
        from ..budget import DEFAULT_LIMITS

        max_steps = DEFAULT_LIMITS.max_dem_steps
    bound = cfg.settle_time / dt
    if not bound <= max_steps:
        from ..budget import WorkLimitError

        raise WorkLimitError(
            f"layer {layer}: settle_time={cfg.settle_time} s at the DEM step dt = {dt:.3e} s "
            f"(contact_steps={cfg.contact_steps}, stiffness_scale={cfg.stiffness_scale}) "
            f"allows {bound:.3g} steps, over the cap max_dem_steps={max_steps:.3g} "
            "(lpbf_env.budget.WorkLimits)")
    max_steps = int(math.ceil(cfg.settle_time / dt))
    guard = int(math.ceil(math.sqrt(2.0 * drop / GRAVITY) / dt))
    ke_tol = cfg.ke_tolerance * float(m.mean()) * GRAVITY * float(diam.mean())
    hist = np.zeros((record, 6))
    # the divergence guard: the potential energy (J) the grains were rained with, above the
    # part's lowest point; frictionless damped contacts and walls cannot give more
    ke_max = GRAVITY * float(np.sum(m * (z - float(top.min()) + r)))
    status, steps, contacts, ke, max_ov, deleted = _run(
        x, z, vx, vz, th, om, r, m, inertia, alive, rim_ptr, rim_bx, rim_bz, a_rim, sx, sz, sr,
        estar, alpha, GRAVITY, dt, max_steps, guard, ke_tol, closed_box, 0.0, track_length, hist,
        ke_max)
    if status == DIVERGED:
        from .stability import StabilityError

        raise StabilityError(
            f"layer {layer}: the powder bed's DEM diverged at step {steps} (t = "
            f"{steps * dt:.3e} s): kinetic energy per grain {ke:.3e} J, above the "
            f"{ke_max / n:.3e} J per grain the grains were rained with (or not finite); "
            f"time step dt = {dt:.3e} s against the Hertz contact time t_c = {tc:.3e} s "
            f"(dt / t_c = {dt / tc:.3g}; the plant takes 1 / contact_steps = "
            f"{1.0 / cfg.contact_steps:.3g})")
    if status != SETTLED:
        raise SettlingError(
            f"layer {layer}: the powder bed did not settle within settle_time = "
            f"{cfg.settle_time} s ({steps} steps of dt = {dt:.3e} s): kinetic energy per "
            f"grain {ke:.3e} J, threshold {ke_tol:.3e} J")
    keep = alive & (z <= recoat_level)
    if n > 0 and not alive.any():
        raise SettlingError(
            f"layer {layer}: every one of the {n} grains rained left through the side walls "
            f"(side_walls='delete'); no powder stayed on the part")
    stats = {"rained": n, "deleted_at_walls": int(deleted),
             "removed_by_recoater": int(np.sum(alive & ~keep)), "grains": int(keep.sum()),
             "steps": int(steps), "settle_time_s": steps * dt, "dt_s": dt,
             "contact_time_s": tc, "contacts": int(contacts), "ke_per_grain_J": float(ke),
             "ke_threshold_J": ke_tol, "max_overlap_m": float(max_ov),
             "wall_s": time.perf_counter() - t_wall, "cpu_s": time.process_time() - t_cpu}
    if record:
        stats["history"] = hist
    return Bed(x=x[keep], z=z[keep], radius=r[keep], layer=np.full(int(keep.sum()), layer),
               theta=th[keep], omega=om[keep], stats=stats)


# --------------------------------------------------------------------------- measures
def area_fraction(bed: Bed, x_lo: float, x_hi: float, z_lo: float, z_hi: float,
                  resolution: float | None = None) -> float:
    """Share (-) of the rectangle [x_lo, x_hi] x [z_lo, z_hi] (m) covered by the bed's
    grains, counted on a grid of spacing ``resolution`` (default: r_min / 25)."""
    if bed.n == 0:
        return 0.0
    h = resolution or float(bed.radius.min()) / 25.0
    xs = np.arange(x_lo + 0.5 * h, x_hi, h)
    zs = np.arange(z_lo + 0.5 * h, z_hi, h)
    covered = np.zeros((zs.size, xs.size), dtype=bool)
    for xc, zc, rc in zip(bed.x, bed.z, bed.radius, strict=True):
        i0, i1 = np.searchsorted(xs, [xc - rc, xc + rc])
        j0, j1 = np.searchsorted(zs, [zc - rc, zc + rc])
        if i0 == i1 or j0 == j1:
            continue
        gx, gz = np.meshgrid(xs[i0:i1] - xc, zs[j0:j1] - zc)
        covered[j0:j1, i0:i1] |= gx * gx + gz * gz <= rc * rc
    return float(covered.mean())


def normal_impact(cfg: PowderConfig, density: float, v_impact: float,
                  surface_radius: float = 3.5e-6, gravity: float = 0.0,
                  dt: float | None = None) -> dict:
    """One grain of ``cfg.grain_diameter`` hitting a fixed surface particle head-on at
    ``v_impact`` (m/s) with its bottom rim particle (radius ``surface_radius``; where the
    rim has no particle on its axis, with the two astride it), with the plant's contact
    law and time step (or the forced step ``dt``, s, run for the same four contact
    times); the analytic check (m* = grain mass, R* = surface_radius / 2, for the
    head-on case).

    Raises :class:`lpbf_env.sph.stability.StabilityError` if the grain's kinetic energy
    ever exceeds the impact's (the guard of :func:`settle_layer`, checked at the end of
    the run here), ``RuntimeError`` if it has not left the surface after four contact
    times.

    Returns the measured restitution (rebound speed over impact speed), the
    contact time (s, the overlap's zero crossings interpolated between steps)
    and Hertz's undamped value, the kinetic energy after over before minus one,
    and the largest drift of kinetic + elastic energy during the contact
    relative to the impact energy (the last two are energy checks for e = 1).
    """
    r = 0.5 * cfg.grain_diameter
    m = density * np.pi * cfg.grain_diameter ** 3 / 6.0
    estar = effective_modulus(cfg)
    a = surface_radius  # rim particles as large as the surface's
    reff = 0.5 * a
    tc = hertz_contact_time(m, reff, estar, v_impact)
    if dt is None:
        dt = tc / cfg.contact_steps
        n_steps = 4 * cfg.contact_steps
    else:
        n_steps = max(4, math.ceil(4.0 * tc / dt))
    rim = rim_particles(r, 2.0 * a)
    # the height of the grain's centre at which its lowest rim particles just touch the
    # surface particle at the origin (one on the axis, or two astride it)
    reach = a + surface_radius
    near = np.abs(rim[:, 0]) < reach
    z0 = float(np.max(-rim[near, 1] + np.sqrt(reach ** 2 - rim[near, 0] ** 2)))
    x = np.zeros(1)
    z = np.array([z0])
    vx = np.zeros(1)
    vz = np.array([-v_impact])
    hist = np.zeros((n_steps, 6))
    ptr = np.array([0, rim.shape[0]], dtype=np.int64)
    e0 = 0.5 * m * v_impact ** 2
    # the guard: a contact cannot give the grain more than it came with (1 % over it:
    # Verlet's own energy error after an elastic bounce is 0.03 % at the plant's step)
    status = _run(x, z, vx, vz, np.zeros(1), np.zeros(1), np.array([r]), np.array([m]),
                  np.array([0.4 * m * r * r]), np.ones(1, dtype=np.bool_), ptr,
                  np.ascontiguousarray(rim[:, 0]), np.ascontiguousarray(rim[:, 1]), a,
                  np.zeros(1), np.zeros(1), np.array([surface_radius]), estar,
                  restitution_damping(cfg.restitution), gravity, dt, n_steps, n_steps + 1, 0.0,
                  False, -1.0, 1.0, hist, 1.01 * e0)[0]
    if status == DIVERGED:
        from .stability import StabilityError

        raise StabilityError(
            f"contact diverged: the grain's kinetic energy exceeded the {e0:.4e} J it came "
            f"with; time step dt = {dt:.4e} s against the Hertz contact time t_c = "
            f"{tc:.4e} s (dt / t_c = {dt / tc:.3g})")
    t = np.concatenate([[0.0], hist[:, 0]])
    ov = z0 - np.concatenate([[z0], hist[:, 1]])  # how far the centre came down from touching
    out = np.flatnonzero((ov[1:] <= 0.0) & (ov[:-1] > 0.0))
    if out.size == 0:
        raise RuntimeError("the grain did not leave the surface within four contact times")
    k = out[0]
    t_end = t[k] + (t[k + 1] - t[k]) * ov[k] / (ov[k] - ov[k + 1])
    energy = 0.5 * m * (hist[:, 2] ** 2 + hist[:, 4] ** 2) + hist[:, 5]
    v_out = hist[-1, 2]
    return {"restitution": v_out / v_impact, "contact_time": t_end,
            "contact_time_hertz": tc, "energy_error": 0.5 * m * v_out ** 2 / e0 - 1.0,
            "energy_drift": float(np.max(np.abs(energy[:k] - e0)) / e0), "dt": dt}
