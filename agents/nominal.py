"""The nominal agent: the LPV model's steady-state power for the target depth at the
layer's theta, constant over the layer's lit segments.

It is the LPV-MPC without its shaping along the layer: the same model of the env's
plant, the same bias estimate (:mod:`agents.estimation`), the same bounds, and one
power per layer instead of a 40-sample plan. Where the MPC beats it, the shaping
pays; where it does not, the layer-to-layer feedback through theta and the bias is
all the MPC adds (docs/control.md says which on each geometry).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from agents.model_agent import ModelAgent


class NominalAgent(ModelAgent):
    """Constant power per layer from the model's steady state (module docstring).

    Arguments as :class:`agents.model_agent.ModelAgent`; build it for an env with
    :meth:`from_env`. After each :meth:`act`, ``last`` holds ``theta`` (K), ``power``
    (W, the constant), ``disturbance`` (the bias used, m) and ``clamped`` (theta
    outside the model's knots).
    """

    def act(self, observation: np.ndarray, info: Mapping[str, Any] | None) -> np.ndarray:
        """Power per segment, W, float64 (N,): :meth:`nominal_power` at theta on the lit
        segments of ``info["next_mask"]`` (all if absent), 0 elsewhere. Refuses the same
        bad input as the MPC (``ValueError``)."""
        theta, mask = self._begin(observation, info)
        p = self.nominal_power(theta)
        u = np.where(mask, p, 0.0)
        self._finish({"theta": theta, "power": u, "disturbance": self.disturbance,
                      "clamped": self._clamped(theta),
                      "n_on": int(mask.sum())}, theta, mask)
        return u.copy()

    def __repr__(self) -> str:
        return f"NominalAgent(estimator={self.estimator!r})"


__all__ = ["NominalAgent"]
