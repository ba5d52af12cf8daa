"""Depth error and power by position along each layer's lit run, per agent: where the
MPC's shaping helps and where it overshoots.

    python scripts/studies/run_start_error.py runs/controllers/nominal_plant_evaluation.json \
        --geometry overhang --agents "nominal,LPV-MPC"

For every print of the named agents on the geometry (layers 3-10), the lit segments
are numbered from the start of the layer's first lit run; per position the mean
depth error (um), its RMS and the mean power (W) over all prints and layers are
printed (positions beyond ``--positions`` pooled in the last column) and written to
``--json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def by_position(episodes: list[dict], agent: str, geometry: str, positions: int = 12,
                layers: tuple[int, int] = (3, 10)) -> dict[str, list[float]]:
    """Mean error (m), RMS error (m) and mean power (W) per position along the run."""
    err: dict[int, list[float]] = {}
    pw: dict[int, list[float]] = {}
    for e in episodes:
        if e["agent"] != agent or e["geometry"] != geometry:
            continue
        D, P = np.asarray(e["depth_m"]), np.asarray(e["power_W"])
        for k in range(layers[0] - 1, min(layers[1], D.shape[0])):
            for j, i in enumerate(np.flatnonzero(P[k] > 0)):
                pos = min(j, positions)
                err.setdefault(pos, []).append(D[k, i] - e["target_depth_m"])
                pw.setdefault(pos, []).append(P[k, i])
    if not err:
        raise ValueError(f"no prints of agent {agent!r} on {geometry!r}")
    keys = sorted(err)
    return {"mean_error_m": [float(np.mean(err[p])) for p in keys],
            "rms_error_m": [float(np.sqrt(np.mean(np.square(err[p])))) for p in keys],
            "mean_power_W": [float(np.mean(pw[p])) for p in keys],
            "n": [len(err[p]) for p in keys]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evaluation", help="an evaluation.json of scripts/run/evaluate.py")
    ap.add_argument("--geometry", default="overhang")
    ap.add_argument("--agents", default="nominal,LPV-MPC")
    ap.add_argument("--positions", type=int, default=12)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    res = json.loads(Path(args.evaluation).read_text())
    out = {}
    for agent in args.agents.split(","):
        out[agent] = r = by_position(res["episodes"], agent, args.geometry, args.positions)
        print(f"{agent} ({args.geometry}), by position from the run's start "
              f"(last: {args.positions} and beyond)")
        print("  mean error (um):", " ".join(f"{v * 1e6:+5.1f}" for v in r["mean_error_m"]))
        print("  RMS error (um): ", " ".join(f"{v * 1e6:5.1f}" for v in r["rms_error_m"]))
        print("  mean power (W): ", " ".join(f"{v:5.1f}" for v in r["mean_power_W"]))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
