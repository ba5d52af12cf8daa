"""The interface every controller in :mod:`agents` answers.

A controller is called once per layer, before the layer is printed, with the
observation and the ``info`` dict that the environment returned last (from
``reset`` for the first layer, from ``step`` afterwards), and answers the power
profile of that layer.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Agent(Protocol):
    """Anything with ``act(observation, info) -> power profile``.

    Structural type: a class needs no base class to be an ``Agent``; it only has
    to provide :meth:`act` with this signature.
    """

    def act(self, observation: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        """Power profile of the layer to be printed next.

        :param observation: the environment's observation, ``[theta]`` with theta
            the mean top-surface temperature (K) at the start of that layer.
        :param info: the environment's info dict; ``info["next_mask"]`` (bool, (N,))
            is the laser-on set of that layer.
        :return: laser power per control segment, W, float64 array of shape (N,).
        """
        ...


class BaseAgent(ABC):
    """Optional base class: an abstract :meth:`act` and a no-op :meth:`reset`."""

    @abstractmethod
    def act(self, observation: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        """Power profile (W, shape (N,)) of the layer to be printed next; see :class:`Agent`."""

    def reset(self) -> None:
        """Forget per-episode state (warm starts and the like) before a new print.

        Stateless controllers keep this default, which does nothing.
        """
        return None
