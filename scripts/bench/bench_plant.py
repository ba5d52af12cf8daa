"""Benchmark of the thermal plant: a 10-layer open-loop brick at several resolutions.

    python scripts/bench/bench_plant.py --dx 14e-6,10e-6,7e-6 --out runs/bench_plant.json
    python scripts/bench/bench_plant.py --fidelity thermofluid --dx 7e-6 --out \
        runs/bench_thermofluid.json

For every dx (um) it prints a 10-layer brick at 125 W and reports the wall
seconds per layer by phase (powder, scan, cool, measure), particles per
layer, and particle-steps per second. In the same run it measures a
memory-bandwidth yardstick on the final particle set: a SciPy CSR mat-vec
over the same neighbour graph (the least work a conduction step can do), and
the wall time of one full plant step (properties + conduction + sources),
and states their ratio. Results go to JSON and a printed table.

``--fidelity thermofluid`` instead prints a 10-layer thermo-fluid brick (rainfall
powder) at each dx after a one-layer warm-up, and reports per layer the wall
seconds by phase (powder, scan, cool, measure) and within scan and cooling by what
they did (conduction, flow, re-binning of moved particles, segment measures;
``LayerResult.timings``), flow steps by binding limit, the largest and mean share of
particles in the flow set, and the flow phase's particle-steps per second counted over
the whole flow set and over its liquid alone (the work that matters: most of the set
is the walls within reach, which cost little); the baseline in the same run is the
thermal fidelity's brick with the same powder model, and the total is compared with
the 100 s target for 10 layers at 7 um.

The powder phase is measured for each powder model (``--powder packing,rainfall``):
the wall and CPU seconds to build the powder of the first ``--powder-layers``
layers of the same brick (for the rainfall DEM: grains, contacts at the end,
steps, simulated settling time), in the same run, so the two models compare on
the same machine load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numba
import numpy as np
import scipy.sparse as sp

from lpbf_env.config import make_config
from lpbf_env.sph.fidelity import make_plant
from lpbf_env.sph.thermal_plant import ThermalPlant


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _timed_print(plant, n_layers: int, power: float) -> tuple[list, float]:
    """One warm-up layer (JIT compilation / cache load), then ``n_layers`` timed
    layers at ``power`` (W) from a fresh reset: the layer results and the wall s."""
    plant.reset(0)
    plant.print_layer(np.full(40, power))
    plant.reset(0)
    t_all = time.perf_counter()
    results = [plant.print_layer(np.full(40, power)) for _ in range(n_layers)]
    return results, time.perf_counter() - t_all


def bench(dx: float, n_layers: int, power: float) -> dict:
    plant = ThermalPlant(make_config(dx=dx, n_layers=n_layers))
    results, wall = _timed_print(plant, n_layers, power)
    layers = [{"layer": r.layer, "particles": r.n_particles, "steps": r.n_steps,
               "dt_s": r.dt, "timings_s": r.timings,
               "particle_steps_per_s": r.n_particles * r.n_steps
               / (r.timings["scan"] + r.timings["cool"]),
               "mean_depth_um": r.mean_depth * 1e6} for r in results]
    parts = plant.particles
    # bandwidth yardstick on the final graph
    A = sp.csr_matrix((parts.G, parts.indices, parts.indptr), shape=(parts.n, parts.n))
    x = np.random.default_rng(0).random(parts.n)
    reps = 200
    t_mv = _best(lambda: [A @ x for _ in range(reps)], 5) / reps
    trace = np.zeros((1, 5))
    energy = np.zeros(3)
    saved = parts.H.copy()

    def steps():
        plant._advance(reps, 0.0, 0.5e-3, 0.0, 0, trace, 0, energy)

    plant.trace_stride = 10**9  # no trace sampling in the timed loop
    t_step = _best(steps, 3) / reps
    parts.H[:] = saved
    return {"dx_um": dx * 1e6, "wall_s": wall, "wall_per_layer_s": wall / n_layers,
            "layers": layers, "final_particles": parts.n, "neighbours": int(parts.indices.size),
            "step_s": t_step, "csr_matvec_s": t_mv, "step_over_matvec": t_step / t_mv}


def bench_thermofluid(dx: float, n_layers: int, power: float) -> dict:
    """A thermo-fluid brick (rainfall powder) against the thermal one in the same run."""
    out = {"dx_um": dx * 1e6}
    for fidelity in ("thermal", "thermofluid"):
        cfg = make_config(dx=dx, n_layers=n_layers, powder="rainfall", fidelity=fidelity)
        results, wall = _timed_print(make_plant(cfg), n_layers, power)
        layers = []
        for r in results:
            row = {"layer": r.layer, "particles": r.n_particles, "steps": r.n_steps,
                   "timings_s": r.timings, "mean_depth_um": r.mean_depth * 1e6}
            if r.extras:
                ex = r.extras
                row.update({k: ex[k] for k in (
                    "flow_wall_s", "rebuild_wall_s", "flow_steps", "steps_by_limit",
                    "thermal_steps_with_flow", "flow_share_max", "flow_share_mean",
                    "flow_particles_max", "v_peak_m_s", "flow_particle_steps",
                    "liquid_particle_steps")})
                row["flow_particle_steps_per_s"] = (ex["flow_particle_steps"]
                                                    / max(ex["flow_wall_s"], 1e-12))
                row["liquid_particle_steps_per_s"] = (ex["liquid_particle_steps"]
                                                      / max(ex["flow_wall_s"], 1e-12))
            layers.append(row)
        out[fidelity] = {"wall_s": wall, "layers": layers}
    out["ratio"] = out["thermofluid"]["wall_s"] / out["thermal"]["wall_s"]
    return out


def print_thermofluid(res: dict, n_layers: int) -> None:
    tf, th = res["thermofluid"], res["thermal"]
    print(f"\nthermo-fluid brick, dx = {res['dx_um']:.0f} um, {n_layers} layers: "
          f"{tf['wall_s']:.1f} s (target 100 s for 10 layers at 7 um); thermal brick, same "
          f"powder: {th['wall_s']:.1f} s; ratio {res['ratio']:.1f}")
    print("| layer | powder s | scan s | cool s | measure s | conduction s | flow s | "
          "re-binning s | segment measures s | flow steps | steps by limit | "
          "flow set max / mean share | M set particle-steps/s | M liquid particle-steps/s | "
          "peak speed m/s |")
    print("| ---: " * 15 + "|")
    for la in tf["layers"]:
        tm = la["timings_s"]
        limits = ", ".join(f"{k} {v}" for k, v in sorted(la["steps_by_limit"].items())) or "-"
        print(f"| {la['layer'] + 1} | {tm['powder']:.2f} | {tm['scan']:.2f} | {tm['cool']:.2f} | "
              f"{tm['measure']:.4f} | {tm['conduction']:.2f} | {tm['flow']:.2f} | "
              f"{tm['rebinning']:.2f} | {tm['segment_measures']:.3f} | {la['flow_steps']} | "
              f"{limits} | {la['flow_share_max']:.3f} / {la['flow_share_mean']:.3f} | "
              f"{la['flow_particle_steps_per_s'] / 1e6:.2f} | "
              f"{la['liquid_particle_steps_per_s'] / 1e6:.2f} | {la['v_peak_m_s']:.2f} |")
    tot = {k: sum(la["timings_s"][k] for la in tf["layers"])
           for k in ("powder", "scan", "cool", "measure", "conduction", "flow", "rebinning",
                     "segment_measures")}
    print("time by phase over the print (s): " + ", ".join(f"{k} {v:.1f}"
                                                          for k, v in tot.items()))


def bench_powder(dx: float, model: str, n_layers: int, power: float) -> dict:
    """Powder phase of the first ``n_layers`` layers of a brick with ``model`` powder."""
    cfg = make_config(dx=dx, n_layers=n_layers, powder=model)
    plant = ThermalPlant(cfg)
    plant.reset(0)
    plant.print_layer(np.full(40, power))  # warm-up: JIT compilation / cache load
    plant.reset(0)
    layers = []
    for _ in range(n_layers):
        t_cpu = time.process_time()
        r = plant.print_layer(np.full(40, power))
        row = {"layer": r.layer, "powder_wall_s": r.timings["powder"],
               "layer_cpu_s": time.process_time() - t_cpu, "particles": r.n_particles}
        if plant.beds:
            st = plant.beds[-1].stats
            row.update({k: st[k] for k in ("grains", "rained", "deleted_at_walls",
                                          "removed_by_recoater", "contacts", "steps",
                                          "settle_time_s", "dt_s", "wall_s", "cpu_s")})
        layers.append(row)
    return {"dx_um": dx * 1e6, "model": model, "layers": layers}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--dx", default="14e-6,10e-6,7e-6",
                    help="particle spacings, m, comma-separated")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--power", type=float, default=125.0)
    ap.add_argument("--powder", default="packing,rainfall",
                    help="powder models whose powder phase is measured ('' to skip)")
    ap.add_argument("--powder-dx", type=float, default=7e-6, help="dx of the powder runs, m")
    ap.add_argument("--powder-layers", type=int, default=3)
    ap.add_argument("--fidelity", default="thermal", choices=("thermal", "thermofluid"))
    ap.add_argument("--out", default="runs/bench_plant.json")
    args = ap.parse_args()
    if args.fidelity == "thermofluid":
        dxs = [float(v) for v in (args.dx if args.dx != "14e-6,10e-6,7e-6" else "7e-6").split(",")]
        runs = []
        for dx in dxs:
            runs.append(bench_thermofluid(dx, args.n_layers, args.power))
            print_thermofluid(runs[-1], args.n_layers)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"fidelity": "thermofluid", "runs": runs},
                                             indent=1))
        print(f"\nwritten {args.out}")
        return
    results = {"machine": {"cpu_count": os.cpu_count(), "numba_threads": numba.get_num_threads(),
                           "python": platform.python_version(), "numba": numba.__version__},
               "runs": []}
    for dx in [float(v) for v in args.dx.split(",")]:
        res = bench(dx, args.n_layers, args.power)
        results["runs"].append(res)
        print(f"dx = {res['dx_um']:.0f} um: {res['wall_s']:.2f} s for {args.n_layers} layers",
              flush=True)
    print()
    print(f"{'dx um':>6} {'wall s':>7} {'s/layer':>8} {'powder':>7} {'scan':>6} {'cool':>6} "
          f"{'measure':>7} {'particles':>15} {'Mpart-steps/s':>13} {'step ms':>8} "
          f"{'matvec ms':>9} {'ratio':>6}")
    for res in results["runs"]:
        ph = {k: np.mean([la["timings_s"][k] for la in res["layers"]])
              for k in ("powder", "scan", "cool", "measure")}
        npart = [la["particles"] for la in res["layers"]]
        rate = np.mean([la["particle_steps_per_s"] for la in res["layers"]]) / 1e6
        print(f"{res['dx_um']:6.0f} {res['wall_s']:7.2f} {res['wall_per_layer_s']:8.3f} "
              f"{ph['powder']:7.3f} {ph['scan']:6.3f} {ph['cool']:6.3f} {ph['measure']:7.4f} "
              f"{npart[0]:>7d}-{npart[-1]:<7d} {rate:13.1f} {res['step_s'] * 1e3:8.3f} "
              f"{res['csr_matvec_s'] * 1e3:9.3f} {res['step_over_matvec']:6.2f}")
    results["powder"] = [bench_powder(args.powder_dx, m, args.powder_layers, args.power)
                         for m in args.powder.split(",") if m]
    if results["powder"]:
        print(f"\npowder phase, dx = {args.powder_dx * 1e6:.0f} um, 2 mm track, per layer:")
        print(f"{'model':>9} {'layer':>5} {'wall s':>7} {'DEM wall s':>10} {'DEM cpu s':>9} "
              f"{'grains':>6} {'rained':>6} {'walls':>5} {'recoat':>6} {'contacts':>8} "
              f"{'steps':>7} {'us/step':>7} {'settle ms':>9}")
        for run in results["powder"]:
            for la in run["layers"]:
                if "steps" in la:
                    print(f"{run['model']:>9} {la['layer'] + 1:5d} {la['powder_wall_s']:7.3f} "
                          f"{la['wall_s']:10.3f} {la['cpu_s']:9.3f} {la['grains']:6d} "
                          f"{la['rained']:6d} {la['deleted_at_walls']:5d} "
                          f"{la['removed_by_recoater']:6d} {la['contacts']:8d} {la['steps']:7d} "
                          f"{la['cpu_s'] / la['steps'] * 1e6:7.2f} "
                          f"{la['settle_time_s'] * 1e3:9.1f}")
                else:
                    print(f"{run['model']:>9} {la['layer'] + 1:5d} {la['powder_wall_s']:7.3f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"\nwritten {args.out}")


if __name__ == "__main__":
    main()
