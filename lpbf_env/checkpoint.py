"""Checkpoint files of a print: the whole plant state between two layers, no pickle.

A checkpoint is one ``.npz``: every array of the plant (all arrays of its particle
set, whatever the fidelity adds, and the plant's own arrays) as entries, and one
JSON entry holding the format, the configuration the env was made with (flat, one
value per field name), the plant's scalar state (layer, time, theta, the state of
each numpy ``Generator`` as ``bit_generator.state``, ...), the env's own state and
the provenance. Restoring it into an env made with the same configuration and
continuing gives the same trajectory, bit for bit, as the uninterrupted run.

What a checkpoint may hold is fixed by :data:`STATE_SCHEMA`: for each fidelity the
names of the particle set's and the plant's arrays, each with its dtype, its shape
(a rule such as "one value per particle") and its range of values, and the names of
their scalars with type and range. A file is restored only when it holds exactly
these names, every array of exactly its dtype and shape with every value in range,
and every scalar of its type and in range (:func:`validate_plant_state`); anything
else - an unknown or missing name, a float32 where float64 belongs, a particle kind
that does not exist, a NaN enthalpy, a neighbour index past the particles, a layer
index past the print, a random generator state of another form - is refused with a
``ValueError`` naming the entry, before anything is changed. Nothing in a checkpoint
names an attribute to set: the schema does.

Written with :func:`lpbf_env.io.atomic_write`: a checkpoint that fails half-way
leaves the previous one whole.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .io import atomic_write, code_version, dumps, json_default, read_npz, utc_now

FORMAT = "lpbf-gym checkpoint v3"
_META_KEY = "__metadata__"
META_KEYS = frozenset({"format", "config", "state", "arrays", "code_version", "date", "layer",
                       "fidelity", "n_particles", "plant_version"})
"""The entries of a checkpoint's JSON metadata, no more and no fewer."""

# --------------------------------------------------------------------------- schema
# Arrays: name -> (dtype, shape, values). Shapes: "n" one value per particle, "n+1",
# "nnz" one per neighbour pair (the length of ``indices``), "ncol" one per lattice
# column of the track (round(track_length / dx)), "ncol+1", "m" one per grain of the
# bed, "any" any length, or a fixed length ("8"). Values: a rule of _VALUE_RULES.
PARTICLE_ARRAYS: dict[str, tuple[str, str, str]] = {
    "x": ("float64", "n", "x"),              # m, along the track
    "z": ("float64", "n", "z"),              # m, up from the substrate top
    "ix": ("int32", "n", "column"),          # lattice column of the particle
    "iz": ("int32", "n", "row"),             # lattice row of the particle
    "kind": ("int8", "n", "kind"),           # SOLID, POWDER, FIXED, FUSED of .sph.thermal
    "layer": ("int16", "n", "layer"),        # layer laid in, -1 substrate
    "grain": ("int32", "n", "grain"),        # resolved grain label, -1 none
    "melted": ("int16", "n", "layer"),       # last layer fully molten, -1 never
    "H": ("float64", "n", "finite"),         # J/kg, enthalpy
    "mass": ("float64", "n", "positive"),    # kg/m
    "vol": ("float64", "n", "positive"),     # m^2
    "T": ("float64", "n", "positive"),       # K
    "k": ("float64", "n", "positive"),       # W/(m K)
    "indptr": ("int64", "n+1", "pairs"),     # CSR row pointers of the neighbour lists
    "indices": ("int64", "nnz", "particle"),  # CSR neighbours
    "G": ("float64", "nnz", "finite"),       # pair coefficients
    "col_ptr": ("int64", "ncol+1", "columns"),  # first particle of each column
    "col_x": ("float64", "ncol", "finite"),  # m, column centres
    "top_idx": ("int64", "ncol", "particle"),  # top particle of each column
    "fixed_idx": ("int64", "any", "particle"),  # the base plate's particles
}
MOVING_PARTICLE_ARRAYS: dict[str, tuple[str, str, str]] = {
    "u": ("float64", "n", "finite"),         # m/s
    "w": ("float64", "n", "finite"),         # m/s
    "rho": ("float64", "n", "positive"),     # kg/m^3
    "phase": ("int8", "n", "phase"),         # WALL, FLUID of .sph.fluid
    "zm": ("float64", "n", "finite"),        # m, metal heights
}
PLANT_ARRAYS: dict[str, tuple[str, str, str]] = {
    "_last_columns": ("bool", "ncol", "any"),  # columns theta was measured on
}
THERMOFLUID_PLANT_ARRAYS: dict[str, tuple[str, str, str]] = {
    "_ledger": ("float64", "8", "finite"),   # J/m, energy ledger of the layer
}
BED_ARRAYS: dict[str, tuple[str, str, str]] = {
    "x": ("float64", "m", "finite"),         # m, grain centres
    "z": ("float64", "m", "finite"),         # m
    "radius": ("float64", "m", "positive"),  # m
    "layer": ("int64", "m", "bed layer"),    # the layer of the bed, for every grain
    "theta": ("float64", "m", "finite"),     # rad, orientation of the grain's particles
    "omega": ("float64", "m", "finite"),     # rad/s
}

