"""The shipped LPV models and the choice of the one that fits an env.

A model is identified on one plant: a fidelity, a particle spacing dx, a melt pool
measure and a plant version (:mod:`lpbf_env.versions`); its metadata says which.
:func:`select_model` returns the shipped model (``agents/data/lpv_*.npz``) that
matches an env on all four, or raises naming the field that no shipped model
matches. :func:`model_mismatches` lists every way a given model and an env differ:
those four (the model is of another plant) and the process conditions it was
identified at (layer thickness, absorptivity: a deliberate mismatch study
changes these on purpose).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

from agents.lpv.model import LPVModel

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "data"
"""Where the shipped models live (``lpv_*.npz``)."""

PLANT_FIELDS = ("fidelity", "dx", "melt_pool_measure", "plant_version")
"""What identifies the plant a model was identified on; a model must share the first
three with the env to be used on it, and the plant version to be used without a
warning (:data:`VERSION_FIELDS`)."""

VERSION_FIELDS = ("plant_version",)
"""Plant fields in which a model may differ from the env and still be used, with a
warning naming both (an earlier version of the same fidelity, dx and measure: the
plant changed in detail, and the model is the best shipped until it is
re-identified). The other plant fields refuse."""

PROCESS_FIELDS = ("layer_thickness", "absorptivity")
"""Process conditions a model was identified at (m, -): a model used at others is
mismatched, which the mismatch studies do on purpose."""

_DEFAULT_PROCESS = {"layer_thickness": 25e-6, "absorptivity": 0.27}
"""The conditions of a model whose metadata predates :data:`PROCESS_FIELDS`: the
configuration defaults it was identified at (lpbf_env.config)."""


def env_conditions(env: Any) -> dict[str, Any]:
    """The plant fields and process conditions of an env (m, -), from its configuration."""
    base = getattr(env, "unwrapped", env)
    cfg = getattr(base, "cfg", None)
    if cfg is None:
        raise TypeError(f"{type(env).__name__} has no lpbf-gym configuration (cfg)")
    from lpbf_env.versions import plant_version

    stands_for = getattr(getattr(base, "plant", None), "stands_for", None)
    if stands_for is not None:  # a surrogate: the agents see the plant it stands for
        return {"fidelity": stands_for["fidelity"], "dx": float(stands_for["dx"]),
                "melt_pool_measure": stands_for["melt_pool_measure"],
                "plant_version": stands_for["plant_version"],
                "layer_thickness": float(cfg.process.layer_thickness),
                "absorptivity": float(cfg.laser.absorptivity)}
    return {"fidelity": cfg.fidelity, "dx": float(cfg.resolution.dx),
            "melt_pool_measure": cfg.process.melt_pool_measure,
            "plant_version": plant_version(cfg.fidelity),
            "layer_thickness": float(cfg.process.layer_thickness),
            "absorptivity": float(cfg.laser.absorptivity)}


def model_conditions(model: LPVModel) -> dict[str, Any]:
    """The plant fields and process conditions a model was identified at (its metadata;
    None where the metadata does not say)."""
    meta = model.metadata
    process = meta.get("process") if isinstance(meta.get("process"), dict) else {}
    out: dict[str, Any] = {k: meta.get(k) for k in PLANT_FIELDS}
    for k in PROCESS_FIELDS:
        out[k] = process.get(k, _DEFAULT_PROCESS[k])
    return out


def _differ(a: Any, b: Any) -> bool:
    if isinstance(a, int | float) and isinstance(b, int | float):
        return not math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=0.0)
    return a != b


def model_mismatches(model: LPVModel, env: Any,
                     fields: tuple[str, ...] = PLANT_FIELDS + PROCESS_FIELDS
                     ) -> list[tuple[str, Any, Any]]:
    """(field, model's value, env's value) for every field of ``fields`` in which the
    model's identification and the env differ."""
    have, want = model_conditions(model), env_conditions(env)
    return [(f, have[f], want[f]) for f in fields if _differ(have[f], want[f])]


def describe(mismatches: list[tuple[str, Any, Any]]) -> str:
    """``"dx: model 7e-06, env 1e-05; ..."``."""
    return "; ".join(f"{f}: model {a!r}, env {b!r}" for f, a, b in mismatches)


@functools.lru_cache(maxsize=32)
def _load(path: str, mtime_ns: int) -> LPVModel:
    return LPVModel.load(path)


def shipped_models(directory: str | Path | None = None) -> dict[Path, LPVModel]:
    """Every shipped model (``lpv_*.npz`` of ``directory``, default :data:`SHIPPED_DIR`),
    by path; loaded once per file version."""
    d = Path(directory) if directory is not None else SHIPPED_DIR
    return {p: _load(str(p), p.stat().st_mtime_ns) for p in sorted(d.glob("lpv_*.npz"))}


def select_model(env: Any, directory: str | Path | None = None) -> tuple[Path, LPVModel]:
    """The shipped model of ``env``'s plant: the one whose fidelity, dx, melt pool
    measure and plant version all match the env's; failing that, one that differs in
    the plant version alone (:data:`VERSION_FIELDS`: the agents' ``from_env`` then
    warns, naming both versions).

    :raises ValueError: no shipped model matches fidelity, dx and measure; the
        message names the fields in which the closest one differs and lists what is
        shipped.
    """
    models = shipped_models(directory)
    if not models:
        raise FileNotFoundError(f"no shipped LPV model (lpv_*.npz) in "
                                f"{directory or SHIPPED_DIR}")
    def rank(item: tuple[Path, LPVModel]) -> tuple[int, int, str]:
        # the plant's own fields first, then the version: a model of an earlier version of
        # the env's plant beats one of another dx, whatever the file names
        fields = [f for f, _, _ in model_mismatches(item[1], env, PLANT_FIELDS)]
        own = sum(f not in VERSION_FIELDS for f in fields)
        return own, len(fields) - own, item[0].name

    (own, n_version, _), path, model = min((rank(item), *item) for item in models.items())
    # a model that names no plant version is not known to be of this plant
    if own == 0 and (n_version == 0 or isinstance(model.metadata.get("plant_version"), str)):
        return path, model
    shipped = ", ".join(f"{p.name} ({describe_model(m)})" for p, m in models.items())
    raise ValueError(
        f"no shipped LPV model of this env's plant; closest {path.name} differs in "
        f"{describe(model_mismatches(model, env, PLANT_FIELDS))}. Shipped: {shipped}. "
        "Identify one (python scripts/run/identify.py) or pass model= explicitly")


def describe_model(model: LPVModel) -> str:
    """``"thermal, dx = 7 um, liquidus, thermal-1"``."""
    c = model_conditions(model)
    dx = f"{c['dx'] * 1e6:g} um" if isinstance(c["dx"], int | float) else "dx ?"
    return f"{c['fidelity']}, dx = {dx}, {c['melt_pool_measure']}, {c['plant_version']}"


__all__ = ["PLANT_FIELDS", "PROCESS_FIELDS", "SHIPPED_DIR", "VERSION_FIELDS", "describe",
           "describe_model", "env_conditions", "model_conditions", "model_mismatches",
           "select_model", "shipped_models"]
