"""Benchmark of the thread policy: the plant with one core busy, on 1, 2 and "auto" threads.

    python scripts/bench/bench_threads.py --out runs/bench_threads.json

Each case runs in a fresh process: a plant of the workload is built, one layer
warms the kernels up (cache load), then ``--layers`` layers of a brick at 125 W are
timed from a fresh reset (wall and CPU seconds, and the threads the policy chose).
Every workload runs with the machine free and with a *spinner*: a process started by
this benchmark that keeps one core busy (pinned to the last core the benchmark may
use) and is stopped after the case. The table gives, for each workload and load,
the best wall seconds of ``--repeats`` prints on 1 thread, 2 threads and ``threads="auto"``
(:mod:`lpbf_env.threads`), and the ratios the policy is judged by: auto against
1 thread under load (target at most 1.1) and auto against 2 threads on a free machine
(the cost of the measurement, ideally 1.0). The threading layer is Numba's default
unless ``--layer`` names one (``omp``, ``workqueue``, ``tbb``).

Workloads: ``thermal`` (thermal fidelity, dx = 7 um, packing powder),
``thermofluid`` (dx = 10 um, rainfall powder), both in the env's own plant, and
``flowstep``: the flow kernel alone on 1,600 particles (1,000 steps of a relaxing liquid
square, the policy asked every 20 steps as the plant asks it).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

WORKLOADS = {
    "thermal": {"fidelity": "thermal", "dx": 7e-6, "powder": "packing"},
    "thermofluid": {"fidelity": "thermofluid", "dx": 10e-6, "powder": "rainfall"},
}


def _spin(cpu: int) -> None:
    """Keep one core busy until terminated."""
    try:
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError):
        pass
    x = 0
    while True:
        x += 1


def flow_worker(threads: str, repeats: int) -> dict:
    """The flow kernel alone: a 40 x 40 liquid square (1,600 particles, the threaded path)
    relaxing under surface tension, 1,000 steps in calls of 20, the policy asked before
    each call as the plant does (verification.fluid.square_patch); the best of ``repeats``."""
    from lpbf_env.sph.flow import run
    from lpbf_env.sph.verification import fluid as fv
    from lpbf_env.threads import ThreadPolicy

    policy = ThreadPolicy(threads if threads == "auto" else int(threads))
    best, used = float("inf"), []
    for r in range(repeats + 1):  # the first run loads the kernels
        st = fv.square_patch(n=40)[0]
        step = 0.25 * st.h / st.params.sound_speed
        w0 = time.perf_counter()
        for _ in range(50):
            used.append(policy.apply())
            run(st, 20 * step, dt=step, chunk=20)
        if r:
            best = min(best, time.perf_counter() - w0)
    return {"wall_s": best, "cpu_s": None, "threads_used": sorted(set(used)),
            "policy": policy.describe()}


def worker(workload: str, threads: str, layers: int, repeats: int) -> dict:
    """Run one case in this process (the best of ``repeats`` timed prints of ``layers``
    layers, each from a fresh reset); returns its measurements."""
    if workload == "flowstep":
        return flow_worker(threads, repeats)
    import numpy as np

    from lpbf_env.config import make_config
    from lpbf_env.sph.fidelity import make_plant

    spec = WORKLOADS[workload]
    cfg = make_config(n_layers=layers + 1, **spec)
    plant = make_plant(cfg, threads=threads if threads == "auto" else int(threads))
    plant.reset(0)
    plant.print_layer(np.full(40, 125.0))  # warm-up: the compiled kernels load
    wall = cpu = float("inf")
    for _ in range(repeats):
        plant.reset(0)
        w0, c0 = time.perf_counter(), time.process_time()
        run = [plant.print_layer(np.full(40, 125.0)) for _ in range(layers)]
        w, c = time.perf_counter() - w0, time.process_time() - c0
        if w < wall:
            wall, cpu, res = w, c, run
    return {"wall_s": wall, "cpu_s": cpu, "threads_used": [r.timings["threads"] for r in res],
            "mean_depth_um": [r.mean_depth * 1e6 for r in res],
            "phases_s": {k: sum(r.timings[k] for r in res)
                         for k in ("scan", "cool", "conduction", "flow", "rebinning")},
            "policy": plant.threads.describe()}


def run_case(workload: str, threads: str, layers: int, repeats: int, layer: str | None) -> dict:
    env = dict(os.environ, NUMBA_NUM_THREADS="2")
    if layer:
        env["NUMBA_THREADING_LAYER"] = layer
    out = subprocess.run([sys.executable, __file__, "--worker", workload, threads, str(layers),
                          str(repeats)],
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--workloads", default="thermal,thermofluid,flowstep")
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--threads", default="1,2,auto")
    ap.add_argument("--layer", default=None, help="NUMBA_THREADING_LAYER (default: Numba's)")
    ap.add_argument("--out", default="runs/bench_threads.json")
    ap.add_argument("--repeats", type=int, default=5, help="timed prints per case (best kept)")
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker[0], args.worker[1], int(args.worker[2]),
                                int(args.worker[3]))))
        return
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0, 1]
    results = {"machine": {"cpus": len(cpus), "layer": args.layer or "default",
                           "loadavg_start": os.getloadavg()}, "cases": []}
    ctx = mp.get_context("spawn")
    for wl in args.workloads.split(","):
        for load in ("free", "busy"):
            for th in args.threads.split(","):
                spinner = None
                if load == "busy":
                    spinner = ctx.Process(target=_spin, args=(cpus[-1],), daemon=True)
                    spinner.start()
                    time.sleep(0.5)
                try:
                    r = run_case(wl, th, args.layers, args.repeats, args.layer)
                finally:
                    if spinner is not None:
                        spinner.terminate()
                        spinner.join()
                r.update(workload=wl, load=load, threads=th)
                results["cases"].append(r)
                print(f"{wl:12s} {load:5s} threads={th:5s} wall {r['wall_s']:7.2f} s  "
                      f"cpu {r['cpu_s'] or float('nan'):7.2f} s  used {r['threads_used']}",
                      flush=True)
    by = {(c["workload"], c["load"], c["threads"]): c["wall_s"] for c in results["cases"]}
    ratios = {}
    print("\n| workload | load | 1 thread s | 2 threads s | auto s | 2 / 1 | auto / 1 | auto / 2 |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for wl in args.workloads.split(","):
        for load in ("free", "busy"):
            one, two, auto = (by.get((wl, load, t)) for t in ("1", "2", "auto"))
            if None in (one, two, auto):
                continue
            ratios[f"{wl}/{load}"] = {"two_over_one": two / one, "auto_over_one": auto / one,
                                      "auto_over_two": auto / two}
            print(f"| {wl} | {load} | {one:.2f} | {two:.2f} | {auto:.2f} | {two / one:.2f} | "
                  f"{auto / one:.2f} | {auto / two:.2f} |")
    results["ratios"] = ratios
    results["machine"]["loadavg_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
