"""The surrogate plant (``fidelity="surrogate"``): a layer in microseconds, for training.

The surrogate stands for one plant (by default the thermal plant at dx = 7 um,
liquidus measure) and is fitted to prints of it (``scripts/run/fit_surrogate.py``).
It holds three parts, each measured on that plant:

* **within a layer** the identified LPV model of :mod:`agents.lpv` (the MPC's model):
  the 2-state depth/length recursion at the layer's theta, each lit run from x = 0;
  the laser's absorbed power enters as ``power * absorptivity / absorptivity_ref``
  (the model is linear in the absorbed power), and a layer thickness other than the
  reference shifts the depth by ``thickness_gain * (t_L - t_L,ref)`` (fitted);
* **from layer to layer** a linear transition of theta (K),
  ``theta' = w . phi(theta, P_abs, f, t_L)`` with the features of
  :func:`transition_features` (the absorbed line energy of the lit segments, the lit
  fraction, ...), fitted by least squares, and its residual scatter ``theta_std``;
* **the noise** of the plant around the model, split as the plant's residuals split
  (m): a per-print offset (``seed_std``: the seed-to-seed scatter of the powder
  packings), a per-layer offset (``layer_std``: layer-to-layer, the whole scatter of
  the plant's layer means about the model) and a per-segment AR(1) sequence
  (``segment_std`` marginal, ``segment_ar`` lag-one coefficient: within the layer),
  centred on each layer's lit segments so that it leaves the layer mean alone. The
  deterministic layer pattern of the thermal plant (docs/plant.md) is part of the
  per-layer scatter here, drawn at random.

What the surrogate does not model is left out of the env's info
(:data:`UNMODELLED`: peak temperature, the box measure, remelt depth, unmelted
fraction, porosity, the end-of-scan temperature, the energy balance, the trace); its
depth is 0 on segments where the laser is off, as the plant's is. Its error against the plant it
stands for, per layer on prints it was not fitted to, is in the file
(:attr:`SurrogateModel.validation`) and in docs/rl.md.

A surrogate file is an ``.npz`` of arrays and one JSON entry (no pickle), checked on
load: every array finite and of its shape, every noise figure >= 0, the AR
coefficient in (-1, 1), the LPV model's depth pole inside the unit circle.
"""

from __future__ import annotations

import functools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import PlantConfig
from .geometry import Geometry, make_geometry
from .io import atomic_write, dumps, read_npz
from .sph.thermal_plant import LayerResult

DATA_DIR = Path(__file__).resolve().parent / "data"
"""Where the shipped surrogate files are."""

DEFAULT_SURROGATE = DATA_DIR / "surrogate_thermal_dx7.npz"
"""The shipped surrogate: the thermal plant at dx = 7 um, liquidus measure."""

FEATURES = ("1", "theta", "layer_energy", "lit_fraction", "theta*lit_fraction",
            "theta^2", "layer_energy*theta", "layer_energy*lit_fraction", "height",
            "thickness")
"""Names of :func:`transition_features`, in order."""

ENERGY_KEYS = ("laser_input", "laser_expected", "beam_off_part", "surface_losses",
               "base_plate", "powder_added", "internal_change", "residual",
               "relative_residual")
"""The energy-balance entries of the env's info; the surrogate has no energy ledger
(all NaN)."""

_META_KEY = "__metadata__"
_ARRAYS = {"knots": 1, "A": 3, "B": 2, "c": 2, "transition": 1}


def transition_features(theta: float, power: np.ndarray, mask: np.ndarray,
                        absorptivity_ratio: float, thickness_offset: float,
                        segment_time: float, height: float) -> np.ndarray:
    """Regressors of the theta transition of one layer (see :data:`FEATURES`).

    The terms a heat balance of the part's top suggests, to second order: theta (the
    heat already there, and theta^2, the losses that grow faster than theta), the
    absorbed energy E of the layer and its products with theta and with the lit
    fraction f (the columns theta is measured over), the part's height (the path to
    the base plate) and the layer-thickness offset (the powder to heat).

    :param theta: theta before the layer, K.
    :param power: applied power per segment, W (N,), 0 where the laser is off.
    :param mask: laser-on set, bool (N,).
    :param absorptivity_ratio: absorptivity / the reference one (-).
    :param thickness_offset: layer thickness minus the reference one, m.
    :param segment_time: duration of one segment, s.
    :param height: the part's height above the substrate after the layer, m.
    :return: ``[1, theta, E, f, theta f, theta^2 / 1e3, E theta / 1e3, E f, height,
        thickness]`` with theta in K, E = absorptivity_ratio * sum_lit(P) dt in mJ (the
        reference absorptivity's share of the beam energy), height in mm and the
        thickness offset in um (scaled so that every column is O(1)-O(1e3)).
    """
    f = float(np.mean(mask))
    e = absorptivity_ratio * float(np.sum(power[mask])) * segment_time * 1e3
    return np.array([1.0, theta, e, f, theta * f, theta * theta / 1e3, e * theta / 1e3,
                     e * f, height * 1e3, thickness_offset * 1e6])


