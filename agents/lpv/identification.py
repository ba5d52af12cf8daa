"""Identification data: the paper's excitation, whole prints under it, and the HDF5 data set.

:func:`generate_dataset` prints whole parts with the paper's excitation
(:func:`identification_profile`: three constant-power sections per layer, each
U[power_min, power_max]) and stores the per-layer traces in an
:class:`IdentificationData` (HDF5), which :meth:`agents.lpv.LPVModel.fit` consumes.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from agents.sweep import one_numba_thread, result_path, run_sweep
from lpbf_env.io import atomic_write, code_version, dumps, is_jsonable, utc_now
from lpbf_env.warmup import warm_kernels

_DATA_FORMAT = "lpbf-gym identification data v1"

DATA_BOUNDS: dict[str, tuple[float, float]] = {
    "theta": (1.0, 1e5),
    "depth": (0.0, 1e-2),
    "length": (0.0, 1e-2),
    "depth_box": (0.0, 1e-2),
    "length_box": (0.0, 1e-2),
    "power": (0.0, 1e4),
}
"""Closed ranges a stored identification data set must lie in (SI): theta in K, the
melt pool sizes in m (0 to 10 mm: a pool is tens of um), the applied power in W
(0 to 10 kW). A file outside them is refused with the entry and the offending value."""

_FLOAT_ENTRIES = ("theta", "depth", "length", "power", "depth_box", "length_box")
_INDEX_ENTRIES = ("print_index", "layer")


def check_data_arrays(arrays: Mapping[str, Any], where: str, allow_empty: bool = False) -> None:
    """``ValueError`` starting with ``where`` (a file name) unless ``arrays`` are the
    entries of an identification data set: ``theta`` (K,), ``depth``, ``length``,
    ``power``, ``mask`` (and optionally ``depth_box``, ``length_box``) (K, N) with
    N >= 1, ``print_index``, ``layer`` (K,); numeric (integer indices >= 0, a mask of
    booleans or 0/1), finite, within :data:`DATA_BOUNDS`; K >= 1 unless ``allow_empty``.
    """
    for name in ("theta", "depth", "length", "power", "print_index", "layer", "mask"):
        if arrays.get(name) is None:
            raise ValueError(f"{where}: identification data lack entry {name!r}")
    kinds = {**{n: "fiu" for n in _FLOAT_ENTRIES}, **{n: "iu" for n in _INDEX_ENTRIES},
             "mask": "biu"}
    arr = {}
    for name, kind in kinds.items():
        if arrays.get(name) is None:
            continue
        a = np.asarray(arrays[name])
        if a.dtype.kind not in kind:
            expected = {"fiu": "numbers", "iu": "integers", "biu": "booleans or 0/1"}[kind]
            raise ValueError(f"{where}: entry {name!r} has dtype {a.dtype}, expected {expected}")
        arr[name] = a
    k = arr["theta"].shape[0] if arr["theta"].ndim == 1 else -1
    if k < 0:
        raise ValueError(f"{where}: entry 'theta' must have shape (K,), got {arr['theta'].shape}")
    if k == 0 and not allow_empty:
        raise ValueError(f"{where}: the identification data hold no layer (K = 0)")
    n = arr["depth"].shape[1] if arr["depth"].ndim == 2 else -1
    if n < 1 or arr["depth"].shape[0] != k:
        raise ValueError(f"{where}: entry 'depth' has shape {arr['depth'].shape}, expected "
                         f"({k}, N) with N >= 1 (one row per theta)")
    for name, a in arr.items():
        shape = (k,) if name in ("theta", *_INDEX_ENTRIES) else (k, n)
        if a.shape != shape:
            raise ValueError(f"{where}: entry {name!r} has shape {a.shape}, expected {shape}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0].tolist()
            raise ValueError(f"{where}: entry {name!r} holds non-finite values (first at "
                             f"index {bad})")
    m = arr["mask"]
    if m.dtype.kind != "b" and m.size and not np.all((m == 0) | (m == 1)):
        raise ValueError(f"{where}: entry 'mask' holds values other than 0/1")
    lit = m.astype(bool)
    for name, (lo, hi) in DATA_BOUNDS.items():
        if name not in arr or not arr[name].size:
            continue
        a = arr[name].astype(np.float64)
        # laser-off samples are never fitted: only their magnitude is checked there
        on = a[lit] if a.ndim == 2 else a
        if on.size and on.min() < lo:
            raise ValueError(f"{where}: entry {name!r} has a value {on.min():.6g} below the "
                             f"plausible range [{lo:g}, {hi:g}] (SI; DATA_BOUNDS)")
        if np.abs(a).max() > hi:
            raise ValueError(f"{where}: entry {name!r} has a value of magnitude "
                             f"{np.abs(a).max():.6g} beyond the plausible range [{lo:g}, "
                             f"{hi:g}] (SI; DATA_BOUNDS)")
    for name in _INDEX_ENTRIES:
        if arr[name].size and arr[name].min() < 0:
            raise ValueError(f"{where}: entry {name!r} has a negative index "
                             f"{int(arr[name].min())}")


# --------------------------------------------------------------------------- excitation


def identification_profile(
    rng: np.random.Generator,
    mask: np.ndarray,
    power_min: float = 100.0,
    power_max: float = 150.0,
    sections: int = 3,
) -> np.ndarray:
    """The paper's identification excitation for one layer.

    The layer's N segments are split into ``sections`` contiguous parts of equal
    size (sizes differ by at most one when N is not divisible), each held at a power
    drawn from U[power_min, power_max]; segments where ``mask`` is False get 0.

    All ``sections`` powers are drawn whatever the mask, so the random stream, and
    hence every later layer, does not depend on the geometry.

    :param rng: source of the random powers.
    :param mask: laser-on set of the layer, bool (N,).
    :param power_min: lower bound of the power draw, W.
    :param power_max: upper bound of the power draw, W.
    :param sections: number of constant-power parts.
    :return: power per segment, W, float64 (N,).
    """
    mask = np.asarray(mask, dtype=bool).reshape(-1)
    n = mask.size
    if sections < 1:
        raise ValueError(f"sections={sections} must be at least 1")
    if not power_min <= power_max:
        raise ValueError(f"need power_min <= power_max, got {power_min}, {power_max}")
    levels = rng.uniform(power_min, power_max, size=sections)
    owner = np.minimum(np.arange(n) * sections // max(n, 1), sections - 1)
    power = levels[owner]
    power[~mask] = 0.0
    return power


# --------------------------------------------------------------------------- data set


@dataclass
class IdentificationData:
    """Per-layer traces of identification prints, one row per printed layer (K rows).

    Attributes (SI):
        theta: (K,) K, scheduling parameter (start surface temperature) of each layer.
        depth: (K, N) m, melt pool depth at the end of each control segment (x^1..x^N).
        length: (K, N) m, melt pool length, same sampling.
        power: (K, N) W, power actually applied (0 where the laser is off).
        print_index: (K,) index of the print (episode) the layer belongs to.
        layer: (K,) layer index within its print.
        mask: (K, N) bool, laser-on set of each layer.
        depth_box, length_box: (K, N) m or None, the paper's bounding-box measure
            beside ``depth``/``length`` (which hold the env's default measure,
            ``metadata["melt_pool_measure"]``); :meth:`with_measure` swaps them in.
        metadata: provenance (fidelity, dx, seeds, code version, date, env kwargs, ...).
    """

    theta: np.ndarray
    depth: np.ndarray
    length: np.ndarray
    power: np.ndarray
    print_index: np.ndarray
    layer: np.ndarray
    mask: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    depth_box: np.ndarray | None = None
    length_box: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.theta = np.asarray(self.theta, dtype=float).reshape(-1)
        self.depth = np.atleast_2d(np.asarray(self.depth, dtype=float))
        self.length = np.atleast_2d(np.asarray(self.length, dtype=float))
        self.power = np.atleast_2d(np.asarray(self.power, dtype=float))
        self.print_index = np.asarray(self.print_index, dtype=np.int64).reshape(-1)
        self.layer = np.asarray(self.layer, dtype=np.int64).reshape(-1)
        self.mask = np.atleast_2d(np.asarray(self.mask, dtype=bool))
        k = self.theta.shape[0]
        shape = self.depth.shape
        for name in ("depth_box", "length_box"):
            if getattr(self, name) is not None:
                setattr(self, name, np.atleast_2d(np.asarray(getattr(self, name), dtype=float)))
        for name in ("length", "power", "mask", "depth_box", "length_box"):
            if getattr(self, name) is not None and getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, depth {shape}")
        for name in ("print_index", "layer"):
            if getattr(self, name).shape[0] != k:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} rows, theta {k}")
        if shape[0] != k:
            raise ValueError(f"depth has {shape[0]} rows, theta {k}")
        self.metadata = dict(self.metadata)

    @property
    def n_layers(self) -> int:
        """Number of layers (rows) K."""
        return int(self.theta.shape[0])

    @property
    def n_controls(self) -> int:
        """Control segments per layer N."""
        return int(self.depth.shape[1])

    def states(self, k: int) -> np.ndarray:
        """Measured states x^1..x^N of row ``k``, (N, 2) m."""
        return np.column_stack([self.depth[k], self.length[k]])

    def subset(self, rows: np.ndarray | Sequence[int]) -> IdentificationData:
        """The rows ``rows`` (indices or a boolean selector) as a new data set."""
        rows = np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        return IdentificationData(
            theta=self.theta[rows],
            depth=self.depth[rows],
            length=self.length[rows],
            power=self.power[rows],
            print_index=self.print_index[rows],
            layer=self.layer[rows],
            mask=self.mask[rows],
            metadata=dict(self.metadata),
            depth_box=None if self.depth_box is None else self.depth_box[rows],
            length_box=None if self.length_box is None else self.length_box[rows],
        )

    def with_measure(self, measure: str) -> IdentificationData:
        """The data set with ``depth``/``length`` in ``measure``: ``"box"`` (the paper's
        bounding box) or the measure stored as default (``metadata["melt_pool_measure"]``,
        ``"liquidus"`` if absent)."""
        default = self.metadata.get("melt_pool_measure", "liquidus")
        if measure == default:
            return self
        if measure != "box" or self.depth_box is None or self.length_box is None:
            raise ValueError(f"measure={measure!r} is not stored in this data set "
                             f"(default {default!r}; 'box' only if depth_box is stored)")
        out = self.subset(np.arange(self.n_layers))
        out.depth, out.length = self.depth_box.copy(), self.length_box.copy()
        out.metadata["melt_pool_measure"] = "box"
        return out

    def prints(self, indices: Sequence[int]) -> IdentificationData:
        """The layers of the prints ``indices`` (e.g. a train/validation split by print)."""
        return self.subset(np.isin(self.print_index, np.asarray(indices)))

    _ARRAYS = ("theta", "depth", "length", "power", "print_index", "layer", "mask")
    _OPTIONAL = ("depth_box", "length_box")

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write to HDF5 (one dataset per array, metadata as a JSON attribute), atomically."""
        import h5py

        with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
            f.attrs["format"] = _DATA_FORMAT
            f.attrs["metadata"] = dumps(self.metadata)
            f.attrs["units"] = json.dumps({"theta": "K", "depth": "m", "length": "m", "power": "W"})
            for name in self._ARRAYS + self._OPTIONAL:
                if getattr(self, name) is not None:
                    # Fletcher-32 checksums: a damaged file fails to read instead of
                    # returning altered numbers (HDF5 checks nothing by default)
                    f.create_dataset(name, data=getattr(self, name), fletcher32=True)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> IdentificationData:
        """Read a file written by :meth:`save`.

        A truncated, corrupt or foreign file, a missing entry, and entries that
        :func:`check_data_arrays` refuses (wrong dtype or shape, non-finite values,
        values outside :data:`DATA_BOUNDS`, negative indices, no layer) raise
        ``ValueError`` naming the file and the entry; so does metadata that is not a
        JSON object."""
        import h5py

        try:
            with h5py.File(path, "r") as f:
                fmt = f.attrs.get("format", "")
                if fmt != _DATA_FORMAT:
                    raise ValueError(f"{path}: not an identification data file "
                                     f"(format {fmt!r})")
                missing = [name for name in cls._ARRAYS if name not in f]
                if missing:
                    raise ValueError(f"{path}: identification data file lacks {missing}")
                arrays = {name: f[name][()] for name in cls._ARRAYS + cls._OPTIONAL
                          if name in f}
                meta = json.loads(f.attrs["metadata"])
        except FileNotFoundError:
            raise
        except (OSError, KeyError, TypeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable identification data file "
                             f"({type(exc).__name__}: {exc})") from exc
        if not isinstance(meta, dict):
            raise ValueError(f"{path}: attribute 'metadata' must be a JSON object, got "
                             f"{type(meta).__name__}")
        check_data_arrays(arrays, str(path))
        return cls(**arrays, metadata=meta)


