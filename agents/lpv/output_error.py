"""Output-error identification of the LPV model, and the rule that picks its knots.

The joint fit (:meth:`agents.lpv.LPVModel.fit_joint`) minimises the one-step
(equation) error: each segment is predicted from the measured state of the segment
before. The controller uses the model differently: it simulates a whole lit run
from x = 0 under a planned power, and the free-run (output) error of that
simulation is what the identification is scored on. :func:`fit_output_error`
minimises that error itself,

    (1/n) sum_lit [ (d_sim - d)^2 / D^2 + w_l (l_sim - l)^2 / D^2 ]
        + 1e-4 lambda sum_k ||P_{k+1}' - P_k'||^2,

(D = 30 um; w_l the weight of the length, small: the MPC tracks the depth; the last
term a light penalty on slope changes between knots, P_k = (A_k, B_k / 1e-6 m/W,
c_k / D), lambda = :data:`SMOOTHNESS`) over the knot parameters (A_k, B_k, c_k), by
scipy's trust-region reflective least squares (a Gauss-Newton method with a trust
region, like Levenberg-Marquardt) from the equation-error fit, the standard start
(Ljung 1999, *System Identification*, sec. 7.3 and 10.2).

Model selection (:func:`select_knots`): K-fold cross-validation over prints of
the free-run depth RMSE for each knot count, then the one-standard-error rule
(Hastie, Tibshirani and Friedman 2009, *The Elements of Statistical Learning*,
sec. 7.10): the fewest knots whose mean held-out error is within one standard
error (over folds) of the best. A flat error surface then picks the simplest
model instead of the noise's minimum.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from agents.lpv.fast import free_run_layers
from agents.lpv.identification import IdentificationData
from agents.lpv.model import (
    _DEPTH_SCALE,
    PLAUSIBLE_BOUNDS,
    LPVModel,
    _joint_solve,
    print_folds,
    slope_change_matrix,
    theta_knots,
)
from lpbf_env.io import code_version, utc_now

LENGTH_WEIGHT = 0.01
"""w_l: the melt pool length (~10x the depth) enters the fit at this weight."""

SMOOTHNESS = 1e-2
"""The slope-change penalty (as in :meth:`LPVModel.fit_joint`), fixed: with the output
error and the one-standard-error rule on the knots it is not a free choice."""

KNOT_GRID = (2, 3, 4, 6, 8)
"""Knot counts (above the shared first-layer theta) the selection compares."""

_B_SCALE = 1e-7
"""Typical B, m/W: parameter scale of the optimiser (A and c: 1 and D)."""


def _pack(A: np.ndarray, B: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.concatenate([A.reshape(-1), B.reshape(-1) / _B_SCALE,
                           c.reshape(-1) / _DEPTH_SCALE])


def _unpack(p: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    A = p[:4 * k].reshape(k, 2, 2)
    B = p[4 * k:6 * k].reshape(k, 2) * _B_SCALE
    c = p[6 * k:].reshape(k, 2) * _DEPTH_SCALE
    return A, B, c


def free_run_rmse(knots: np.ndarray, A: np.ndarray, B: np.ndarray, c: np.ndarray,
                  data: IdentificationData) -> tuple[float, float]:
    """(depth, length) free-run RMSE (m) over the lit samples of ``data``."""
    d, ell = free_run_layers(knots, A, B, c, data.theta, data.power, data.mask)
    m = data.mask
    return (float(np.sqrt(np.mean((d[m] - data.depth[m]) ** 2))),
            float(np.sqrt(np.mean((ell[m] - data.length[m]) ** 2))))


def _fit(data: IdentificationData, knots: np.ndarray, smoothness: float,
         length_weight: float, max_nfev: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                       dict[str, Any]]:
    from scipy.optimize import least_squares

    k = knots.size
    A0, B0, c0 = _joint_solve(data, knots, smoothness)
    m = data.mask
    n = int(m.sum())
    wl = math.sqrt(length_weight)
    d_meas, l_meas = data.depth[m], data.length[m]
    D = slope_change_matrix(knots)

    def residuals(p):
        A, B, c = _unpack(p, k)
        d, ell = free_run_layers(knots, A, B, c, data.theta, data.power, data.mask)
        out = [(d[m] - d_meas) / (_DEPTH_SCALE * math.sqrt(n)),
               wl * (ell[m] - l_meas) / (_DEPTH_SCALE * math.sqrt(n))]
        if smoothness > 0.0 and k > 2:
            # a light slope-change penalty (module docstring)
            P = np.concatenate([A.reshape(k, 4), B / 1e-6, c / _DEPTH_SCALE], axis=1)
            out.append(math.sqrt(smoothness) * (D @ P).reshape(-1) * 1e-2)
        return np.concatenate(out)

    p0 = _pack(A0, B0, c0)
    res = least_squares(residuals, p0, method="trf", x_scale="jac", max_nfev=max_nfev)
    A, B, c = _unpack(res.x, k)
    stable = all(np.max(np.abs(np.linalg.eigvals(a))) < PLAUSIBLE_BOUNDS["spectral_radius"]
                 for a in A)
    info = {"cost_start": float(0.5 * np.sum(residuals(p0) ** 2)),
            "cost_end": float(res.cost), "nfev": int(res.nfev), "status": int(res.status),
            "stable": bool(stable)}
    if not stable:  # an unstable knot is no melt pool model: keep the start
        return A0, B0, c0, {**info, "kept": "equation_error_start"}
    return A, B, c, {**info, "kept": "output_error"}


def select_knots(data: IdentificationData, knot_grid: Sequence[int] = KNOT_GRID,
                 folds: int = 5, smoothness: float = SMOOTHNESS,
                 length_weight: float = LENGTH_WEIGHT, max_nfev: int = 200
                 ) -> tuple[int, list[dict[str, Any]]]:
    """The knot count by cross-validation over prints and the one-standard-error rule
    (module docstring). Returns it and the table (per count: mean held-out free-run
    depth RMSE, m, its standard error over folds, the per-fold values)."""
    splits = print_folds(data, folds)
    table = []
    for nk in knot_grid:
        per_fold = []
        for train, test in splits:
            knots = theta_knots(train.theta, int(nk))
            A, B, c, _ = _fit(train, knots, smoothness, length_weight, max_nfev)
            per_fold.append(free_run_rmse(knots, A, B, c, test)[0])
        f = np.array(per_fold)
        table.append({"n_knots": int(nk), "depth_rmse": float(f.mean()),
                      "se": float(f.std(ddof=1) / math.sqrt(f.size)),
                      "per_fold": f.tolist()})
    best = min(table, key=lambda r: r["depth_rmse"])
    chosen = min(r["n_knots"] for r in table
                 if r["depth_rmse"] <= best["depth_rmse"] + best["se"])
    return chosen, table


def fit_output_error(data: IdentificationData, n_knots: int | None = None,
                     smoothness: float = SMOOTHNESS, length_weight: float = LENGTH_WEIGHT,
                     metadata: Mapping[str, Any] | None = None, max_nfev: int = 400,
                     folds: int = 5) -> LPVModel:
    """The LPV model by output error (module docstring); ``n_knots`` by
    :func:`select_knots` if None. ``metadata["identification"]`` holds the selection
    table, the cost at the equation-error start and at the end, and which was kept."""
    if data.n_layers == 0:
        raise ValueError("empty identification data set")
    table = None
    if n_knots is None:
        n_knots, table = select_knots(data, folds=folds, smoothness=smoothness,
                                      length_weight=length_weight)
    knots = theta_knots(data.theta, int(n_knots))
    A, B, c, info = _fit(data, knots, smoothness, length_weight, max_nfev)
    meta = {
        "source": dict(data.metadata), "n_layers": data.n_layers, "n_points": int(knots.size),
        "n_controls": data.n_controls, "fidelity": data.metadata.get("fidelity"),
        "dx": data.metadata.get("dx"), "seeds": data.metadata.get("seeds"),
        "melt_pool_measure": data.metadata.get("melt_pool_measure"),
        "code_version": code_version(), "date": utc_now(),
        "method": "output error (free-run simulation of every lit run from x = 0), "
                  "trust-region Gauss-Newton from the joint equation-error fit; knots by "
                  "cross-validation and the one-standard-error rule",
        "n_knots": int(n_knots), "smoothness": float(smoothness),
        "length_weight": float(length_weight),
        "data_theta_range": [float(data.theta.min()), float(data.theta.max())],
        "identification": {**info, "knot_selection": table},
    }
    meta.update(metadata or {})
    model = LPVModel(knots, A, B, c, meta)
    model.metadata["training_rmse"] = model.rmse(data)
    return model


__all__ = ["KNOT_GRID", "LENGTH_WEIGHT", "SMOOTHNESS", "fit_output_error", "free_run_rmse",
           "select_knots"]
