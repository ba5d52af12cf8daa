"""One evaluator for every agent: the same env, seed and metrics for MPC, RL and open loop."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import lpbf_env  # noqa: F401  (registers the envs)
from agents.mpc import LPVMPCAgent
from agents.open_loop import OpenLoopAgent
from lpbf_env.plots import plot_layer_averages, plot_time_series
from lpbf_env.rollout import EpisodeRecord, run_episode

ENV_IDS = {"brick": "LPBF-Brick-v0", "overhang": "LPBF-Overhang-v0"}


def make_env(geometry: str = "brick", **overrides: Any) -> gym.Env:
    """``gym.make`` of the env of ``geometry`` with ``max_episode_steps = n_layers``."""
    n_layers = int(overrides.get("n_layers", 10))
    return gym.make(ENV_IDS[geometry], max_episode_steps=n_layers, **overrides)


def compare(agents: Mapping[str, Any], geometry: str = "brick", seed: int = 0,
            progress: bool = True, **overrides: Any) -> dict[str, EpisodeRecord]:
    """Print the same part (same env settings and seed) once per agent."""
    out = {}
    for label, agent in agents.items():
        env = make_env(geometry, **overrides)
        if hasattr(agent, "reset"):
            agent.reset()
        out[label] = run_episode(env, agent, seed=seed, label=label, progress=progress)
        env.close()
    return out


def tracking_metrics(rec: EpisodeRecord, target_depth: float, power_bounds=(100.0, 150.0),
                     skip_layers: int = 1) -> dict[str, Any]:
    """Depth tracking of one print (SI units unless a key says otherwise).

    ``skip_layers``: leading layers left out of the error statistics (the first
    layer starts from the cold substrate and is a transient for every controller).
    """
    depth = rec.layer_mean("depth")
    err = depth - target_depth
    power = rec.stack("power")
    on = power > 0
    mean_power = rec.layer_mean("power")
    tail = err[skip_layers:]
    return {
        "layer_mean_depth_um": (depth * 1e6).round(3).tolist(),
        "layer_error_um": (err * 1e6).round(3).tolist(),
        "max_abs_error_after_skip_um": float(np.max(np.abs(tail)) * 1e6) if tail.size else 0.0,
        "mean_abs_error_after_skip_um": float(np.mean(np.abs(tail)) * 1e6) if tail.size else 0.0,
        "layer_mean_power_W": mean_power.round(3).tolist(),
        "power_within_bounds": bool(np.all((power[on] >= power_bounds[0] - 1e-9)
                                           & (power[on] <= power_bounds[1] + 1e-9))),
        "mean_power_decreasing": bool(np.all(np.diff(mean_power[skip_layers:]) <= 1e-9)),
        "theta_K": rec.stack("theta").round(1).tolist(),
        "surface_end_of_scan_K": rec.stack("surface_temperature_end_of_scan").round(1).tolist(),
        "return": float(np.sum(rec.rewards)),
    }


def solve_time_stats(history: list[Mapping[str, Any]]) -> dict[str, float]:
    """Median, p95 and max of the controller's solve times, s."""
    t = np.array([h["solve_time_s"] for h in history if h.get("solve_time_s") is not None])
    if t.size == 0:
        return {}
    return {"median_s": float(np.median(t)), "p95_s": float(np.percentile(t, 95)),
            "max_s": float(t.max()), "n": int(t.size)}


def closed_loop_study(geometry: str, dx: float, fidelity: str, solver: str, model: str | None,
                      seed: int, n_layers: int, target_depth: float, out: Path,
                      progress: bool = True) -> dict:
    """LPV-MPC against open loop 125 W on the same part and seed; figures, traces and
    ``summary.json`` go to ``out``. Returns the summary (tracking metrics, solve times,
    fallbacks, clamped layers)."""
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


def print_study_table(summary: dict) -> None:
    """Per-layer table and the headline figures of :func:`closed_loop_study`."""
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
