"""Which part of the melt pool measure carries the thermal plant's layer-to-layer pattern.

    python scripts/studies/lattice_mechanism.py --dx 10e-6 --processes 2
    python scripts/studies/lattice_mechanism.py --fidelity thermofluid --seeds 4 --rounding dithered

Open loop at 125 W on the brick, seeds 0-9, 10 layers. At the end of every lit segment
(the instant the plant measures the melt pool) it records, for the fully molten region
(H >= H_l): its area (particles x dx^2, m^2 per m), the height of its lowest particle,
the top edge under two definitions (the highest inside top face, which the liquidus
measure used before, and the mean over the region's columns of their highest inside
face, which it uses now), all relative to the recoat plane, and the liquidus depth
under both top edges. Each is averaged over the lit segments of a layer and over the
seeds, and the seed mean over layers 2-10 minus a quadratic trend gives an RMS and a
lag-1 autocorrelation (near -1: a period-2 alternation every seed shares). Beside
them, per layer: the particles the layer's powder added per column (``rows_laid``,
rows) and the standard deviation of the column tops after the layer (``top_std_um``,
the part's roughness).

Two ways of rounding the powder rows (``--rounding``): ``dithered`` (the plant's
:func:`lpbf_env.sph.powder.whole_rows`) and ``plain`` (rounding to the nearest whole
row, as the plant did before; this script substitutes it in its own processes only).

The thermo-fluid fidelity (``--fidelity thermofluid``, on the rainfall powder) lays no
rows, so only ``dithered`` (the plant as it is) applies there; its particles stand at
free heights, and the two top edges then differ by how far the pool's highest molten
particle stands above the pool's mean surface (there "highest" is that particle's
z + dx/2; the measure before used the top of its cell of the fixed grid).

Writes ``--json`` (default docs/figures/lattice_mechanism_<fidelity>_dx<dx>.json) and
prints the table.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from functools import partial
from pathlib import Path

import numpy as np

from lpbf_env.sph import powder

DITHERED = powder.whole_rows
"""The plant's rounding, kept before a worker substitutes the plain one (a pool worker
runs prints of both kinds)."""

QUANTITIES = ("area_um2", "bottom_um", "top_highest_um", "top_mean_um",
              "depth_highest_um", "depth_mean_um", "rows_laid", "top_std_um")


def _plain(rng, rows):
    return np.maximum(np.rint(np.asarray(rows, dtype=np.float64)), 0).astype(np.int64)


def plant_kwargs(fidelity: str, dx: float, n_layers: int = 10) -> dict:
    """The ``make_config`` keywords of the study's plant (m)."""
    extra = {"powder": "rainfall"} if fidelity == "thermofluid" else {}
    return {"fidelity": fidelity, "dx": dx, "n_layers": n_layers, **extra}


