"""The evaluation protocol: what one print scores, how prints are aggregated, how
sure the numbers are, and the floor they are measured against.

Per print, over the scored window of layers (default 3-10, 1-based):

- ``layer_rms``: the RMS over the window's layers of the layer-mean depth error
  (the mean depth over a layer's lit segments minus d_ref), m: what a
  layer-to-layer controller can act on;
- ``segment_rms``: the RMS over every lit segment of the window of the depth error
  d_i - d_ref, m: what the MPC's cost charges.

Aggregation (one, stated everywhere): the mean over the evaluation seeds of the
per-print RMS. Every arm prints the same seeds (paired), so the difference between
two arms is taken seed by seed. Uncertainty: percentile bootstrap over seeds
(:data:`N_BOOT` resamples, 95 %), for each arm's mean, for the paired difference
and for the paired ratio of two arms' means.

The floor: with the same input on every seed (open loop at a constant power), the
depth still differs from seed to seed (the powder is random). Each seed's RMS
deviation from the seed mean over the window (of the layer means, or of every lit
segment), corrected for the seed mean's own estimate and averaged over seeds as the
scores are, is the scale of the error that a controller acting before each layer
cannot be expected to remove: a reference level on the same quantity and scale as
the error (``layer_rms`` against the layer floor, ``segment_rms`` against the
segment floor), not a strict bound (:func:`floor`). What the seed mean itself does
from layer to layer beyond a smooth trend (a quadratic in the layer index over the
window), less its own noise, is reported beside it as ``pattern_rms``: a
deterministic layer-to-layer pattern that every seed shares, which a perfect
controller could remove only if its model knew it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

N_BOOT = 10_000
"""Bootstrap resamples."""

LEVEL = 0.95
"""Confidence level of every interval."""

AGGREGATION = "mean over seeds of the per-print RMS over layers {lo}-{hi}"
"""The one aggregation, as the tables state it."""


def window_rows(n_layers: int, layers: tuple[int, int]) -> slice:
    """Rows (0-based) of the 1-based inclusive window ``layers``, cut to ``n_layers``;
    ``ValueError`` if it selects none."""
    lo, hi = max(1, int(layers[0])), min(int(n_layers), int(layers[1]))
    if hi < lo:
        raise ValueError(f"layers={tuple(layers)} selects no layer of a {n_layers}-layer print")
    return slice(lo - 1, hi)


def print_scores(depth: np.ndarray, power: np.ndarray, target: float,
                 layers: tuple[int, int] = (3, 10)) -> dict[str, float]:
    """``layer_rms`` and ``segment_rms`` (m) of one print (module docstring).

    :param depth: (n_layers, N) depth at the end of each segment, m: the layers
        printed (a print the plant stopped has fewer; none in the window gives NaN).
    :param power: (n_layers, N) applied power, W (lit where > 0).
    """
    depth = np.asarray(depth, dtype=float)
    power = np.asarray(power, dtype=float)
    nan = {"layer_rms": float("nan"), "segment_rms": float("nan")}
    if depth.ndim != 2 or depth.shape[0] < max(1, int(layers[0])):
        return nan  # a print the plant stopped before the window
    rows = window_rows(depth.shape[0], layers)
    d, lit = depth[rows], power[rows] > 0
    done = np.all(np.isfinite(d) | ~lit, axis=1) & lit.any(axis=1)
    if not done.any():
        return nan
    d, lit = d[done], lit[done]
    layer_err = np.array([row[m].mean() for row, m in zip(d, lit, strict=True)]) - target
    seg_err = d[lit] - target
    return {"layer_rms": float(np.sqrt(np.mean(layer_err**2))),
            "segment_rms": float(np.sqrt(np.mean(seg_err**2)))}


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed))


def bootstrap_mean(values: Sequence[float], n_boot: int = N_BOOT, seed: int = 0
                   ) -> dict[str, Any]:
    """Mean of ``values`` (one per seed) with its percentile bootstrap interval."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0}
    idx = _rng(seed).integers(0, x.size, size=(n_boot, x.size))
    means = x[idx].mean(axis=1)
    a = (1.0 - LEVEL) / 2.0
    return {"mean": float(x.mean()), "lo": float(np.quantile(means, a)),
            "hi": float(np.quantile(means, 1.0 - a)), "n": int(x.size)}


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the 25 % trimmed mean of ``values`` (``scipy.stats.trim_mean``,
    which rliable uses too: floor(n / 4) values cut from each end, none weighted
    fractionally; with 5 runs, the mean of the middle 3)."""
    from scipy.stats import trim_mean

    x = np.asarray(values, dtype=float)
    return float(trim_mean(x[np.isfinite(x)], 0.25)) if np.isfinite(x).any() else float("nan")


def bootstrap_iqm(values: Sequence[float], n_boot: int = N_BOOT, seed: int = 0
                  ) -> dict[str, Any]:
    """:func:`iqm` of ``values`` (one per training run) with its percentile bootstrap
    interval over runs (the aggregate of the RL baselines, docs/rl.md). A run without
    a finite score is left out and counted in ``n_dropped``. With a handful of runs the
    percentile interval is coarse and covers less than its nominal 95 %."""
    x = np.asarray(values, dtype=float)
    dropped = int(np.count_nonzero(~np.isfinite(x)))
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"iqm": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0,
                "n_dropped": dropped}
    from scipy.stats import trim_mean

    idx = _rng(seed).integers(0, x.size, size=(n_boot, x.size))
    boots = trim_mean(x[idx], 0.25, axis=1)
    a = (1.0 - LEVEL) / 2.0
    return {"iqm": iqm(x), "lo": float(np.quantile(boots, a)),
            "hi": float(np.quantile(boots, 1.0 - a)), "n": int(x.size), "n_dropped": dropped}


def paired(a: Sequence[float], b: Sequence[float], n_boot: int = N_BOOT, seed: int = 0
           ) -> dict[str, Any]:
    """Paired comparison of two arms on the same seeds (``a[i]``, ``b[i]``: seed i):
    the mean difference a - b and the ratio mean(a) / mean(b), each with its
    percentile bootstrap interval (the seeds resampled together), and the share of
    seeds on which a is below b."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired arms need the same seeds: {x.shape} against {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size == 0:
        nan = float("nan")
        return {"diff": nan, "diff_lo": nan, "diff_hi": nan, "ratio": nan, "ratio_lo": nan,
                "ratio_hi": nan, "a_below_b": nan, "n": 0}
    idx = _rng(seed).integers(0, x.size, size=(n_boot, x.size))
    xa, ya = x[idx].mean(axis=1), y[idx].mean(axis=1)
    q = (1.0 - LEVEL) / 2.0
    d, r = xa - ya, xa / ya
    return {"diff": float(x.mean() - y.mean()), "diff_lo": float(np.quantile(d, q)),
            "diff_hi": float(np.quantile(d, 1.0 - q)), "ratio": float(x.mean() / y.mean()),
            "ratio_lo": float(np.quantile(r, q)), "ratio_hi": float(np.quantile(r, 1.0 - q)),
            "a_below_b": float(np.mean(x < y)), "n": int(x.size)}


