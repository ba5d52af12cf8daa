"""The paper's process window, measured on a plant: the four criteria its plant meets.

    python scripts/studies/process_window.py --fidelity thermofluid --dx 7e-6 \
        --seeds 0,1,2 --powers 60,80,100,125 --run-dir runs/process_window \
        --out docs/figures/process_window_thermofluid_dx7.json [--workers 2] [--resume]

The paper states its plant's window: 100 W is the least power that consistently gives a
melt pool, 150 W the most, the 30 um target is tracked inside it on both geometries,
and the identification inputs (three sections a layer, U[100, 150] W, ten 10-layer
prints) reach theta up to 1340 K. On the plant chosen here (fidelity, dx, powder) the
study measures, per geometry (brick and overhang) and on the same seeds for every arm:

* (a) for each constant power of ``--powers`` (W), the share of lit segments with a
  melt pool (depth > 0, the env's ``melt_pool_measure``) in each layer; the smallest
  power whose share is at least 95 % in every layer of every seed (target 90-105 W);
* (b) the closed loop: the nominal agent (the plant's shipped LPV model, or
  ``--model``) tracking 30 um; at every theta it reached, the model's steady-state
  power for 30 um, unclipped (:meth:`agents.lpv.LPVModel.steady_power`; target
  105-145 W), and the layer-mean depth it achieved;
* (c) the identification inputs (:func:`agents.lpv.identification.identification_profile`,
  the draw from ``numpy.random.default_rng([seed, 24])``): theta at layer 10 (target
  1340 K +- 10 %; the paper's validation prints 1280 K);
* (d) the share of lit segments with a positive remelt depth (the pool reached below
  the previous layer's top, :mod:`lpbf_env.sph.fusion`) over layers 2-10, in every arm
  (target at least 90 %).

Every print is one task of the sweep runner (:func:`agents.sweep.run_sweep`, one result
file per task, resumable, one Numba thread per worker). A print the plant stops (its
stability checks) keeps the layers before the stop and records the message; the
summary says how many stopped and scores the layers they printed.
"""

from __future__ import annotations

import argparse
import warnings
from functools import partial
from pathlib import Path

import numpy as np

from agents.sweep import adopt_finished, one_numba_thread, run_sweep
from lpbf_env.io import atomic_write, code_version, dumps, utc_now

TARGETS = {"a_min_power_W": (90.0, 105.0), "b_steady_power_W": (105.0, 145.0),
           "c_theta_layer10_K": (0.9 * 1340.0, 1.1 * 1340.0), "d_remelt_share": (0.9, 1.0)}
"""The paper's window as the study scores it (docs/calibration.md): W, W, K, -."""

POOL_SHARE = 0.95
"""Share of a layer's lit segments that must hold a melt pool for (a), -."""

TARGET_DEPTH = 30e-6
"""m, the paper's reference depth."""


