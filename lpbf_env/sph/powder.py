"""Powder layers for the thermal fidelity: consolidated-equivalent rows of metal.

Two models (``PowderConfig.model``) give the metal above each lattice column:
``"packing"`` (default), a seeded random monolayer along the track, described
below; ``"rainfall"``, the paper's rainfall DEM (:mod:`lpbf_env.sph.dem`), whose
settled bed gives the metal of its grains above each column
(:func:`bed_rows`). Both lay it as rows of particles in the same way.

The thermal fidelity keeps particles fixed, so a loose bed of 40 um grains
could never consolidate and would put the height of the loose bed inside every
melt pool bounding box. Instead each layer is built as follows (see
:class:`lpbf_env.config.PowderConfig`):

1. the recoater levels the bed at a plane that rises by the layer thickness
   t_L every layer; the gap above a column is the distance from its top face
   to that plane (zero where the part stands above it). The first plane lies
   one grain diameter above the flat substrate (the paper's first layer:
   40 um grains sitting on the substrate), see :func:`recoat_plane`;
2. grains of diameter D are laid along the track by random sequential placement,
   with gaps between grains drawn from an exponential law of mean
   D (1 / coverage - 1); the solid fraction of the bed above each lattice
   column, phi_c, is the chord of the grains through that column over D,
   averaged over a running window of one grain diameter (mean about
   coverage * pi / 4);
3. the column receives phi_c * gap / dx rows of powder particles, rounded to a
   whole number with a triangular dither (:func:`whole_rows`: on average that
   metal, whatever fraction of a row the recoat plane leaves above the part,
   except within half a row of none): the metal of the grains in the gap,
   consolidated (the melt pool depth then keeps the paper's meaning, the height
   of fully molten metal, in every fidelity).

Low columns receive more powder than high ones, so the surface stays level as
on a real machine, and in the steady state each layer adds t_L of metal (the
gap settles at t_L / phi). The particles conduct as a loose bed until they melt.

With the rainfall model step 2 is the DEM (:mod:`lpbf_env.sph.dem`): grains
rain onto the exposed surface particles of the part, settle, and the recoater
removes those whose centre lies above the plane. Step 3 then follows the same
rule as the packing, with the local solid fraction measured on the settled bed
(:func:`bed_rows`):

    phi_c = <m>_c / <g>_c  (clipped to [0, 1]),   rows_c = phi_c g_c / dx (dithered, rounded),

m_c the chord length of the settled grains through column c (their metal per
unit width, m), g_c the column's gap (m) and <.> the running mean over
``smoothing_window`` (one grain diameter). The metal of the bed within a grain
diameter is kept, but it is laid where the gap is, low columns taking more, as
the melt runs into the lows of the part before it solidifies. Laying each
grain's chord on the columns under it instead (rows_c = <m>_c / dx) keeps
every grain's metal where the grain happened to rest: a grain bridging a
narrow low raises its rims as much as the low, nothing levels the surface, and
the part roughens by about a grain every few layers (at dx = 14 um, 125 W: the
standard deviation of the part top grew from 1.3 um to 13 um over ten layers
and the depth from 21 to 77 um; docs/calibration.md).

Recoat rule of the rainfall (:func:`lpbf_env.sph.dem.settle_layer`): the plane
rises by t_L per layer as for the packing; the grains rained fill the whole gap
under it, ends included, at the random close packing of discs; the side walls
hold the bed (``PowderConfig.side_walls="hold"``), so a low end of the part is
refilled like any other low. With the paper's deleting walls
(``side_walls="delete"``) frictionless grains run off the part's sloping ends,
the ends receive less powder every layer, and the part becomes a mound (at
dx = 14 um, 125 W, the ends stopped growing after seven layers, 160-170 um
below the middle after ten).
"""

from __future__ import annotations

import numpy as np

from ..config import PowderConfig