# Scalars: name -> (type, values). Values: a rule of _SCALAR_RULES.
PARTICLE_SCALARS: dict[str, tuple[type, str]] = {
    "dx": (float, "config dx"), "h": (float, "config h"), "z0": (float, "config z0"),
}
MOVING_PARTICLE_SCALARS: dict[str, tuple[type, str]] = {
    "rho0": (float, "config density"), "n_columns": (int, "config ncol"),
}
PLANT_SCALARS: dict[str, tuple[type, str]] = {
    "layer": (int, "layer"), "time": (float, "time"), "theta": (float, "temperature"),
    "recoat_level": (float, "recoat level"), "dt": (float, "step"),
    "_dt_limit": (float, "limit"), "n_seg_steps": (int, "count"),
    "n_cool_steps": (int, "count"), "trace_stride": (int, "count"),
}
THERMOFLUID_PLANT_SCALARS: dict[str, tuple[type, str]] = {
    "_conduction_limit": (float, "limit"), "_n_grains": (int, "grains"),
}
GENERATORS = ("_rng",)
"""Plant attributes that are numpy ``Generator`` s (stored as their PCG64 state)."""
BED_LISTS = ("beds",)
"""Plant attributes that are lists of settled DEM beds (:class:`.sph.dem.Bed`)."""


@dataclasses.dataclass(frozen=True)
class StateSchema:
    """Everything one fidelity's plant state holds (see the module docstring)."""

    particle_arrays: dict[str, tuple[str, str, str]]
    particle_scalars: dict[str, tuple[type, str]]
    plant_arrays: dict[str, tuple[str, str, str]]
    plant_scalars: dict[str, tuple[type, str]]
    generators: tuple[str, ...] = GENERATORS
    bed_lists: tuple[str, ...] = BED_LISTS

    def plant_names(self) -> set[str]:
        """Every plant attribute the state holds (the particle set aside)."""
        return (set(self.plant_arrays) | set(self.plant_scalars) | set(self.generators)
                | set(self.bed_lists))


STATE_SCHEMA: dict[str, StateSchema] = {
    "thermal": StateSchema(PARTICLE_ARRAYS, PARTICLE_SCALARS, PLANT_ARRAYS, PLANT_SCALARS),
    "thermofluid": StateSchema(
        {**PARTICLE_ARRAYS, **MOVING_PARTICLE_ARRAYS},
        {**PARTICLE_SCALARS, **MOVING_PARTICLE_SCALARS},
        {**PLANT_ARRAYS, **THERMOFLUID_PLANT_ARRAYS},
        {**PLANT_SCALARS, **THERMOFLUID_PLANT_SCALARS}),
}
"""The plant state of each fidelity (``PlantConfig.fidelity``)."""

_INT_MAX = 2 ** 31 - 1
_SHAPE_WORDS = {"n": "one per particle", "n+1": "one per particle and one", "nnz":
                "one per neighbour pair", "ncol": "one per lattice column", "ncol+1":
                "one per lattice column and one", "m": "one per grain of the bed"}


