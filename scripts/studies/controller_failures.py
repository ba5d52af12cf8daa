"""Where the controllers fail: every method under every shift, one table.

    python scripts/studies/controller_failures.py --out runs/controller_failures \
        --json docs/figures/controller_failures.json [--processes 2] [--seeds 0-9]

Open loop 125 W, ``nominal``, the default LPV-MPC and the shipped RL policy print the
brick on the same seeds (paired) on the default plant (thermal, dx = 7 um) and under
each shift of :data:`SHIFTS` (open loop only where the plant or the part changes):

* the overhang (a part the model was identified for; the policy trained on both);
* absorptivity +-10 % and layer thickness +-20 % against the identified 0.27 and 25 um;
* Gaussian sensor noise of 50 K on the observed theta (:class:`lpbf_env.wrappers.ThetaNoise`);
* 20 layers, scored over layers 16-20: theta beyond the 15-layer identification prints,
  and past the policy's 10 training layers;
* another plant than the one the agents were built on: the thermal plant at dx = 10 um
  on the rainfall DEM's powder (the models and policy come from dx = 7 um, seeded
  packing);
* an injected failure of the MPC's solver (``mpc?fail=primary``: every solve of the
  compiled QP fails; ``mpc?fail=all``: every solver fails).

Per method and shift: the layer-mean RMS depth error over the scored layers (mean over
seeds of the per-print RMS, 95 % bootstrap interval), its paired ratio to the same
method on the default plant (same seeds and window), the layers whose mean power sits
within 1 W of a bound, requests outside the bounds (clipped by the env), the layers on
which the model agents' theta lay outside their model (clamped to its edge), the
fields in which their model does not match the plant (recorded, not warned), the MPC's
fallbacks by kind on the scored layers, and over the whole print the requests clipped,
the warnings issued and the prints the plant stopped. Every print
goes through the one evaluator (:func:`agents.evaluate.evaluate_agents`; finished
prints are cached in ``--out/episodes`` and a rerun resumes).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from agents import protocol
from agents.evaluate import _ci as ci  # the evaluator's interval format
from agents.evaluate import evaluate_agents
from lpbf_env.io import atomic_write, code_version, dumps, utc_now

ARMS = {"open loop 125 W": "open-loop:125", "nominal": "nominal", "LPV-MPC": "mpc",
        "RL (shipped)": "rl"}
CONTROLLERS = {k: v for k, v in ARMS.items() if k != "open loop 125 W"}
"""The arms that read theta (on a shifted process, open loop is the plant's own change,
which the ratio to the default plant already removes from each controller's row)."""
BASE = {"fidelity": "thermal", "dx": 7e-6}
SHIPPED = "agents/data/lpv_thermal_dx7.npz"
"""The shipped model of the default plant."""
DEFAULT = "default plant"

SHIFTS: dict[str, dict] = {
    DEFAULT: {},
    "overhang": {"geometry": "overhang"},
    "absorptivity -10 % (0.243)": {"env": {"absorptivity": 0.243}, "arms": CONTROLLERS},
    "absorptivity +10 % (0.297)": {"env": {"absorptivity": 0.297}, "arms": CONTROLLERS},
    "layer thickness -20 % (20 um)": {"env": {"layer_thickness": 20e-6}, "arms": CONTROLLERS},
    "layer thickness +20 % (30 um)": {"env": {"layer_thickness": 30e-6}, "arms": CONTROLLERS},
    # open loop does not read theta: its prints would be the default plant's
    "theta noise 50 K": {"env": {"theta_noise": 50.0}, "arms": CONTROLLERS},
    "20 layers, scored 16-20": {"env": {"n_layers": 20}, "layers": (16, 20)},
    "another plant: dx = 10 um, rainfall powder": {
        "env": {"dx": 10e-6, "powder": "rainfall"},
        # no model is shipped for this plant: the agents run the dx = 7 um one, named
        "arms": {**ARMS, "nominal": f"nominal:{SHIPPED}", "LPV-MPC": f"mpc:{SHIPPED}"}},
    "MPC solver fails (primary)": {"arms": {"LPV-MPC": "mpc?fail=primary"}},
    "MPC solver fails (every solver)": {"arms": {"LPV-MPC": "mpc?fail=all"}},
}
"""Shift label -> ``geometry`` (default brick), ``env`` overrides of the default plant,
the scored ``layers`` (default 3-10) and the ``arms`` (default :data:`ARMS`)."""

BOUND_MARGIN = 1.0
"""W: a layer whose mean power lies within this of u_min or u_max sits at a bound."""


def run_shift(name: str, spec: dict, seeds: list[int], processes: int, out: Path,
              only: list[str] | None = None) -> dict:
    env = {**BASE, **spec.get("env", {})}
    n_layers = int(env.pop("n_layers", 10))
    layers = tuple(spec.get("layers", (3, 10)))
    arms = {k: v for k, v in spec.get("arms", ARMS).items() if not only or k in only}
    res = evaluate_agents(arms, geometries=[spec.get("geometry", "brick")],
                          seeds=seeds, fidelities={name: env}, layers=layers,
                          processes=processes, out=out, n_layers=n_layers)
    return {"layers": list(layers), "n_layers": n_layers, "episodes": res["episodes"]}


def describe(eps: list[dict], layers: tuple[int, int], pmin: float = 100.0,
             pmax: float = 150.0) -> dict:
    """What the method did over the prints ``eps`` (one per seed), on the scored layers."""
    lo, hi = layers
    at_bound = total = 0
    clamped = 0
    fallbacks: Counter = Counter()
    warned: Counter = Counter()
    mismatched: set = set()
    for e in eps:
        pw = np.asarray(e["layer_mean_power_W"], dtype=float)[lo - 1:hi]
        at_bound += int(np.sum((pw <= pmin + BOUND_MARGIN) | (pw >= pmax - BOUND_MARGIN)))
        total += pw.size
        model = e.get("model") or {}
        clamped += sum(1 for i in model.get("clamped_layers", []) if lo - 1 <= i < hi)
        mismatched.update(str(m[0]) for m in model.get("mismatches", []))
        for i, f in enumerate((e.get("mpc") or {}).get("fallbacks", [])):
            if f is not None and lo - 1 <= i < hi:
                fallbacks[f] += 1
        for w in e.get("warnings", []):
            warned[w] += 1
    return {"layers_at_bound": at_bound, "layers_scored": total,
            "clamped_layers": clamped, "fallbacks": dict(fallbacks),
            "bound_violations": int(sum(e["n_clipped"] + e["n_forced_off"] for e in eps)),
            "warnings": dict(warned), "mismatches": sorted(mismatched),
            "stopped": [{"seed": e["seed"], "layers_done": e["n_layers_done"],
                         "message": e["stability_error"]} for e in eps
                        if e.get("stability_error")]}


def table(results: dict, seeds: list[int]) -> tuple[list[dict], str]:
    """The rows (JSON) and the Markdown table of every method under every shift."""
    def scores(eps, layers):
        by_seed = {e["seed"]: e for e in eps}
        return [protocol.print_scores(np.asarray(by_seed[s]["depth_m"]),
                                      np.asarray(by_seed[s]["power_W"]),
                                      by_seed[s]["target_depth_m"], layers)["layer_rms"]
                if s in by_seed else float("nan") for s in seeds]

    base_eps = results[DEFAULT]["episodes"]
    rows = []
    for shift, res in results.items():
        layers = tuple(res["layers"])
        for arm in dict.fromkeys(e["agent"] for e in res["episodes"]):
            eps = [e for e in res["episodes"] if e["agent"] == arm]
            rms = scores(eps, layers)
            row = {"shift": shift, "agent": arm, "spec": eps[0]["spec"],
                   "layers": list(layers), "layer_rms_per_seed_m": rms,
                   "layer_rms": protocol.bootstrap_mean(rms), **describe(eps, layers)}
            if shift != DEFAULT and layers == (3, 10):
                ref = scores([e for e in base_eps if e["agent"] == arm], layers)
                row["ratio_to_default_plant"] = protocol.paired(rms, ref)
            rows.append(row)
    return rows, markdown(rows)


def markdown(rows: list[dict]) -> str:
    """The Markdown table of the rows of :func:`table` (also read back from the JSON)."""
    def what(r):
        parts = []
        if r["mismatches"]:
            parts.append("model mismatch recorded: " + ", ".join(r["mismatches"]))
        if r["clamped_layers"]:
            parts.append(f"theta outside the model on {r['clamped_layers']} layers")
        if r["fallbacks"]:
            parts.append("fell back: " + ", ".join(f"{k} x{v}" for k, v in
                                                   sorted(r["fallbacks"].items())))
        if r["warnings"]:
            parts.append("warned: " + "; ".join(f"{k[:120]} (x{v})" for k, v in
                                                r["warnings"].items()))
        if r["stopped"]:
            parts.append(f"{len(r['stopped'])} prints stopped by the plant")
        return "; ".join(parts) or "-"

    lines = ["| shift | method | layer-mean RMS (um) | x on the default plant | layers at a "
             "bound | requests clipped | what it did |", "| --- | --- | --- | --- | --- | --- "
             "| --- |"]
    for r in rows:
        rat = r.get("ratio_to_default_plant")
        rtxt = (f"{rat['ratio']:.2f} [{rat['ratio_lo']:.2f}, {rat['ratio_hi']:.2f}]"
                if rat else ("1" if r["shift"] == DEFAULT else "(other window)"))
        lines.append(f"| {r['shift']} (layers {r['layers'][0]}-{r['layers'][1]}) | {r['agent']} "
                     f"| {ci(r['layer_rms'])} | {rtxt} | {r['layers_at_bound']} of "
                     f"{r['layers_scored']} | {r['bound_violations']} | {what(r)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/controller_failures")
    ap.add_argument("--json", default="docs/figures/controller_failures.json")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--shifts", default="",
                    help="labels of SHIFTS separated by ';' (labels hold commas; default: all)")
    ap.add_argument("--arms", default="",
                    help=f"labels of ARMS separated by ';' (default: all): {list(ARMS)}")
    args = ap.parse_args()
    only = [w.strip() for w in args.arms.split(";") if w.strip()]
    if set(only) - set(ARMS):
        ap.error(f"--arms: unknown {sorted(set(only) - set(ARMS))}; choose from {list(ARMS)}")
    a, _, b = args.seeds.partition("-")
    seeds = list(range(int(a), int(b or a) + 1))
    wanted = [w.strip() for w in args.shifts.split(";") if w.strip()]
    unknown = [w for w in wanted if w not in SHIFTS]
    if unknown:
        ap.error(f"--shifts: unknown {unknown}; choose from {list(SHIFTS)}")
    names = [s for s in SHIFTS if not wanted or s in wanted]
    if DEFAULT not in names:
        names.insert(0, DEFAULT)
    out = Path(args.out)
    results = {}
    for name in names:
        print(f"\n== {name} ==", flush=True)
        results[name] = run_shift(name, SHIFTS[name], seeds, args.processes, out, only)
    rows, md = table(results, seeds)
    doc = {"command": "python scripts/studies/controller_failures.py"
           + (f" --shifts '{args.shifts}'" if args.shifts else "")
           + (f" --arms '{args.arms}'" if args.arms else ""), "date": utc_now(),
           "code_version": code_version(), "seeds": seeds,
           "aggregation": "mean over seeds of the per-print layer-mean RMS depth error over "
                          "the scored layers; 95 % percentile bootstrap over seeds",
           "rows": rows}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        Path(tmp).write_text(dumps(doc))
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(md)
    print(md)
    print(json.dumps({"rows": len(rows)}))


if __name__ == "__main__":
    main()
