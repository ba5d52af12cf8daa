"""One evaluator for every agent: the same env, seed and metrics for MPC, RL and open loop."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

import lpbf_env  # noqa: F401  (registers the envs)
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
