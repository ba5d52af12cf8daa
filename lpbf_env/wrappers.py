"""Gymnasium wrappers of the layer env that model the machine around the plant.

:class:`ThetaNoise`
    sensor noise on the observed mean surface temperature: the observation is
    theta + e, e ~ N(0, sd^2) K, drawn afresh for every observation from a generator
    seeded by ``reset(seed=...)``; the plant and its seed are untouched. ``info["theta"]``
    (the theta that preceded the step) is the noisy value the agent saw, as a machine
    would log it; the true one is ``info["theta_true"]``. A pyrometer or thermal camera
    reads a surface's temperature to a few percent (emissivity uncertainty dominates),
    i.e. tens of kelvin at the plant's 300-1300 K.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

MAX_THETA_NOISE = 1000.0
"""K: the largest standard deviation :class:`ThetaNoise` accepts."""


class ThetaNoise(gym.ObservationWrapper):
    """Gaussian noise of standard deviation ``sd`` (K) on the observation ``[theta]``.

    The noise generator is seeded from ``reset``'s seed (a separate stream from the
    env's, so the same seed prints the same part with or without noise); a reset
    without a seed continues the stream. The noisy value is clipped to the observation
    space.

    :param env: an env whose observation is ``[theta]`` (K).
    :param sd: the noise's standard deviation, K, in [0, :data:`MAX_THETA_NOISE`].
    """

    _STREAM = 0x7E7A  # the noise's stream within the seed's SeedSequence

    def __init__(self, env: gym.Env, sd: float):
        super().__init__(env)
        if isinstance(sd, bool) or not isinstance(sd, (int, float, np.floating, np.integer)):
            raise TypeError(f"theta_noise={sd!r} must be a number (K)")
        sd = float(sd)
        if not (math.isfinite(sd) and 0.0 <= sd <= MAX_THETA_NOISE):
            raise ValueError(f"theta_noise={sd} K must lie in [0, {MAX_THETA_NOISE:g}]")
        self.sd = sd
        self._rng = np.random.default_rng(self._STREAM)
        self._seen = float("nan")

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), self._STREAM]))
        obs, info = self.env.reset(seed=seed, options=options)
        obs = self.observation(obs)
        info = {**info, "theta_true": info.get("theta"), "theta": float(obs[0])}
        self._seen = float(obs[0])
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        # the layer's theta as the agent saw it before the step, the truth beside it
        info = {**info, "theta_true": info.get("theta"), "theta": self._seen}
        obs = self.observation(obs)
        self._seen = float(obs[0])
        return obs, reward, terminated, truncated, info

    def observation(self, observation: np.ndarray) -> np.ndarray:
        space = self.observation_space
        noisy = np.asarray(observation, dtype=np.float64) + self.sd * self._rng.standard_normal(
            np.shape(observation))
        return np.clip(noisy, space.low, space.high).astype(space.dtype)


__all__ = ["ThetaNoise", "MAX_THETA_NOISE"]
