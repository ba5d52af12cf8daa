"""The fidelity ladder: what each plant costs, how far it is from the reference, which a job needs.

A *rung* is one plant configuration (``gym.make`` overrides: fidelity, dx, powder
model) or a predictor (the LPV model fed the reference's theta). ``scripts/ladder.py``
prints every rung on the same inputs, geometries and seeds and hands the prints to
:func:`build_ladder`, which reduces them to, per rung:

* **cost**: CPU and wall seconds per 10-layer print (mean over its prints; one Numba
  thread per worker, so CPU seconds are what one core spends) and the peak resident
  memory of a print (MiB, the worker process's high-water mark, interpreter included);
* **error** against the reference rung, per metric of :data:`METRICS`: the RMS of the
  paired difference rung(seed s) - reference(seed s) over geometries, inputs, seeds and
  layers (segments for ``depth_segment``), with a 95 % bootstrap interval over seeds
  (seeds resampled with replacement, the same draw for every metric), and its *bias*,
  the RMS of the seed-mean difference;
* beside each metric the reference's **floor**: the same RMS between two reference
  prints of different seeds on the same input, the error of a second reference print;
  and the rung's **ratio** to it (error / floor over the same bootstrap draws, with its
  interval). In expectation error^2 = bias^2 + var(rung) + var(reference) and floor^2 =
  2 var(reference): a ratio of 1 is a rung that predicts a reference print as well as
  another reference print does; a rung smoother than the reference (no packing scatter
  of its own) can be below 1 with a bias, and a rung on the same powder model and dx
  as the reference may share its packings and so its scatter.

The same seed gives another powder packing on another rung (another dx, another
powder model), so the paired difference holds the seed-to-seed scatter of both plants.
With three seeds a percentile bootstrap over seeds covers about 75 % rather than its
nominal 95 %: the intervals are indicative.

:func:`recommend` answers "which plant for this job": the cheapest plant rung (not a
predictor, which needs the reference's own theta) that the plant never stopped and
that covers every value the reference has, whose error in every metric of the job
(:data:`JOBS`) is not resolved above the reference's floor (the lower end of its ratio
interval at most 1), or, with an explicit tolerance, whose error is at most that. The
evidence comes with the answer. The shipped ladder (``lpbf_env/data/ladder.json``,
written by ``python scripts/ladder.py``) is what :func:`load_ladder` reads by default;
every field is checked on load.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .io import atomic_write, dumps

DATA_FILE = Path(__file__).resolve().parent / "data" / "ladder.json"
"""The shipped ladder summary (``python scripts/ladder.py``)."""

PAPER_PLANT_CPU_S = 7200.0
"""The paper's plant: about 2 h of one core per 10-layer print (the paper's runtime)."""

LAYERS_PER_PRINT = 10
"""Costs are reported per print of this many layers (the paper's part)."""

N_BOOT = 2000
"""Bootstrap resamples of the seeds for every interval."""


@dataclass(frozen=True)
class Metric:
    """One quantity a rung is judged on: its unit and what it is."""

    unit: str
    description: str
    scale: float = 1.0
    """Factor to the unit printed in tables (m -> um: 1e6)."""
    shown: str = ""
    """The printed unit."""


METRICS: dict[str, Metric] = {
    "depth_layer": Metric("m", "layer-mean melt pool depth over lit segments, every layer",
                          1e6, "um"),
    "length_layer": Metric("m", "layer-mean melt pool length over lit segments, every layer",
                           1e6, "um"),
    "theta_layer": Metric("K", "theta (mean surface temperature before the layer), layers 2 on",
                          1.0, "K"),
    "remelt_layer": Metric("m", "layer-mean remelt depth of the previous layer over lit "
                           "segments, layers 2 on", 1e6, "um"),
    "unmelted_layer": Metric("-", "share of the part below its top never fully molten, "
                             "every layer", 100.0, "%"),
    "depth_segment": Metric("m", "melt pool depth of every lit segment of every layer",
                            1e6, "um"),
    "closed_loop": Metric("m", "RMS depth error over layers 3-10 of the LPV-MPC identified on "
                          "the rung and run on the reference plant", 1e6, "um"),
}
"""What a rung is judged on. Every metric but ``closed_loop`` is an error against the
reference; ``closed_loop`` is the closed-loop tracking error itself."""


@dataclass(frozen=True)
class Job:
    """A use of a plant: the metrics whose error decides whether a rung serves it."""

    metrics: tuple[str, ...]
    description: str


JOBS: dict[str, Job] = {
    "quick-look": Job(("depth_layer",),
                      "see how a power schedule builds heat: the layer-mean depth"),
    "identification-data": Job(("depth_segment", "theta_layer"),
                               "data for the LPV model: depth per segment at the theta reached"),
    "rl-training": Job(("depth_layer", "theta_layer"),
                       "many episodes of the layer-to-layer dynamics a policy learns"),
    "controller-tuning": Job(("closed_loop",),
                             "a controller built on the rung, judged on the reference"),
    "final-evaluation": Job(("depth_layer", "length_layer", "theta_layer", "depth_segment"),
                            "the figures a study reports"),
    "melt-pool-physics": Job(("depth_segment", "remelt_layer", "unmelted_layer"),
                             "what the pool fuses: depth, remelt, unfused powder"),
}
"""The jobs :func:`recommend` knows and the metrics each is judged on."""


# ----------------------------------------------------------------------------- per print


def _layer_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mean of ``values`` (L, N) over each layer's lit segments; nan where none is lit."""
    out = np.full(values.shape[0], np.nan)
    for k in range(values.shape[0]):
        if mask[k].any():
            out[k] = float(np.mean(values[k][mask[k]]))
    return out


def metric_values(p: Mapping[str, Any], metric: str) -> np.ndarray:
    """The values of ``metric`` in print ``p`` (a print of ``scripts/ladder.py``): (L,)
    per layer, or (L, N) per segment with nan on unlit segments; nan where the rung
    does not model the quantity."""
    mask = np.asarray(p["mask"], dtype=bool)
    if metric == "depth_layer":
        return _layer_mean(np.asarray(p["depth"], float), mask)
    if metric == "length_layer":
        return _layer_mean(np.asarray(p["length"], float), mask)
    if metric == "theta_layer":
        v = np.asarray(p["theta"], float).copy()
        v[:1] = np.nan  # the first layer starts on the cold plate on every plant
        return v
    if metric == "remelt_layer":
        v = _layer_mean(np.asarray(p["remelt"], float), mask)
        v[:1] = np.nan  # layer 1 has no earlier layer of the part to remelt
        return v
    if metric == "unmelted_layer":
        return np.asarray(p["unmelted"], float).copy()
    if metric == "depth_segment":
        return np.where(mask, np.asarray(p["depth"], float), np.nan)
    raise ValueError(f"metric {metric!r} unknown; choose one of {sorted(METRICS)}")


def _cell(p: Mapping[str, Any]) -> tuple[str, str]:
    return str(p["geometry"]), str(p["input"])


def _stack(prints: Sequence[Mapping[str, Any]], metric: str, cells: Sequence[tuple],
           seeds: Sequence[int], n_layers: int) -> np.ndarray:
    """(cells, seeds, values) of ``metric``, nan where a print or a layer is missing."""
    by = {(*_cell(p), int(p["seed"])): p for p in prints}
    rows = []
    for c in cells:
        per_seed = []
        for s in seeds:
            p = by.get((*c, s))
            if p is None:
                per_seed.append(None)
                continue
            v = metric_values(p, metric)
            full = np.full((n_layers, *v.shape[1:]), np.nan)
            full[: min(n_layers, v.shape[0])] = v[:n_layers]
            per_seed.append(full.reshape(-1))
        width = max((len(v) for v in per_seed if v is not None), default=0)
        rows.append([np.full(width, np.nan) if v is None else v for v in per_seed])
    width = max((len(v) for r in rows for v in r), default=0)
    return np.array([[np.pad(v, (0, width - len(v)), constant_values=np.nan) for v in r]
                     for r in rows]).reshape(len(cells), len(seeds), width)


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")


def _boot_draws(n_seeds: int, rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, n_seeds, size=(N_BOOT, n_seeds))


def _interval(boot: np.ndarray) -> tuple[float, float]:
    """95 % percentile interval of the finite bootstrap values (nan if none)."""
    boot = boot[np.isfinite(boot)]
    if not boot.size:
        return math.nan, math.nan
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(lo), float(hi)


def _boot_paired(d: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """RMS of the paired differences ``d`` (cells, seeds, values) of each seed draw."""
    return np.array([_rms(d[:, idx]) for idx in draws])


def _pairs_rms(ref: np.ndarray, idx: np.ndarray) -> float:
    """RMS of ref(seed a) - ref(seed b) over the pairs of positions of ``idx`` that are
    different seeds (nan if there is none)."""
    diffs = [(ref[:, a] - ref[:, b]).reshape(-1) for i, a in enumerate(idx)
             for b in idx[i + 1:] if a != b]
    return _rms(np.concatenate(diffs)) if diffs else math.nan


def seed_floor(ref: np.ndarray, draws: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
    """The reference's own scatter: RMS of ref(seed a) - ref(seed b) over every pair of
    different seeds, its bootstrap interval (pairs of a draw that are the same seed are
    left out) and the bootstrap values themselves. Its ``n`` counts the pairs of values.
    With two seeds there is one pair and no interval (nan)."""
    n = ref.shape[1]
    boot = np.array([_pairs_rms(ref, idx) for idx in draws]) if n >= 3 else np.full(len(draws),
                                                                                 np.nan)
    lo, hi = _interval(boot)
    n_pairs = sum(int(np.isfinite(ref[:, a] - ref[:, b]).sum()) for a in range(n)
                  for b in range(a + 1, n))
    return ({"error": _pairs_rms(ref, np.arange(n)) if n >= 2 else math.nan, "lo": lo, "hi": hi,
             "n": n_pairs}, boot)


def paired_error(rung: np.ndarray, ref: np.ndarray, draws: np.ndarray,
                 floor_boot: np.ndarray | None = None, floor: float = math.nan
                 ) -> dict[str, Any]:
    """Paired RMS error of ``rung`` against ``ref`` (both (cells, seeds, values)), its
    95 % bootstrap interval over seeds (``draws``: resampled seed indices), its bias
    (RMS over cells and values of the seed-mean difference; it holds the seed noise
    too, about 2 var / n_seeds), the number of paired values and ``coverage``, the share
    of the reference's values the rung has. With the floor's bootstrap values
    (``floor_boot``, the same draws) and ``floor``: ``ratio`` = error / floor and its
    interval."""
    d = rung - ref
    boot = _boot_paired(d, draws)
    lo, hi = _interval(boot)
    with warnings.catch_warnings():  # all-nan columns are expected (unlit, not modelled)
        warnings.simplefilter("ignore", RuntimeWarning)
        bias = _rms(np.nanmean(d, axis=1))
    n_ref = int(np.isfinite(ref).sum())
    out = {"error": _rms(d), "lo": lo, "hi": hi, "bias": bias, "n": int(np.isfinite(d).sum()),
           "coverage": float(np.isfinite(d).sum() / n_ref) if n_ref else math.nan}
    if floor_boot is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            rlo, rhi = _interval(boot / floor_boot)
        out.update(ratio=out["error"] / floor if floor > 0 else math.nan,
                   ratio_lo=rlo, ratio_hi=rhi)
    return out


def _cost(prints: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Mean CPU and wall seconds per 10-layer print and the largest peak RSS (MiB). Over
    the prints that ran to their end when there are any (a stopped print's cost is its
    finished layers scaled to 10, which under-counts a part that grows)."""
    full = [p for p in prints if not p.get("stability_error")] or list(prints)
    cpu, wall, peak = [], [], []
    for p in full:
        n = len(np.asarray(p["cpu_s"]))
        if n == 0:
            continue
        cpu.append(float(np.sum(p["cpu_s"])) * LAYERS_PER_PRINT / n)
        wall.append(float(np.sum(p["wall_s"])) * LAYERS_PER_PRINT / n)
        peak.append(float(p.get("peak_rss_mib", math.nan)))
    return {"cpu_s_per_print": float(np.mean(cpu)) if cpu else math.nan,
            "wall_s_per_print": float(np.mean(wall)) if wall else math.nan,
            "peak_rss_mib": float(np.nanmax(peak)) if peak and np.isfinite(peak).any()
            else math.nan,
            "n_prints": len(cpu)}


def build_ladder(prints: Sequence[Mapping[str, Any]], reference: str,
                 predicted: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
                 closed_loop: Mapping[str, Mapping[str, Any]] | None = None,
                 seed: int = 0) -> dict[str, Any]:
    """The ladder summary (JSON-able) of the prints of ``scripts/ladder.py``.

    :param prints: dicts with ``rung``, ``env``, ``geometry``, ``input``, ``seed`` and
        the per-layer arrays of ``scripts/ladder.py``'s ``ladder_print`` (SI).
    :param reference: the rung every other is measured against.
    :param predicted: predictor label -> prints of the same form (their ``cpu_s`` the
        predictor's own cost); a label may not be a rung's.
    :param closed_loop: rung -> the closed loop of the MPC identified on it, run on the
        reference (``error``, ``lo``, ``hi`` m, ``n`` seeds, ``per_seed``, ``stopped``,
        ``vs_best``: the paired comparison with the best rung's, as ``scripts/ladder.py``
        reduces it).
    :param seed: seed of the bootstrap draws (the same draws for every rung and metric).
    :return: ``{"reference", "metrics", "floors", "rungs": {label: {"env", "kind",
        "cost", "metrics", "stability_errors"}}, ...}``.
    """
    groups: dict[str, list] = {}
    envs: dict[str, Any] = {}
    for p in prints:
        groups.setdefault(str(p["rung"]), []).append(p)
        envs.setdefault(str(p["rung"]), dict(p.get("env", {})))
    if reference not in groups:
        raise ValueError(f"reference rung {reference!r} has no prints; rungs: {sorted(groups)}")
    kinds = dict.fromkeys(groups, "plant")
    for name, ps in (predicted or {}).items():
        if name in groups:
            raise ValueError(f"predictor {name!r} has the name of a rung")
        groups[name] = [dict(p, rung=name) for p in ps]
        envs[name] = {}
        kinds[name] = "predictor"
    ref = groups[reference]
    cells = sorted({_cell(p) for p in ref})
    seeds = sorted({int(p["seed"]) for p in ref})
    n_layers = max(len(np.asarray(p["theta"])) for p in ref)
    draws = _boot_draws(len(seeds), np.random.default_rng(seed))
    floors, floor_boot, ref_stack = {}, {}, {}
    for m in METRICS:
        if m == "closed_loop":
            continue
        ref_stack[m] = _stack(ref, m, cells, seeds, n_layers)
        floors[m], floor_boot[m] = seed_floor(ref_stack[m], draws)
    rungs: dict[str, Any] = {}
    for name, ps in groups.items():
        entry: dict[str, Any] = {"env": envs[name], "kind": kinds[name], "cost": _cost(ps),
                                 "metrics": {}, "n_prints": len(ps),
                                 "stability_errors": [p["stability_error"] for p in ps
                                                      if p.get("stability_error")]}
        for m, rs in ref_stack.items():
            st = rs if name == reference else _stack(ps, m, cells, seeds, n_layers)
            if not np.isfinite(st).any():
                continue  # the rung does not model it (or never got there: see coverage)
            # the mean over every value the rung has (SI): the sign of its bias
            mean = float(np.nanmean(st))
            if name == reference:
                entry["metrics"][m] = {**floors[m], "is_reference": True, "mean": mean}
                continue
            entry["metrics"][m] = {**paired_error(st, rs, draws, floor_boot[m],
                                                  floors[m]["error"]), "mean": mean}
        rungs[name] = entry
    for name, cl in (closed_loop or {}).items():
        if name not in rungs:
            raise ValueError(f"closed loop of rung {name!r}, which has no prints")
        rungs[name]["metrics"]["closed_loop"] = dict(cl)
    return {"reference": reference, "cells": [list(c) for c in cells], "seeds": seeds,
            "n_layers": n_layers, "metrics": {k: vars(v) for k, v in METRICS.items()},
            "floors": floors, "rungs": rungs,
            "aggregation": ("paired RMS over geometries x inputs x seeds x layers (segments "
                            "for depth_segment) of rung(seed s) - reference(seed s); 95 % "
                            f"percentile bootstrap over seeds ({N_BOOT} draws, the same for "
                            "every rung and metric); floor: RMS of reference(seed a) - "
                            "reference(seed b), a != b; ratio: error / floor on the same "
                            "draws; closed_loop: mean over seeds of the per-print RMS over "
                            "layers 3-10, bootstrap over seeds")}


# ----------------------------------------------------------------------------- the ladder


def _number(v: Any, where: str, *, nan: bool = True, low: float = 0.0) -> float:
    """``v`` as a float >= ``low`` (nan allowed if ``nan``); ``ValueError`` naming ``where``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) and v is not None:
        raise ValueError(f"{where}={v!r}: expected a number")
    try:
        x = math.nan if v is None else float(v)
    except OverflowError:
        raise ValueError(f"{where}={v!r}: out of range") from None
    if math.isnan(x):
        if not nan:
            raise ValueError(f"{where} is not a number (nan)")
        return x
    if math.isinf(x) or x < low:
        raise ValueError(f"{where}={v!r}: expected a finite number >= {low:g}")
    return x


def _check_stat(s: Any, where: str, metric: str) -> None:
    if metric not in METRICS:
        raise ValueError(f"{where}: metric {metric!r} unknown; choose one of {sorted(METRICS)}")
    if not isinstance(s, Mapping):
        raise ValueError(f"{where} must be an object")
    lo, hi = (_number(s.get(k), f"{where}.{k}") for k in ("lo", "hi"))
    _number(s.get("error"), f"{where}.error")
    if lo > hi:
        raise ValueError(f"{where}: lo={lo!r} above hi={hi!r}")
    for k in ("ratio", "ratio_lo", "ratio_hi", "bias"):
        if k in s:
            _number(s[k], f"{where}.{k}")
    if "coverage" in s and _number(s["coverage"], f"{where}.coverage") > 1.0:
        raise ValueError(f"{where}.coverage={s['coverage']!r}: a share, at most 1")
    if metric == "closed_loop":
        if isinstance(s.get("n"), bool) or not isinstance(s.get("n"), int) or s["n"] < 0:
            raise ValueError(f"{where}.n={s.get('n')!r}: expected a count of seeds")
        if isinstance(s.get("stopped", 0), bool) or not isinstance(s.get("stopped", 0), int):
            raise ValueError(f"{where}.stopped={s.get('stopped')!r}: expected a count")
        vs = s.get("vs_best")
        if vs is not None:
            if not isinstance(vs, Mapping):
                raise ValueError(f"{where}.vs_best must be an object")
            _number(vs.get("diff_lo"), f"{where}.vs_best.diff_lo", low=-math.inf)


@dataclass(frozen=True)
class Ladder:
    """A checked ladder summary (the output of :func:`build_ladder`)."""

    reference: str
    rungs: dict[str, dict[str, Any]]
    floors: dict[str, dict[str, float]]
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], where: str = "ladder") -> Ladder:
        """Check ``doc`` and wrap it; ``ValueError`` naming ``where`` and the field."""
        if not isinstance(doc, Mapping):
            raise ValueError(f"{where}: expected a JSON object, got {type(doc).__name__}")
        for key in ("reference", "rungs", "floors"):
            if key not in doc:
                raise ValueError(f"{where}: field {key!r} missing")
        rungs, floors, ref = doc["rungs"], doc["floors"], doc["reference"]
        if not isinstance(ref, str):
            raise ValueError(f"{where}: field 'reference' must be a rung's name, got {ref!r}")
        if not isinstance(rungs, Mapping) or not rungs:
            raise ValueError(f"{where}: field 'rungs' must be a non-empty object")
        if ref not in rungs:
            raise ValueError(f"{where}: reference {ref!r} is not a rung")
        if not isinstance(floors, Mapping):
            raise ValueError(f"{where}: field 'floors' must be an object")
        for m, f in floors.items():
            _check_stat(f, f"{where}: floors.{m}", m)
        for name, r in rungs.items():
            w = f"{where}: rungs.{name}"
            if not isinstance(r, Mapping):
                raise ValueError(f"{w} must be an object")
            if not isinstance(r.get("env"), Mapping):
                raise ValueError(f"{w}.env must be an object of gym.make overrides")
            if r.get("kind") not in ("plant", "predictor"):
                raise ValueError(f"{w}.kind={r.get('kind')!r}: expected 'plant' or 'predictor'")
            if name == ref and r["kind"] != "plant":
                raise ValueError(f"{w}: the reference must be a plant")
            cost = r.get("cost")
            if not isinstance(cost, Mapping):
                raise ValueError(f"{w}.cost missing")
            for k in ("cpu_s_per_print", "wall_s_per_print"):
                _number(cost.get(k), f"{w}.cost.{k}", nan=False)
            _number(cost.get("peak_rss_mib"), f"{w}.cost.peak_rss_mib")
            errs = r.get("stability_errors", [])
            if not isinstance(errs, list) or not all(isinstance(e, str) for e in errs):
                raise ValueError(f"{w}.stability_errors must be a list of messages")
            ms = r.get("metrics")
            if not isinstance(ms, Mapping):
                raise ValueError(f"{w}.metrics must be an object")
            for m, st in ms.items():
                _check_stat(st, f"{w}.metrics.{m}", m)
        return cls(ref, {k: dict(v) for k, v in rungs.items()},
                   {k: dict(v) for k, v in floors.items()}, dict(doc))

    def cost(self, rung: str) -> float:
        """CPU seconds per 10-layer print of ``rung``."""
        return float(self.rungs[rung]["cost"]["cpu_s_per_print"])

    def error(self, rung: str, metric: str) -> dict[str, Any] | None:
        """The error statistics of ``rung`` in ``metric`` (None if not measured)."""
        return self.rungs[rung]["metrics"].get(metric)


def load_ladder(path: str | Path | None = None) -> Ladder:
    """The ladder summary in ``path`` (default :data:`DATA_FILE`), checked."""
    path = Path(path) if path is not None else DATA_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no ladder summary (python scripts/ladder.py "
                                "writes it)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    return Ladder.from_dict(doc, str(path))


def save_ladder(doc: Mapping[str, Any], path: str | Path) -> Path:
    """Check ``doc`` and write it as JSON (atomically)."""
    Ladder.from_dict(doc, str(path))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        Path(tmp).write_text(dumps(doc))
    return path


def pareto_front(costs: Sequence[float], errors: Sequence[float]) -> list[int]:
    """Indices of the points no other point beats in both cost and error (lower is
    better; a tie in one and better in the other beats), sorted by cost. Points with a
    non-finite cost or error are left out."""
    c = np.asarray(costs, float)
    e = np.asarray(errors, float)
    ok = np.flatnonzero(np.isfinite(c) & np.isfinite(e))
    front = []
    for i in ok:
        dominated = any((c[j] <= c[i] and e[j] <= e[i]) and (c[j] < c[i] or e[j] < e[i])
                        for j in ok if j != i)
        if not dominated:
            front.append(int(i))
    return sorted(front, key=lambda i: (c[i], e[i]))


# ----------------------------------------------------------------------------- recommend


@dataclass(frozen=True)
class Recommendation:
    """The cheapest rung for a job, and why.

    ``env``: the rung's ``gym.make`` overrides; ``cost_cpu_s``: CPU seconds per 10-layer
    print; ``evidence``: metric -> ``{"error", "lo", "hi", "tolerance", "rule"}`` (SI,
    see :data:`METRICS`); ``rejected``: the cheaper rungs and why each was turned down."""

    job: str
    rung: str
    env: dict[str, Any]
    cost_cpu_s: float
    evidence: dict[str, dict[str, Any]]
    rejected: list[tuple[str, str]]


def _tolerances(job: Job, tolerance: float | Mapping[str, float] | None
                ) -> dict[str, float] | None:
    """The user's tolerance per metric of ``job`` (None: the default rule)."""
    if tolerance is None:
        return None
    if isinstance(tolerance, Mapping):
        extra = sorted(set(tolerance) - set(job.metrics))
        if extra:
            raise ValueError(f"tolerance: {extra} are not metrics of this job "
                             f"({list(job.metrics)})")
        missing = [m for m in job.metrics if m not in tolerance]
        if missing:
            raise ValueError(f"tolerance: no value for metric {missing[0]!r} of this job")
        return {m: _number(tolerance[m], f"tolerance[{m!r}]", nan=False) for m in job.metrics}
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)):
        raise ValueError(f"tolerance={tolerance!r}: expected a number (SI) or a mapping "
                         "metric -> number")
    units = {METRICS[x].unit for x in job.metrics}
    if len(units) > 1:
        raise ValueError(f"tolerance: one number for metrics of units {sorted(units)}; "
                         "pass a mapping metric -> tolerance (SI)")
    return dict.fromkeys(job.metrics, _number(tolerance, "tolerance", nan=False))


def _judge(ladder: Ladder, name: str, m: str, tol: dict[str, float] | None
           ) -> tuple[dict[str, Any] | None, str | None]:
    """(evidence, None) if rung ``name`` serves metric ``m``, else (None, why not)."""
    s = ladder.error(name, m)
    mt = METRICS[m]
    if s is None or not math.isfinite(s["error"]):
        return None, f"{m} not measured on this rung"
    ev = {"error": float(s["error"]), "lo": float(s["lo"]), "hi": float(s["hi"])}
    if m == "closed_loop":
        if s.get("stopped"):
            return None, f"its MPC's print stopped on the reference on {s['stopped']} seeds"
        if tol is not None:
            ev.update(tolerance=tol[m], rule="error <= tolerance")
            ok = s["error"] <= tol[m]
        else:
            vs = s.get("vs_best")
            best = min(v["metrics"]["closed_loop"]["error"] for v in ladder.rungs.values()
                       if "closed_loop" in v["metrics"])
            ev.update(tolerance=best, rule="the best measured, or not resolved above it "
                      "(paired difference's interval reaches 0)")
            ok = vs is None or vs["diff_lo"] <= 0.0
    elif name == ladder.reference:
        return {**ev, "tolerance": ev["error"], "rule": "the reference itself"}, None
    else:
        if s.get("coverage", 1.0) < 1.0:
            return None, (f"{m} covers {100 * s['coverage']:.0f} % of the reference's values "
                          "(its prints stopped or are missing)")
        floor = float(ladder.floors[m]["error"])
        if tol is not None:
            ev.update(tolerance=tol[m], rule="error <= tolerance")
            ok = s["error"] <= tol[m]
        elif math.isfinite(s.get("ratio_lo", math.nan)):
            ev.update(tolerance=floor, ratio=s["ratio"], ratio_lo=s["ratio_lo"],
                      ratio_hi=s["ratio_hi"],
                      rule="not resolved above the floor (ratio interval reaches 1)")
            ok = s["ratio_lo"] <= 1.0
        else:  # fewer than 3 seeds: no interval of the floor
            ev.update(tolerance=floor, rule="error <= floor (no interval: fewer than 3 seeds)")
            ok = s["error"] <= floor
    if ok:
        return ev, None
    return None, (f"{m} error {ev['error'] * mt.scale:.3g} [{ev['lo'] * mt.scale:.3g}, "
                  f"{ev['hi'] * mt.scale:.3g}] {mt.shown} not within the tolerance "
                  f"{ev['tolerance'] * mt.scale:.3g} {mt.shown} (rule: {ev['rule']})")


def recommend(job: str, tolerance: float | Mapping[str, float] | None = None,
              ladder: Ladder | str | Path | None = None) -> Recommendation:
    """The cheapest plant rung that serves ``job``.

    :param job: one of :data:`JOBS`.
    :param tolerance: the largest acceptable error, SI (m, K, -): one number when the
        job's metrics share a unit, or metric -> number. Default: a rung serves a metric
        when its error is not resolved above the reference's floor (the lower end of
        its ratio interval is at most 1; with fewer than 3 seeds, error <= floor); for
        ``closed_loop``, when its MPC is the best measured or its paired difference to
        the best one's interval reaches 0.
    :param ladder: a :class:`Ladder`, a path to a ladder JSON, or None (the shipped one).
    :raises ValueError: an unknown job, a bad tolerance, or no rung within it.
    :raises LookupError: the ladder has no evidence for a metric of the job (no floor,
        or no closed loop measured).

    Rungs are tried in order of CPU seconds per print. Turned down: predictors (they
    run on the reference's own theta and have no env), rungs the plant stopped on a
    print, rungs missing values the reference has, and a rung that does not model a
    metric of the job (the surrogate's remelt depth). The reference serves every metric
    it measured, whatever the tolerance: it is the standard the others are held to.
    """
    if job not in JOBS:
        raise ValueError(f"job {job!r} unknown; choose one of {sorted(JOBS)}")
    if not isinstance(ladder, Ladder):
        ladder = load_ladder(ladder)
    spec = JOBS[job]
    for m in spec.metrics:
        if m == "closed_loop":
            found = any("closed_loop" in r["metrics"] for r in ladder.rungs.values())
        else:
            found = math.isfinite(float(ladder.floors.get(m, {}).get("error", math.nan)))
        if not found:
            raise LookupError(f"job {job!r}: the ladder has no evidence for metric {m!r} "
                              f"({METRICS[m].description})")
    tol = _tolerances(spec, tolerance)
    rejected: list[tuple[str, str]] = []
    for name in sorted(ladder.rungs, key=lambda r: (ladder.cost(r), r)):
        r = ladder.rungs[name]
        if r["kind"] == "predictor":
            rejected.append((name, "a predictor: it runs on the reference's own theta"))
            continue
        if r.get("stability_errors") and name != ladder.reference:
            rejected.append((name, f"the plant stopped {len(r['stability_errors'])} of its "
                             f"{r.get('n_prints', '?')} prints"))
            continue
        evidence, why = {}, None
        for m in spec.metrics:
            ev, why = _judge(ladder, name, m, tol)
            if why is not None:
                break
            evidence[m] = ev
        if why is None:
            return Recommendation(job, name, dict(r["env"]), ladder.cost(name), evidence,
                                  rejected)
        rejected.append((name, why))
    raise ValueError(f"job {job!r}: no rung within the tolerance; "
                     + "; ".join(f"{r}: {w}" for r, w in rejected))


# ----------------------------------------------------------------------------- tables, chart


def _fmt(s: Mapping[str, float] | None, metric: str) -> str:
    if s is None or not math.isfinite(s.get("error", math.nan)):
        return "-"
    k = METRICS[metric].scale
    if not (math.isfinite(s.get("lo", math.nan)) and math.isfinite(s.get("hi", math.nan))):
        return f"{s['error'] * k:.2f}"  # no interval (fewer than 3 seeds)
    return f"{s['error'] * k:.2f} [{s['lo'] * k:.2f}, {s['hi'] * k:.2f}]"


def markdown_table(ladder: Ladder, metrics: Sequence[str] | None = None) -> str:
    """One row per rung (by cost): cost, peak memory and every metric's error with its
    interval; the reference's floors in the last row."""
    metrics = list(metrics or [m for m in METRICS
                               if any(m in r["metrics"] for r in ladder.rungs.values())])
    head = ["rung", "CPU s / print", "wall s / print", "peak MiB", "prints stopped"] + [
        f"{m} ({METRICS[m].shown})" for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name in sorted(ladder.rungs, key=lambda r: ladder.cost(r)):
        r = ladder.rungs[name]
        c = r["cost"]
        label = (f"{name} (reference: its floor)" if name == ladder.reference else
                 f"{name} (predictor)" if r["kind"] == "predictor" else name)
        peak = c.get("peak_rss_mib")
        peak = f"{peak:.0f}" if isinstance(peak, (int, float)) and math.isfinite(peak) else "-"
        lines.append("| " + " | ".join(
            [label, f"{c['cpu_s_per_print']:.3g}", f"{c['wall_s_per_print']:.3g}", peak,
             f"{len(r.get('stability_errors', []))} of {r.get('n_prints', '?')}"]
            + [_fmt(r["metrics"].get(m), m) for m in metrics]) + " |")
    lines.append("| " + " | ".join(
        ["floor: reference, another seed", "", "", "", ""]
        + [_fmt(ladder.floors.get(m), m) if m != "closed_loop" else "-" for m in metrics])
        + " |")
    return "\n".join(lines)


def recommend_table(ladder: Ladder) -> str:
    """The answer of :func:`recommend` for every job (default tolerances)."""
    lines = ["| job | metrics | rung | CPU s / print | evidence (error / tolerance) |",
             "| --- | --- | --- | --- | --- |"]
    for job, spec in JOBS.items():
        try:
            rec = recommend(job, ladder=ladder)
        except (LookupError, ValueError) as exc:
            lines.append(f"| {job} | {', '.join(spec.metrics)} | none | | {exc} |")
            continue
        ev = "; ".join(
            f"{m} {e['error'] * METRICS[m].scale:.2f} / {e['tolerance'] * METRICS[m].scale:.2f} "
            f"{METRICS[m].shown}" for m, e in rec.evidence.items())
        lines.append(f"| {job} | {', '.join(spec.metrics)} | {rec.rung} | "
                     f"{rec.cost_cpu_s:.3g} | {ev} |")
    return "\n".join(lines)


def plot_ladder(ladder: Ladder, path: str | Path, metric: str = "depth_layer") -> Path:
    """Accuracy against cost: the error of ``metric`` (with its interval) against CPU
    seconds per 10-layer print (log axis), one labelled point per rung, the Pareto front,
    the reference's floor and the paper's plant (~2 h, error not known)."""
    import matplotlib.pyplot as plt

    from .plots import save_figure

    mt = METRICS[metric]
    names = [n for n in ladder.rungs if metric in ladder.rungs[n]["metrics"]]
    if not names:
        raise ValueError(f"plot_ladder: no rung measured metric {metric!r}")
    cost = np.array([ladder.cost(n) for n in names])
    err = np.array([ladder.rungs[n]["metrics"][metric]["error"] for n in names]) * mt.scale
    lo = np.array([ladder.rungs[n]["metrics"][metric]["lo"] for n in names]) * mt.scale
    hi = np.array([ladder.rungs[n]["metrics"][metric]["hi"] for n in names]) * mt.scale
    fig, ax = plt.subplots(figsize=(8.5, 5.2))
    colors = {"thermofluid": "C3", "thermal": "C0", "surrogate": "C2"}
    for i, n in enumerate(names):
        fid = ladder.rungs[n]["env"].get("fidelity", "")
        color = colors.get(fid, "C4")  # a predictor has no plant
        marker = "*" if n == ladder.reference else ("s" if "packing" in n else "o")
        ax.errorbar(cost[i], err[i], yerr=[[max(err[i] - lo[i], 0)], [max(hi[i] - err[i], 0)]],
                    fmt=marker, color=color, ms=9 if marker == "*" else 6, capsize=3)
        label = n + (" (uses the reference's theta)" if ladder.rungs[n]["kind"] == "predictor"
                     else " (reference: its floor)" if n == ladder.reference else "")
        ax.annotate(label, (cost[i], err[i]), textcoords="offset points", xytext=(5, 4),
                    fontsize=7)
    plants = [i for i, n in enumerate(names) if ladder.rungs[n]["kind"] == "plant"]
    front = [plants[i] for i in pareto_front(cost[plants], err[plants])]
    if front:
        ax.step(cost[front], err[front], where="post", color="0.3", lw=1, ls="--",
                label="Pareto front of the plants")
    fl = ladder.floors.get(metric)
    if fl and math.isfinite(fl["error"]):
        ax.axhspan(fl["lo"] * mt.scale, fl["hi"] * mt.scale, color="0.85", zorder=0)
        ax.axhline(fl["error"] * mt.scale, color="0.5", lw=1,
                   label="reference, another seed (floor)")
    ax.axvline(PAPER_PLANT_CPU_S, color="C1", lw=1, ls=":")
    ax.annotate("paper's plant, ~2 h\n(error not known)", (PAPER_PLANT_CPU_S, 0.98),
                xycoords=("data", "axes fraction"), ha="right", va="top", fontsize=8,
                color="C1")
    ax.set_xscale("log")
    ax.set_xlim(right=max(PAPER_PLANT_CPU_S * 2.5, float(np.nanmax(cost)) * 2))
    ax.set_xlabel("CPU seconds per 10-layer print (one core, s)")
    ax.set_ylabel(f"error against {ladder.reference} ({mt.shown})")
    ax.set_title(f"{metric}: {mt.description}", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return save_figure(fig, path)
