"""Linear parameter-varying (LPV) melt pool model: fit, interpolation, storage.

Within a layer the controller model is

    x^{i+1} = A(theta) x^i + B(theta) u^i + c(theta),   i = 0 .. N-1,   x^0 = 0,

with x = (melt pool depth d, melt pool length l) in m, u the laser power of
control segment i in W, and theta the mean top-surface temperature (K) at the
start of the layer. ``x^{i+1}`` is the state at the end of segment ``i``, which is
what the environment reports as ``info["depth"][i]`` and ``info["length"][i]``.

The model is (A, B, c) at K knots in theta, interpolated linearly, elementwise,
between them (hat functions). :meth:`LPVModel.fit_joint` (the shipped fit) finds
all knots' matrices in one least squares over the identification data
(:mod:`agents.lpv.identification`), i.e. it minimises the error of the interpolated
model itself, with a smoothness penalty chosen by cross-validation over the
training prints; :meth:`LPVModel.fit` is the paper's one model per layer (or per
group of layers). Every lit run of a layer starts from x = 0; laser-off samples
are not fitted. Outside the knots (the data's theta range) the edge model is used
and the caller is told so (the ``clamped`` flag).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lpbf_env.io import atomic_write, code_version, dumps, read_npz, utc_now

if TYPE_CHECKING:
    from agents.lpv.identification import IdentificationData

STATE_NAMES = ("depth", "length")
"""Order of the state components: x = (depth, length), both in m."""

_DEPTH_SCALE = 3e-5
"""Typical state magnitude, m (a 30 um pool): column scale of the least squares."""

_POWER_SCALE = 1e2
"""Typical power, W: column scale of the least squares."""

_MODEL_FORMAT = "lpbf-gym LPV model v1"

PLAUSIBLE_BOUNDS: dict[str, float] = {
    "spectral_radius": 1.0,
    "A": 10.0,
    "B": 1e-4,
    "c": 1e-3,
    "theta_min": 1.0,
    "theta_max": 1e5,
}
"""What :meth:`LPVModel.load` accepts from a file (SI). Each knot's A must be a stable
discrete-time matrix (spectral radius strictly below ``spectral_radius``: a pool depth
that grows without bound from one 50 us segment to the next is no melt pool model),
with entries within +-``A`` (dimensionless); B within +-``B`` m/W (the shipped models:
~1e-6 m/W, so 100 um per watt is two orders beyond any plant); c within +-``c`` m
(1 mm per segment; shipped: <1e-4 m); knots within [``theta_min``, ``theta_max``] K.
Files outside these bounds are rejected with the reason; models fitted in memory
(cross-validation folds, ...) are not held to them."""


# --------------------------------------------------------------------------- least squares


def steady_gain_offset(A: np.ndarray, B: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """(gain m/W, offset m) of the first state's fixed point under a constant power u:
    x* = (I - A)^-1 (B u + c), so depth* = gain u + offset; (0, 0) where I - A is
    singular. The first row of (I - A)^-1 is written out for the 2 x 2 case."""
    det = (1.0 - A[0, 0]) * (1.0 - A[1, 1]) - A[0, 1] * A[1, 0]
    if det != 0.0 and math.isfinite(det):
        gain = ((1.0 - A[1, 1]) * B[0] + A[0, 1] * B[1]) / det
        offset = ((1.0 - A[1, 1]) * c[0] + A[0, 1] * c[1]) / det
        return float(gain), float(offset)
    return 0.0, 0.0


def run_starts(mask: np.ndarray) -> np.ndarray:
    """Bool (N,): segment i starts a lit run (lit, and segment i-1 off or i = 0)."""
    mask = np.asarray(mask, dtype=bool).reshape(-1)
    return mask & ~np.concatenate([[False], mask[:-1]])


def _regression(states: np.ndarray, powers: np.ndarray,
                mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Regressors [x^i, u^i, 1] and targets x^{i+1} of the lit samples of one layer, SI.

    Each lit run starts from x = 0 (the state before its first segment is taken as 0,
    as the lit-segment OCP does); off samples are left out. Without ``mask`` every
    segment is lit: (N, 4) and (N, 2).
    """
    states = np.asarray(states, dtype=float)
    powers = np.asarray(powers, dtype=float).reshape(-1)
    if states.ndim != 2 or states.shape[1] != 2:
        raise ValueError(f"states must have shape (N, 2), got {states.shape}")
    if powers.shape[0] != states.shape[0]:
        raise ValueError(f"powers has {powers.shape[0]} samples, states {states.shape[0]}")
    mask = np.ones(powers.shape[0], dtype=bool) if mask is None else np.asarray(mask, bool)
    prev = np.vstack([np.zeros((1, 2)), states[:-1]])  # x^0 = 0 is prepended
    prev[run_starts(mask)] = 0.0
    phi = np.column_stack([prev, powers, np.ones_like(powers)])
    return phi[mask], states[mask]


