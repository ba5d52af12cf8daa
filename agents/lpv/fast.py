"""Compiled pieces of the LPV model used once per layer by the agents: the model at a
theta, the lit-run simulation and the least-squares bias of a printed layer.

Plain functions over arrays (Numba, cached): the agents call them from ``act``,
where a few microseconds of NumPy overhead per call would be most of the time.
They compute what :meth:`agents.lpv.LPVModel.at` and :func:`agents.lpv.simulate_affine`
compute (tests hold them equal); :func:`bias_ls` is the bias measurement of
:mod:`agents.estimation`.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def model_at(thetas, As, Bs, cs, theta):  # pragma: no cover - compiled
    """(A (2, 2), B (2,), c (2,), clamped) of the hat-function model at ``theta`` (K):
    linear, elementwise, between the knots; the edge knot outside them (clamped)."""
    k = thetas.shape[0]
    A = np.empty((2, 2))
    B = np.empty(2)
    c = np.empty(2)
    if theta <= thetas[0] or theta >= thetas[k - 1]:
        j = 0 if theta <= thetas[0] else k - 1
        clamped = theta < thetas[0] or theta > thetas[k - 1]
        A[:, :] = As[j]
        B[:] = Bs[j]
        c[:] = cs[j]
        return A, B, c, clamped
    j = np.searchsorted(thetas, theta, side="right") - 1
    w = (theta - thetas[j]) / (thetas[j + 1] - thetas[j])
    for a in range(2):
        B[a] = (1.0 - w) * Bs[j, a] + w * Bs[j + 1, a]
        c[a] = (1.0 - w) * cs[j, a] + w * cs[j + 1, a]
        for b in range(2):
            A[a, b] = (1.0 - w) * As[j, a, b] + w * As[j + 1, a, b]
    return A, B, c, False


@njit(cache=True)
def run_states(A, B, c, power, mask, lit_form):  # pragma: no cover - compiled
    """Model depth and length at the end of every segment (m, each (N,)) under ``power``
    (W), from x = 0; with ``lit_form`` every lit run of ``mask`` restarts from x = 0."""
    n = power.shape[0]
    depth = np.empty(n)
    length = np.empty(n)
    d = 0.0
    ell = 0.0
    for i in range(n):
        if lit_form and mask[i] and (i == 0 or not mask[i - 1]):
            d = 0.0
            ell = 0.0
        nd = A[0, 0] * d + A[0, 1] * ell + B[0] * power[i] + c[0]
        ell = A[1, 0] * d + A[1, 1] * ell + B[1] * power[i] + c[1]
        d = nd
        depth[i] = d
        length[i] = ell
    return depth, length


@njit(cache=True)
def depth_run(A, B, c, power, mask, lit_form):  # pragma: no cover - compiled
    """The depth of :func:`run_states`, m, (N,)."""
    return run_states(A, B, c, power, mask, lit_form)[0]


@njit(cache=True)
def bias_ls(A, B, c, power, depth, mask, lit_form):  # pragma: no cover - compiled
    """(delta, ok): the least-squares bias (m per segment on the depth equation) that
    explains the measured ``depth`` (m) on the lit segments, and False if none is lit.

    delta = sum s_i r_i / sum s_i^2, r the measured minus the predicted depth, s the
    depth response to a unit bias (the model with B = 0, c = [1, 0])."""
    pred = depth_run(A, B, c, power, mask, lit_form)
    sens = depth_run(A, np.zeros(2), np.array([1.0, 0.0]), power, mask, lit_form)
    num = 0.0
    den = 0.0
    for i in range(power.shape[0]):
        if mask[i]:
            num += sens[i] * (depth[i] - pred[i])
            den += sens[i] * sens[i]
    if den > 0.0:
        return num / den, True
    return 0.0, False


@njit(cache=True)
def layer_bias(thetas, As, Bs, cs, theta, power, depth, mask, lit_form):  # pragma: no cover
    """:func:`bias_ls` of the model at ``theta`` (K): one compiled call per layer."""
    A, B, c, _ = model_at(thetas, As, Bs, cs, theta)
    return bias_ls(A, B, c, power, depth, mask, lit_form)


@njit(cache=True)
def free_run_layers(thetas, As, Bs, cs, theta, power, mask):  # pragma: no cover - compiled
    """Free-run states of many layers: row k simulated at ``theta[k]`` (K) under
    ``power[k]`` (W), every lit run of ``mask[k]`` from x = 0; returns depth and length
    (m), each (n_layers, N), 0 where the laser is off."""
    n_rows, n = power.shape
    depth = np.zeros((n_rows, n))
    length = np.zeros((n_rows, n))
    for k in range(n_rows):
        A, B, c, _ = model_at(thetas, As, Bs, cs, theta[k])
        d, ell = run_states(A, B, c, power[k], mask[k], True)
        for i in range(n):
            if mask[k, i]:
                depth[k, i] = d[i]
                length[k, i] = ell[i]
    return depth, length
