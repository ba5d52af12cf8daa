"""Benchmark of the flow kernels: particle-steps per second of one flow step.

Two problems of ``lpbf_env.sph.verification.fluid``, advanced a fixed number of
flow steps (``flow.run`` with a forced step):

* ``square`` - a liquid square of n x n particles relaxing under surface tension
  (the Laplace problem: no walls, no temperature gradient);
* ``pool`` - a liquid layer of 2n x n particles on three rows of Adami walls with
  side walls, gravity and a Marangoni stress from an imposed dT/dx (the
  thermocapillary film: every term of the plant's flow step);
* ``dambreak`` - PySPH's ``dam_break_2d`` geometry and particle count (5,000 fluid,
  6,818 with walls; one size), the figure to compare with PySPH's own particle-step
  rate on that example (docs/benchmarks.md gives PySPH's, measured on this machine).

The baseline, measured in the same process on the same particles and neighbour
lists, is one call of the thermal fidelity's conduction kernel
(``thermal.conduction_update``, threaded like the flow). Each thread count runs in
its own process (``NUMBA_NUM_THREADS``); the load average of the machine is
recorded, since on the shared machine only ratios measured in the same run
compare. Writes JSON and prints a table.

    python scripts/bench/bench_fluid.py --sizes 20,40,60 --threads 1,2 --out runs/bench_fluid.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _square(n: int):
    from lpbf_env.sph.flow import FlowState
    from lpbf_env.sph.fluid import FLUID
    from lpbf_env.sph.verification import fluid as fv

    dx = 1.0 / n
    i, k = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x, z = (i.ravel() + 0.5) * dx, (k.ravel() + 0.5) * dx
    params = fv.lab_params(density=1.0, sound_speed=30.0 * 1.33, viscosity=0.19,
                           surface_tension=1.0, dsigma_dT=0.0, gravity=(0.0, 0.0),
                           carman_kozeny=0.0, surface_model="csf")
    return FlowState(x=x, z=z, mass=np.full(x.size, dx * dx),
                     phase=np.full(x.size, FLUID, dtype=np.int8), dx=dx, h=1.3 * dx,
                     params=params)


def _pool(n: int):
    """The thermocapillary film's set-up (verification.fluid.thermocapillary_film) on
    2n x n fluid particles, started at rest with a hydrostatic density."""
    from lpbf_env.sph.flow import FlowState
    from lpbf_env.sph.fluid import FLUID
    from lpbf_env.sph.verification import fluid as fv

    depth, rho0, c0 = 1e-3, 1000.0, 1.0
    dx = depth / n
    h = 1.3 * dx
    length = 2 * n * dx
    g = c0 * c0 / (100.0 * depth)
    mu = rho0 * 0.5 * h * c0
    tau = -0.1 * depth * rho0 * g * depth / (1.5 * length)
    params = fv.lab_params(density=rho0, sound_speed=c0, eos_gamma=7.0, viscosity=mu,
                           surface_tension=0.02, dsigma_dT=tau / 1e3,
                           surface_tension_temperature=0.0, gravity=(0.0, -g),
                           carman_kozeny=0.0, surface_model="csf")
    x, z, phase = fv.box(2 * n, n, dx, wall_height=n)
    fl = phase == FLUID
    rho = rho0 * (1.0 + rho0 * g * np.clip(depth - z, 0, None) / (rho0 * c0 * c0 / 7.0)) ** (1 / 7)
    return FlowState(x=x, z=z, mass=np.full(x.size, rho0 * dx * dx), phase=phase, dx=dx, h=h,
                     params=params, rho=np.where(fl, rho, rho0),
                     T=fv.film_temperature(x, length, depth, 1e3))


def _dam_break(n: int = 0):
    """PySPH's ``dam_break_2d`` geometry (``pysph/examples/dam_break_2d.py``): a water
    column 1 m wide and 2 m high in a 4 m x 4 m container, dx = 0.02 m (5,000 fluid
    particles), three rows of walls below and at both sides (1,818 wall particles),
    rho0 = 1000 kg/m^3, c0 = 10 sqrt(2 g 2 m); the project's viscous WCSPH (mu from the
    artificial viscosity alpha = 0.1: mu = rho0 alpha h c0 / 8) without surface tension.
    ``n`` is ignored (the size is PySPH's)."""
    import math

    from lpbf_env.sph.flow import FlowState
    from lpbf_env.sph.fluid import FLUID
    from lpbf_env.sph.verification import fluid as fv

    dx, rho0, g = 0.02, 1000.0, 9.81
    h = 1.3 * dx
    c0 = 10.0 * math.sqrt(2.0 * g * 2.0)
    params = fv.lab_params(density=rho0, sound_speed=c0, eos_gamma=7.0,
                           viscosity=rho0 * 0.1 * h * c0 / 8.0, surface_tension=0.0,
                           dsigma_dT=0.0, gravity=(0.0, -g), carman_kozeny=0.0,
                           surface_model="csf")
    x, z, phase = fv.box(200, 100, dx, fluid_cols=50, wall_height=200)
    fl = phase == FLUID
    rho = rho0 * (1.0 + rho0 * g * np.clip(2.0 - z, 0, None) / (rho0 * c0 * c0 / 7.0)) ** (1 / 7)
    return FlowState(x=x, z=z, mass=np.full(x.size, rho0 * dx * dx), phase=phase, dx=dx, h=h,
                     params=params, rho=np.where(fl, rho, rho0))


PROBLEMS = {"square": _square, "pool": _pool, "dambreak": _dam_break}


def bench(problem: str, n: int, steps: int) -> dict:
    """Wall time of one flow step and of one conduction call on the same lists."""
    import numba

    from lpbf_env.config import MaterialConfig
    from lpbf_env.sph.flow import PARALLEL_MIN, run
    from lpbf_env.sph.thermal import SOLID, conduction_update, material_array, pair_coefficients

    st = PROBLEMS[problem](n)
    dt = 0.25 * st.h / st.params.sound_speed
    run(st, 2 * dt, dt=dt)  # compile and warm up
    t0 = time.perf_counter()
    run(st, steps * dt, dt=dt, chunk=steps)
    t_flow = (time.perf_counter() - t0) / steps
    # baseline: the thermal conduction kernel on the same particles and lists
    mat = material_array(MaterialConfig(), 293.0)
    vol = st.mass / st.rho
    G = pair_coefficients(st.x, st.z, vol, st.indptr, st.indices, st.h)
    size = st.x.size
    H = np.zeros(size)
    T = np.full(size, 300.0)
    kk = np.full(size, 20.0)
    kind = np.full(size, SOLID, dtype=np.int8)
    no_grain = np.full(size, -1, dtype=np.int32)
    conduction_update(st.indptr, st.indices, G, T, kk, st.mass, kind, no_grain, mat, 1e-9, H)
    reps = 20 * steps
    t0 = time.perf_counter()
    for _ in range(reps):
        conduction_update(st.indptr, st.indices, G, T, kk, st.mass, kind, no_grain, mat, 1e-9, H)
    t_cond = (time.perf_counter() - t0) / reps
    return {"problem": problem, "particles": int(size), "fluid": int(st.fluid.sum()),
            "threads": numba.get_num_threads(),
            "path": "threaded" if size >= PARALLEL_MIN and numba.get_num_threads() > 1
            else "serial",
            "list_pairs_per_particle": float(st.indices.size / size),
            "flow_step_ms": 1e3 * t_flow, "conduction_ms": 1e3 * t_cond,
            "flow_over_conduction": t_flow / t_cond,
            "flow_Mparticle_steps_per_s": size / t_flow / 1e6,
            "steps": steps, "rebuilds": int(st.rebuilds)}


def _worker(args: argparse.Namespace) -> None:
    sizes = args.sizes.split(",")
    rows = [bench(p, int(s), args.steps) for p in args.problems.split(",")
            for s in (sizes[:1] if p == "dambreak" else sizes)]  # the dam break has one size
    print(json.dumps(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,40,60", help="n of the problems (comma list)")
    ap.add_argument("--problems", default="square,pool,dambreak")
    ap.add_argument("--threads", default="1,2", help="NUMBA_NUM_THREADS of each run")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", default="runs/bench_fluid.json")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        _worker(a)
        return
    load0 = os.getloadavg()
    rows = []
    for t in a.threads.split(","):
        env = dict(os.environ, NUMBA_NUM_THREADS=t)
        cmd = [sys.executable, __file__, "--worker", "--sizes", a.sizes, "--problems",
               a.problems, "--steps", str(a.steps)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        rows += json.loads(res.stdout.strip().splitlines()[-1])
    load1 = os.getloadavg()
    meta = {"load_average_1min": [load0[0], load1[0]], "cpus": os.cpu_count(),
            "note": "shared machine: compare ratios measured in the same run"}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    tmp.replace(out)
    print(f"load average {load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} cpus")
    print("| problem | particles (fluid) | threads | path | pairs/particle (list) | "
          "flow step ms | conduction ms | flow / conduction | flow M particle-steps/s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['problem']} | {r['particles']} ({r['fluid']}) | {r['threads']} | "
              f"{r['path']} | {r['list_pairs_per_particle']:.1f} | {r['flow_step_ms']:.3f} | "
              f"{r['conduction_ms']:.4f} | {r['flow_over_conduction']:.1f} | "
              f"{r['flow_Mparticle_steps_per_s']:.2f} |")


if __name__ == "__main__":
    main()
