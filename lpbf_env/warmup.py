"""Compile the plant's kernels in one process before worker processes start.

Numba's on-disk cache keeps one index file per module, which a process reads,
extends and writes back without a lock. Processes that compile different
signatures of one module at the same moment can leave an index whose entries
point at another signature's machine code: on this project's cache, three
studies started together on an empty cache left ``cells.rebuild_if_needed``
pointing at the wrong code, and the next process to load it segfaulted.

Pools and vector envs therefore call :func:`warm_kernels` in the parent first. It
prints one small layer (1 mm track, dx = 10 um) for each combination of fidelity
and powder model the workers will run, so that every kernel they need is compiled
and written by this one process and the workers only read the cache. The kernels'
types do not depend on the track, the resolution, the geometry or the thread count,
so the small print compiles everything a full one needs (``tests/test_warmup.py``
checks that a different print then compiles nothing). On a warm cache it takes
about 2 s; on an empty one about 20 s for the thermal fidelity and 70 s for the
thermo-fluid one (which also compiles the thermal kernels), time the workers would
otherwise each have spent compiling.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from .config import PlantConfig, make_config

# the smallest print the config accepts that reaches every kernel: one layer of a
# 1 mm track at dx = 10 um on a thin substrate (grains of 4 dx)
_SMALL = dict(dx=10e-6, n_layers=1, track_length=1e-3, substrate_height=0.07e-3)


def kernel_variants(configs: Iterable[PlantConfig | Mapping[str, Any]]) -> list[tuple[str, str]]:
    """The distinct (fidelity, powder model) pairs of ``configs`` (plant configs or
    ``gym.make`` keyword overrides), in first-seen order: the pairs whose kernels differ."""
    seen: dict[tuple[str, str], None] = {}
    for c in configs:
        cfg = c if isinstance(c, PlantConfig) else make_config(**dict(c))
        seen.setdefault((cfg.fidelity, cfg.powder.model), None)
    return list(seen)


def warm_kernels(
    configs: Iterable[PlantConfig | Mapping[str, Any]] = ({},),
) -> list[tuple[str, str]]:
    """Compile (or load from the cache) every kernel the plants of ``configs`` use, in
    this process, by printing one small layer at 125 W for each of their
    :func:`kernel_variants`.

    :param configs: plant configs or ``gym.make`` keyword overrides
        (``{"fidelity": "thermofluid", "powder": "rainfall", "dx": 7e-6}``); only the
        fidelity and the powder model are read. Default: the default plant.
    :return: the (fidelity, powder model) pairs printed.
    """
    from .sph.fidelity import DRIVERS, make_plant

    variants = kernel_variants(configs)
    for fidelity, powder in variants:
        if not DRIVERS[fidelity].has_particles:
            # the surrogate runs the compiled LPV pieces: one default print compiles them
            plant = make_plant(make_config(fidelity=fidelity, n_layers=1))
        else:
            plant = make_plant(make_config(fidelity=fidelity, powder=powder, **_SMALL))
        plant.reset(0)
        plant.print_layer(np.full(40, 125.0))
    return variants
