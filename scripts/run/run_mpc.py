"""Closed-loop LPV-MPC print (the paper's Algorithm 1) beside its baselines on one seed.

    python scripts/run/run_mpc.py --geometry brick --out runs/demo   # what `make demo` runs
    python scripts/run/run_mpc.py --geometry overhang --solver fast --out runs/mpc_overhang

Every layer: read theta from the env, solve the OCP for the layer's laser-on set
(``info["next_mask"]``), print the layer. The same part is printed on the same plant
and seed by the nominal agent (the model's steady-state power, constant per layer),
open loop at 125 W and the shipped RL policy; the table ends with a sentence that
holds whatever the numbers (one seed ranks nothing below the plant's scatter; the
paired 10-seed result of docs/control.md is quoted when its JSON is present).

Writes to ``--out``: ``timeseries_lpv_mpc.png`` and ``timeseries_open_loop_125_w.png``
(power, depth with reference, length and melt pool temperature; last layer zoomed),
``layer_averages.png`` (every arm: depth, length, end-of-scan surface temperature,
power), the traces (``.npz``) and ``summary.json`` (tracking metrics, layer-mean and
per-segment RMS errors, solve times, fallbacks).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.evaluate import closed_loop_study, print_study_table

_FIG = Path(__file__).resolve().parents[2] / "docs" / "figures"
REFERENCE = {"brick": _FIG / "controllers_nominal_plant.json",
             "overhang": _FIG / "controllers_nominal_plant.json"}
"""The paired 10-seed evaluation the demo quotes (``scripts/run/evaluate.py --preset
controllers``, its floors and comparisons)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--geometry", default="brick", choices=["brick", "overhang"])
    ap.add_argument("--fidelity", default="thermal")
    ap.add_argument("--dx", type=float, default=7e-6, help="particle spacing, m")
    ap.add_argument("--solver", default="fast", choices=["fast", "daqp", "cvxpy"])
    ap.add_argument("--model", default=None, help="LPV model .npz (default: the shipped one)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--target-depth", type=float, default=30e-6, help="m")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    out = Path(args.out or f"runs/mpc_{args.geometry}")
    summary = closed_loop_study(args.geometry, args.dx, args.fidelity, args.solver, args.model,
                                args.seed, args.n_layers, args.target_depth, out)
    ref = REFERENCE.get(args.geometry)
    reference = (json.loads(ref.read_text()) if ref is not None and ref.exists()
                 and args.fidelity == "thermal" and args.dx == 7e-6 else None)
    print_study_table(summary, reference)
    print(f"figures and summary in {out}/")


if __name__ == "__main__":
    main()
