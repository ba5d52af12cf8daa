"""The fidelities of the plant and the factory that builds one.

A fidelity is a driver class with the :class:`.thermal_plant.ThermalPlant`
interface (``reset``, ``print_layer``, ``next_mask``, ``field``, ``get_state``,
``set_state``), chosen by ``PlantConfig.fidelity`` (:data:`lpbf_env.config.FIDELITIES`):

* ``"thermal"``: :class:`.thermal_plant.ThermalPlant`, fixed particles on a
  lattice, enthalpy conduction, laser and losses (docs/plant.md);
* ``"thermofluid"``: :class:`.thermofluid_plant.ThermoFluidPlant`, the paper's
  plant, the same plus the flow of the melt on powder grains (docs/thermofluid.md);
* ``"surrogate"``: :class:`lpbf_env.surrogate.SurrogatePlant`, no particles: the
  LPV model within a layer, a fitted theta transition and the measured noise of the
  plant it stands for (docs/rl.md).
"""

from __future__ import annotations

from .. import budget
from ..config import FIDELITIES, PlantConfig
from ..geometry import Geometry
from ..surrogate import SurrogatePlant
from .thermal_plant import ThermalPlant
from .thermofluid_plant import ThermoFluidPlant

DRIVERS: dict[str, type[ThermalPlant]] = {
    "thermal": ThermalPlant,
    "thermofluid": ThermoFluidPlant,
    "surrogate": SurrogatePlant,
}
"""Driver class of each fidelity name."""

if tuple(DRIVERS) != FIDELITIES:  # the configuration validates the name against FIDELITIES
    raise ImportError(f"fidelity drivers {tuple(DRIVERS)} differ from config.FIDELITIES "
                      f"{FIDELITIES}")


def make_plant(cfg: PlantConfig, geometry: Geometry | None = None,
               limits: budget.WorkLimits | dict | None = None,
               threads: int | str = "auto") -> ThermalPlant:
    """The plant of ``cfg.fidelity`` (:data:`DRIVERS`) on ``geometry`` (default: the
    configuration's), within the caps ``limits`` (default
    :data:`lpbf_env.budget.DEFAULT_LIMITS`; a configuration past one raises
    :class:`lpbf_env.budget.WorkLimitError`, a ``ValueError``), its kernels on
    ``threads`` Numba threads (:mod:`lpbf_env.threads`: ``"auto"``, the cores other
    processes leave free, or a count)."""
    if not isinstance(cfg, PlantConfig):
        raise TypeError(f"cfg must be a PlantConfig, got {type(cfg).__name__}")
    return DRIVERS[cfg.fidelity](cfg, geometry, limits, threads)


__all__ = ["DRIVERS", "make_plant"]
