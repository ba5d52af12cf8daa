"""The paper's runtime figure: CPU seconds per layer of the simulator and of the controller.

    python scripts/bench/bench_runtime.py --fidelity thermofluid --dx 7e-6 \
        --out docs/figures/bench_runtime.json --figure docs/figures/runtime.png

A closed-loop print with the LPV-MPC (``make_agent("mpc")``, built for the env) on the
brick and on the overhang, 10 layers at the given fidelity and dx, seed 0. For every
layer it records the CPU seconds (``time.process_time``: all threads of this process)
and wall seconds of the simulator (``env.step``: powder, scan, cooling, measures) and
of the controller (``agent.act``: estimate and OCP solve), and draws them per layer on
a log axis as in the paper's Figure (C: block, F: overhang). The paper's simulator took
about 2 h for 10 layers on one core (about 720 CPU s per layer) and its controller
about 1 ms per layer.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import lpbf_env  # noqa: F401  (registers the envs)
from agents.evaluate import make_agent

PAPER_SIMULATOR_S = 7200.0 / 10
"""CPU s per layer of the paper's simulator (about 2 h for 10 layers on one core)."""


def _lit_mean(depth: np.ndarray, power: np.ndarray) -> float:
    lit = np.asarray(power) > 0
    return float(np.mean(np.asarray(depth)[lit])) if lit.any() else 0.0


def closed_loop(geometry: str, fidelity: str, dx: float, n_layers: int, seed: int) -> dict:
    kw = {"powder": "rainfall"} if fidelity == "thermofluid" else {}
    env = gym.make("LPBF-Brick-v0", geometry=geometry, fidelity=fidelity, dx=dx,
                   n_layers=n_layers, **kw)
    agent = make_agent("mpc", env.unwrapped)
    if hasattr(agent, "reset"):
        agent.reset()
    obs, info = env.reset(seed=seed)
    rows = []
    done = False
    while not done:
        c0, w0 = time.process_time(), time.perf_counter()
        action = agent.act(obs, info)
        c1, w1 = time.process_time(), time.perf_counter()
        obs, _, done, _, info = env.step(action)
        c2, w2 = time.process_time(), time.perf_counter()
        rows.append({"layer": int(info["layer"]) + 1, "controller_cpu_s": c1 - c0,
                     "controller_wall_s": w1 - w0, "simulator_cpu_s": c2 - c1,
                     "simulator_wall_s": w2 - w1, "threads": info["timings"]["threads"],
                     "mean_depth_um": _lit_mean(info["depth"], info["power"]) * 1e6})
    env.close()
    return {"geometry": geometry, "layers": rows}


def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(res["runs"]), figsize=(5 * len(res["runs"]), 3.6),
                             sharey=True, squeeze=False)
    for ax, run in zip(axes[0], res["runs"], strict=True):
        lay = [r["layer"] for r in run["layers"]]
        ax.semilogy(lay, [r["simulator_cpu_s"] for r in run["layers"]], "o-", label="simulator")
        ax.semilogy(lay, [r["controller_cpu_s"] for r in run["layers"]], "s-",
                    label="controller (LPV-MPC)")
        ax.axhline(PAPER_SIMULATOR_S, color="0.5", ls="--", lw=1,
                   label="paper's simulator (~2 h / 10 layers)")
        ax.axhline(1e-3, color="0.5", ls=":", lw=1, label="paper's controller (~1 ms)")
        ax.set_title(f"{run['geometry']} ({res['fidelity']}, dx = {res['dx_um']:.0f} um)")
        ax.set_xlabel("layer")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("CPU time per layer (s)")
    axes[0][-1].legend(fontsize=7, loc="center right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--fidelity", default="thermal", choices=("thermal", "thermofluid"))
    ap.add_argument("--dx", type=float, default=7e-6, help="particle spacing, m")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/bench_runtime.json")
    ap.add_argument("--figure", default=None, help="PNG of the runtime figure")
    args = ap.parse_args()
    res = {"fidelity": args.fidelity, "dx_um": args.dx * 1e6, "runs": []}
    for geometry in ("brick", "overhang"):
        run = closed_loop(geometry, args.fidelity, args.dx, args.n_layers, args.seed)
        res["runs"].append(run)
        print(f"\n{geometry}, {args.fidelity}, dx = {args.dx * 1e6:.0f} um")
        print("| layer | simulator CPU s | simulator wall s | controller CPU ms | "
              "controller wall ms | depth um |")
        print("| ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in run["layers"]:
            print(f"| {r['layer']} | {r['simulator_cpu_s']:.2f} | {r['simulator_wall_s']:.2f} | "
                  f"{r['controller_cpu_s'] * 1e3:.2f} | {r['controller_wall_s'] * 1e3:.2f} | "
                  f"{r['mean_depth_um']:.1f} |", flush=True)
        sim = sum(r["simulator_cpu_s"] for r in run["layers"])
        ctl = sum(r["controller_cpu_s"] for r in run["layers"])
        print(f"total: simulator {sim:.1f} CPU s, controller {ctl * 1e3:.1f} CPU ms "
              f"(ratio {sim / max(ctl, 1e-12):.0f}); the paper's simulator ~7200 CPU s")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    if args.figure:
        figure(res, Path(args.figure))
    print(f"wrote {args.out}" + (f" and {args.figure}" if args.figure else ""))


if __name__ == "__main__":
    main()