@dataclass(frozen=True)
class SurrogateModel:
    """A fitted surrogate (see the module docstring). SI units.

    :param knots: theta knots of the LPV model, K, (k,).
    :param A, B, c: the LPV model at each knot ((k, 2, 2), (k, 2) 1/W, (k, 2) m).
    :param lit_form: each lit run starts from x = 0 (the model's form).
    :param transition: weights of :func:`transition_features` (K per feature unit).
    :param theta0: theta before the first layer, K.
    :param theta_std: residual scatter of the transition, K.
    :param seed_std, layer_std: per-print and per-layer depth offsets, m.
    :param segment_std: marginal scatter of the per-segment noise, m.
    :param segment_ar: its lag-one autocorrelation (-), in (-1, 1).
    :param thickness_gain: depth shift per metre of extra layer thickness (m/m).
    :param depth_offset: the plant's mean depth minus the LPV model's on the reference
        prints, m (the model's own bias on them, which the surrogate keeps: it stands
        for the plant, not for the model).
    :param stands_for: the plant it was fitted to: ``fidelity``, ``dx`` (m),
        ``melt_pool_measure``, ``plant_version``, ``layer_thickness`` (m) and
        ``absorptivity`` (-) of its prints, ``n_controls``, ``n_layers`` (the prints'
        length, the most a surrogate env may print).
    :param validation: its errors against that plant on prints not fitted (m, K).
    :param metadata: provenance (data sets, seeds, code version, date).
    """

    knots: np.ndarray
    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    lit_form: bool
    transition: np.ndarray
    theta0: float
    theta_std: float
    seed_std: float
    layer_std: float
    segment_std: float
    segment_ar: float
    thickness_gain: float
    depth_offset: float
    stands_for: dict[str, Any]
    validation: dict[str, Any] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_surrogate(self, "surrogate")

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the surrogate to ``path`` (``.npz``, atomically)."""
        path = Path(path)
        meta = {"format": "lpbf-gym surrogate v1", "lit_form": bool(self.lit_form),
                **{k: float(getattr(self, k)) for k in _SCALARS},
                "stands_for": self.stands_for, "validation": self.validation,
                "metadata": self.metadata, "features": list(FEATURES)}
        arrays = {k: np.asarray(getattr(self, k), dtype=np.float64) for k in _ARRAYS}
        arrays[_META_KEY] = np.array(dumps(meta))
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> SurrogateModel:
        """Read and check a surrogate file; ``ValueError`` naming the file and entry."""
        path = Path(path)
        arrays = read_npz(path, "surrogate file")
        where = str(path)
        missing = sorted((set(_ARRAYS) | {_META_KEY}) - set(arrays))
        if missing:
            raise ValueError(f"{where}: surrogate file lacks the entries {missing}")
        unknown = sorted(set(arrays) - set(_ARRAYS) - {_META_KEY})
        if unknown:
            raise ValueError(f"{where}: unknown entries {unknown}")
        try:
            meta = json.loads(str(arrays[_META_KEY]))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: entry {_META_KEY!r} is not JSON ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != "lpbf-gym surrogate v1":
            raise ValueError(f"{where}: not an lpbf-gym surrogate v1 file")
        if meta.get("features") != list(FEATURES):
            raise ValueError(f"{where}: entry 'features' is {meta.get('features')}, this "
                             f"code's transition features are {list(FEATURES)}")
        kw: dict[str, Any] = {}
        for k, ndim in _ARRAYS.items():
            a = arrays[k]
            if a.dtype != np.float64 or a.ndim != ndim:
                raise ValueError(f"{where}: entry {k!r} must be float64 with {ndim} "
                                 f"dimensions, got {a.dtype} {a.shape}")
            kw[k] = a
        for k in _SCALARS:
            v = meta.get(k)
            if not isinstance(v, int | float) or isinstance(v, bool):
                raise ValueError(f"{where}: entry {k!r} is {v!r}, not a number")
            kw[k] = float(v)
        for k in ("stands_for", "validation", "metadata"):
            if not isinstance(meta.get(k), dict):
                raise ValueError(f"{where}: entry {k!r} is not a JSON object")
            kw[k] = meta[k]
        if not isinstance(meta.get("lit_form"), bool):
            raise ValueError(f"{where}: entry 'lit_form' is not a boolean")
        try:
            return cls(lit_form=meta["lit_form"], **kw)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from exc


_SCALARS = ("theta0", "theta_std", "seed_std", "layer_std", "segment_std", "segment_ar",
            "thickness_gain", "depth_offset")
_STANDS_FOR = ("fidelity", "dx", "melt_pool_measure", "plant_version", "layer_thickness",
               "absorptivity", "n_controls", "n_layers")


def check_surrogate(s: SurrogateModel, where: str) -> None:
    """``ValueError`` naming the field of ``s`` that is not a usable surrogate."""
    k = np.asarray(s.knots).shape[0] if np.ndim(s.knots) == 1 else -1
    shapes = {"knots": (k,), "A": (k, 2, 2), "B": (k, 2), "c": (k, 2),
              "transition": (len(FEATURES),)}
    for name, shape in shapes.items():
        a = np.asarray(getattr(s, name))
        if k < 1 or a.shape != shape:
            raise ValueError(f"{where}: {name} has shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: {name} holds non-finite values")
    if np.any(np.diff(s.knots) <= 0):
        raise ValueError(f"{where}: knots must increase strictly, got {list(s.knots)}")
    for name in _SCALARS:
        if not math.isfinite(float(getattr(s, name))):
            raise ValueError(f"{where}: {name}={getattr(s, name)} is not finite")
    for name in ("theta_std", "seed_std", "layer_std", "segment_std"):
        if getattr(s, name) < 0:
            raise ValueError(f"{where}: {name}={getattr(s, name)} must be >= 0")
    if not -1.0 < s.segment_ar < 1.0:
        raise ValueError(f"{where}: segment_ar={s.segment_ar} must be in (-1, 1)")
    if not 0.0 < s.theta0 < 6000.0:
        raise ValueError(f"{where}: theta0={s.theta0} K must be in (0, 6000) K")
    radius = max(float(np.max(np.abs(np.linalg.eigvals(a)))) for a in np.asarray(s.A))
    if radius >= 1.0:
        raise ValueError(f"{where}: the LPV model's A has spectral radius {radius:.3f} >= 1 "
                         "at a knot (an unstable layer)")
    missing = [f for f in _STANDS_FOR if f not in s.stands_for]
    if missing:
        raise ValueError(f"{where}: stands_for lacks {missing}")


def load_surrogate(path: str | os.PathLike | None = None) -> SurrogateModel:
    """The surrogate in ``path`` (default :data:`DEFAULT_SURROGATE`), read and checked
    once per file version (a randomised env builds a plant for every print)."""
    p = Path(path if path is not None else DEFAULT_SURROGATE).resolve()
    return _load_cached(str(p), p.stat().st_mtime_ns if p.exists() else -1)


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, mtime_ns: int) -> SurrogateModel:
    return SurrogateModel.load(path)


FREE_FIELDS = frozenset({"fidelity", "absorptivity", "layer_thickness", "geometry",
                         "n_layers", "target_depth", "melt_pool_measure", "dx"})
"""Configuration fields a surrogate env may set (absorptivity and layer thickness scale
it; dx and the measure must be its plant's; ``n_layers`` up to the fitted prints'); the
reward's weights (section ``weights``) are free too. Any other field changes a plant the
surrogate was not fitted to."""


def check_config(model: SurrogateModel, cfg: PlantConfig, where: str) -> None:
    """``ValueError`` naming the field in which ``cfg`` asks for a plant the surrogate
    does not stand for: dx, melt pool measure, N, more layers than its prints had, or
    any field outside :data:`FREE_FIELDS` changed from the default configuration (scan
    speed, beam, material, powder, power bounds, ...). Absorptivity and layer thickness
    may differ: the surrogate scales with them (see the module docstring)."""
    import dataclasses

    default = PlantConfig()
    for section in ("material", "laser", "process", "powder", "resolution", "fluid"):
        mine, ref = getattr(cfg, section), getattr(default, section)
        for f in dataclasses.fields(mine):
            if f.name in FREE_FIELDS:
                continue
            a, b = getattr(mine, f.name), getattr(ref, f.name)
            same = (np.array_equal(np.asarray(a), np.asarray(b))
                    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray) else a == b)
            if not same:
                raise ValueError(f"{f.name}={a!r}: the surrogate {where} was fitted with "
                                 f"{f.name}={b!r} and models no other; use the "
                                 f"{model.stands_for['fidelity']} plant")
    max_layers = int(model.stands_for.get("n_layers", 10))
    if cfg.process.n_layers > max_layers:
        raise ValueError(f"n_layers={cfg.process.n_layers}: the surrogate {where} was fitted "
                         f"on prints of {max_layers} layers; its theta transition is not "
                         "known past them")
    st = model.stands_for
    if not math.isclose(float(cfg.resolution.dx), float(st["dx"]), rel_tol=1e-9):
        raise ValueError(f"dx={cfg.resolution.dx}: the surrogate {where} stands for the "
                         f"{st['fidelity']} plant at dx={st['dx']} m; pass dx={st['dx']} or "
                         "fit a surrogate of that plant (scripts/run/fit_surrogate.py)")
    if cfg.process.melt_pool_measure != st["melt_pool_measure"]:
        raise ValueError(f"melt_pool_measure={cfg.process.melt_pool_measure!r}: the "
                         f"surrogate {where} models the {st['melt_pool_measure']!r} measure")
    if int(cfg.process.n_controls) != int(st["n_controls"]):
        raise ValueError(f"n_controls={cfg.process.n_controls}: the surrogate {where} was "
                         f"fitted with N={st['n_controls']} segments")


UNMODELLED = ("depth_box", "length_box", "peak_temperature", "remelt_depth",
              "unmelted_fraction", "porosity", "surface_temperature_end_of_scan",
              "energy_balance", "trace")
"""The env's info entries the surrogate does not compute (left out of its info)."""