def _between(lo: str, hi: str) -> Callable[[np.ndarray, dict], np.ndarray]:
    return lambda a, c: (a >= c[lo]) & (a <= c[hi])


# name -> (what the values must be, formatted with the limits; test of the good values)
_VALUE_RULES: dict[str, tuple[str, Callable[[np.ndarray, dict], np.ndarray]]] = {
    "any": ("anything", lambda a, c: np.ones(a.shape, dtype=bool)),
    "finite": ("finite", lambda a, c: np.isfinite(a)),
    "positive": ("finite and above 0", lambda a, c: np.isfinite(a) & (a > 0)),
    "x": ("inside the domain, {x_lo:.6g} to {x_hi:.6g} m", _between("x_lo", "x_hi")),
    "z": ("inside the domain, {z_lo:.6g} to {z_hi:.6g} m", _between("z_lo", "z_hi")),
    "column": ("a column index 0 to {ncol_last}", _between("zero", "ncol_last")),
    "row": ("a row index {row_lo} to {row_hi}", _between("row_lo", "row_hi")),
    "kind": ("a particle kind {kinds}", lambda a, c: np.isin(a, c["kinds"])),
    "phase": ("a flow phase {phases}", lambda a, c: np.isin(a, c["phases"])),
    "layer": ("a layer index -1 to {layer_last}", _between("minus_one", "layer_last")),
    "grain": ("a grain label -1 to {grain_last}", _between("minus_one", "grain_last")),
    "particle": ("a particle index 0 to {n_last}", _between("zero", "n_last")),
    "bed layer": ("the bed's own layer {bed}", lambda a, c: a == c["bed"]),
    # pointer arrays: checked as a whole in _check_values
    "pairs": ("row pointers rising from 0 to {nnz}", None),
    "columns": ("column pointers rising strictly from 0 to {n}", None),
}


def _scalar_ok(rule: str, v: Any, c: dict) -> str | None:
    """None when the scalar ``v`` keeps ``rule``, else what it must be."""
    if rule.startswith("config "):
        want = c[rule[7:]]
        return None if v == want else f"{want!r}, as the configuration gives"
    if rule == "positive":
        return None if math.isfinite(v) and v > 0 else "finite and above 0"
    if rule == "temperature":
        ok = math.isfinite(v) and 0 < v <= c["t_cap"]
        return None if ok else f"a temperature above 0 and at most {c['t_cap']} K"
    if rule == "step":  # a whole number of steps per control segment
        ok = math.isfinite(v) and 0 < v <= c["segment_time"]
        return None if ok else f"a time step above 0 and at most {c['segment_time']!r} s"
    if rule == "limit":  # a stability limit: never above the laser's (.sph.stability)
        ok = math.isfinite(v) and 0 < v <= c["laser_limit"]
        return None if ok else f"a time step above 0 and at most {c['laser_limit']!r} s"
    if rule == "count":
        return None if 1 <= v <= 10 ** 18 else "a count 1 to 1e18"
    if rule == "grains":
        return None if 0 <= v <= _INT_MAX else f"a count 0 to {_INT_MAX}"
    if rule == "layer":
        return None if 0 <= v <= c["n_layers"] else f"a layer 0 to {c['n_layers']}"
    if rule == "time":  # one scan plus cooling per layer printed
        want = c["layer"] * c["layer_time"]
        ok = math.isfinite(v) and abs(v - want) <= 1e-9 * max(want, 1e-300)
        return None if ok else f"{want!r} s ({c['layer']} layers of {c['layer_time']!r} s)"
    if rule == "recoat level":  # the recoat plane of the last layer laid, 0 before any
        ok = math.isfinite(v) and 0.0 <= v <= c["recoat_max"]
        return None if ok else f"a height 0 to {c['recoat_max']!r} m"
    raise AssertionError(rule)