def detrend(x: np.ndarray) -> tuple[np.ndarray, int, float]:
    """(residual, degrees of freedom, lag-1 autocorrelation) of a sequence about its
    least-squares quadratic in the index (a line for three points or fewer); the
    autocorrelation is near -1 for a period-2 alternation, NaN if it is undefined."""
    x = np.asarray(x, dtype=float)
    n = x.size
    k = np.arange(n, dtype=float)
    deg = min(2, n - 1)
    resid = x - np.polyval(np.polyfit(k, x, deg), k)
    ss = float(np.sum(resid**2))
    lag1 = float(np.sum(resid[1:] * resid[:-1]) / ss) if n > 2 and ss > 0.0 else float("nan")
    return resid, max(n - (deg + 1), 1), lag1


def alternation(layer_means: np.ndarray, first: int = 2, last: int = 10
                ) -> dict[str, Any]:
    """The period-2 part of the pattern, seed by seed: for each seed, the mean over layers
    ``first``-``last`` of (-1)^k times its layer-mean depth minus a quadratic trend (m;
    k the layer index), then the mean over seeds with its percentile bootstrap interval.
    Unlike the lag-1 autocorrelation of the seed mean (scale-free: for pure noise over 9
    layers, quadratic detrend, it averages -0.33 with a standard deviation of 0.24, so
    |lag-1| < 0.3 holds for 43 % of patternless plants), its interval shrinks with the
    seeds, and an interval containing zero says that no alternation is resolved."""
    per_seed = []
    for x in np.asarray(layer_means, dtype=float):
        resid = detrend(x[first - 1:last])[0]
        per_seed.append(float(np.mean(resid * (-1.0) ** np.arange(first, last + 1))))
    return bootstrap_mean(per_seed)