class SurrogatePlant:
    """The plant of ``fidelity="surrogate"``: the driver interface of
    :class:`lpbf_env.sph.thermal_plant.ThermalPlant` (``reset``, ``print_layer``,
    ``next_mask``, ``field``, ``done``) on a :class:`SurrogateModel`.

    :param cfg: the env's configuration (its dx, measure and N must be the ones the
        surrogate stands for; absorptivity and layer thickness scale it).
    :param geometry: the part (default the configuration's).
    :param limits, threads: accepted for the driver interface; a surrogate layer is a
        few microseconds of work, so there is nothing to cap or thread.
    :param path: surrogate file (default the shipped one, :data:`DEFAULT_SURROGATE`).
    """

    has_particles = False
    """No particle set: no checkpoint, VTK or field image (the env refuses them)."""
    unmodelled = UNMODELLED

    def __init__(self, cfg: PlantConfig, geometry: Geometry | None = None,
                 limits: Any = None, threads: int | str = "auto",
                 path: str | os.PathLike | None = None):
        self.cfg = cfg
        p = cfg.process
        self.geometry = geometry or make_geometry(p.geometry, p.n_layers, p.n_controls)
        self.path = Path(path) if path is not None else DEFAULT_SURROGATE
        self.model = load_surrogate(self.path)
        check_config(self.model, cfg, str(self.path))
        st = self.model.stands_for
        self.stands_for = dict(st)
        """The plant this surrogate stands for (fidelity, dx, measure, plant version)."""
        self._abs_ratio = float(cfg.laser.absorptivity) / float(st["absorptivity"])
        self._thickness = float(p.layer_thickness) - float(st["layer_thickness"])
        self._depth_shift = (self.model.depth_offset
                             + self.model.thickness_gain * self._thickness)
        from agents.lpv.fast import model_at, run_states  # compiled; agents needs lpbf_env

        self._model_at, self._run_states = model_at, run_states
        self.segment_callback = None
        self.layer = 0
        self.time = 0.0
        self.theta = float("nan")
        self._rng: np.random.Generator | None = None
        self._seed_offset = 0.0

    @property
    def n_layers(self) -> int:
        return self.geometry.n_layers

    @property
    def done(self) -> bool:
        return self.layer >= self.n_layers

    @property
    def ready(self) -> bool:
        """True once :meth:`reset` has been called."""
        return self._rng is not None

    def next_mask(self) -> np.ndarray:
        """Laser-on set of the next layer (all False after the last)."""
        if self.done:
            return np.zeros(self.cfg.process.n_controls, dtype=bool)
        return self.geometry.mask(self.layer).copy()

    def reset(self, seed: int | np.random.SeedSequence | None = None) -> float:
        """Start a print: draw the print's offset; return theta before layer 1, K."""
        self._rng = np.random.default_rng(seed)
        self._seed_offset = float(self._rng.normal(0.0, self.model.seed_std))
        self.layer = 0
        self.time = 0.0
        self.theta = float(self.model.theta0)
        return self.theta

    def _noise(self, n: int) -> np.ndarray:
        """Per-segment AR(1) noise of marginal scatter ``segment_std``, m, (n,)."""
        m = self.model
        e = self._rng.standard_normal(n)
        w = np.empty(n)
        prev = e[0] * m.segment_std
        w[0] = prev
        s = m.segment_std * math.sqrt(1.0 - m.segment_ar ** 2)
        for i in range(1, n):
            prev = m.segment_ar * prev + s * e[i]
            w[i] = prev
        return w

    def print_layer(self, power: np.ndarray) -> LayerResult:
        """Print the next layer with the applied ``power`` (W, (N,), 0 where off)."""
        if self._rng is None:
            raise RuntimeError("call reset() before print_layer()")
        if self.done:
            raise RuntimeError("the part is finished; call reset()")
        t0 = time.perf_counter()
        p, m = self.cfg.process, self.model
        u = np.ascontiguousarray(power, dtype=np.float64)
        mask = self.geometry.mask(self.layer).copy()
        theta = self.theta
        A, B, c, _ = self._model_at(m.knots, m.A, m.B, m.c, theta)
        depth, length = self._run_states(A, B, c, u * self._abs_ratio, mask, m.lit_form)
        layer_offset = self._seed_offset + float(self._rng.normal(0.0, m.layer_std))
        w = self._noise(p.n_controls)
        if mask.any():  # centred on the layer: the layer offset carries the layer's scatter
            w -= w[mask].mean()
        depth = depth + self._depth_shift + layer_offset + w
        depth = np.where(mask, np.maximum(depth, 0.0), 0.0)
        length = np.where(mask, np.maximum(length, 0.0), 0.0)
        phi = transition_features(theta, u, mask, self._abs_ratio, self._thickness,
                                  p.segment_time, (self.layer + 1) * p.layer_thickness)
        theta_next = float(m.transition @ phi + self._rng.normal(0.0, m.theta_std))
        # never below the ambient the part cools towards (a narrow part can extrapolate)
        theta_next = min(max(theta_next, p.ambient_temperature), 6000.0)
        nan = np.full(p.n_controls, np.nan)
        result = LayerResult(
            layer=self.layer, mask=mask, power=u.copy(), depth=depth, length=length,
            peak_temperature=nan.copy(), theta=theta, surface_temperature_end_of_scan=np.nan,
            theta_next=theta_next, trace=np.empty((0, 5)),
            energy_balance={k: np.nan for k in ENERGY_KEYS},
            timings={}, n_particles=0, n_steps=0, dt=np.nan,
            depth_box=nan.copy(), length_box=nan.copy(), depth_liquidus=depth.copy(),
            length_liquidus=length.copy(), remelt_depth=nan.copy(),
            extras={"surrogate": str(self.path.name)})
        self.layer += 1
        self.time += p.scan_time + p.cooling_time
        self.theta = theta_next
        result.timings.update(total=time.perf_counter() - t0, threads=1)
        return result

    def field(self) -> dict:
        raise ValueError("the surrogate plant has no particle field to draw or export")


__all__ = ["DEFAULT_SURROGATE", "FEATURES", "SurrogateModel", "SurrogatePlant",
           "check_config", "load_surrogate", "transition_features"]