def _limits(cfg: Any, n: int, nnz: int, layer: int, n_grains: int | None) -> dict[str, Any]:
    """The bounds the values of a state must keep, from the configuration."""
    from .sph.fluid import FLUID, WALL
    from .sph.powder import recoat_plane
    from .sph.stability import T_CAP, laser_dt_limit
    from .sph.thermal import FIXED, FUSED, POWDER, SOLID

    p, r = cfg.process, cfg.resolution
    dx = r.dx
    ncol = int(round(p.track_length / dx))
    nsub = int(round(p.substrate_height / dx))
    z0 = -nsub * dx
    level = 0.0
    for i in range(layer):
        level = recoat_plane(level, i, p.layer_thickness, cfg.powder)
    # the flow's domain box (the thermo-fluid run stops a particle outside it), padded
    pad = 20.0 * dx
    z_lo = z0 - r.base_rows * dx - pad
    z_hi = max(level, 0.0) + 10.0 * p.layer_thickness + pad
    return {
        "dx": dx, "h": r.h, "z0": z0, "ncol": ncol, "density": cfg.material.density,
        "n": n, "nnz": nnz, "zero": 0, "minus_one": -1, "n_last": n - 1,
        "ncol_last": ncol - 1, "x_lo": -pad, "x_hi": p.track_length + pad,
        "z_lo": z_lo, "z_hi": z_hi, "row_lo": int(math.floor((z_lo - z0) / dx)) - 1,
        "row_hi": int(math.ceil((z_hi - z0) / dx)) + 1,
        "kinds": [SOLID, POWDER, FIXED, FUSED], "phases": [WALL, FLUID],
        "layer": layer, "layer_last": layer - 1, "n_layers": p.n_layers,
        "grain_last": _INT_MAX - 1 if n_grains is None else n_grains - 1,
        "layer_time": p.scan_time + p.cooling_time, "segment_time": p.segment_time,
        "t_cap": T_CAP, "laser_limit": laser_dt_limit(cfg.laser.beam_radius, p.scan_speed),
        "recoat_max": level + p.layer_thickness if layer else 0.0,
        "rainfall": cfg.powder.model == "rainfall",
    }


def _check_keys(where: str, got: Any, expected: set[str] | frozenset[str]) -> None:
    """``ValueError`` unless ``got`` is a mapping with exactly the keys ``expected``."""
    if not isinstance(got, dict):
        raise ValueError(f"{where} is a {type(got).__name__}, not a JSON object")
    unknown = sorted(set(got) - set(expected), key=str)
    if unknown:
        raise ValueError(f"{where} holds unknown entries {unknown[:5]}; a checkpoint holds "
                         f"only {sorted(expected)}")
    missing = sorted(set(expected) - set(got))
    if missing:
        raise ValueError(f"{where} lacks {missing[:5]}")


def _check_array(key: str, a: Any, spec: tuple[str, str, str], dims: dict[str, int],
                 lim: dict[str, Any]) -> None:
    dtype, shape, rule = spec
    if not isinstance(a, np.ndarray):
        raise ValueError(f"entry {key!r} is a {type(a).__name__}, not an array")
    if a.dtype != np.dtype(dtype):
        raise ValueError(f"entry {key!r} has dtype {a.dtype}, the state holds {dtype}")
    want = (dims[shape],) if shape in dims else (int(shape),) if shape.isdigit() else None
    if a.ndim != 1 or (want is not None and a.shape != want):
        raise ValueError(f"entry {key!r} has shape {a.shape}, the state holds "
                         f"{want if want is not None else '(any length,)'} "
                         f"({_SHAPE_WORDS.get(shape, 'fixed')})")
    what, good = _VALUE_RULES[rule]
    if good is None:  # a pointer array: from 0, rising, to the total
        end = lim["nnz"] if rule == "pairs" else lim["n"]
        steps = np.diff(a)
        rising = np.all(steps >= 0) if rule == "pairs" else np.all(steps > 0)
        if a.size == 0 or a[0] != 0 or a[-1] != end or not rising:
            raise ValueError(f"entry {key!r}: must be {what.format(**lim)}")
        return
    bad = np.flatnonzero(~good(a, lim))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"entry {key!r}: every value must be {what.format(**lim)}, "
                         f"{bad.size} are not (the first: {a[i].item()!r} at index {i})")


