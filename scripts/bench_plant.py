"""Benchmark of the thermal plant: a 10-layer open-loop brick at several resolutions.

    python scripts/bench_plant.py --dx 14,10,7 --out runs/bench_plant.json

For every dx (um) it prints a 10-layer brick at 125 W and reports the wall
seconds per layer by phase (powder, scan, cool, measure), particles per
layer, and particle-steps per second. In the same run it measures a
memory-bandwidth yardstick on the final particle set: a SciPy CSR mat-vec
over the same neighbour graph (the least work a conduction step can do), and
the wall time of one full plant step (properties + conduction + sources),
and states their ratio. Results go to JSON and a printed table.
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
from lpbf_env.sph.plant import ThermalPlant


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench(dx: float, n_layers: int, power: float) -> dict:
    cfg = make_config(dx=dx, n_layers=n_layers)
    plant = ThermalPlant(cfg)
    plant.reset(0)
    plant.print_layer(np.full(40, power))  # warm-up: JIT compilation / cache load
    plant.reset(0)
    layers = []
    t_all = time.perf_counter()
    for _ in range(n_layers):
        r = plant.print_layer(np.full(40, power))
        layers.append({"layer": r.layer, "particles": r.n_particles, "steps": r.n_steps,
                       "dt_s": r.dt, "timings_s": r.timings,
                       "particle_steps_per_s": r.n_particles * r.n_steps
                       / (r.timings["scan"] + r.timings["cool"]),
                       "mean_depth_um": r.mean_depth * 1e6})
    wall = time.perf_counter() - t_all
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--dx", default="14,10,7", help="particle spacings, um")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--power", type=float, default=125.0)
    ap.add_argument("--out", default="runs/bench_plant.json")
    args = ap.parse_args()
    results = {"machine": {"cpu_count": os.cpu_count(), "numba_threads": numba.get_num_threads(),
                           "python": platform.python_version(), "numba": numba.__version__},
               "runs": []}
    for dx in [float(v) * 1e-6 for v in args.dx.split(",")]:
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
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"\nwritten {args.out}")


if __name__ == "__main__":
    main()