def run_print(task: dict) -> dict:
    """One print of ``task`` (kind "constant" with ``power`` W, "identification" or
    "closed"; geometry, seed, fidelity, dx m, powder, n_layers, model): per layer the
    mask, depth (m), remelt depth (m), theta (K, the observation before the layer),
    the power applied (W), and for the closed loop the model's unclipped steady power
    at that theta (W)."""
    import gymnasium as gym

    import lpbf_env  # noqa: F401  (registers the environments)
    from agents.lpv.identification import identification_profile
    from lpbf_env.sph.stability import StabilityError

    kw = {"fidelity": task["fidelity"], "dx": task["dx"], "n_layers": task["n_layers"],
          "geometry": task["geometry"]}
    if task["powder"]:
        kw["powder"] = task["powder"]
    if task["kind"] == "constant":  # the env clips to its power bounds: widen them to reach P
        kw["power_min"] = min(100.0, task["power"])
        kw["power_max"] = max(150.0, task["power"])
    env = gym.make("LPBF-Brick-v0", **kw)
    rec: dict[str, list] = {k: [] for k in ("mask", "depth", "remelt", "theta", "power",
                                            "steady_power")}
    error = None
    try:
        obs, info = env.reset(seed=task["seed"])
        agent = None
        if task["kind"] == "closed":
            from agents.nominal import NominalAgent
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a mismatch is recorded below
                agent = NominalAgent.from_env(env, model=task["model"] or None)
            agent.reset()
        rng = np.random.default_rng([task["seed"], 24])
        done = False
        while not done:
            mask = np.asarray(info["next_mask"], dtype=bool)
            theta = float(np.asarray(obs).reshape(-1)[0])
            if task["kind"] == "constant":
                u = np.where(mask, task["power"], 0.0)
            elif task["kind"] == "identification":
                u = identification_profile(rng, mask)
            else:
                u = agent.act(obs, info)
                sp = agent.model.steady_power(theta, TARGET_DEPTH)
                rec["steady_power"].append(sp if np.isfinite(sp) else None)  # None: unreachable
            try:
                obs, _, terminated, truncated, info = env.step(u.astype(np.float32))
            except StabilityError as exc:
                error = str(exc)
                if rec["steady_power"]:
                    rec["steady_power"].pop()  # the layer did not finish
                break
            rec["mask"].append(mask.tolist())
            rec["depth"].append(np.asarray(info["depth"], dtype=float).tolist())
            rec["remelt"].append(np.asarray(info["remelt_depth"], dtype=float).tolist())
            rec["theta"].append(float(info["theta"]))
            rec["power"].append(np.asarray(info["power"], dtype=float).tolist())
            done = bool(terminated or truncated)
        out: dict = dict(rec)
        out["stability_error"] = error
        out["plant_version"] = str(info.get("plant_version", ""))
        if agent is not None:
            out["model"] = {k: agent.model.metadata.get(k) for k in
                            ("fidelity", "dx", "melt_pool_measure", "plant_version")}
            from agents.lpv.shipped import describe
            out["model_mismatches"] = describe(agent.mismatches)
        return out
    finally:
        env.close()


ARMS = ("constant", "identification", "closed")
"""The study's arms: constant powers (a, d), identification inputs (c, d), closed loop (b, d)."""


def tasks(fidelity: str, dx: float, powder: str, seeds: list[int], powers: list[float],
          geometries: list[str], n_layers: int, model: str,
          arms: tuple[str, ...] = ARMS) -> list[dict]:
    """Every print of the study: each geometry x (each constant power, the
    identification inputs, the closed loop; those of ``arms``) x each seed."""
    unknown = set(arms) - set(ARMS)
    if unknown:
        raise ValueError(f"arms {sorted(unknown)} unknown; choose from {ARMS}")
    base = {"fidelity": fidelity, "dx": dx, "powder": powder, "n_layers": n_layers}
    out = []
    for g in geometries:
        for s in seeds:
            if "constant" in arms:
                out += [{**base, "kind": "constant", "power": p, "geometry": g, "seed": s}
                        for p in powers]
            if "identification" in arms:
                out.append({**base, "kind": "identification", "geometry": g, "seed": s})
            if "closed" in arms:
                out.append({**base, "kind": "closed", "geometry": g, "seed": s,
                            "model": model})
    return out