def _check_derived(arrays: dict[str, np.ndarray], lim: dict[str, Any]) -> None:
    """The particle set's column structure agrees with its particles: sorted by column,
    ``col_ptr`` bounding each column's particles, ``top_idx`` the last of each column,
    ``fixed_idx`` exactly the base plate's particles (each array already in range)."""
    from .sph.thermal import FIXED

    a = {k[len("particles/"):]: v for k, v in arrays.items() if k.startswith("particles/")}
    ncol = lim["ncol"]
    if not np.array_equal(a["ix"], np.repeat(np.arange(ncol), np.diff(a["col_ptr"]))):
        raise ValueError("entries 'particles/ix' and 'particles/col_ptr' disagree: the "
                         "particles must be sorted by column, col_ptr bounding each column")
    if not np.array_equal(a["top_idx"], a["col_ptr"][1:] - 1):
        raise ValueError("entry 'particles/top_idx' must be the last particle of each column "
                         "(col_ptr[1:] - 1)")
    if not np.array_equal(a["fixed_idx"], np.flatnonzero(a["kind"] == FIXED)):
        raise ValueError("entry 'particles/fixed_idx' must list exactly the particles of kind "
                         f"FIXED ({FIXED}), in order")
    # a particle melts only after it was laid, and the base plate never melts
    laid_later = (a["melted"] >= 0) & (a["melted"] < a["layer"])
    if laid_later.any():
        i = int(np.flatnonzero(laid_later)[0])
        raise ValueError(f"entry 'particles/melted' of particle {i} is layer {a['melted'][i]}, "
                         f"before the layer {a['layer'][i]} that laid it")
    if np.any(a["melted"][a["kind"] == FIXED] >= 0):
        raise ValueError("entry 'particles/melted' marks a base-plate (FIXED) particle as "
                         "molten; the base plate is a fixed-temperature boundary")


def _check_scalar(key: str, v: Any, spec: tuple[type, str], lim: dict[str, Any]) -> None:
    kind, rule = spec
    # JSON keeps floats as floats and ints as ints; bool is an int in Python, not here
    if type(v) is not kind:
        raise ValueError(f"entry {key!r} is {v!r} ({type(v).__name__}), the state holds a "
                         f"{kind.__name__}")
    why = _scalar_ok(rule, v, lim)
    if why is not None:
        raise ValueError(f"entry {key!r} is {v!r}, must be {why}")


def check_generator_state(key: str, state: Any) -> dict[str, Any]:
    """``state`` if it is the ``bit_generator.state`` of a numpy ``PCG64`` (the generator
    of ``np.random.default_rng`` and of Gymnasium), else ``ValueError`` naming ``key``."""
    _check_keys(f"generator {key!r}", state, {"bit_generator", "state", "has_uint32",
                                              "uinteger"})
    if state["bit_generator"] != "PCG64":
        raise ValueError(f"generator {key!r}: bit generator {state['bit_generator']!r}, "
                         "a checkpoint holds 'PCG64'")
    _check_keys(f"generator {key!r} state", state["state"], {"state", "inc"})
    words = {"state": (state["state"]["state"], 2 ** 128),
             "inc": (state["state"]["inc"], 2 ** 128),
             "has_uint32": (state["has_uint32"], 2), "uinteger": (state["uinteger"], 2 ** 32)}
    for name, (v, top) in words.items():
        if type(v) is not int or not 0 <= v < top:
            raise ValueError(f"generator {key!r}: {name} is {v!r}, must be an integer "
                             f"0 to {top - 1}")
    if state["state"]["inc"] % 2 == 0:  # PCG64's increment is odd by construction
        raise ValueError(f"generator {key!r}: inc must be odd")
    return state


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """JSON form of a numpy ``Generator``: its ``bit_generator.state``."""
    return rng.bit_generator.state


def generator_from_state(state: dict[str, Any], key: str = "np_random") -> np.random.Generator:
    """A ``Generator`` continuing exactly where the one of :func:`generator_state` was;
    ``ValueError`` naming ``key`` for a state that is not a PCG64's."""
    gen = np.random.PCG64()
    gen.state = check_generator_state(key, state)
    return np.random.Generator(gen)


