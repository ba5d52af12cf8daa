"""Run an agent through an env, one episode, and keep what every layer produced."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from .io import atomic_write


@dataclass
class EpisodeRecord:
    """Per-layer results of one print (SI units); arrays are stacked over layers."""

    label: str
    scan_time: float
    cooling_time: float
    observations: list[float] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    error: str | None = None
    """Why the print stopped early (:func:`run_episode` with ``stop_on``), else None."""

    def stack(self, key: str) -> np.ndarray:
        return np.array([info[key] for info in self.infos])

    def _has(self, key: str) -> bool:
        return bool(self.infos) and all(key in i for i in self.infos)

    @property
    def layer_time(self) -> float:
        """Scan plus cooling time of one layer, s."""
        return self.scan_time + self.cooling_time

    @property
    def n_layers(self) -> int:
        return len(self.infos)

    @property
    def masks(self) -> np.ndarray:
        return np.array([info["power"] > 0 for info in self.infos])

    def layer_mean(self, key: str) -> np.ndarray:
        """Mean of an (N,) info entry over the laser-on segments of each layer."""
        vals = self.stack(key)
        power = self.stack("power")
        out = np.full(len(vals), np.nan)
        for i, (v, p) in enumerate(zip(vals, power, strict=True)):
            on = p > 0
            if on.any():
                out[i] = v[on].mean()
        return out

    def summary(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "mean_depth_m": self.layer_mean("depth").tolist(),
            "mean_length_m": self.layer_mean("length").tolist(),
            "mean_power_W": self.layer_mean("power").tolist(),
            "theta_K": self.stack("theta").tolist(),
            "surface_end_of_scan_K": (self.stack("surface_temperature_end_of_scan").tolist()
                                      if self._has("surface_temperature_end_of_scan")
                                      else None),
            "return": float(np.sum(self.rewards)),
            "wall_s": float(sum(i["timings"]["total"] for i in self.infos)),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Atomic ``.npz`` (no pickle) with a JSON metadata entry."""
        arrays = {k: self.stack(k) for k in ("depth", "length", "peak_temperature", "power",
                                              "theta", "surface_temperature_end_of_scan")
                  if self._has(k)}  # a surrogate print has no peak temperature
        arrays["rewards"] = np.array(self.rewards)
        for i, info in enumerate(self.infos):
            if "trace" in info:
                arrays[f"trace_{i}"] = info["trace"]
        meta = {"label": self.label, "scan_time": self.scan_time,
                "cooling_time": self.cooling_time,
                "timings": [dict(i["timings"]) for i in self.infos],
                "energy_balance": [i.get("energy_balance") for i in self.infos]}
        arrays["metadata"] = np.array(json.dumps(meta))
        with atomic_write(path) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)


def run_episode(env, agent, seed: int | None = 0, label: str | None = None,
                progress: bool = True,
                stop_on: tuple[type[BaseException], ...] = ()) -> EpisodeRecord:
    """Print a whole part with ``agent.act(observation, info)`` choosing each layer.

    The agent's ``reset()`` (if it has one) is called first: a controller reused
    across prints starts each one afresh (its estimate, warm start and history).

    An exception of a type in ``stop_on`` raised by a layer ends the print there: the
    finished layers are kept and the message goes to ``EpisodeRecord.error`` (e.g.
    ``stop_on=(StabilityError,)``, a plant that diverged); any other exception
    propagates.
    """
    obs, info = env.reset(seed=seed)
    if callable(getattr(agent, "reset", None)):
        agent.reset()
    p = env.unwrapped.cfg.process
    rec = EpisodeRecord(label or repr(agent), p.scan_time, p.cooling_time)
    n = env.unwrapped.cfg.process.n_layers
    bar = tqdm(total=n, desc=rec.label, unit="layer", disable=not progress, leave=False)
    terminated = truncated = False
    while not (terminated or truncated):
        action = agent.act(obs, info)
        try:
            step = env.step(action)
        except stop_on as exc:
            rec.error = str(exc)  # the plant's message names the layer
            break
        rec.observations.append(float(obs[0]))
        obs, reward, terminated, truncated, info = step
        rec.infos.append(info)
        rec.rewards.append(float(reward))
        bar.update(1)
        bar.set_postfix(depth_um=f"{info['depth'][info['power'] > 0].mean() * 1e6:.1f}"
                        if (info["power"] > 0).any() else "-")
    bar.close()
    return rec