def layer_shares(res: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per printed layer: the share of lit segments with a melt pool (depth > 0) and
    with a positive remelt depth (-); NaN for a layer with no lit segment."""
    pool, remelt = [], []
    for m, d, r in zip(res["mask"], res["depth"], res["remelt"], strict=True):
        m = np.asarray(m, dtype=bool)
        if not m.any():
            pool.append(np.nan)
            remelt.append(np.nan)
            continue
        pool.append(float(np.mean(np.asarray(d)[m] > 0.0)))
        remelt.append(float(np.mean(np.asarray(r)[m] > 0.0)))
    return np.array(pool), np.array(remelt)


def remelt_share(res: dict, supported: bool = False) -> float | None:
    """Share (-) of the lit segments of layers 2 on with a positive remelt depth, counted
    over segments (not averaged over layers); with ``supported`` only the segments lit
    in the layer below too (an overhang's new segments lie on loose powder, which no
    pool can remelt into a solid layer). None if the print has no such segment."""
    hit = n = 0
    for k in range(1, len(res["mask"])):
        m = np.asarray(res["mask"][k], dtype=bool)
        if supported:
            m = m & np.asarray(res["mask"][k - 1], dtype=bool)
        hit += int(np.sum(np.asarray(res["remelt"][k])[m] > 0.0))
        n += int(m.sum())
    return hit / n if n else None


def _lit_mean(res: dict, key: str) -> np.ndarray:
    return np.array([np.asarray(v)[np.asarray(m, dtype=bool)].mean()
                     if np.any(m) else np.nan for v, m in zip(res[key], res["mask"],
                                                             strict=True)])


def _finite(x: float) -> float | None:
    """x, or None where it is NaN or infinite (the JSON stays strict)."""
    return float(x) if x is not None and np.isfinite(x) else None


def _spread(values: list) -> dict | None:
    """Mean, minimum and maximum over seeds of the values that exist."""
    v = [x for x in values if x is not None]
    return {"mean": float(np.mean(v)), "min": float(min(v)), "max": float(max(v)),
            "n": len(v)} if v else None


def window_verdict(by_power: dict, powers: list[float], low: float, high: float) -> dict:
    """(a) from the grid: the least power that holds a pool in every layer of every
    seed, the bracket (largest failing power below it, it] the threshold lies in, and
    "met" if the bracket lies within [low, high] W, "missed" if it lies outside, else
    "undecided" (the grid cannot tell, or prints of a deciding power stopped)."""
    status = {p: by_power[f"{p:g}"]["passes"] for p in powers}
    passing = [p for p in powers if status[p] is True]
    a = min(passing) if passing else None
    failing_below = [p for p in powers if status[p] is False and (a is None or p < a)]
    lo = max(failing_below) if failing_below else None
    if a is None:
        bracket = [lo, None]
    else:
        bracket = [lo, a]
    undecided_between = [p for p in powers if status[p] is None
                         and (lo is None or p > lo) and (a is None or p < a)]
    if undecided_between or (a is None and lo is None):
        verdict = "undecided"
    elif a is not None and a <= high and lo is not None and lo >= low:
        verdict = "met"
    elif (a is not None and a < low) or (lo is not None and lo >= high):
        verdict = "missed"
    else:
        verdict = "undecided"
    return {"a_min_power_W": a, "a_bracket_W": bracket, "a_verdict": verdict}


def summarise(task_list: list[dict], results: list[dict]) -> dict:
    """The four criteria per geometry, each with the value achieved and its target."""
    geoms = sorted({t["geometry"] for t in task_list})
    out: dict = {}
    for g in geoms:
        rows = [(t, r) for t, r in zip(task_list, results, strict=True) if t["geometry"] == g]
        stopped = [f"{t['kind']} {t.get('power', '')} seed {t['seed']}: layer "
                   f"{len(r['theta']) + 1}" for t, r in rows if r["stability_error"]]
        # (a): a power passes if every print ran to the end with a pool in >= 95 % of
        # the lit segments of every layer; None (undecided) if one stopped and the rest
        # passed, False if any finished layer fell short
        powers = sorted({t["power"] for t, _ in rows if t["kind"] == "constant"})
        by_power = {}
        for p in powers:
            prints = [(t, r) for t, r in rows if t["kind"] == "constant" and t["power"] == p]
            shares = [layer_shares(r)[0] for _, r in prints]
            done = np.concatenate(shares) if shares else np.zeros(0)
            done = done[np.isfinite(done)]
            worst = float(done.min()) if done.size else None
            complete = all(len(r["theta"]) == t["n_layers"] for t, r in prints)
            if worst is not None and worst < POOL_SHARE:
                passes = False
            elif complete and worst is not None:
                passes = True
            else:
                passes = None
            per_seed_worst = {int(t["seed"]): _finite(np.nanmin(sh)) if np.isfinite(sh).any()
                              else None for (t, _), sh in zip(prints, shares, strict=True)}
            by_power[f"{p:g}"] = {
                "passes": passes, "worst_layer_pool_share": worst,
                "worst_by_seed": per_seed_worst,
                "mean_depth_um": _finite(np.nanmean([np.nanmean(_lit_mean(r, "depth"))
                                                     for _, r in prints if r["theta"]]) * 1e6)
                if any(r["theta"] for _, r in prints) else None,
                "remelt_share": _spread([remelt_share(r) for _, r in prints]),
                "remelt_share_supported": _spread([remelt_share(r, True) for _, r in prints]),
            }
        a = window_verdict(by_power, powers, *TARGETS["a_min_power_W"])
        # (b): the closed loop's steady powers at the theta it planned each layer with
        closed = [r for t, r in rows if t["kind"] == "closed"]
        sp = [v for r in closed for v in r["steady_power"]]
        unreachable = sum(v is None for v in sp)
        steady = np.array([v for v in sp if v is not None], dtype=float)
        theta_cl = np.concatenate([np.asarray(r["theta"]) for r in closed]) if closed \
            else np.zeros(0)
        cl_rms = [float(np.sqrt(np.nanmean((_lit_mean(r, "depth")[2:] - TARGET_DEPTH) ** 2)))
                  * 1e6 for r in closed if len(r["theta"]) > 2]
        b_low, b_high = TARGETS["b_steady_power_W"]
        b_range = [float(steady.min()), float(steady.max())] if steady.size else None
        # (c): theta at layer 10 (the observation before layer 10, index 9)
        ident = [r for t, r in rows if t["kind"] == "identification"]
        theta10 = [float(r["theta"][9]) for r in ident if len(r["theta"]) >= 10]
        c_low, c_high = TARGETS["c_theta_layer10_K"]
        # (d): per arm, the share over the lit segments of layers 2 on, per seed
        d = {}
        for kind in ("identification", "closed"):
            prints = [r for t, r in rows if t["kind"] == kind]
            d[kind] = {"all": _spread([remelt_share(r) for r in prints]),
                       "supported": _spread([remelt_share(r, True) for r in prints])}
        for p in powers:
            d[f"constant {p:g} W"] = {"all": by_power[f"{p:g}"]["remelt_share"],
                                      "supported": by_power[f"{p:g}"]["remelt_share_supported"]}
        d_min = [v["all"]["min"] for v in d.values() if v["all"] is not None]
        out[g] = {
            **a, "a_grid_W": powers, "a_by_power": by_power,
            "b_steady_power_W": b_range, "b_unreachable_layers": unreachable,
            "b_verdict": None if b_range is None else
            ("met" if b_low <= b_range[0] and b_range[1] <= b_high and not unreachable
             else "missed"),
            "b_theta_K": [float(theta_cl.min()), float(theta_cl.max())] if theta_cl.size
            else None,
            "b_closed_loop_rms_um_layers3_on": cl_rms,
            "b_closed_loop_mean_power_W": [_finite(np.nanmean([
                np.mean(np.asarray(pw)[np.asarray(m, dtype=bool)]) if np.any(m) else np.nan
                for pw, m in zip(r["power"], r["mask"], strict=True)])) for r in closed
                if r["power"]],
            "c_theta_layer10_K": theta10,
            "c_verdict": None if not theta10 else
            ("met" if all(c_low <= v <= c_high for v in theta10) else "missed"),
            "d_remelt_share": d,
            "d_verdict": None if not d_min else
            ("met" if min(d_min) >= TARGETS["d_remelt_share"][0] else "missed"),
            "stopped": stopped,
        }
    return {"targets": TARGETS, "pool_share": POOL_SHARE, "geometries": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fidelity", default="thermofluid", choices=("thermal", "thermofluid"),
                    help="a particle plant (the surrogate models no remelt depth)")
    ap.add_argument("--dx", type=float, default=7e-6, help="m")
    ap.add_argument("--powder", default="rainfall", help="powder model ('' for the default)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--powers", default="60,80,100,125", help="W, comma separated")
    ap.add_argument("--geometries", default="brick,overhang")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--arms", default=",".join(ARMS), help=f"comma separated, of {ARMS}")
    ap.add_argument("--model", default="", help="LPV model .npz of the closed loop "
                    "(default: the shipped one of the plant)")
    ap.add_argument("--run-dir", default="runs/process_window")
    ap.add_argument("--out", default="runs/process_window.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    powers = [float(p) for p in args.powers.split(",") if p]
    geoms = [g for g in args.geometries.split(",") if g]
    if not seeds or not geoms:
        ap.error("--seeds and --geometries need at least one entry")
    if args.n_layers < 2:
        ap.error("--n-layers must be at least 2 (the remelt share is scored after layer 1)")
    for p in powers:
        if not 0.0 < p <= 1000.0:
            ap.error(f"--powers: {p:g} W is outside (0, 1000] W")
    arms = tuple(a for a in args.arms.split(",") if a)
    try:
        task_list = tasks(args.fidelity, args.dx, args.powder, seeds, powers, geoms,
                          args.n_layers, args.model, arms)
    except ValueError as exc:
        ap.error(f"--arms: {exc}")
    from lpbf_env.warmup import warm_kernels

    if args.resume:  # powers or seeds added: keep what the directory has, run the rest
        adopt_finished(args.run_dir, task_list)
    results = run_sweep(run_print, task_list, args.run_dir, workers=args.workers,
                        resume=args.resume, initializer=one_numba_thread,
                        warmup=partial(warm_kernels, [{"fidelity": args.fidelity, **(
                            {"powder": args.powder} if args.powder else {})}]),
                        desc="window prints", unit="print")
    summary = summarise(task_list, results)
    doc = {"command": "python scripts/studies/process_window.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in (
            ("fidelity", args.fidelity), ("dx", f"{args.dx:g}"), ("powder", args.powder or "''"),
            ("seeds", args.seeds), ("powers", args.powers), ("geometries", args.geometries),
            ("n_layers", args.n_layers), ("arms", args.arms))) + (
                f" --model {args.model}" if args.model else ""),
           "code_version": code_version(), "date": utc_now(), "tasks": task_list,
           "results": results, "summary": summary}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as tmp:
        Path(tmp).write_text(dumps(doc))
    for g, r in summary["geometries"].items():
        print(f"== {g} ==")
        for p, row in r["a_by_power"].items():
            share = row["remelt_share"]
            print(f"  {p:>5} W: passes {row['passes']}, worst layer's pool share "
                  f"{row['worst_layer_pool_share']}, depth {row['mean_depth_um']} um, "
                  f"remelt share after layer 1 {share['mean'] if share else None}")
        print(f"  (a) least power with a pool in >= 95 % of every layer: {r['a_min_power_W']} W,"
              f" threshold in ({r['a_bracket_W'][0]}, {r['a_bracket_W'][1]}] W (target 90-105):"
              f" {r['a_verdict']}")
        print(f"  (b) steady power for 30 um at the closed loop's theta {r['b_theta_K']} K: "
              f"{r['b_steady_power_W']} W, {r['b_unreachable_layers']} layers unreachable "
              f"(target 105-145): {r['b_verdict']}; closed-loop RMS "
              f"{r['b_closed_loop_rms_um_layers3_on']} um")
        print(f"  (c) theta at layer 10 under identification inputs: {r['c_theta_layer10_K']} K "
              f"(target 1206-1474): {r['c_verdict']}")
        print("  (d) remelt share after layer 1 (all / supported, mean [min] over seeds): "
              + "; ".join(f"{k} {v['all']['mean']:.2f} [{v['all']['min']:.2f}] / "
                          f"{v['supported']['mean']:.2f}" for k, v in r["d_remelt_share"].items()
                          if v["all"] and v["supported"])
              + f" (target >= 0.9): {r['d_verdict']}")
        if r["stopped"]:
            print(f"  stopped: {r['stopped']}")
    print(f"written {out}")


if __name__ == "__main__":
    main()