def recoat_plane(previous: float, layer: int, layer_thickness: float,
                 cfg: PowderConfig) -> float:
    """z (m) of the recoat plane of ``layer`` (0-based) above the substrate top.

    Layer 0: ``cfg.first_layer`` (one grain diameter by default, the grains sit
    on the substrate); every later layer: the previous plane plus the layer
    thickness (m).
    """
    if layer == 0:
        return cfg.first_layer
    return previous + layer_thickness


def grain_centres(rng: np.random.Generator, track_length: float, cfg: PowderConfig) -> np.ndarray:
    """x of the grain centres (m) of one monolayer, random sequential placement."""
    d = cfg.grain_diameter
    mean_gap = d * (1.0 / cfg.coverage - 1.0)
    centres = []
    x = rng.uniform(0.0, d)  # random phase of the first grain
    while x - 0.5 * d < track_length:
        centres.append(x)
        x += d + (rng.exponential(mean_gap) if mean_gap > 0 else 0.0)
    return np.asarray(centres)


def solid_fraction(col_x: np.ndarray, centres: np.ndarray, cfg: PowderConfig,
                   dx: float) -> np.ndarray:
    """Solid fraction (-) of the monolayer above each column, smoothed over one grain."""
    r = 0.5 * cfg.grain_diameter
    chord = np.empty(col_x.size)
    # blocks of columns keep the (columns x grains) temporary under ~16 MB; each
    # column's sum is the same whatever the block
    block = max(1, 2_000_000 // max(1, centres.size))
    for a in range(0, col_x.size, block):
        dxg = col_x[a:a + block, None] - centres[None, :]
        chord[a:a + block] = 2.0 * np.sqrt(np.clip(r * r - dxg * dxg, 0.0, None)).sum(
            axis=1) / cfg.grain_diameter
    return _running_mean(chord, cfg, dx)


def _running_mean(values: np.ndarray, cfg: PowderConfig, dx: float) -> np.ndarray:
    half = max(0, int(round(0.5 * cfg.smoothing_window / dx)))
    if half == 0:
        return values
    # running mean with edge replication, a window of one grain diameter
    padded = np.pad(values, half, mode="edge")
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    return np.convolve(padded, kernel, mode="valid")


def layer_rows(rng: np.random.Generator, col_x: np.ndarray, gap: np.ndarray,
               track_length: float, cfg: PowderConfig, dx: float) -> np.ndarray:
    """Number of powder particle rows (int, >= 0) to add on top of every column,
    given the gap (m) between each column's top face and the recoat plane (the
    metal, rounded by :func:`whole_rows`)."""
    centres = grain_centres(rng, track_length, cfg)
    phi = solid_fraction(col_x, centres, cfg, dx)
    return whole_rows(rng, phi * np.maximum(gap, 0.0) / dx)


def whole_rows(rng: np.random.Generator, rows: np.ndarray) -> np.ndarray:
    """Whole rows of powder particles (int, >= 0) for the metal ``rows`` (-, in rows of
    dx) above each column: rounded after adding a triangular dither, the sum of two
    independent uniform draws on [-1/2, 1/2] row.

    Why not plain rounding: every column top is a lattice face and the recoat plane
    rises by t_L, which is in general not a whole number of rows (25 um on dx = 7 um is
    3.57), so the fraction of a row the plane leaves above the part alternates from
    layer to layer, and with it the error plain rounding makes in every column (its
    mean and spread). That error shapes the part's top, whose local maxima the melt
    pool's top edge used to follow: the thermal plant's depth alternated from layer to
    layer with the same sign in every seed (docs/plant.md). With the triangular dither
    the rounding error's mean (zero) and variance (1/4 row^2) are the same whatever
    the input (non-subtractive dither: Wannamaker, Lipshitz, Vanderkooy and Wright,
    "A theory of nonsubtractive dither", IEEE Trans. Signal Process. 48 (2000)
    499-516), so each column receives on average exactly its metal and the part's
    roughness no longer depends on where the plane falls against the rows. The price
    is a rougher top (standard deviation 6.6-7.1 um against 4.9-5.9 um at dx = 10 um),
    which scales with dx.

    Near zero the clip at no rows breaks the balance: a column with r < 1/2 row of
    metal receives on average (1/2 - r)^2 / 2 rows more than r, and one with no gap
    (its top at the plane) a row in one draw of eight. In the steady state a column
    receives t_L / dx rows (3.6 at dx = 7 um), and only the highest columns come near.
    The draws are two per column, so with the packing model the grains of a later
    layer differ between two dx for the same seed.
    """
    rows = np.asarray(rows, dtype=np.float64)
    dither = rng.uniform(-0.5, 0.5, rows.size) + rng.uniform(-0.5, 0.5, rows.size)
    return np.maximum(np.rint(rows + dither), 0).astype(np.int64)


def bed_metal(bed, col_x: np.ndarray) -> np.ndarray:
    """Metal of a settled bed above each column centre ``col_x`` (m): the sum of
    the chords of its grains through the column, m (metal area per unit width)."""
    metal = np.zeros(col_x.size)
    for xc, rc in zip(bed.x, bed.radius, strict=True):
        lo, hi = np.searchsorted(col_x, [xc - rc, xc + rc])
        dxg = col_x[lo:hi] - xc
        metal[lo:hi] += 2.0 * np.sqrt(np.clip(rc * rc - dxg * dxg, 0.0, None))
    return metal


def bed_solid_fraction(bed, col_x: np.ndarray, gap: np.ndarray, cfg: PowderConfig,
                       dx: float) -> np.ndarray:
    """Local solid fraction (-) of a settled bed in the gap: the running means (over
    ``cfg.smoothing_window``) of its metal above each column (:func:`bed_metal`, m)
    and of the gap (m), their ratio clipped to [0, 1]; 0 where there is no gap."""
    g = _running_mean(np.maximum(gap, 0.0), cfg, dx)
    m = _running_mean(bed_metal(bed, col_x), cfg, dx)
    phi = np.divide(m, g, out=np.zeros_like(m), where=g > 0.0)
    return np.clip(phi, 0.0, 1.0)


def bed_rows(bed, col_x: np.ndarray, gap: np.ndarray, cfg: PowderConfig,
             dx: float, rng: np.random.Generator) -> np.ndarray:
    """Rows of powder particles (int, >= 0) per column for a settled DEM bed, given
    the gap (m) between each column's top face and the recoat plane: the bed's local
    solid fraction (:func:`bed_solid_fraction`) times the gap, over dx (the packing's
    rule, :func:`layer_rows`, with the fraction measured on the bed), rounded by
    :func:`whole_rows` with draws from ``rng``."""
    phi = bed_solid_fraction(bed, col_x, gap, cfg, dx)
    return whole_rows(rng, phi * np.maximum(gap, 0.0) / dx)


def deposit(rng: np.random.Generator, parts, gap: np.ndarray, recoat_level: float, layer: int,
            track_length: float, cfg: PowderConfig, density: float,
            max_dem_steps: int | None = None) -> tuple:
    """Powder rows per column for one layer, and the DEM bed (None for the packing).

    ``parts``: the plant's :class:`~lpbf_env.sph.particles.ParticleSet`; ``gap`` (m):
    distance from each column's top face to the recoat plane at z = ``recoat_level`` (m).
    Raises :class:`lpbf_env.sph.dem.SettlingError` (nothing is changed) if a DEM
    bed does not settle, ``ValueError`` if it could take more than ``max_dem_steps``
    steps (see :func:`lpbf_env.sph.dem.settle_layer`).
    """
    if cfg.model == "packing":
        return layer_rows(rng, parts.col_x, gap, track_length, cfg, parts.dx), None
    from .dem import exposed_surface, settle_layer

    sx, sz, sr = exposed_surface(parts.col_x, parts.z[parts.top_idx], parts.dx)
    bed = settle_layer(rng, sx, sz, sr, recoat_level, track_length, cfg, density, parts.dx,
                       layer=layer, closed_box=cfg.side_walls == "hold",
                       max_steps=max_dem_steps)
    return bed_rows(bed, parts.col_x, gap, cfg, parts.dx, rng), bed