def one_print(task: Mapping) -> dict[str, list[float]]:
    """Per-layer means (over lit segments) of :data:`QUANTITIES` for one print (a sweep
    task: ``fidelity``, ``dx`` (m), ``seed``, ``rounding``, ``n_layers``)."""
    from lpbf_env.config import make_config
    from lpbf_env.sph.fidelity import make_plant
    from lpbf_env.sph.thermal import FIXED, MAT_HL

    seed, n_layers = int(task["seed"]), int(task["n_layers"])
    powder.whole_rows = _plain if task["rounding"] == "plain" else DITHERED
    cfg = make_config(**plant_kwargs(task["fidelity"], float(task["dx"]), n_layers))
    plant = make_plant(cfg, threads=1)
    plant.reset(seed)
    seg: dict[str, list[float]] = {q: [] for q in QUANTITIES[:4]}

    def at_segment_end(i: int) -> None:
        p = plant.particles
        inside = (p.H >= plant.mat[MAT_HL]) & (p.kind != FIXED)
        if not inside.any():
            for v in seg.values():
                v.append(np.nan)
            return
        face = p.z[inside] + 0.5 * p.dx
        cols = p.ix[inside]
        highest = np.full(int(cols.max()) + 1, -np.inf)
        np.maximum.at(highest, cols, face)
        highest = highest[np.isfinite(highest)]
        level = plant.recoat_level
        seg["area_um2"].append(inside.sum() * p.dx**2 * 1e12)
        seg["bottom_um"].append((p.z[inside].min() - level) * 1e6)
        seg["top_highest_um"].append((highest.max() - level) * 1e6)
        seg["top_mean_um"].append((highest.mean() - level) * 1e6)

    plant.segment_callback = at_segment_end
    out: dict[str, list[float]] = {q: [] for q in QUANTITIES}
    for _ in range(n_layers):
        for v in seg.values():
            v.clear()
        n_before = plant.particles.n
        res = plant.print_layer(np.full(cfg.process.n_controls, 125.0))
        p = plant.particles
        n_columns = p.col_ptr.size - 1
        out["rows_laid"].append((p.n - n_before) / n_columns)
        out["top_std_um"].append(float(np.std(p.z[p.top_idx])) * 1e6)
        m = res.mask
        for q, v in seg.items():
            out[q].append(float(np.nanmean(np.asarray(v)[m])))
        d_mean = res.depth_liquidus[m] * 1e6
        shift = np.asarray(seg["top_highest_um"])[m] - np.asarray(seg["top_mean_um"])[m]
        out["depth_mean_um"].append(float(d_mean.mean()))
        out["depth_highest_um"].append(float(np.nanmean(d_mean + shift)))
    return out


def main() -> None:
    from agents.protocol import detrend
    from agents.sweep import run_sweep
    from lpbf_env.warmup import warm_kernels

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dx", type=float, default=10e-6)
    ap.add_argument("--fidelity", default="thermal", choices=["thermal", "thermofluid"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--rounding", default="plain,dithered")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--out", default="runs/lattice_mechanism",
                    help="the sweep's run directory (one file per print, resumable)")
    args = ap.parse_args()
    roundings = args.rounding.split(",")
    if not set(roundings) <= {"plain", "dithered"}:
        raise SystemExit(f"--rounding: choose from plain, dithered, got {args.rounding!r}")
    if args.fidelity == "thermofluid" and roundings != ["dithered"]:
        raise SystemExit("--fidelity thermofluid lays no powder rows: pass --rounding dithered")
    result = {"fidelity": args.fidelity, "dx_m": args.dx, "seeds": args.seeds,
              "power_W": 125.0, "layers": "2-10",
              "command": f"python scripts/studies/lattice_mechanism.py --fidelity {args.fidelity} "
                         f"--dx {args.dx:g} --seeds {args.seeds} --rounding {args.rounding}",
              "rows": []}
    tasks = [{"fidelity": args.fidelity, "dx": args.dx, "seed": seed, "rounding": rounding,
              "n_layers": 10} for rounding in roundings for seed in range(args.seeds)]
    run_dir = Path(args.out) / f"{args.fidelity}_dx{args.dx * 1e6:g}"
    results = run_sweep(one_print, tasks, run_dir, workers=args.processes, resume=True,
                        warmup=partial(warm_kernels, [plant_kwargs(args.fidelity, args.dx)]),
                        desc="prints", unit="print")
    for rounding in roundings:
        prints = [r for t, r in zip(tasks, results, strict=True) if t["rounding"] == rounding]
        print(f"{args.fidelity}, rounding {rounding}, dx = {args.dx * 1e6:g} um: "
              "seed mean by layer, and the detrended pattern over layers 2-10")
        for q in QUANTITIES:
            mean = np.array([p[q] for p in prints]).mean(axis=0)
            resid, _, lag1 = detrend(mean[1:10])
            rms = float(np.sqrt(np.mean(resid**2)))
            result["rows"].append({"rounding": rounding, "quantity": q,
                                   "seed_mean_by_layer": mean.tolist(),
                                   "pattern_rms": rms, "pattern_lag1": lag1})
            print(f"  {q:<17}" + " ".join(f"{v:8.2f}" for v in mean)
                  + f" | RMS {rms:7.3f} lag-1 {lag1:+.2f}")
    default = f"docs/figures/lattice_mechanism_{args.fidelity}_dx{args.dx * 1e6:g}.json"
    path = Path(args.json or default)
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
