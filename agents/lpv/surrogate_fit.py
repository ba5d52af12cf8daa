"""Fitting the surrogate plant (:mod:`lpbf_env.surrogate`) to prints of the plant it
stands for.

The LPV model is the identified one (it is not refitted: the surrogate's layer is
the MPC's model). From the prints (:class:`agents.lpv.identification.IdentificationData`,
each tagged with its absorptivity and layer thickness) this fits, in order:

1. the model's mean bias on the reference prints (kept: the surrogate stands for the
   plant) and the depth shift per metre of extra layer thickness, from the mean residual
   (plant minus model, lit segments, layers after ``skip_layers``) of the prints at
   other thicknesses against that of the reference prints (least squares through 0);
2. the noise, on the reference prints: per-segment AR(1) from the residuals about
   each layer's mean (marginal scatter and lag-one coefficient, pooled over lit
   runs, both corrected for the layer mean taken out, so that the surrogate's noise,
   drawn and then centred on each layer, has the residuals' statistics); per-layer
   scatter from the within-print variance of the layer means; per-print scatter from
   the variance of the print means less the part the layer scatter explains (a
   one-way random-effects split, method of moments, clamped at 0);
3. the theta transition by least squares on every print's layers
   (:func:`lpbf_env.surrogate.transition_features`), its residual scatter with the
   degrees of freedom taken off.

:func:`validate` scores a surrogate on prints it was not fitted to: its noise-free
free run from the plant's applied powers (theta from its own transition) against
the plant, per layer, beside the plant's seed-to-seed scatter of the same quantity.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from agents.lpv.fast import model_at, run_states
from agents.lpv.identification import IdentificationData
from agents.lpv.model import LPVModel
from lpbf_env.config import ProcessConfig
from lpbf_env.surrogate import FEATURES, SurrogateModel, transition_features


def ar1_mean_variance(sigma: float, phi: float, n: int) -> float:
    """Variance of the mean of n consecutive stationary AR(1) terms of marginal
    scatter ``sigma`` and lag-one coefficient ``phi``:
    sigma^2 / n [1 + 2 sum_{k<n} (1 - k/n) phi^k]."""
    k = np.arange(1, n)
    return sigma ** 2 / n * (1.0 + 2.0 * float(np.sum((1.0 - k / n) * phi ** k)))


def residuals(model: LPVModel, data: IdentificationData, absorptivity_ratio: float = 1.0,
              depth_shift: float = 0.0) -> list[np.ndarray]:
    """Per layer, the plant's depth minus the model's (m) on the lit segments, the model
    run at the layer's measured theta with the applied power scaled by
    ``absorptivity_ratio`` and shifted by ``depth_shift`` (m)."""
    out = []
    for k in range(data.theta.shape[0]):
        A, B, c, _ = model_at(model.thetas, model.A, model.B, model.c, float(data.theta[k]))
        mask = np.asarray(data.mask[k], dtype=bool)
        pred, _ = run_states(A, B, c, np.ascontiguousarray(data.power[k]) * absorptivity_ratio,
                             mask, True)
        out.append((data.depth[k] - pred - depth_shift)[mask])
    return out


def _layers_after(data: IdentificationData, skip: int) -> np.ndarray:
    return np.flatnonzero(np.asarray(data.layer) >= skip)


def fit_noise(res: Sequence[np.ndarray], data: IdentificationData,
              skip_layers: int) -> dict[str, float]:
    """The per-segment, per-layer and per-print scatter of ``res`` (see the module
    docstring), m; with the layer and print counts they came from."""
    rows = _layers_after(data, skip_layers)
    dev, lag_a, lag_b, n_seg = [], [], [], []
    by_print: dict[int, list[float]] = {}
    for k in rows:
        r = res[k]
        if r.size < 2:
            continue
        m = float(np.mean(r))
        w = r - m
        dev.append(w)
        lag_a.append(w[:-1])
        lag_b.append(w[1:])
        n_seg.append(r.size)
        by_print.setdefault(int(data.print_index[k]), []).append(m)
    w_all = np.concatenate(dev)
    n_bar = 1.0 / float(np.mean(1.0 / np.asarray(n_seg, dtype=float)))  # the bias is ~1/n
    # The residuals about each layer's own mean understate both figures: the lag-one
    # coefficient by about (1 + 3 phi) / n (Marriott & Pope 1954, Biometrika 41:390),
    # the variance by the variance of the mean itself (ar1_mean_variance / sigma^2).
    raw = float(np.sum(np.concatenate(lag_a) * np.concatenate(lag_b)) / np.sum(w_all ** 2))
    phi = float(np.clip((raw * n_bar + 1.0) / (n_bar - 3.0), -0.99, 0.99))
    # weighted by n, as the pooled sum of squares is
    shrink = float(np.average([1.0 - ar1_mean_variance(1.0, phi, n) for n in n_seg],
                              weights=n_seg))
    seg_std = math.sqrt(float(np.mean(w_all ** 2)) / shrink)
    means = [np.asarray(v) for v in by_print.values() if len(v) >= 2]
    # the surrogate's segment noise has zero mean over each layer (it is drawn, then its
    # lit mean taken out), so the layer means carry the whole measured layer scatter
    within = float(np.mean([np.var(v, ddof=1) for v in means]))
    layer_var = within
    n_l = float(np.mean([v.size for v in means]))
    print_means = np.array([v.mean() for v in means])
    between = float(np.var(print_means, ddof=1)) if print_means.size > 1 else 0.0
    seed_var = max(0.0, between - within / n_l)
    return {"segment_std": seg_std, "segment_ar": phi, "layer_std": math.sqrt(layer_var),
            "seed_std": math.sqrt(seed_var), "mean_residual": float(np.mean(print_means)),
            "n_prints": len(means), "n_layers": int(sum(v.size for v in means))}


def _features(data: IdentificationData, abs_ratio: float, dthick: float,
              segment_time: float, thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """(features (n, F), next theta (n,)) of the layers of ``data`` that have a next
    layer in the same print."""
    X, y = [], []
    for k in range(data.theta.shape[0] - 1):
        if data.print_index[k + 1] != data.print_index[k]:
            continue
        X.append(transition_features(float(data.theta[k]), data.power[k],
                                     np.asarray(data.mask[k], dtype=bool), abs_ratio, dthick,
                                     segment_time, (int(data.layer[k]) + 1) * thickness))
        y.append(float(data.theta[k + 1]))
    return np.array(X), np.array(y)


def fit_surrogate(model: LPVModel, sets: Mapping[str, tuple[IdentificationData, float, float]],
                  reference: Sequence[str], stands_for: Mapping[str, Any],
                  process: ProcessConfig | None = None, skip_layers: int = 1,
                  metadata: Mapping[str, Any] | None = None) -> tuple[SurrogateModel, dict]:
    """Fit a surrogate (see the module docstring).

    :param model: the LPV model of the plant (its layer model).
    :param sets: name -> (prints, absorptivity (-), layer thickness (m)).
    :param reference: names of the sets at the reference conditions
        (``stands_for["absorptivity"]``, ``stands_for["layer_thickness"]``); the noise
        is fitted on them.
    :param stands_for: the plant's fields (see :class:`lpbf_env.surrogate.SurrogateModel`).
    :param skip_layers: leading layers of each print left out of the depth statistics
        (layer 1 starts from the cold substrate).
    :return: the surrogate and a report (per-set residual means, m; the fit's numbers).
    """
    p = process or ProcessConfig()
    a_ref, t_ref = float(stands_for["absorptivity"]), float(stands_for["layer_thickness"])
    report: dict[str, Any] = {"sets": {}}
    res_mean: dict[str, float] = {}
    for name, (data, a, t) in sets.items():
        res = residuals(model, data, a / a_ref)
        rows = _layers_after(data, skip_layers)
        unscaled = residuals(model, data, 1.0)
        res_mean[name] = float(np.mean(np.concatenate([res[k] for k in rows])))
        report["sets"][name] = {
            "absorptivity": a, "layer_thickness_m": t, "n_prints": int(np.unique(
                data.print_index).size),
            "mean_residual_m": res_mean[name],
            "mean_residual_unscaled_power_m": float(np.mean(np.concatenate(
                [unscaled[k] for k in rows])))}
    base = float(np.mean([res_mean[n] for n in reference]))
    dts = np.array([t - t_ref for (_, _, t) in sets.values()])
    off = np.array([res_mean[n] - base for n in sets])
    gain = float(np.sum(dts * off) / np.sum(dts ** 2)) if np.any(dts != 0) else 0.0
    report["thickness_gain_m_per_m"] = gain

    ref_data = [sets[n][0] for n in reference]
    merged = _merge(ref_data)
    noise = fit_noise(residuals(model, merged), merged, skip_layers)
    report["noise"] = noise

    X, y = [], []
    for data, a, t in sets.values():
        Xi, yi = _features(data, a / a_ref, t - t_ref, p.segment_time, t)
        X.append(Xi)
        y.append(yi)
    X, y = np.concatenate(X), np.concatenate(y)
    w, *_ = np.linalg.lstsq(X, y, rcond=None)
    rank = int(np.linalg.matrix_rank(X))
    resid = y - X @ w
    theta_std = float(math.sqrt(np.sum(resid ** 2) / max(1, y.size - rank)))
    report["transition"] = {"weights": dict(zip(FEATURES, w.tolist(), strict=True)),
                            "rank": rank, "n_layers": int(y.size),
                            "residual_std_K": theta_std}
    theta0 = float(np.mean([d.theta[np.asarray(d.layer) == 0].mean()
                            for d, _, _ in sets.values()]))
    sur = SurrogateModel(
        knots=model.thetas.copy(), A=model.A.copy(), B=model.B.copy(), c=model.c.copy(),
        lit_form=True, transition=w, theta0=theta0, theta_std=theta_std,
        seed_std=noise["seed_std"], layer_std=noise["layer_std"],
        segment_std=noise["segment_std"], segment_ar=noise["segment_ar"],
        thickness_gain=gain, depth_offset=base, stands_for=dict(stands_for),
        metadata=dict(metadata or {}))
    return sur, report


def _merge(datas: Sequence[IdentificationData]) -> IdentificationData:
    """One data set of several, print indices kept apart."""
    parts, offset = [], 0
    for d in datas:
        parts.append((d, offset))
        offset += int(np.max(d.print_index)) + 1
    cat = {k: np.concatenate([getattr(d, k) for d, _ in parts])
           for k in ("theta", "depth", "length", "power", "layer", "mask")}
    cat["print_index"] = np.concatenate([d.print_index + o for d, o in parts])
    return IdentificationData(metadata=dict(datas[0].metadata), **cat)


def free_run(sur: SurrogateModel, power: np.ndarray, mask: np.ndarray,
             absorptivity_ratio: float = 1.0, thickness_offset: float = 0.0,
             segment_time: float | None = None) -> dict[str, np.ndarray]:
    """The surrogate's noise-free print under the powers ``power`` (W, (L, N)) on the
    masks ``mask`` (bool (L, N)): theta (K, (L,)), depth and length (m, (L, N))."""
    p = ProcessConfig()
    st = segment_time if segment_time is not None else p.segment_time
    thickness = float(sur.stands_for["layer_thickness"]) + thickness_offset
    L = power.shape[0]
    theta = np.empty(L)
    depth = np.zeros_like(power, dtype=float)
    length = np.zeros_like(power, dtype=float)
    th = sur.theta0
    for k in range(L):
        theta[k] = th
        m = np.asarray(mask[k], dtype=bool)
        A, B, c, _ = model_at(sur.knots, sur.A, sur.B, sur.c, th)
        d, ell = run_states(A, B, c, np.ascontiguousarray(power[k]) * absorptivity_ratio, m,
                            True)
        depth[k] = np.where(m, d + sur.depth_offset + sur.thickness_gain * thickness_offset,
                            0.0)
        length[k] = np.where(m, ell, 0.0)
        th = float(sur.transition @ transition_features(th, power[k], m, absorptivity_ratio,
                                                        thickness_offset, st,
                                                        (k + 1) * thickness))
        th = min(max(th, p.ambient_temperature), 6000.0)  # as the plant clamps it
    return {"theta": theta, "depth": depth, "length": length}


def layer_mean_floor(sur: SurrogateModel) -> float:
    """The scatter (m) of a layer's mean depth about any noise-free model, by the
    surrogate's own noise figures (the per-print and per-layer offsets; the segment
    noise is centred on each layer): the smallest layer-mean error a deterministic
    surrogate can have."""
    return math.sqrt(sur.seed_std ** 2 + sur.layer_std ** 2)


def validate(sur: SurrogateModel, data: IdentificationData,
             absorptivity_ratio: float = 1.0, thickness_offset: float = 0.0
             ) -> dict[str, Any]:
    """Per-layer errors of the surrogate's noise-free free run against the prints of
    ``data`` (each run from the plant's applied powers, theta from its own transition).

    :return: per layer (1-based): RMS over prints of the layer-mean depth error (m),
        its mean (bias, m), of the theta error (K) and of the per-segment depth error
        (m); beside them the noise floor of the layer mean (:func:`layer_mean_floor`,
        m) and of the per-segment depth (the marginal scatter of all three noises, m).
    """
    prints = np.unique(data.print_index)
    L = int(np.max(data.layer)) + 1
    e_mean = np.full((prints.size, L), np.nan)
    e_theta = np.full((prints.size, L), np.nan)
    e_seg = np.full((prints.size, L), np.nan)
    for a, pidx in enumerate(prints):
        rows = np.flatnonzero(data.print_index == pidx)
        rows = rows[np.argsort(data.layer[rows])]
        run = free_run(sur, data.power[rows], data.mask[rows], absorptivity_ratio,
                       thickness_offset)
        for j, k in enumerate(rows):
            m = np.asarray(data.mask[k], dtype=bool)
            layer = int(data.layer[k])
            d_plant, d_sur = data.depth[k][m], run["depth"][j][m]
            e_mean[a, layer] = d_sur.mean() - d_plant.mean()
            e_seg[a, layer] = math.sqrt(float(np.mean((d_sur - d_plant) ** 2)))
            e_theta[a, layer] = run["theta"][j] - data.theta[k]

    def rms(x):
        return np.sqrt(np.nanmean(x ** 2, axis=0))

    seg_floor = math.sqrt(sur.seed_std ** 2 + sur.layer_std ** 2 + sur.segment_std ** 2)
    return {"layers": list(range(1, L + 1)), "n_prints": int(prints.size),
            "layer_mean_depth_rms_m": rms(e_mean).tolist(),
            "layer_mean_depth_bias_m": np.nanmean(e_mean, axis=0).tolist(),
            "theta_rms_K": rms(e_theta).tolist(),
            "segment_depth_rms_m": rms(e_seg).tolist(),
            "noise_floor_layer_mean_m": [layer_mean_floor(sur)] * L,
            "noise_floor_segment_m": seg_floor,
            "theta_one_step_std_K": sur.theta_std}
