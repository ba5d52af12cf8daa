"""Part geometries as laser-on masks Xi_l, one row of N booleans per layer.

Segment i of a layer covers x in [i L / N, (i + 1) L / N) of the track of
length L; where ``mask[l, i]`` is False the laser is off during that segment
(power forced to 0). Powder is spread over the whole track in every layer, so
segments that are off stay loose powder, and a layer that is wider than the one
under it is printed partly over that loose powder (an overhang).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Geometry:
    """A part: ``masks`` is a read-only bool array of shape (n_layers, N)."""

    name: str
    masks: np.ndarray

    @property
    def n_layers(self) -> int:
        return int(self.masks.shape[0])

    @property
    def n_controls(self) -> int:
        return int(self.masks.shape[1])

    def mask(self, layer: int) -> np.ndarray:
        """Laser-on set of ``layer`` (0-based), bool (N,)."""
        return self.masks[layer]


def _freeze(masks: np.ndarray) -> np.ndarray:
    masks = np.array(masks, dtype=bool, copy=True)
    masks.setflags(write=False)
    return masks


def brick(n_layers: int = 10, n_controls: int = 40) -> Geometry:
    """The paper's block: the laser is on over the whole track in every layer."""
    return Geometry("brick", _freeze(np.ones((n_layers, n_controls), dtype=bool)))


def overhang(n_layers: int = 10, n_controls: int = 40, base_fraction: float = 0.5) -> Geometry:
    """The paper's overhanging trapezoid (wider at the top).

    Layer 0 covers the central ``base_fraction`` of the track; each layer above
    widens by one segment on each side until the full track is reached, so its
    outer segments are printed over loose powder.
    """
    if not 0.0 < base_fraction <= 1.0:
        raise ValueError(f"base_fraction={base_fraction} must be in (0, 1]")
    base = max(1, int(round(base_fraction * n_controls)))
    start = (n_controls - base) // 2
    masks = np.zeros((n_layers, n_controls), dtype=bool)
    for layer in range(n_layers):
        lo = max(0, start - layer)
        hi = min(n_controls, start + base + layer)
        masks[layer, lo:hi] = True
    return Geometry("overhang", _freeze(masks))


def from_mask(mask: np.ndarray, name: str = "custom") -> Geometry:
    """A user geometry from a boolean (n_layers, N) array."""
    arr = np.asarray(mask)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"a geometry mask must be 2-D (n_layers, N), got shape {arr.shape}")
    if arr.dtype != bool and not np.isin(arr, (0, 1)).all():
        raise ValueError("a geometry mask must be boolean (or 0/1)")
    return Geometry(name, _freeze(arr.astype(bool)))


GEOMETRIES = {"brick": brick, "overhang": overhang}


def make_geometry(spec, n_layers: int, n_controls: int) -> Geometry:
    """Resolve a geometry spec: a name in :data:`GEOMETRIES`, a :class:`Geometry`, or a mask."""
    if isinstance(spec, Geometry):
        geom = spec
    elif isinstance(spec, str):
        if spec not in GEOMETRIES:
            raise ValueError(f"unknown geometry {spec!r}; choose {sorted(GEOMETRIES)} or a mask")
        return GEOMETRIES[spec](n_layers, n_controls)
    else:
        geom = from_mask(spec)
    if geom.masks.shape != (n_layers, n_controls):
        raise ValueError(
            f"geometry {geom.name!r} has shape {geom.masks.shape}, expected "
            f"(n_layers, N) = ({n_layers}, {n_controls})"
        )
    return geom