# --------------------------------------------------------------------------- data generation


def plant_metadata(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """What a model identified on the env of ``env_kwargs`` must carry to be matched to
    an env later (:mod:`agents.lpv.shipped`): the plant version and the process
    conditions (layer thickness m, absorptivity -)."""
    from lpbf_env.config import make_config
    from lpbf_env.versions import plant_version

    cfg = make_config(None, **{k: v for k, v in env_kwargs.items() if k != "limits"})
    return {"plant_version": plant_version(cfg.fidelity),
            "process": {"layer_thickness": float(cfg.process.layer_thickness),
                        "absorptivity": float(cfg.laser.absorptivity)}}


def _env_provenance(env: Any, env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Fidelity and dx of an environment: its configuration if it exposes one, else kwargs."""
    out: dict[str, Any] = {
        "fidelity": env_kwargs.get("fidelity"),
        "dx": env_kwargs.get("dx"),
    }
    cfg = None
    for holder in (getattr(env, "unwrapped", None), env):
        for name in ("config", "cfg", "plant_config"):
            cfg = getattr(holder, name, None)
            if cfg is not None:
                break
        if cfg is not None:
            break
    if cfg is not None:
        fid = getattr(cfg, "fidelity", None)
        res = getattr(cfg, "resolution", None)
        dx = getattr(res, "dx", None) if res is not None else getattr(cfg, "dx", None)
        if fid is not None:
            out["fidelity"] = fid
        if dx is not None:
            out["dx"] = float(dx)
    return out


def _run_print(task: Mapping[str, Any]) -> dict[str, Any]:
    """Print one part with identification excitation (one task of the sweep).

    ``task``: ``print_index``, root ``seed`` and ``env_kwargs``; the print's seed
    sequence is the ``print_index``-th child of ``SeedSequence(seed)``. A layer that
    raises :class:`lpbf_env.sph.stability.StabilityError` ends the print: the layers
    before it are kept (each is a complete sample of the data set) and the message
    is returned as ``stability_error`` (None when the print ran to the end).
    """
    import gymnasium as gym

    import lpbf_env  # noqa: F401  (registers the environments)
    from lpbf_env.sph.stability import StabilityError

    print_index, env_kwargs = int(task["print_index"]), dict(task["env_kwargs"])
    # SeedSequence(seed).spawn(n)[p] is SeedSequence(seed, spawn_key=(p,)): the same
    # stream for print p whatever n and whichever worker runs it
    seq = np.random.SeedSequence(task["seed"], spawn_key=(print_index,))
    env_seed = int(seq.generate_state(1, dtype=np.uint32)[0])
    rng = np.random.default_rng(seq)
    env = gym.make("LPBF-Brick-v0", **env_kwargs)
    try:
        p_lo = float(np.min(env.action_space.low))
        p_hi = float(np.max(env.action_space.high))
        obs, info = env.reset(seed=env_seed)
        rows: dict[str, list[Any]] = {k: [] for k in ("theta", "depth", "length", "power",
                                                      "layer", "mask", "depth_box",
                                                      "length_box")}
        done = False
        error = None
        while not done:
            mask = np.asarray(info["next_mask"], dtype=bool)
            theta_obs = float(np.asarray(obs).reshape(-1)[0])
            u = identification_profile(rng, mask, p_lo, p_hi)
            try:
                obs, _, terminated, truncated, info = env.step(u.astype(np.float32))
            except StabilityError as exc:
                error = str(exc)  # the plant's message names the layer
                break
            rows["theta"].append(float(info.get("theta", theta_obs)))
            rows["depth"].append(np.asarray(info["depth"], dtype=float))
            rows["length"].append(np.asarray(info["length"], dtype=float))
            rows["depth_box"].append(np.asarray(info["depth_box"], dtype=float))
            rows["length_box"].append(np.asarray(info["length_box"], dtype=float))
            rows["power"].append(np.asarray(info.get("power", u), dtype=float))
            rows["layer"].append(int(info.get("layer", len(rows["layer"]))))
            rows["mask"].append(mask)
            done = bool(terminated or truncated)
        n_seg = int(env.unwrapped.cfg.process.n_controls)
        out = {k: np.asarray(v, dtype=bool if k == "mask" else None) for k, v in rows.items()}
        for k in ("depth", "length", "power", "mask", "depth_box", "length_box"):
            out[k] = out[k].reshape(-1, n_seg)  # also when no layer finished
        out["stability_error"] = error
        out["print_index"] = np.full(len(rows["theta"]), print_index, dtype=np.int64)
        out["env_seed"] = env_seed
        out["provenance"] = _env_provenance(env, env_kwargs)
        out["provenance"]["melt_pool_measure"] = env.unwrapped.cfg.process.melt_pool_measure
        return out
    finally:
        env.close()


def generate_dataset(
    n_prints: int,
    seed: int,
    env_kwargs: Mapping[str, Any] | None = None,
    processes: int = 2,
    progress: bool = True,
    *,
    backend: str = "process",
    address: str | None = None,
    run_dir: str | os.PathLike[str] | None = None,
    resume: bool = False,
) -> IdentificationData:
    """Identification data: ``n_prints`` whole prints with :func:`identification_profile`.

    Each print ``p`` gets the ``p``-th child of ``np.random.SeedSequence(seed)``: it
    seeds ``env.reset`` and the generator of the excitation powers, so every print is
    reproducible on its own and independent of the number of workers and the backend.
    The prints are the tasks of a sweep (:func:`agents.sweep.run_sweep`): each print's
    traces are written to ``run_dir`` as soon as it is finished, and a generation that
    was killed continues with ``resume=True``, giving the same data set.

    :param n_prints: number of episodes of ``LPBF-Brick-v0``.
    :param seed: root seed.
    :param env_kwargs: overrides passed to ``gym.make`` (``dx``, ``n_layers``, ``geometry``, ...).
    :param processes: worker processes (spawn) or CPUs of a local Ray instance;
        1 with the process backend runs in this process.
    :param progress: show a tqdm bar over prints.
    :param backend: ``"process"`` (local pool) or ``"ray"``.
    :param address: Ray cluster to join (``"auto"``, ``"host:port"``); None starts a
        local instance.
    :param run_dir: directory of the per-print result files (None: a temporary one,
        removed afterwards, so nothing to resume).
    :param resume: continue the generation already in ``run_dir``.
    :return: all layers of all prints, in print order.
    """
    env_kwargs = dict(env_kwargs or {})
    if n_prints < 1:
        raise ValueError(f"n_prints={n_prints} must be at least 1")
    tasks = [{"print_index": p, "seed": seed, "env_kwargs": env_kwargs} for p in range(n_prints)]
    sweep = {"backend": backend, "workers": processes, "address": address,
             "initializer": one_numba_thread, "warmup": partial(warm_kernels, [env_kwargs]),
             "progress": progress,
             "desc": "identification prints", "unit": "print"}
    if run_dir is None:
        with tempfile.TemporaryDirectory(prefix="identification_") as tmp:
            results = run_sweep(_run_print, tasks, tmp, **sweep)
    else:
        results = run_sweep(_run_print, tasks, run_dir, resume=resume, **sweep)

    for i, r in enumerate(results):
        # a result file read back on resume is data from disk: check it like a data set
        where = (f"identification print {i}" if run_dir is None
                 else str(result_path(run_dir, i)))
        check_data_arrays({k: r.get(k) for k in (*_FLOAT_ENTRIES, *_INDEX_ENTRIES, "mask")},
                          where, allow_empty=True)

    def cat(key: str) -> np.ndarray:
        return np.concatenate([r[key] for r in results], axis=0)

    prov = results[0]["provenance"]
    metadata = {
        "fidelity": prov.get("fidelity"),
        "dx": prov.get("dx"),
        "seed": seed,
        "seeds": [int(r["env_seed"]) for r in results],
        "seed_scheme": "np.random.SeedSequence(seed).spawn(n_prints): env.reset seed and "
        "excitation rng per print",
        "n_prints": n_prints,
        "env_id": "LPBF-Brick-v0",
        "env_kwargs": {k: (v if is_jsonable(v) else repr(v)) for k, v in env_kwargs.items()},
        "excitation": "identification_profile, 3 sections, U[power_min, power_max]",
        "melt_pool_measure": prov.get("melt_pool_measure"),
        # prints cut short by a StabilityError: {print index: message}; their earlier
        # layers are in the data
        "stability_errors": {str(i): r["stability_error"] for i, r in enumerate(results)
                             if r.get("stability_error")},
        "code_version": code_version(),
        "date": utc_now(),
    }
    return IdentificationData(
        theta=cat("theta"),
        depth=cat("depth"),
        length=cat("length"),
        power=cat("power"),
        print_index=cat("print_index"),
        layer=cat("layer"),
        mask=cat("mask"),
        metadata=metadata,
        depth_box=cat("depth_box"),
        length_box=cat("length_box"),
    )