def _solve_scaled(phi: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least squares target ~ phi @ theta in scaled units; returns (A, B, c) SI."""
    if not (np.all(np.isfinite(phi)) and np.all(np.isfinite(target))):
        raise ValueError("identification data contain non-finite values")
    # In SI the columns differ by ~7 orders of magnitude (3e-5 m against 1e2 W), which
    # squares into the normal equations; scaling makes every column O(1).
    col = np.array([_DEPTH_SCALE, _DEPTH_SCALE, _POWER_SCALE, 1.0])
    sol, _, rank, _ = np.linalg.lstsq(phi / col, target / _DEPTH_SCALE, rcond=None)
    if rank < phi.shape[1]:
        warnings.warn(
            f"rank-deficient identification regression (rank {rank} < 4): the layer does "
            "not excite every regressor (e.g. constant power); minimum-norm fit returned",
            RuntimeWarning,
            stacklevel=3,
        )
    # x_scaled^{+} = sol^T [x_scaled, u_scaled, 1]  ->  back to SI.
    theta_si = sol * _DEPTH_SCALE / col[:, None]
    A = theta_si[:2].T.copy()
    B = theta_si[2].copy()
    c = theta_si[3].copy()
    return A, B, c


def fit_layer(states: np.ndarray, powers: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares affine model of one layer.

    Minimises sum_i ||x^{i+1} - A x^i - B u^i - c||^2 over i = 0..N-1 with x^0 = 0
    prepended to the measured samples.

    :param states: measured x^1..x^N, (N, 2): depth and length, m.
    :param powers: applied u^0..u^{N-1}, (N,), W.
    :return: A (2, 2) [-], B (2,) [m/W], c (2,) [m].
    """
    phi, target = _regression(states, powers)
    return _solve_scaled(phi, target)


def _fit_layers(
    states: Sequence[np.ndarray], powers: Sequence[np.ndarray], masks: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One least squares over several layers that share a scheduling parameter."""
    parts = [_regression(s, p, m) for s, p, m in zip(states, powers, masks, strict=True)]
    phi = np.vstack([p[0] for p in parts])
    target = np.vstack([p[1] for p in parts])
    return _solve_scaled(phi, target)


# --------------------------------------------------------------------------- model


@dataclass
class LPVModel:
    """Affine per-layer models at K scheduling points, interpolated linearly in theta.

    Attributes (SI):
        thetas: (K,) K, strictly increasing scheduling points.
        A: (K, 2, 2) state matrices [-].
        B: (K, 2) input vectors, m/W.
        c: (K, 2) affine terms, m.
        metadata: provenance (fidelity, dx, seeds, code version, date, ...).
    """

    thetas: np.ndarray
    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.thetas = np.asarray(self.thetas, dtype=float).reshape(-1)
        self.A = np.asarray(self.A, dtype=float).reshape(-1, 2, 2)
        self.B = np.asarray(self.B, dtype=float).reshape(-1, 2)
        self.c = np.asarray(self.c, dtype=float).reshape(-1, 2)
        k = self.thetas.shape[0]
        if k == 0:
            raise ValueError("an LPV model needs at least one scheduling point")
        if not (self.A.shape[0] == self.B.shape[0] == self.c.shape[0] == k):
            raise ValueError(
                f"inconsistent sizes: {k} thetas, A {self.A.shape}, B {self.B.shape}, "
                f"c {self.c.shape}"
            )
        for name in ("thetas", "A", "B", "c"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} contains non-finite values")
        order = np.argsort(self.thetas, kind="stable")
        self.thetas, self.A, self.B, self.c = (
            self.thetas[order],
            self.A[order],
            self.B[order],
            self.c[order],
        )
        if np.any(np.diff(self.thetas) <= 0):
            raise ValueError("scheduling points must be distinct (pool layers of equal theta)")
        self.metadata = dict(self.metadata)

    @property
    def n_points(self) -> int:
        """Number of scheduling points K."""
        return int(self.thetas.shape[0])

    @property
    def theta_range(self) -> tuple[float, float]:
        """(min, max) identified theta, K."""
        return float(self.thetas[0]), float(self.thetas[-1])

    def at(self, theta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Model at scheduling parameter ``theta`` (K).

        :return: (A (2, 2), B (2,) m/W, c (2,) m, clamped). ``clamped`` is True when
            theta lies outside [min theta, max theta] and the edge model was used.
        """
        theta = float(theta)
        if not np.isfinite(theta):
            raise ValueError(f"theta={theta} is not finite")
        th = self.thetas
        if theta <= th[0] or theta >= th[-1]:
            k = 0 if theta <= th[0] else th.shape[0] - 1
            clamped = bool(theta < th[0] or theta > th[-1])
            return self.A[k].copy(), self.B[k].copy(), self.c[k].copy(), clamped
        j = int(np.searchsorted(th, theta, side="right")) - 1
        w = (theta - th[j]) / (th[j + 1] - th[j])
        # (1 - w) * M_j + w * M_{j+1} returns M_j bit for bit at a grid point (w = 0).
        A = (1.0 - w) * self.A[j] + w * self.A[j + 1]
        B = (1.0 - w) * self.B[j] + w * self.B[j + 1]
        c = (1.0 - w) * self.c[j] + w * self.c[j + 1]
        return A, B, c, False

    def simulate(self, theta: float, powers: np.ndarray,
                 mask: np.ndarray | None = None) -> np.ndarray:
        """Open-loop states x^1..x^N from x^0 = 0 under ``powers`` (W, (N,)), (N, 2) m.

        With ``mask`` (bool (N,)) every lit run restarts from x = 0 (the lit-segment
        form); without it the model runs through every segment (the paper's form).
        """
        A, B, c, _ = self.at(theta)
        return simulate_affine(A, B, c, powers, None if mask is None else run_starts(mask))

    def steady_power(self, theta: float, depth: float) -> float:
        """Constant power (W, not clipped to any bound) whose steady-state depth at
        ``theta`` (K) is ``depth`` (m), from :func:`steady_gain_offset` of the model at
        theta (edge model outside the knots); +inf where the model's steady gain is not
        positive (no power reaches it)."""
        A, B, c, _ = self.at(theta)
        gain, offset = steady_gain_offset(A, B, c)
        return (float(depth) - offset) / gain if gain > 0 else math.inf

    @classmethod
    def fit(
        cls,
        dataset: IdentificationData,
        metadata: Mapping[str, Any] | None = None,
        bins: int | None = None,
    ) -> LPVModel:
        """One least-squares model per layer of ``dataset``, sorted by theta.

        Layers with exactly the same theta (e.g. the first layer of every print,
        which starts from the same ambient state) cannot be told apart by the
        interpolation, so their data are pooled into one least squares.

        With ``bins`` the other layers are pooled too, into ``bins`` groups of
        equal count along theta (quantiles), one least squares per group at the
        group's mean theta. A single layer holds 40 noisy samples of a plant whose
        depth moves in steps of dx, so per-layer fits scatter from one theta to
        the next (a gain can even change sign); pooling trades that variance for
        a coarser theta grid.

        :param dataset: identification traces.
        :param metadata: extra provenance merged over the data set's metadata.
        :param bins: None for the paper's one model per layer, else the number of
            theta groups of the layers that do not share a theta.
        :return: the fitted :class:`LPVModel`.
        """
        if dataset.n_layers == 0:
            raise ValueError("empty identification data set")
        if bins is None:
            groups = cls._equal_theta_groups(dataset)
            method = "per-layer least squares, x^0 = 0, layers of equal theta pooled"
        else:
            groups = cls._quantile_groups(dataset, int(bins))
            method = (f"least squares pooled over {int(bins)} theta quantile groups "
                      "(plus layers of equal theta), x^0 = 0")
        return cls._fit_groups(dataset, groups, method, metadata)

    @classmethod
    def fit_joint(
        cls,
        dataset: IdentificationData,
        n_knots: int | None = None,
        smoothness: float | None = None,
        metadata: Mapping[str, Any] | None = None,
        knot_grid: Sequence[int] = (4, 6, 8, 11, 15, 20),
        smoothness_grid: Sequence[float] = (0.0, 1e-3, 1e-2, 1e-1, 1.0, 10.0),
        folds: int = 5,
    ) -> LPVModel:
        """One least squares for the interpolated LPV model itself.

        The model the MPC uses is (A, B, c)(theta) = sum_k phi_k(theta) (A_k, B_k, c_k)
        with hat functions phi_k on knots t_k (linear interpolation, :meth:`at`). This
        fit minimises, over all lit samples of all layers at once, the one-step error
        of exactly that model,

            (1/n) sum ||x^{i+1} - sum_k phi_k(theta) (A_k x^i + B_k u^i + c_k)||^2
              + lambda sum_k ||P_{k+1}' - P_k'||^2,

        (scaled units; P_k' the slope of the parameters between knots times the mean
        knot spacing), instead of fitting per-group models and interpolating them
        afterwards. Knots: every theta shared by several layers (the first layer of
        every print, at ambient) and ``n_knots`` quantiles of the other layers' theta,
        the smallest and largest included, so the model is clamped only outside the
        data. ``n_knots`` and ``smoothness`` (lambda) default to the pair with the
        smallest free-run depth RMSE in ``folds``-fold cross-validation over the
        prints of ``dataset`` (held-out prints, never validation data).

        :return: the model; ``metadata["cross_validation"]`` holds the CV table.
        """
        if dataset.n_layers == 0:
            raise ValueError("empty identification data set")
        cv_table = None
        if n_knots is None or smoothness is None:
            ks = [n_knots] if n_knots is not None else list(knot_grid)
            ls = [smoothness] if smoothness is not None else list(smoothness_grid)
            cv_table = cross_validate(dataset, ks, ls, folds)
            best = min(cv_table, key=lambda row: row["depth_rmse"])
            n_knots, smoothness = int(best["n_knots"]), float(best["smoothness"])
        knots = theta_knots(dataset.theta, int(n_knots))
        A, B, c = _joint_solve(dataset, knots, float(smoothness))
        meta = {
            "source": dict(dataset.metadata),
            "n_layers": dataset.n_layers,
            "n_points": int(knots.size),
            "n_controls": dataset.n_controls,
            "fidelity": dataset.metadata.get("fidelity"),
            "dx": dataset.metadata.get("dx"),
            "seeds": dataset.metadata.get("seeds"),
            "melt_pool_measure": dataset.metadata.get("melt_pool_measure"),
            "code_version": code_version(),
            "date": utc_now(),
            "method": "joint least squares of the hat-function LPV model, lit samples, "
                      "each lit run from x = 0",
            "n_knots": int(n_knots),
            "smoothness": float(smoothness),
            "data_theta_range": [float(dataset.theta.min()), float(dataset.theta.max())],
        }
        if cv_table is not None:
            meta["cross_validation"] = cv_table
        meta.update(metadata or {})
        model = cls(knots, A, B, c, meta)
        model.metadata["training_rmse"] = model.rmse(dataset)
        return model

    @staticmethod
    def _equal_theta_groups(dataset: IdentificationData) -> list[np.ndarray]:
        """One group of layer indices per distinct theta."""
        _, inverse = np.unique(dataset.theta, return_inverse=True)
        return [np.flatnonzero(inverse == g) for g in range(inverse.max() + 1)]

    @staticmethod
    def _quantile_groups(dataset: IdentificationData, bins: int) -> list[np.ndarray]:
        """Layers of a shared theta pooled, the others in ``bins`` equal-count groups."""
        if bins < 1:
            raise ValueError(f"bins={bins} must be at least 1")
        values, counts = np.unique(dataset.theta, return_counts=True)
        shared = np.isin(dataset.theta, values[counts > 1])
        groups = [np.flatnonzero(dataset.theta == v) for v in values[counts > 1]]
        rest = np.flatnonzero(~shared)
        if rest.size:
            order = rest[np.argsort(dataset.theta[rest], kind="stable")]
            groups += [g for g in np.array_split(order, min(bins, rest.size)) if g.size]
        return groups

    @classmethod
    def _fit_groups(cls, dataset: IdentificationData, groups: list[np.ndarray], method: str,
                    metadata: Mapping[str, Any] | None) -> LPVModel:
        """One least squares per group of layers, at the group's mean theta, sorted."""
        thetas = np.array([dataset.theta[g].mean() for g in groups])
        order = np.argsort(thetas)
        A = np.empty((len(groups), 2, 2))
        B = np.empty((len(groups), 2))
        c = np.empty((len(groups), 2))
        for out, g in enumerate(order):
            rows = groups[g]
            A[out], B[out], c[out] = _fit_layers(
                [dataset.states(k) for k in rows], [dataset.power[k] for k in rows],
                [dataset.mask[k] for k in rows],
            )
        meta = {
            "source": dict(dataset.metadata),
            "n_layers": dataset.n_layers,
            "n_points": len(groups),
            "n_controls": dataset.n_controls,
            "fidelity": dataset.metadata.get("fidelity"),
            "dx": dataset.metadata.get("dx"),
            "seeds": dataset.metadata.get("seeds"),
            "code_version": code_version(),
            "date": utc_now(),
            "method": method,
        }
        meta.update(metadata or {})
        model = cls(thetas[order], A, B, c, meta)
        model.metadata["training_rmse"] = model.rmse(dataset)
        return model

    def rmse(self, dataset: IdentificationData) -> dict[str, float]:
        """Open-loop RMSE of the model on ``dataset``.

        Each layer is simulated with its applied powers at its theta, every lit run
        from x = 0 (free run, not one-step prediction), and compared with the
        measured traces on its lit segments.

        :return: ``{"depth": m, "length": m, "n_samples": count, "n_clamped": count}``,
            RMSE over all lit samples of all layers.
        """
        se = np.zeros(2)
        n = 0
        clamped = 0
        for k in range(dataset.n_layers):
            A, B, c, flag = self.at(dataset.theta[k])
            clamped += int(flag)
            m = dataset.mask[k]
            pred = simulate_affine(A, B, c, dataset.power[k], run_starts(m))
            se += np.sum((pred[m] - dataset.states(k)[m]) ** 2, axis=0)
            n += int(m.sum())
        rmse = np.sqrt(se / max(n, 1))
        return {
            "depth": float(rmse[0]),
            "length": float(rmse[1]),
            "n_samples": float(n),
            "n_clamped": float(clamped),
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write to ``.npz`` (arrays and a JSON metadata string, no pickles), atomically."""
        # a file object keeps numpy from appending ".npz" to the temporary name
        with atomic_write(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, format=np.array(_MODEL_FORMAT), thetas=self.thetas, A=self.A, B=self.B,
                     c=self.c, metadata=np.array(dumps(self.metadata)))
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> LPVModel:
        """Read a file written by :meth:`save` (``allow_pickle=False``).

        Every problem is a ``ValueError`` that names the file and the entry: a
        truncated, corrupt or foreign file; a missing entry; a non-numeric entry or
        one of the wrong shape (``thetas`` (K,), ``A`` (K, 2, 2), ``B`` and ``c``
        (K, 2)); non-finite values; knots that are not strictly increasing; metadata
        that is not a JSON object (or an ``n_controls`` that is not a positive
        integer); and implausible magnitudes (:data:`PLAUSIBLE_BOUNDS`: an unstable
        knot, coefficients beyond the bounds).
        """
        z = read_npz(path, "LPV model")
        fmt = str(z["format"]) if "format" in z and z["format"].dtype.kind in "US" else ""
        if fmt != _MODEL_FORMAT:
            raise ValueError(f"{path}: not an LPV model file (format {fmt!r})")
        missing = [k for k in ("thetas", "A", "B", "c", "metadata") if k not in z]
        if missing:
            raise ValueError(f"{path}: LPV model file lacks {missing}")
        try:
            metadata = json.loads(str(z["metadata"]))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: unreadable LPV model metadata ({exc})") from exc
        if not isinstance(metadata, dict):
            raise ValueError(f"{path}: entry 'metadata' must be a JSON object, got "
                             f"{type(metadata).__name__}")
        n_controls = metadata.get("n_controls")
        if n_controls is not None and (isinstance(n_controls, bool)
                                       or not isinstance(n_controls, int) or n_controls < 1):
            raise ValueError(f"{path}: metadata 'n_controls'={n_controls!r} must be a "
                             "positive integer")
        arrays = {}
        for name in ("thetas", "A", "B", "c"):
            if z[name].dtype.kind not in "fiu":
                raise ValueError(f"{path}: entry {name!r} is not numeric (dtype {z[name].dtype})")
            arrays[name] = z[name].astype(np.float64)
        k = arrays["thetas"].shape[0] if arrays["thetas"].ndim == 1 else -1
        shapes = {"thetas": (k,), "A": (k, 2, 2), "B": (k, 2), "c": (k, 2)}
        if k < 1:
            raise ValueError(f"{path}: entry 'thetas' must have shape (K,) with K >= 1, got "
                             f"{arrays['thetas'].shape}")
        for name, shape in shapes.items():
            if arrays[name].shape != shape:
                raise ValueError(f"{path}: entry {name!r} has shape {arrays[name].shape}, "
                                 f"expected {shape} ({k} knots)")
            if not np.all(np.isfinite(arrays[name])):
                bad = np.argwhere(~np.isfinite(arrays[name]))[0].tolist()
                raise ValueError(f"{path}: entry {name!r} holds non-finite values (first at "
                                 f"index {bad})")
        th = arrays["thetas"]
        if np.any(np.diff(th) <= 0.0):
            j = int(np.flatnonzero(np.diff(th) <= 0.0)[0])
            raise ValueError(f"{path}: entry 'thetas' is not strictly increasing "
                             f"(knot {j + 1}: {th[j + 1]} K after {th[j]} K)")
        check_plausible(arrays, f"{path}: ")
        return cls(metadata=metadata, **arrays)


def check_plausible(arrays: Mapping[str, np.ndarray], where: str = "") -> None:
    """``ValueError`` (prefixed by ``where``) if LPV coefficients (``thetas`` (K,), ``A``
    (K, 2, 2), ``B``, ``c`` (K, 2), SI) are outside :data:`PLAUSIBLE_BOUNDS`."""
    b = PLAUSIBLE_BOUNDS
    th = np.asarray(arrays["thetas"], dtype=float)
    if th.min() < b["theta_min"] or th.max() > b["theta_max"]:
        raise ValueError(f"{where}entry 'thetas' spans [{th.min():.6g}, {th.max():.6g}] K, "
                         f"outside the plausible [{b['theta_min']:g}, {b['theta_max']:g}] K")
    for name, unit in (("A", ""), ("B", " m/W"), ("c", " m")):
        a = np.abs(np.asarray(arrays[name], dtype=float))
        if a.max() > b[name]:
            idx = np.unravel_index(int(np.argmax(a)), a.shape)
            raise ValueError(f"{where}entry {name!r} has |{name}{list(map(int, idx))}| = "
                             f"{a.max():.3g}{unit}, beyond the plausible bound {b[name]:g}"
                             f"{unit} (agents.lpv.PLAUSIBLE_BOUNDS)")
    for j, A in enumerate(np.asarray(arrays["A"], dtype=float)):
        rho = float(np.max(np.abs(np.linalg.eigvals(A))))
        if rho >= b["spectral_radius"]:
            raise ValueError(f"{where}entry 'A' at knot {j} (theta {th[j]:.1f} K) has "
                             f"spectral radius {rho:.4g} >= {b['spectral_radius']:g}: an "
                             "unstable segment-to-segment model")


def theta_knots(theta: np.ndarray, n_knots: int) -> np.ndarray:
    """Knots (K) of the joint fit: thetas shared by several layers, plus ``n_knots``
    quantiles (min and max included) of the other layers' thetas."""
    if n_knots < 2:
        raise ValueError(f"n_knots={n_knots} must be at least 2")
    theta = np.asarray(theta, dtype=float)
    values, counts = np.unique(theta, return_counts=True)
    shared = values[counts > 1]
    rest = theta[~np.isin(theta, shared)]
    inner = np.quantile(rest, np.linspace(0.0, 1.0, n_knots)) if rest.size else np.array([])
    return np.unique(np.concatenate([shared, inner]))


def hat_weights(theta: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """(n, K) hat-function values of each theta on the knots (edge value outside)."""
    theta = np.clip(np.asarray(theta, dtype=float), knots[0], knots[-1])
    out = np.zeros((theta.size, knots.size))
    if knots.size == 1:
        out[:, 0] = 1.0
        return out
    j = np.clip(np.searchsorted(knots, theta, side="right") - 1, 0, knots.size - 2)
    w = (theta - knots[j]) / (knots[j + 1] - knots[j])
    rows = np.arange(theta.size)
    out[rows, j] = 1.0 - w
    out[rows, j + 1] += w
    return out


def _joint_solve(dataset: IdentificationData, knots: np.ndarray,
                 smoothness: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, c) at ``knots`` of the joint hat-function least squares (see fit_joint)."""
    col = np.array([_DEPTH_SCALE, _DEPTH_SCALE, _POWER_SCALE, 1.0])
    kk = knots.size
    blocks, targets = [], []
    weights = hat_weights(dataset.theta, knots)
    for k in range(dataset.n_layers):
        phi, target = _regression(dataset.states(k), dataset.power[k], dataset.mask[k])
        blocks.append((weights[k][None, :, None] * (phi / col)[:, None, :]).reshape(
            phi.shape[0], 4 * kk))
        targets.append(target / _DEPTH_SCALE)
    X = np.vstack(blocks)
    Y = np.vstack(targets)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise ValueError("identification data contain non-finite values")
    n = X.shape[0]
    rows = [X / math.sqrt(n)]
    rhs = [Y / math.sqrt(n)]
    if smoothness > 0.0 and kk > 2:
        D = slope_change_matrix(knots)
        rows.append(math.sqrt(smoothness) * np.kron(D, np.eye(4)))
        rhs.append(np.zeros((4 * (kk - 2), 2)))
    sol, *_ = np.linalg.lstsq(np.vstack(rows), np.vstack(rhs), rcond=None)
    sol = sol.reshape(kk, 4, 2) * _DEPTH_SCALE / col[None, :, None]
    A = np.transpose(sol[:, :2, :], (0, 2, 1)).copy()
    B = sol[:, 2, :].copy()
    c = sol[:, 3, :].copy()
    return A, B, c


def print_folds(dataset: IdentificationData, folds: int
                ) -> list[tuple[IdentificationData, IdentificationData]]:
    """(training, held-out) data of each of ``folds`` groups of whole prints."""
    prints = np.unique(dataset.print_index)
    folds = int(min(folds, prints.size))
    if folds < 2:
        raise ValueError("cross-validation needs at least two prints")
    out = []
    for g in np.array_split(prints, folds):
        held = np.isin(dataset.print_index, g)
        out.append((dataset.subset(~held), dataset.subset(held)))
    return out


def slope_change_matrix(knots: np.ndarray) -> np.ndarray:
    """(K-2, K) second differences of knot values, scaled by the mean knot spacing: row r
    is the change of slope at knot r + 1 (the smoothness penalty of the joint fit)."""
    kk = knots.size
    D = np.zeros((max(kk - 2, 0), kk))
    if kk > 2:
        h = np.diff(knots)
        hbar = float(np.mean(h))
        for r in range(kk - 2):
            D[r, r] = hbar / h[r]
            D[r, r + 1] = -hbar / h[r] - hbar / h[r + 1]
            D[r, r + 2] = hbar / h[r + 1]
    return D


def cross_validate(dataset: IdentificationData, knot_grid: Sequence[int],
                   smoothness_grid: Sequence[float], folds: int = 5) -> list[dict[str, float]]:
    """Free-run depth RMSE (m) of :meth:`LPVModel.fit_joint` on held-out prints.

    The prints of ``dataset`` are split into ``folds`` groups; each (n_knots,
    smoothness) pair is fitted on all but one group and scored on that one.
    :return: one row per pair: ``n_knots``, ``smoothness``, ``depth_rmse`` (m).
    """
    splits = print_folds(dataset, folds)
    table = []
    for nk in knot_grid:
        for lam in smoothness_grid:
            se = 0.0
            count = 0.0
            for train, test in splits:
                knots = theta_knots(train.theta, int(nk))
                A, B, c = _joint_solve(train, knots, float(lam))
                r = LPVModel(knots, A, B, c).rmse(test)
                se += r["depth"] ** 2 * r["n_samples"]
                count += r["n_samples"]
            table.append({"n_knots": int(nk), "smoothness": float(lam),
                          "depth_rmse": float(math.sqrt(se / max(count, 1.0)))})
    return table


def simulate_affine(A: np.ndarray, B: np.ndarray, c: np.ndarray, powers: np.ndarray,
                    reset: np.ndarray | None = None) -> np.ndarray:
    """States x^1..x^N of x^{i+1} = A x^i + B u^i + c from x^0 = 0.

    :param A: (2, 2) [-]. :param B: (2,) m/W. :param c: (2,) m.
    :param powers: u^0..u^{N-1}, W.
    :param reset: bool (N,), optional: x^i is set to 0 before segment i where True
        (the start of every lit run in the lit-segment form, :func:`run_starts`).
    :return: (N, 2) m.
    """
    powers = np.asarray(powers, dtype=float).reshape(-1)
    rs = [False] * powers.size if reset is None else np.asarray(reset, bool).tolist()
    a00, a01, a10, a11 = (float(v) for v in np.asarray(A, dtype=float).reshape(4))
    b0, b1 = (float(v) for v in np.asarray(B, dtype=float).reshape(2))
    c0, c1 = (float(v) for v in np.asarray(c, dtype=float).reshape(2))
    out = np.empty((powers.size, 2))
    d = ell = 0.0
    # Scalar recursion: for 2 states, numpy's per-call overhead exceeds the arithmetic.
    for i, u in enumerate(powers.tolist()):
        if rs[i]:
            d = ell = 0.0
        d, ell = a00 * d + a01 * ell + b0 * u + c0, a10 * d + a11 * ell + b1 * u + c1
        out[i, 0] = d
        out[i, 1] = ell
    return out


def synthetic_model(
    thetas: Sequence[float] | np.ndarray | None = None,
    target_depth: float = 30e-6,
    depth_gain: float = 0.4e-6,
    theta_gain: float = 0.02e-6,
    metadata: Mapping[str, Any] | None = None,
) -> LPVModel:
    """A toy LPV family with the plant's orders of magnitude (tests, benchmarks).

    Steady states are affine in power and theta: the depth is ``target_depth`` at
    125 W and theta = 600 K, grows by ``depth_gain`` m per W and by ``theta_gain`` m
    per K (a hotter part melts deeper, so it needs less power). The pole of the depth
    and the depth-length coupling also vary with theta, so interpolation matters.

    :param thetas: scheduling points, K (default 7 points over 300-900 K).
    :return: an :class:`LPVModel` with ``metadata["synthetic"] = True``.
    """
    th = np.linspace(300.0, 900.0, 7) if thetas is None else np.asarray(thetas, dtype=float)
    A = np.empty((th.size, 2, 2))
    B = np.empty((th.size, 2))
    c = np.empty((th.size, 2))
    u_ref = 125.0
    for k, t in enumerate(th):
        s = (t - 300.0) / 600.0
        A[k] = [[0.55 + 0.15 * s, 0.02], [0.45 - 0.1 * s, 0.7]]
        eye_minus_a = np.eye(2) - A[k]
        x_ss = np.array(
            [target_depth + theta_gain * (t - 600.0), 4.0 * target_depth + 0.05e-6 * (t - 600.0)]
        )
        gain = np.array([depth_gain, 1.2e-6])  # steady-state gain dx_ss/du, m/W
        B[k] = eye_minus_a @ gain
        c[k] = eye_minus_a @ x_ss - B[k] * u_ref
    meta = {"synthetic": True, "fidelity": "synthetic", "code_version": code_version()}
    meta.update(metadata or {})
    return LPVModel(th, A, B, c, meta)