def floor(depths: Sequence[np.ndarray], powers: Sequence[np.ndarray], target: float,
          layers: tuple[int, int] = (3, 10), n_boot: int = N_BOOT, seed: int = 0
          ) -> dict[str, Any]:
    """The floor of prints made with the same input on different seeds (module docstring).

    On the scale of the scores: per seed, the RMS over the window of its deviation from
    the seed mean (layer means, or every lit segment), times sqrt(S / (S - 1)) (the
    seed mean is estimated from the same S seeds), then the mean over seeds, with the
    percentile bootstrap of that mean over seeds. It is a reference level, not a strict
    lower bound: it is measured at the constant input, not at a controller's operating
    point, and feedback could in principle remove a seed's scatter that persists from
    layer to layer.

    ``pattern_rms``: the seed mean's layer error about a quadratic trend, with the
    part its own noise contributes (the seed-to-seed variance / S per layer) taken out:
    sqrt(max(0, RSS / (n - 3) - mean variance / S)).

    :param depths, powers: per seed, (n_layers, N) depth (m) and power (W).
    :return: ``layer`` and ``segment`` (m, with their intervals), ``pattern_rms`` (m),
        ``pattern_lag1`` (the lag-1 autocorrelation of the detrended seed mean, -) and
        the seed-mean layer error they are taken from.
    """
    D = np.stack([np.asarray(d, dtype=float) for d in depths])
    P = np.stack([np.asarray(p, dtype=float) for p in powers])
    n_seeds = D.shape[0]
    if n_seeds < 2:
        raise ValueError("the floor needs at least two seeds")
    if not np.all((P > 0) == (P[0] > 0)):
        raise ValueError("the floor needs the same laser-on sets on every seed")
    rows = window_rows(D.shape[1], layers)
    lit = P[0, rows] > 0
    seg = D[:, rows]                                            # (S, L, N)
    lay = np.stack([[row[m].mean() for row, m in zip(s, lit, strict=True)] for s in seg])
    corr = math.sqrt(n_seeds / (n_seeds - 1.0))
    per_seed_lay = corr * np.sqrt(np.mean((lay - lay.mean(axis=0)) ** 2, axis=1))
    dev_seg = (seg - seg.mean(axis=0))[:, lit]                  # (S, lit samples)
    per_seed_seg = corr * np.sqrt(np.mean(dev_seg**2, axis=1))
    mean_err = lay.mean(axis=0) - target
    resid, dof, lag1 = detrend(mean_err)
    noise = float(np.mean(lay.var(axis=0, ddof=1))) / n_seeds
    pattern = math.sqrt(max(0.0, float(np.sum(resid**2)) / dof - noise))

    def level(x, s):
        b = bootstrap_mean(x, n_boot, seed + s)
        return {"value": b["mean"], "lo": b["lo"], "hi": b["hi"]}

    return {"layer": level(per_seed_lay, 0), "segment": level(per_seed_seg, 1),
            "pattern_rms": pattern, "pattern_lag1": lag1,
            "seed_mean_layer_error": mean_err.tolist(),
            "n_seeds": int(n_seeds)}


def score_table(episodes: Sequence[Mapping[str, Any]], layers: tuple[int, int]
                ) -> dict[tuple[str, str, str], dict[int, dict[str, float]]]:
    """(plant, geometry, agent) -> seed -> :func:`print_scores` of every print."""
    out: dict[tuple[str, str, str], dict[int, dict[str, float]]] = {}
    for ep in episodes:
        key = (ep["fidelity"], ep["geometry"], ep["agent"])
        out.setdefault(key, {})[int(ep["seed"])] = print_scores(
            np.asarray(ep["depth_m"]), np.asarray(ep["power_W"]), ep["target_depth_m"], layers)
    return out


def compare_arms(episodes: Sequence[Mapping[str, Any]], layers: tuple[int, int],
                 n_boot: int = N_BOOT) -> list[dict[str, Any]]:
    """Every paired comparison the evaluation supports, on the seeds both arms share:
    two agents on the same plant and geometry (``kind="agents"``), and one agent on a
    plant against the same agent on the first plant listed (``kind="plants"``, e.g.
    under a mismatch against the nominal plant)."""
    table = score_table(episodes, layers)
    plants = list(dict.fromkeys(k[0] for k in table))
    pairs: list[tuple[str, tuple, tuple]] = []
    scenes = list(dict.fromkeys(k[:2] for k in table))
    for scene in scenes:
        arms = [k for k in table if k[:2] == scene]
        pairs += [("agents", ka, kb) for i, ka in enumerate(arms) for kb in arms[i + 1:]]
    for ka in table:
        kb = (plants[0],) + ka[1:]
        if ka[0] != plants[0] and kb in table:
            pairs.append(("plants", ka, kb))
    out = []
    for kind, ka, kb in pairs:
        seeds = sorted(set(table[ka]) & set(table[kb]))
        if not seeds:
            continue
        row = {"kind": kind, "plant": ka[0], "geometry": ka[1], "a": ka[2],
               "plant_b": kb[0], "b": kb[2], "seeds": seeds}
        for m in ("layer_rms", "segment_rms"):
            row[m] = paired([table[ka][s][m] for s in seeds],
                            [table[kb][s][m] for s in seeds], n_boot)
        out.append(row)
    return out


__all__ = ["AGGREGATION", "LEVEL", "N_BOOT", "alternation", "bootstrap_mean", "compare_arms",
           "detrend", "floor", "paired", "print_scores", "score_table", "window_rows"]
