"""A change's cost measured paired: the plant of a git ref and this one, in one process.

    python scripts/bench/bench_paired.py --ref 9e4f1e2 --fidelity thermofluid --dx 7e-6 \
        --n-layers 10 --out runs/bench_paired.json

The shared machine's speed drifts by tens of percent between runs, so two plants are
compared in the same process, layer by layer alternately: the package of ``--ref``
(``git archive`` into a temporary folder, imported as ``lpbf_base``) and the working
tree's ``lpbf_env``, both on the same configuration and seed at 125 W, one Numba thread
each by default (``--threads``; a fixed count: the thread policy would otherwise react to
the other's load). Per
layer it records the wall and CPU seconds of each and their ratio, and whether the two
layers gave the same depths, lengths and theta bit for bit (a refactor must). Prints a
table and the median and total ratios; JSON to ``--out``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def import_ref(ref: str, where: Path):
    """``lpbf_env`` of git ``ref``, imported as the package ``lpbf_base`` from ``where``."""
    blob = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", ref, "lpbf_env"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(where, filter="data")
    (where / "lpbf_env").rename(where / "lpbf_base")
    sys.path.insert(0, str(where))
    return importlib.import_module("lpbf_base")


def make_plant(pkg, fidelity: str, kwargs: dict, threads: int = 1):
    """The plant class of ``fidelity`` from package ``pkg`` on ``kwargs``, on ``threads``
    Numba threads."""
    config = importlib.import_module(pkg.__name__ + ".config")
    if fidelity == "thermofluid":
        cls = importlib.import_module(pkg.__name__ + ".sph.thermofluid_plant").ThermoFluidPlant
    else:
        cls = importlib.import_module(pkg.__name__ + ".sph.thermal_plant").ThermalPlant
    return cls(config.make_config(**kwargs), threads=threads)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ref", required=True, help="git ref of the plant to compare with")
    ap.add_argument("--fidelity", default="thermofluid", choices=("thermal", "thermofluid"))
    ap.add_argument("--dx", type=float, default=7e-6, help="particle spacing, m")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--power", type=float, default=125.0, help="W")
    ap.add_argument("--threads", type=int, default=1, help="Numba threads of both plants")
    ap.add_argument("--out", default="runs/bench_paired.json")
    args = ap.parse_args()
    if args.n_layers < 1:
        ap.error("--n-layers must be at least 1")

    import lpbf_env

    kwargs = dict(fidelity=args.fidelity, dx=args.dx, n_layers=args.n_layers)
    if args.fidelity == "thermofluid":
        kwargs["powder"] = "rainfall"
    with tempfile.TemporaryDirectory(prefix="bench_paired_") as tmp:
        base = import_ref(args.ref, Path(tmp))
        # a one-layer print of each first: the kernels compile outside the timing
        for pkg in (base, lpbf_env):
            warm = make_plant(pkg, args.fidelity, {**kwargs, "n_layers": 1}, args.threads)
            warm.reset(seed=args.seed)
            warm.print_layer(np.full(warm.cfg.process.n_controls, args.power))
        plants = {"ref": make_plant(base, args.fidelity, kwargs, args.threads),
                  "this": make_plant(lpbf_env, args.fidelity, kwargs, args.threads)}
        for p in plants.values():
            p.reset(seed=args.seed)
        power = np.full(plants["this"].cfg.process.n_controls, args.power)
        rows = []
        for layer in range(args.n_layers):
            row: dict = {"layer": layer + 1}
            results = {}
            # alternate which plant goes first, so that neither always runs after the other
            order = ("ref", "this") if layer % 2 == 0 else ("this", "ref")
            for name in order:
                w0, c0 = time.perf_counter(), time.process_time()
                results[name] = plants[name].print_layer(power)
                row[f"{name}_wall_s"] = time.perf_counter() - w0
                row[f"{name}_cpu_s"] = time.process_time() - c0
            a, b = results["ref"], results["this"]
            row["ratio_wall"] = row["this_wall_s"] / row["ref_wall_s"]
            row["ratio_cpu"] = row["this_cpu_s"] / row["ref_cpu_s"]
            row["identical"] = bool(np.array_equal(a.depth, b.depth)
                                    and np.array_equal(a.length, b.length)
                                    and a.theta_next == b.theta_next)
            rows.append(row)
            print(f"layer {row['layer']:2d}: ref {row['ref_cpu_s']:7.2f} CPU s, this "
                  f"{row['this_cpu_s']:7.2f} CPU s, ratio {row['ratio_cpu']:.3f} (wall "
                  f"{row['ratio_wall']:.3f}), identical {row['identical']}", flush=True)
    tot = {k: float(sum(r[k] for r in rows)) for k in ("ref_cpu_s", "this_cpu_s",
                                                          "ref_wall_s", "this_wall_s")}
    out = {"ref": args.ref, "fidelity": args.fidelity, "dx": args.dx, "seed": args.seed,
           "threads": args.threads,
           "power_W": args.power, "n_layers": args.n_layers, "layers": rows, **tot,
           "ratio_cpu_total": tot["this_cpu_s"] / tot["ref_cpu_s"],
           "ratio_wall_total": tot["this_wall_s"] / tot["ref_wall_s"],
           "ratio_cpu_median": float(np.median([r["ratio_cpu"] for r in rows])),
           "identical": all(r["identical"] for r in rows),
           "command": " ".join(sys.argv)}
    print(f"total CPU s: ref {tot['ref_cpu_s']:.1f}, this {tot['this_cpu_s']:.1f}, ratio "
          f"{out['ratio_cpu_total']:.3f} (median layer {out['ratio_cpu_median']:.3f}); "
          f"identical: {out['identical']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
