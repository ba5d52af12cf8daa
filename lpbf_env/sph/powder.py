"""Powder layers: a seeded random packing of circular grains, consolidated-equivalent.

The thermal fidelity keeps particles fixed, so a loose bed of 40 um grains
could never consolidate and would put 40 um of powder inside every melt pool
bounding box. Instead each layer is built as follows (see
:class:`lpbf_env.config.PowderConfig`):

1. grains of diameter D are laid along the track by random sequential placement,
   with gaps drawn from an exponential law of mean D (1 / coverage - 1);
2. the solid height of the grains above each lattice column (the chord of every
   grain through that column) is averaged over a running window of one grain
   diameter, which is the metal a column holds once the grains melt and level;
3. that height divided by dx, rounded, is the number of powder particle rows
   added on top of the column.

The layer thus carries the metal of the grains (mean height about
coverage * pi / 4 * D) and its thickness varies from column to column with the
random packing; the particles conduct as a loose bed until they melt.
"""

from __future__ import annotations

import numpy as np

from ..config import PowderConfig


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


def solid_height(col_x: np.ndarray, centres: np.ndarray, cfg: PowderConfig,
                 dx: float) -> np.ndarray:
    """Consolidated-equivalent metal height (m) above each column."""
    r = 0.5 * cfg.grain_diameter
    dxg = col_x[:, None] - centres[None, :]
    chord = 2.0 * np.sqrt(np.clip(r * r - dxg * dxg, 0.0, None)).sum(axis=1)
    half = max(0, int(round(0.5 * cfg.smoothing_window / dx)))
    if half == 0:
        return chord
    # running mean with edge replication, a window of one grain diameter
    padded = np.pad(chord, half, mode="edge")
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    return np.convolve(padded, kernel, mode="valid")


def layer_rows(rng: np.random.Generator, col_x: np.ndarray, track_length: float,
               cfg: PowderConfig, dx: float) -> np.ndarray:
    """Number of powder particle rows (int, >= 1) to add on top of every column."""
    centres = grain_centres(rng, track_length, cfg)
    rows = np.rint(solid_height(col_x, centres, cfg, dx) / dx).astype(np.int64)
    return np.maximum(rows, 1)