def validate_plant_state(arrays: dict[str, np.ndarray], scalars: Any, cfg: Any) -> None:
    """Check a plant state of the fidelity ``cfg.fidelity`` against :data:`STATE_SCHEMA`.

    ``arrays``: the entries ``particles/<name>``, ``plant/<name>`` and
    ``beds/plant/<list>/<i>/<name>``; ``scalars``: ``{"particles": {...}, "plant":
    {...}, "generators": {"plant/<name>": state}, "beds": {"plant/<list>": [stats]}}``.
    Raises ``ValueError`` naming the first entry that is unknown, missing, of another
    dtype or shape, or out of range.
    """
    if cfg.fidelity not in STATE_SCHEMA:
        raise ValueError(f"no checkpoint schema for fidelity {cfg.fidelity!r}")
    sch = STATE_SCHEMA[cfg.fidelity]
    _check_keys("plant state", scalars, {"particles", "plant", "generators", "beds"})
    _check_keys("plant state 'particles'", scalars["particles"], set(sch.particle_scalars))
    _check_keys("plant state 'plant'", scalars["plant"], set(sch.plant_scalars))
    _check_keys("plant state 'generators'", scalars["generators"],
                {f"plant/{g}" for g in sch.generators})
    _check_keys("plant state 'beds'", scalars["beds"], {f"plant/{b}" for b in sch.bed_lists})
    beds = scalars["beds"]
    for key, stats in beds.items():
        if not isinstance(stats, list):
            raise ValueError(f"entry {key!r} is a {type(stats).__name__}, not a list of beds")
        for i, st in enumerate(stats):
            if not isinstance(st, dict):
                raise ValueError(f"entry {key!r} bed {i}: statistics are a "
                                 f"{type(st).__name__}, not a JSON object")
            for name, v in st.items():
                if not (v is None or isinstance(v, bool | int | float | str)):
                    raise ValueError(f"entry {key!r} bed {i} statistic {name!r} is a "
                                     f"{type(v).__name__}, not a number")
    expected = ({f"particles/{k}" for k in sch.particle_arrays}
                | {f"plant/{k}" for k in sch.plant_arrays}
                | {f"beds/{key}/{i}/{f}" for key, stats in beds.items()
                   for i in range(len(stats)) for f in BED_ARRAYS})
    unknown = sorted(set(arrays) - expected)
    if unknown:
        raise ValueError(f"unknown entries {unknown[:5]}: the {cfg.fidelity} plant's state "
                         "has no such arrays")
    missing = sorted(expected - set(arrays))
    if missing:
        raise ValueError(f"the state lacks the entries {missing[:5]}")

    for key, state in scalars["generators"].items():
        check_generator_state(key, state)
    plant = scalars["plant"]
    layer = plant["layer"]
    if type(layer) is not int:
        raise ValueError(f"entry 'plant/layer' is {layer!r} ({type(layer).__name__}), the "
                         "state holds an int")
    if not 0 <= layer <= cfg.process.n_layers:  # before the limits, which replay the layers
        raise ValueError(f"entry 'plant/layer' is {layer!r}, must be a layer 0 to "
                         f"{cfg.process.n_layers}")
    n_grains = plant.get("_n_grains")
    if "_n_grains" in sch.plant_scalars and type(n_grains) is not int:
        raise ValueError(f"entry 'plant/_n_grains' is {n_grains!r}, the state holds an int")
    for key in ("particles/x", "particles/indices"):
        if not isinstance(arrays[key], np.ndarray) or arrays[key].ndim != 1:
            raise ValueError(f"entry {key!r} is not a one-dimensional array")
    n, nnz = arrays["particles/x"].shape[0], arrays["particles/indices"].shape[0]
    lim = _limits(cfg, n, nnz, layer, n_grains)
    for name, spec in sch.particle_scalars.items():
        _check_scalar(f"particles/{name}", scalars["particles"][name], spec, lim)
    for name, spec in sch.plant_scalars.items():
        _check_scalar(f"plant/{name}", plant[name], spec, lim)
    dims = {"n": n, "n+1": n + 1, "nnz": nnz, "ncol": lim["ncol"], "ncol+1": lim["ncol"] + 1}
    for name, spec in sch.particle_arrays.items():
        _check_array(f"particles/{name}", arrays[f"particles/{name}"], spec, dims, lim)
    for name, spec in sch.plant_arrays.items():
        _check_array(f"plant/{name}", arrays[f"plant/{name}"], spec, dims, lim)
    _check_derived(arrays, lim)
    for key, stats in beds.items():
        if len(stats) != (layer if lim["rainfall"] else 0):
            raise ValueError(f"entry {key!r} holds {len(stats)} beds; after {layer} layers of "
                             f"{'rainfall' if lim['rainfall'] else 'packing'} powder there "
                             f"are {layer if lim['rainfall'] else 0}")
        for i in range(len(stats)):
            first = arrays[f"beds/{key}/{i}/x"]
            m = first.shape[0] if isinstance(first, np.ndarray) and first.ndim == 1 else -1
            for f, spec in BED_ARRAYS.items():
                _check_array(f"beds/{key}/{i}/{f}", arrays[f"beds/{key}/{i}/{f}"], spec,
                             {**dims, "m": m}, {**lim, "bed": i})


