"""Open-loop agent: the same constant power on every laser-on segment of every layer."""

from __future__ import annotations

from typing import Any

import numpy as np


class OpenLoopAgent:
    """Constant laser power (W), the paper's heat build-up reference (125 W).

    ``act`` returns ``power`` on the segments of ``info["next_mask"]`` and 0 on
    the others (all segments when the info carries no mask).
    """

    def __init__(self, power: float = 125.0, n_controls: int = 40):
        if not np.isfinite(power) or power < 0:
            raise ValueError(f"power={power} W must be finite and non-negative")
        self.power = float(power)
        self.n_controls = int(n_controls)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        mask = np.asarray(info.get("next_mask", np.ones(self.n_controls, dtype=bool)), dtype=bool)
        return np.where(mask, self.power, 0.0)

    def __repr__(self) -> str:
        return f"OpenLoopAgent(power={self.power})"
