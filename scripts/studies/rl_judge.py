"""Judge the RL recipe's policies on a plant they were not trained on, paired with the MPC.

    python scripts/studies/rl_judge.py --runs runs/rl_recipe/finetune_dx14 \\
        --shipped sac_residual_s2 --out runs/rl_judge_dx7            # thermal dx = 7 um
    python scripts/studies/rl_judge.py --runs runs/rl_recipe/finetune_dx14 --only-shipped \\
        --shipped sac_residual_s2 --fidelity thermofluid:7e-6 --geometries brick \\
        --seeds 0-2 --baselines fresh --out runs/rl_judge_tf             # thermo-fluid

Prints every policy of ``--runs`` (each run's ``final/``) through the evaluator on the
evaluation seeds (resumable: ``--out/episodes``), and pairs them with the MPC and the
nominal agent on the same seeds: from the controller study's JSON (``--baselines``, by
default ``docs/figures/controllers_nominal_plant.json``, whose prints are of the same
plant version and seeds) or printed here (``--baselines fresh``). Reports per geometry
the interquartile mean over training runs of each run's mean over seeds, with its
bootstrap interval, and for the shipped run the paired difference and ratio to the MPC
and to the nominal agent. Writes ``--json`` (default ``docs/figures/rl_judged_<plant>.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

BASELINES = ("LPV-MPC", "nominal", "open loop")


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main() -> None:
    from agents import protocol
    from agents.evaluate import evaluate_agents
    from lpbf_env.io import dumps

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", required=True, help="directory of training runs")
    ap.add_argument("--shipped", required=True, help="name of the shipped run in --runs")
    ap.add_argument("--only-shipped", action="store_true")
    ap.add_argument("--fidelity", default="thermal:7e-6", help="fidelity:dx of the plant")
    ap.add_argument("--geometries", default="brick,overhang")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--baselines", default="docs/figures/controllers_nominal_plant.json")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--out", default="runs/rl_judge")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    fid, dx = args.fidelity.split(":")
    plant = f"{fid} dx={float(dx) * 1e6:.0f}um"
    seeds, geoms = _seeds(args.seeds), args.geometries.split(",")
    runs = sorted(p for p in Path(args.runs).iterdir() if (p / "final").is_dir())
    if args.only_shipped:
        runs = [p for p in runs if p.name == args.shipped]
    if args.shipped not in [p.name for p in runs]:
        raise SystemExit(f"--shipped {args.shipped} is not a run of {args.runs}")
    agents = {f"RL {p.name}": f"rl:{p / 'final'}" for p in runs}
    if args.baselines == "fresh":
        # printed here: the MPC and nominal (open loop adds a print per seed for little)
        agents.update({"LPV-MPC": "mpc", "nominal": "nominal"})
    kw = {"dx": float(dx)} if fid == "thermal" else {"fidelity": fid, "dx": float(dx),
                                                      "powder": "rainfall"}
    res = evaluate_agents(agents, geoms, seeds, {plant: kw}, processes=args.processes,
                          out=Path(args.out))
    per_seed = {(r["geometry"], r["agent"]): r["rms_depth_error_m"] for r in res["summary"]}
    if args.baselines != "fresh":
        ref = json.loads(Path(args.baselines).read_text())
        if ref["seeds"][:len(seeds)] != seeds and not set(seeds) <= set(ref["seeds"]):
            raise SystemExit(f"{args.baselines} has seeds {ref['seeds']}, not {seeds}")
        for r in ref["summary"]:
            if r["fidelity"] != plant:
                continue
            name = {"LPV-MPC": "LPV-MPC", "nominal": "nominal",
                    "open loop 125 W": "open loop"}.get(r["agent"])
            if name is not None:
                idx = [r["seeds"].index(s) for s in seeds]
                per_seed[(r["geometry"], name)] = [r["rms_depth_error_m"][i] for i in idx]
    report = {"plant": plant, "seeds": seeds, "runs": [p.name for p in runs],
              "shipped": args.shipped, "aggregation": protocol.AGGREGATION.format(lo=3, hi=10),
              "baselines": args.baselines, "geometries": {}}
    for g in geoms:
        run_means = {p.name: float(np.nanmean(per_seed[(g, f"RL {p.name}")])) for p in runs}
        ship = per_seed[(g, f"RL {args.shipped}")]
        row = {"run_means_m": run_means, "iqm_over_runs": protocol.bootstrap_iqm(
            list(run_means.values())), "shipped": protocol.bootstrap_mean(ship),
               "shipped_per_seed_m": ship}
        for base in BASELINES:
            if (g, base) in per_seed:
                row[f"{base}_per_seed_m"] = per_seed[(g, base)]
                row[f"{base}"] = protocol.bootstrap_mean(per_seed[(g, base)])
                row[f"shipped_vs_{base}"] = protocol.paired(ship, per_seed[(g, base)])
        report["geometries"][g] = row
    out = Path(args.json or f"docs/figures/rl_judged_{fid}_dx{float(dx) * 1e6:.0f}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(dumps(report) + "\n")
    um = 1e6
    for g, row in report["geometries"].items():
        i = row["iqm_over_runs"]
        s = row["shipped"]
        print(f"{plant} {g}: RL IQM over {i['n']} runs {i['iqm'] * um:.2f} "
              f"[{i['lo'] * um:.2f}, {i['hi'] * um:.2f}] um; shipped {s['mean'] * um:.2f} "
              f"[{s['lo'] * um:.2f}, {s['hi'] * um:.2f}] um")
        for base in BASELINES:
            if f"shipped_vs_{base}" in row:
                c, b = row[f"shipped_vs_{base}"], row[base]
                print(f"   {base} {b['mean'] * um:.2f}; shipped / {base} {c['ratio']:.2f} "
                      f"[{c['ratio_lo']:.2f}, {c['ratio_hi']:.2f}], difference "
                      f"{c['diff'] * um:+.2f} [{c['diff_lo'] * um:+.2f}, "
                      f"{c['diff_hi'] * um:+.2f}] um")


if __name__ == "__main__":
    main()
