"""The thermal plant's layer-to-layer pattern against the recoat step's fit to the lattice.

    python scripts/studies/lattice_pattern.py --processes 2 --out runs/lattice_pattern

Open loop at 125 W on the brick, seeds 0-9 (the same for every plant), 10 layers, at
particle spacings dx and layer thicknesses t chosen so that t / dx is a whole number of
lattice rows (t = 21 and 28 um at dx = 7 um; 20 and 30 um at dx = 10 um) or not (25 um
at both). For each plant: the seed-mean layer-mean depth over layers 2-10 minus a
quadratic trend, its RMS and lag-1 autocorrelation (the pattern every seed shares;
the raw figures of the calibration issue's target, and the noise-corrected pattern of
:func:`agents.protocol.floor` over layers 3-10 beside them), and the seed-to-seed floor.
If the pattern comes from the recoat plane's offset against the lattice (the new
powder top at 40 + t k um falls at a varying fraction of a row), it is absent when
t / dx is whole. Writes ``--json`` (default docs/figures/lattice_pattern.json) and
prints the table; prints are cached in ``--out`` (the sweep runner, resumable).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.evaluate import evaluate_agents, floors
from agents.protocol import alternation, detrend
from lpbf_env.versions import plant_version

PLANTS = {
    "dx 7 um, t 25 um": {"dx": 7e-6, "layer_thickness": 25e-6},
    "dx 7 um, t 21 um (3 rows)": {"dx": 7e-6, "layer_thickness": 21e-6},
    "dx 7 um, t 28 um (4 rows)": {"dx": 7e-6, "layer_thickness": 28e-6},
    "dx 10 um, t 25 um": {"dx": 10e-6, "layer_thickness": 25e-6},
    "dx 10 um, t 20 um (2 rows)": {"dx": 10e-6, "layer_thickness": 20e-6},
    "dx 10 um, t 30 um (3 rows)": {"dx": 10e-6, "layer_thickness": 30e-6},
}


def detrended(layer_means: np.ndarray, first: int = 2, last: int = 10) -> tuple[float, float]:
    """(RMS, lag-1 autocorrelation) of the seed mean of ``layer_means`` (seeds, layers; m)
    over layers ``first``-``last`` (1-based) minus a quadratic in the layer index."""
    resid, _, lag1 = detrend(np.asarray(layer_means, dtype=float).mean(axis=0)[first - 1:last])
    return float(np.sqrt(np.mean(resid**2))), lag1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--out", default="runs/lattice_pattern")
    ap.add_argument("--json", default="docs/figures/lattice_pattern.json")
    ap.add_argument("--plants", default="all",
                    help="'default' (t = 25 um at dx = 7 and 10 um, the target's plants) or 'all'")
    ap.add_argument("--rescore", action="store_true",
                    help="score the prints already cached in --out/episodes, whatever code "
                         "revision made them (no printing)")
    args = ap.parse_args()
    if args.plants not in ("all", "default"):
        raise SystemExit(f"--plants: choose 'all' or 'default', got {args.plants!r}")
    plants = {name: kw for name, kw in PLANTS.items()
              if args.plants == "all" or kw["layer_thickness"] == 25e-6}
    fids = {name: {"fidelity": "thermal", **kw} for name, kw in plants.items()}
    if args.rescore:
        episodes, revisions = [], set()
        for f in sorted((Path(args.out) / "episodes").glob("*.json")):
            cached = json.loads(f.read_text())
            if cached["key"]["fidelity"] in fids and cached["key"]["seed"] < args.seeds:
                episodes.append(cached["result"])
                revisions.add(cached["key"]["code_revision"])
        print(f"rescoring {len(episodes)} cached prints, code revisions {sorted(revisions)}")
        res = {"episodes": episodes}
    else:
        res = evaluate_agents({"open loop 125 W": "open-loop:125"}, geometries=("brick",),
                              seeds=range(args.seeds), fidelities=fids,
                              processes=args.processes, out=Path(args.out), layers=(3, 10),
                              n_layers=10)
    fl = {f["plant"]: f for f in floors(res["episodes"], (3, 10))}
    rows = []
    print(f"{'plant':<28} {'t/dx':>5} {'RMS l2-10 (um)':>15} {'lag-1':>6} "
          f"{'pattern l3-10 (um)':>19} {'floor (um)':>11} {'alternation (um) [95 %]':>24}")
    for name, kw in plants.items():
        eps = [e for e in res["episodes"] if e["fidelity"] == name]
        layer_means = np.array([e["layer_mean_depth_m"] for e in eps])
        rms, lag1 = detrended(layer_means)
        alt = alternation(layer_means)
        f = fl[name]
        row = {"plant": name, **kw, "rows_per_layer": kw["layer_thickness"] / kw["dx"],
               "detrended_rms_l2_10_m": rms, "lag1_l2_10": lag1,
               "pattern_rms_l3_10_m": f["pattern_rms"], "pattern_lag1_l3_10": f["pattern_lag1"],
               "floor_layer_m": f["layer"]["value"], "n_seeds": len(eps),
               "alternation_m": alt}
        rows.append(row)
        print(f"{name:<28} {row['rows_per_layer']:5.2f} {rms * 1e6:15.2f} {lag1:+6.2f} "
              f"{f['pattern_rms'] * 1e6:19.2f} {f['layer']['value'] * 1e6:11.2f} "
              f"{alt['mean'] * 1e6:+8.2f} [{alt['lo'] * 1e6:+.2f}, {alt['hi'] * 1e6:+.2f}]")
    Path(args.json).write_text(json.dumps({
        "rows": rows, "target": "RMS <= 0.3 um and |lag-1| < 0.3 (layers 2-10)",
        "lag1_null": "pure noise, 9 layers, quadratic detrend: mean -0.33, sd 0.24, "
                     "P(|lag-1| < 0.3) = 0.43 (100,000 draws)",
        "plant_version": plant_version("thermal"),
        "command": "python scripts/studies/lattice_pattern.py --processes "
                   f"{args.processes} --out {args.out} --plants {args.plants}"}, indent=1))


if __name__ == "__main__":
    main()