def validate(arrays: dict[str, np.ndarray], meta: dict[str, Any],
             cfg: Any) -> tuple[np.random.Generator, float]:
    """Check everything a checkpoint restores into an env of configuration ``cfg`` (its
    configuration already compared, :func:`check_config`): the plant state
    (:func:`validate_plant_state`), the env's state (its generator, a PCG64 state, and
    the previous power, W) and the provenance (fidelity, layer, particle count). Returns
    the env's (generator, previous power); ``ValueError`` naming the entry otherwise."""
    if meta["fidelity"] != cfg.fidelity:
        raise ValueError(f"metadata entry 'fidelity' is {meta['fidelity']!r}, this env's "
                         f"fidelity is {cfg.fidelity!r}")
    env = meta["state"]["env"]
    _check_keys("env state", env, {"np_random", "prev_power"})
    rng = generator_from_state(env["np_random"], "env/np_random")
    prev = env["prev_power"]
    top = cfg.process.power_max
    if type(prev) is not float or not 0.0 <= prev <= top:
        raise ValueError(f"entry 'env/prev_power' is {prev!r}, must be a power 0 to {top} W")
    plant = meta["state"]["plant"]
    validate_plant_state(arrays, plant, cfg)
    if meta["layer"] != plant["plant"]["layer"]:
        raise ValueError(f"metadata entry 'layer' is {meta['layer']}, the plant state's layer "
                         f"{plant['plant']['layer']}")
    n = arrays["particles/x"].shape[0]
    if meta["n_particles"] != n:
        raise ValueError(f"metadata entry 'n_particles' is {meta['n_particles']}, the state "
                         f"holds {n} particles")
    return rng, prev


# ------------------------------------------------------------------------- files
def config_record(cfg: Any) -> dict[str, Any]:
    """The configuration as a flat, JSON-normalised ``{field name: value}`` map.

    Field names are unique across the sections of
    :class:`~lpbf_env.config.PlantConfig`, so a flat map names each field the way
    ``gym.make`` takes it (``dx``, ``absorptivity``, ``geometry``, ...).
    """
    flat: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            for sub in dataclasses.fields(value):
                flat[sub.name] = getattr(value, sub.name)
        else:
            flat[f.name] = value
    return json.loads(json.dumps(flat, default=json_default, sort_keys=True))


def check_config(saved: dict[str, Any], cfg: Any, path: str | os.PathLike[str]) -> None:
    """Raise ``ValueError`` naming the first field where ``cfg`` differs from ``saved``."""
    current = config_record(cfg)
    for name in sorted(set(saved) | set(current), key=str):
        a, b = saved.get(name, "<absent>"), current.get(name, "<absent>")
        if a != b:
            shown = [v if len(repr(v)) < 80 else repr(v)[:77] + "..." for v in (a, b)]
            raise ValueError(
                f"{path}: checkpoint was written with {name}={shown[0]!r}, this env has "
                f"{name}={shown[1]!r}; make the env with the configuration of the checkpoint"
            )


