"""Closed-loop LPV-MPC print (the paper's Algorithm 1) against open-loop 125 W.

    python scripts/run_mpc.py --geometry brick
    python scripts/run_mpc.py --geometry overhang --solver fast --out runs/mpc_overhang

Every layer: read theta from the env, solve the OCP for the layer's laser-on set
(``info["next_mask"]``), print the layer. The same part is printed open loop at
125 W on the same plant and seed. Writes to ``--out``: ``timeseries_mpc.png``
(power, depth with reference, length and melt pool temperature; last layer
zoomed), ``timeseries_open_loop.png``, ``layer_averages.png`` (closed vs open
loop: depth, length, end-of-scan surface temperature, power), the traces
(``.npz``) and ``summary.json`` (tracking metrics, solve times, fallbacks).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.evaluate import compare, solve_time_stats, tracking_metrics
from agents.mpc import LPVMPCAgent
from agents.open_loop import OpenLoopAgent
from lpbf_env.plots import plot_layer_averages, plot_time_series


def run(geometry: str, dx: float, fidelity: str, solver: str, model: str | None, seed: int,
        n_layers: int, target_depth: float, out: Path, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    mpc = LPVMPCAgent(model=model, target_depth=target_depth, solver=solver)
    recs = compare({"LPV-MPC": mpc, "open loop 125 W": OpenLoopAgent(125.0)},
                   geometry=geometry, seed=seed, progress=progress, dx=dx,
                   fidelity=fidelity, n_layers=n_layers, target_depth=target_depth)
    summary = {"geometry": geometry, "dx": dx, "fidelity": fidelity, "solver": solver,
               "seed": seed, "target_depth_m": target_depth,
               "model": str(model or "shipped"), "model_theta_range_K": list(mpc.model.theta_range)}
    for label, rec in recs.items():
        summary[label] = tracking_metrics(rec, target_depth)
        stem = "mpc" if label == "LPV-MPC" else "open_loop"
        rec.save(out / f"{stem}.npz")
        plot_time_series(rec, out / f"timeseries_{stem}.png", target_depth)
    hist = mpc.history[-n_layers:]
    summary["LPV-MPC"]["solve_time"] = solve_time_stats(hist)
    summary["LPV-MPC"]["fallbacks"] = [h["fallback"] for h in hist]
    summary["LPV-MPC"]["clamped_layers"] = [i for i, h in enumerate(hist) if h["clamped"]]
    summary["LPV-MPC"]["status"] = [h["status"] for h in hist]
    plot_layer_averages(list(recs.values()), out / "layer_averages.png", target_depth)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def print_table(summary: dict) -> None:
    m, o = summary["LPV-MPC"], summary["open loop 125 W"]
    print(f"\n{summary['geometry']}, {summary['fidelity']}, dx = {summary['dx'] * 1e6:.0f} um, "
          f"target {summary['target_depth_m'] * 1e6:.0f} um, solver {summary['solver']}")
    print(f"{'layer':>5} {'theta K':>8} {'MPC depth':>10} {'MPC power':>10} {'OL depth':>9} "
          f"{'OL theta':>9}")
    for i, (d, p) in enumerate(zip(m["layer_mean_depth_um"], m["layer_mean_power_W"],
                                   strict=True)):
        print(f"{i + 1:5d} {m['theta_K'][i]:8.0f} {d:10.2f} {p:10.2f} "
              f"{o['layer_mean_depth_um'][i]:9.2f} {o['theta_K'][i]:9.0f}")
    st = m["solve_time"]
    print(f"MPC: max |mean depth error| layers 2-{len(m['theta_K'])} = "
          f"{m['max_abs_error_after_skip_um']:.2f} um (open loop "
          f"{o['max_abs_error_after_skip_um']:.2f} um); powers within bounds: "
          f"{m['power_within_bounds']}; mean power decreasing: {m['mean_power_decreasing']}")
    print(f"solve time: median {st['median_s'] * 1e3:.3f} ms, p95 {st['p95_s'] * 1e3:.3f} ms, "
          f"max {st['max_s'] * 1e3:.3f} ms; fallbacks: "
          f"{sum(f is not None for f in m['fallbacks'])}; clamped layers: {m['clamped_layers']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--geometry", default="brick", choices=["brick", "overhang"])
    ap.add_argument("--fidelity", default="thermal")
    ap.add_argument("--dx", type=float, default=7e-6, help="particle spacing, m")
    ap.add_argument("--solver", default="cvxpy", choices=["cvxpy", "fast"])
    ap.add_argument("--model", default=None, help="LPV model .npz (default: the shipped one)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--target-depth", type=float, default=30e-6, help="m")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    out = Path(args.out or f"runs/mpc_{args.geometry}")
    summary = run(args.geometry, args.dx, args.fidelity, args.solver, args.model, args.seed,
                  args.n_layers, args.target_depth, out)
    print_table(summary)
    print(f"figures and summary in {out}/")


if __name__ == "__main__":
    main()
