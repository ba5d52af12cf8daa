"""SPH smoothing kernel: Wendland C2 in 2D (support 2h).

W(r, h) = 7 / (4 pi h^2) (1 - q/2)^4 (2 q + 1),  q = r / h < 2
(Wendland 1995; normalisation for 2D as in Dehnen and Aly 2012, MNRAS 425:1068).
"""

from __future__ import annotations

import math

import numba as nb

SUPPORT = 2.0
"""Kernel support in units of h."""


@nb.njit(cache=True, fastmath=False)
def wendland_w(r: float, h: float) -> float:
    """Kernel value, 1/m^2."""
    q = r / h
    if q >= 2.0:
        return 0.0
    a = 1.0 - 0.5 * q
    return 7.0 / (4.0 * math.pi * h * h) * a * a * a * a * (2.0 * q + 1.0)


@nb.njit(cache=True, fastmath=False)
def wendland_dwdr(r: float, h: float) -> float:
    """Radial derivative dW/dr, 1/m^3 (non-positive)."""
    q = r / h
    if q >= 2.0:
        return 0.0
    a = 1.0 - 0.5 * q
    return -35.0 / (4.0 * math.pi * h * h * h) * q * a * a * a