def save(path: str | os.PathLike[str], arrays: dict[str, np.ndarray], state: dict[str, Any],
         cfg: Any, info: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint atomically.

    :param arrays: named arrays (any dtype but object).
    :param state: JSON-able scalar state (restored exactly: JSON keeps ints whole and
        floats round-trip through ``repr``).
    :param cfg: the :class:`~lpbf_env.config.PlantConfig` of the env.
    :param info: the provenance entries of :data:`META_KEYS` (layer, fidelity,
        n_particles).
    """
    for name, value in arrays.items():
        if name == _META_KEY:
            raise ValueError(f"array name {_META_KEY!r} is reserved")
        if value.dtype == object:
            raise TypeError(f"array {name!r} is an object array (would need pickle)")
    meta = {"format": FORMAT, "config": config_record(cfg), "state": state,
            "arrays": sorted(arrays), "code_version": code_version(), "date": utc_now(),
            **(info or {})}
    if set(meta) != META_KEYS:
        raise ValueError(f"checkpoint metadata must hold exactly {sorted(META_KEYS)}, "
                         f"got {sorted(meta)}")
    text = dumps(meta)
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays, **{_META_KEY: np.array(text)})
    return Path(path)


_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a local file header; an empty archive
_NPY_MAGIC = b"\x93NUMPY"


def load(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a checkpoint: (arrays, metadata). ``ValueError`` naming the file when it is
    truncated, corrupt (the zip's CRC is checked on every entry), not a checkpoint, or
    holds other entries than a checkpoint does (in the archive or in its metadata). The
    plant state itself is checked by :func:`validate_plant_state`."""
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head.startswith(_NPY_MAGIC):
        raise ValueError(f"{path}: not a checkpoint (a bare .npy array, not an .npz archive)")
    if not head.startswith(_ZIP_MAGIC):
        raise ValueError(f"{path}: not a checkpoint (not an .npz archive: starts with "
                         f"{head!r})")
    try:
        entries = read_npz(path, "checkpoint")
    except TypeError as exc:  # whatever numpy's loader does not turn into a ValueError
        raise ValueError(f"{path}: not a readable checkpoint file ({exc})") from exc
    if _META_KEY not in entries:
        raise ValueError(f"{path}: not a checkpoint (no metadata entry)")
    raw = entries.pop(_META_KEY)
    if raw.dtype.kind != "U" or raw.shape != ():
        raise ValueError(f"{path}: checkpoint metadata is a {raw.dtype} array of shape "
                         f"{raw.shape}, not a JSON text")
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: unreadable checkpoint metadata ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise ValueError(f"{path}: not a checkpoint (format {fmt!r}, expected {FORMAT!r})")
    try:
        _check_keys("metadata", meta, META_KEYS)
        for key in ("config", "state"):
            if not isinstance(meta[key], dict):
                raise ValueError(f"metadata entry {key!r} is not a JSON object")
        _check_keys("metadata 'state'", meta["state"], {"plant", "env"})
        listed = meta["arrays"]
        if not isinstance(listed, list) or not all(isinstance(a, str) for a in listed):
            raise ValueError("metadata entry 'arrays' is not a list of names")
        missing = sorted(set(listed) - set(entries))
        if missing:
            raise ValueError(f"the archive lacks the arrays {missing[:5]}")
        unlisted = sorted(set(entries) - set(listed))
        if unlisted:
            raise ValueError(f"the archive holds entries its metadata does not list "
                             f"{unlisted[:5]}")
        for key in ("layer", "n_particles"):
            if type(meta[key]) is not int:
                raise ValueError(f"metadata entry {key!r} is {meta[key]!r}, not an int")
        if not isinstance(meta["plant_version"], str) or not meta["plant_version"]:
            raise ValueError(f"metadata entry 'plant_version' is {meta['plant_version']!r}, "
                             "not a version name")
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    return entries, meta
