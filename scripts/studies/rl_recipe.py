"""The RL baseline's recipe, measured: SAC and PPO, plain and residual, 5 training seeds.

    python scripts/studies/rl_recipe.py --out runs/rl_recipe            # everything
    python scripts/studies/rl_recipe.py --out runs/rl_recipe --stage train
    python scripts/studies/rl_recipe.py --out runs/rl_recipe --stage finetune

Stages (each resumable: finished runs are kept and skipped):

0. ``tune``: a grid over the learning rate (:data:`GRID`) for each algorithm and arm,
   one training seed (100), scored on the surrogate on evaluation seeds 10-19 (not
   the final ones); the best cell of each (algorithm, arm) is used after, and the best
   of them all is fine-tuned;
1. ``train``: every (algorithm, arm, training seed) on the surrogate plant
   (``agents/rl/hyperparams/{sac,ppo}.yml``: domain randomisation, control features,
   layer-mean reward; arm ``residual`` on the nominal agent, arm ``plain`` two knot
   powers over the bounds), through the sweep runner;
2. ``score``: each final policy on the surrogate, brick and overhang, evaluation
   seeds 0-9 (the nominal agent, the MPC and open loop on the same seeds), the
   protocol's layer-mean RMS over layers 3-10 per print, mean over seeds per run, and
   the interquartile mean over the training seeds with its bootstrap interval;
3. ``finetune``: the best (algorithm, arm) of the tuning, each seed fine-tuned on the
   thermal plant at dx = 14 um (randomised the same way), scored there on seeds 0-4;
   the run of the median seed is the one to ship (``--ship`` copies it to
   ``agents/data/rl``).

Writes ``<out>/rl_recipe.json`` and ``docs/figures/rl_recipe.json`` and
``rl_learning_curves.png`` (surrogate evaluation RMS against environment steps, each
run). Judging at dx = 7 um and on the thermo-fluid plant goes through the evaluator
(docs/rl.md gives the commands).
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path
from typing import Any

import numpy as np

ALGOS = ("sac", "ppo")
ARMS = ("residual", "plain")
EVAL_SEEDS = tuple(range(10))
GEOMETRIES = ("brick", "overhang")
TUNE_SEEDS = tuple(range(10, 20))
GRID = {"learning_rate": [3e-4, 1e-3, 3e-3]}
"""The tuning grid (each algorithm and arm, one training seed)."""
DX14_BASELINES = ("nominal:agents/data/lpv_thermal_dx7.npz", "open-loop")
"""No LPV model is shipped for dx = 14 um: the nominal agent there runs the dx = 7 um one
(the residual policies' base does the same, :func:`agents.rl.wrappers.nominal_base`)."""
FINETUNE = {"sac": {"learning_starts": 50}, "ppo": {"n_steps": 100, "batch_size": 50}}
"""What a fine-tune of a few hundred steps changes: SAC starts learning after 50 steps
(the replay buffer is not carried over), PPO updates every 100."""


def recipe(algo: str, arm: str, env_kwargs: dict | None = None) -> dict[str, Any]:
    """The rl-zoo3 entry of ``algo`` with the arm's action wrapper (and plant)."""
    from agents.rl.training import HYPERPARAMS_DIR, load_hyperparams

    hp = copy.deepcopy(load_hyperparams(HYPERPARAMS_DIR / f"{algo}.yml", "LPBF-Brick-v0"))
    if arm == "plain":
        wr = []
        for item in hp["env_wrapper"]:
            name = item if isinstance(item, str) else next(iter(item))
            if name.endswith("ResidualAction"):
                item = {"agents.rl.wrappers.KnotPowerAction": {"n_knots": 2}}
            wr.append(item)
        hp["env_wrapper"] = wr
    if env_kwargs is not None:
        hp["env_kwargs"] = dict(env_kwargs)
    return hp


def score_policy(agent_factory, env_kwargs: dict, seeds=EVAL_SEEDS,
                 geometries=GEOMETRIES) -> dict[str, list[float]]:
    """Layer-mean RMS (m, layers 3-10) of each print, per geometry, seeds in order."""
    import gymnasium as gym

    from agents.protocol import print_scores
    from lpbf_env.rollout import run_episode

    out = {}
    for g in geometries:
        vals = []
        for s in seeds:
            env = gym.make("LPBF-Brick-v0", geometry=g, **env_kwargs)
            agent = agent_factory(env)
            rec = run_episode(env, agent, seed=int(s), progress=False)
            p = env.unwrapped.cfg.process
            vals.append(print_scores(rec.stack("depth"), rec.stack("power"),
                                     p.target_depth)["layer_rms"])
            env.close()
        out[g] = vals
    return out


def _train_task(task: dict) -> dict:
    """One training (or fine-tuning) run; returns its scores (sweep task)."""
    import torch

    from agents.rl import RLAgent
    from agents.rl.policy_files import load_normalization
    from agents.rl.training import train

    torch.set_num_threads(1)
    out = Path(task["dir"])
    hp = {**recipe(task["algo"], task["arm"], task.get("env_kwargs")),
          **task.get("overrides", {})}
    if not (out / "final" / "policy.json").is_file():
        train(task["algo"], hp, out, seed=task["seed"], n_timesteps=task["timesteps"],
              eval_seeds=tuple(task["eval_seeds"]), eval_freq=task["eval_freq"],
              checkpoint_freq=task["eval_freq"], progress=False,
              init_from=task.get("init_from"), resume=True)
    final = out / "final"
    meta = load_normalization(final / "normalization.npz")["metadata"]
    scores = score_policy(lambda env: RLAgent.from_env(env, final), task["score_env"],
                          task["score_seeds"])
    z = np.load(out / "evaluations.npz")
    return {"scores": scores, "curve_steps": z["timesteps"].tolist(),
            "curve_rms_m": np.mean(z["rms_depth_error_m"], axis=1).tolist(),
            "train_wall_s": float(meta.get("train_wall_s", float("nan")))}


def baselines(env_kwargs: dict, seeds=EVAL_SEEDS,
              specs: tuple[str, ...] = ("nominal", "mpc", "open-loop")
              ) -> dict[str, dict[str, list[float]]]:
    """The agents ``specs`` (:func:`agents.evaluate.make_agent`) on the same plant and
    seeds."""
    from agents.evaluate import make_agent

    return {name: score_policy(lambda env, n=name: make_agent(n, env), env_kwargs, seeds)
            for name in specs}


def aggregate(per_run: list[dict[str, list[float]]]) -> dict[str, Any]:
    """Per geometry: each run's mean over seeds and the IQM over runs with its interval."""
    from agents.protocol import bootstrap_iqm

    out = {}
    for g in per_run[0]:
        run_means = [float(np.nanmean(r[g])) for r in per_run]
        out[g] = {"run_means_m": run_means, **bootstrap_iqm(run_means)}
    return out


def main() -> None:
    from agents.sweep import run_sweep
    from lpbf_env.io import dumps

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/rl_recipe")
    ap.add_argument("--stage", default="all", choices=["all", "tune", "train", "finetune"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--timesteps", type=int, default=None,
                    help="environment steps per run (default: the YAML entry's n_timesteps)")
    ap.add_argument("--finetune-timesteps", type=int, default=300)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--algos", nargs="+", default=list(ALGOS))
    ap.add_argument("--arms", nargs="+", default=list(ARMS))
    ap.add_argument("--ship", action="store_true",
                    help="copy the median fine-tuned run's policy to agents/data/rl")
    ap.add_argument("--figures", default="docs/figures")
    args = ap.parse_args()
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    report_path = root / "rl_recipe.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    sur = {"fidelity": "surrogate"}
    sweep = {"workers": args.processes, "resume": True, "unit": "run"}

    if args.stage in ("all", "tune"):
        # one training seed (100) per cell, scored on evaluation seeds 10-19: the
        # final evaluation seeds 0-9 play no part in any choice
        tasks = [{"algo": a, "arm": arm, "seed": 100, "timesteps": args.timesteps,
                  "dir": str(root / "tune" / f"{a}_{arm}_lr{lr:g}"), "eval_seeds": [500],
                  "eval_freq": 2000, "score_env": sur, "score_seeds": list(TUNE_SEEDS),
                  "overrides": {"learning_rate": lr}}
                 for a in args.algos for arm in args.arms for lr in GRID["learning_rate"]]
        res = run_sweep(_train_task, tasks, root / "sweep_tune", desc="tuning", **sweep)
        cells = [{"algo": t["algo"], "arm": t["arm"], **t["overrides"],
                  "score_m": float(np.mean([np.mean(r["scores"][g]) for g in GEOMETRIES]))}
                 for t, r in zip(tasks, res, strict=True)]
        chosen = {}
        for a in args.algos:
            for arm in args.arms:
                best = min((c for c in cells if c["algo"] == a and c["arm"] == arm),
                           key=lambda c: c["score_m"])
                chosen[f"{a}-{arm}"] = {"learning_rate": best["learning_rate"],
                                        "score_m": best["score_m"]}
        report["tuning"] = {"grid": GRID, "training_seed": 100, "score_seeds": list(TUNE_SEEDS),
                            "score": "mean over brick and overhang of the mean over seeds "
                                     "of the layer-mean RMS, layers 3-10, surrogate",
                            "cells": cells, "chosen": chosen}
        report_path.write_text(dumps(report) + "\n")
    tuned = {k: {"learning_rate": v["learning_rate"]}
             for k, v in report.get("tuning", {}).get("chosen", {}).items()}

    if args.stage in ("all", "train"):
        tasks = [{"algo": a, "arm": arm, "seed": s, "timesteps": args.timesteps,
                  "overrides": tuned.get(f"{a}-{arm}", {}),
                  "dir": str(root / "surrogate" / f"{a}_{arm}_s{s}"), "eval_seeds": [500, 501],
                  "eval_freq": 1000, "score_env": sur, "score_seeds": list(EVAL_SEEDS)}
                 for a in args.algos for arm in args.arms for s in args.seeds]
        res = run_sweep(_train_task, tasks, root / "sweep_train", desc="training", **sweep)
        runs = {}
        for t, r in zip(tasks, res, strict=True):
            runs.setdefault(f"{t['algo']}-{t['arm']}", []).append({**r, "seed": t["seed"]})
        report["surrogate"] = {
            "plant": sur, "eval_seeds": list(EVAL_SEEDS), "timesteps": args.timesteps,
            "arms": {k: {"aggregate": aggregate([r["scores"] for r in v]), "runs": v}
                     for k, v in runs.items()},
            "baselines": {k: {g: {"per_seed_m": v[g], "mean_m": float(np.mean(v[g]))}
                              for g in v} for k, v in baselines(sur).items()}}
        report_path.write_text(dumps(report) + "\n")
        _curves(report["surrogate"], Path(args.figures) / "rl_learning_curves.png")

    if args.stage in ("all", "finetune"):
        # chosen on the tuning seeds, never on the evaluation seeds it is reported on
        chosen = report["tuning"]["chosen"]
        best = min(chosen, key=lambda k: chosen[k]["score_m"])
        algo, arm = best.split("-")
        dx14 = {"dx": 14e-6}
        tasks = [{"algo": algo, "arm": arm, "seed": s, "timesteps": args.finetune_timesteps,
                  "overrides": {**tuned.get(best, {}), **FINETUNE[algo]},
                  "dir": str(root / "finetune_dx14" / f"{algo}_{arm}_s{s}"),
                  "init_from": str(root / "surrogate" / f"{algo}_{arm}_s{s}"),
                  "env_kwargs": dx14, "eval_seeds": [500], "eval_freq": 100,
                  "score_env": dx14, "score_seeds": [0, 1, 2, 3, 4]}
                 for s in args.seeds]
        res = run_sweep(_train_task, tasks, root / "sweep_finetune", desc="fine-tuning",
                        **sweep)
        runs = [{**r, "seed": t["seed"], "dir": t["dir"]}
                for t, r in zip(tasks, res, strict=True)]
        agg = aggregate([r["scores"] for r in runs])
        means = [np.mean([np.mean(r["scores"][g]) for g in GEOMETRIES]) for r in runs]
        median = runs[int(np.argsort(means)[len(means) // 2])]
        report["finetune_dx14"] = {
            "arm": best, "plant": dx14, "timesteps": args.finetune_timesteps,
            "score_seeds": [0, 1, 2, 3, 4], "aggregate": agg, "runs": runs,
            "median_run": median["dir"],
            "baselines": {k: {g: {"per_seed_m": v[g], "mean_m": float(np.mean(v[g]))}
                              for g in v}
                          for k, v in baselines(dx14, [0, 1, 2, 3, 4], DX14_BASELINES).items()}}
        report_path.write_text(dumps(report) + "\n")
        if args.ship:
            from agents.rl.training import ship_policy

            ship_policy(Path(median["dir"]) / "final")
    fig = Path(args.figures)
    fig.mkdir(parents=True, exist_ok=True)
    (fig / "rl_recipe.json").write_text(dumps(_slim(report)) + "\n")
    _print(report)


def _slim(report: dict) -> dict:
    """The report without the learning curves (they are in the figure)."""
    out = copy.deepcopy(report)
    for part in ("surrogate",):
        for arm in out.get(part, {}).get("arms", {}).values():
            for r in arm["runs"]:
                r.pop("curve_steps", None)
                r.pop("curve_rms_m", None)
    for r in out.get("finetune_dx14", {}).get("runs", []):
        r.pop("curve_steps", None)
        r.pop("curve_rms_m", None)
    return out


def _print(report: dict) -> None:
    for part in ("surrogate", "finetune_dx14"):
        if part not in report:
            continue
        print(f"== {part}: layer-mean RMS over layers 3-10 (um), IQM over training seeds "
              "[95 % CI]")
        arms = report[part]["arms"] if part == "surrogate" else {
            report[part]["arm"]: report[part]}
        for name, a in arms.items():
            row = "  ".join(f"{g} {a['aggregate'][g]['iqm'] * 1e6:.2f} "
                            f"[{a['aggregate'][g]['lo'] * 1e6:.2f}, "
                            f"{a['aggregate'][g]['hi'] * 1e6:.2f}]" for g in GEOMETRIES)
            print(f"  {name:14s} {row}")
        for name, b in report[part]["baselines"].items():
            print(f"  {name:14s} " + "  ".join(f"{g} {b[g]['mean_m'] * 1e6:.2f}"
                                                for g in GEOMETRIES))


def _curves(part: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (name, arm) in enumerate(part["arms"].items()):
        for j, r in enumerate(arm["runs"]):
            ax.plot(r["curve_steps"], np.array(r["curve_rms_m"]) * 1e6, color=f"C{i}",
                    alpha=0.6, label=name if j == 0 else None)
    for k, (name, b) in enumerate(part["baselines"].items()):
        ax.axhline(b["brick"]["mean_m"] * 1e6, color=f"C{k + 5}", ls=":",
                   label=f"{name} (brick, eval seeds 0-9)")
    ax.set_xlabel("environment steps (layers)")
    ax.set_ylabel("layer-mean depth RMS, layers 3-10 (um)")
    ax.set_title("Training on the surrogate: evaluation prints (brick, seeds 500-501)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
