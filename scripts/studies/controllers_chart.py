"""The controllers' chart: tracking error against compute per action, same plant and seeds.

    python scripts/studies/controllers_chart.py --out runs/controller_failures \
        --json docs/figures/controllers_chart.json [--processes 2] [--seeds 0-9]

Open loop 125 W, ``nominal``, the LPV-MPC on each of its three solver paths (the
compiled condensed QP, DAQP, CVXPY + OSQP) and the shipped RL policy print the brick on
the default plant (thermal, dx = 7 um), seeds 0-9, through the one evaluator (the
prints are shared with ``scripts/studies/controller_failures.py`` when ``--out`` is the
same). Drawn (``docs/figures/controllers_chart.png``): the layer-mean RMS depth error
over layers 3-10 (mean over seeds, 95 % bootstrap interval) against the wall time of
one ``act`` call (median over every call of every seed, bar to the 95th percentile),
log axis.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.evaluate import evaluate_agents
from lpbf_env.io import atomic_write, code_version, dumps, utc_now

ARMS = {"open loop 125 W": "open-loop:125", "nominal": "nominal", "LPV-MPC": "mpc",
        "LPV-MPC (DAQP)": "mpc-daqp", "LPV-MPC (CVXPY)": "mpc-cvxpy", "RL (shipped)": "rl"}
PLANT = {"default plant": {"fidelity": "thermal", "dx": 7e-6}}
LABEL_OFFSET = {"nominal": (-12, 9), "LPV-MPC": (4, -15), "RL (shipped)": (-30, -16),
                "LPV-MPC (DAQP)": (4, 9)}
"""Points of the labels that would overlap (offset points)."""


def draw(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.6), constrained_layout=True)
    for r in rows:
        med, p95 = r["act_median_s"], r["act_p95_s"]
        b = r["layer_rms"]
        y, lo, hi = b["mean"] * 1e6, b["lo"] * 1e6, b["hi"] * 1e6
        ax.errorbar([med], [y], yerr=[[y - lo], [hi - y]], xerr=[[0.0], [p95 - med]],
                    fmt="o", capsize=3)
        ax.annotate(r["agent"], (med, y), textcoords="offset points",
                    xytext=LABEL_OFFSET.get(r["agent"], (6, 6)), fontsize=8)
    ax.set_xscale("log")
    ax.set_ylim(bottom=1.0)
    ax.set_xlabel("compute per action: act() wall time, median (bar to p95) (s)")
    ax.set_ylabel("layer-mean RMS depth error, layers 3-10 (um)")
    ax.set_title("controllers on the thermal plant, dx = 7 um, brick, 10 paired seeds",
                 fontsize=9)
    fig.savefig(path, dpi=130)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/controller_failures")
    ap.add_argument("--json", default="docs/figures/controllers_chart.json")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--redraw", action="store_true", help="run nothing: draw from --json")
    args = ap.parse_args()
    if args.redraw:
        import json

        draw(json.loads(Path(args.json).read_text())["rows"], Path(args.json).with_suffix(".png"))
        return
    a, _, b = args.seeds.partition("-")
    seeds = list(range(int(a), int(b or a) + 1))
    res = evaluate_agents(ARMS, geometries=["brick"], seeds=seeds, fidelities=PLANT,
                          layers=(3, 10), processes=args.processes, out=Path(args.out),
                          n_layers=10)
    rows = [{k: r[k] for k in ("agent", "layer_rms", "segment_rms", "act_median_s",
                               "act_p95_s", "n_actions", "bound_violations")}
            for r in res["summary"]]
    doc = {"command": "python scripts/studies/controllers_chart.py", "date": utc_now(),
           "code_version": code_version(), "seeds": seeds, "rows": rows}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        Path(tmp).write_text(dumps(doc))
    draw(rows, path.with_suffix(".png"))
    for r in rows:
        b = r["layer_rms"]
        print(f"{r['agent']:<18} {b['mean'] * 1e6:5.2f} [{b['lo'] * 1e6:.2f}, "
              f"{b['hi'] * 1e6:.2f}] um   act median {r['act_median_s'] * 1e3:8.3f} ms, "
              f"p95 {r['act_p95_s'] * 1e3:8.3f} ms")


if __name__ == "__main__":
    main()
