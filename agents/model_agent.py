"""What every agent built on the LPV model shares: the model of the env's plant, the
process settings, the laser-on sets, the offset-free bias estimate and the nominal
power.

Two agents build on it: :class:`agents.mpc.LPVMPCAgent` (the paper's MPC, which
shapes the power along the layer) and :class:`agents.nominal.NominalAgent` (the
model's steady-state power for the target at theta, constant over the layer: the
MPC without its shaping). Both are made for an env with ``from_env``, which takes
the shipped model of that env's plant (:func:`agents.lpv.shipped.select_model`: same
fidelity, dx, melt pool measure and plant version) or raises naming the field; an
explicit ``model=`` still works and warns, naming every field in which its
identification differs from the env.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from agents.base import BaseAgent
from agents.estimation import DEFAULT_NOISE, BiasKalman, BiasNoise
from agents.lpv import LPVModel
from agents.lpv.fast import layer_bias, model_at
from agents.lpv.model import steady_gain_offset
from agents.lpv.shipped import (
    PLANT_FIELDS,
    PROCESS_FIELDS,
    SHIPPED_DIR,
    VERSION_FIELDS,
    describe,
    model_mismatches,
    select_model,
)
from lpbf_env.config import ProcessConfig

DEFAULT_MODEL_PATH = SHIPPED_DIR / "lpv_thermal_dx7.npz"
"""The shipped LPV model of the thermal plant at dx = 7 um (the default env's)."""

ESTIMATORS = ("kalman", "off")
"""``"kalman"``: the bias filter of :mod:`agents.estimation`; ``"off"``: no estimate."""

MAX_HISTORY = 10_000
"""Records kept in ``history`` (the oldest go first): a bounded memory for an agent
that is never reset."""


class ModelMismatchWarning(UserWarning):
    """An agent runs on a plant its LPV model was not identified on."""


def load_model(path: str | Path | None = None) -> LPVModel:
    """The LPV model in ``path`` (default :data:`DEFAULT_MODEL_PATH`), with a clear
    message if the file is missing."""
    p = Path(path) if path is not None else DEFAULT_MODEL_PATH
    if not p.exists():
        raise FileNotFoundError(
            f"LPV model file {p} not found; produce it with `python scripts/run/identify.py` "
            "or pass model=LPVModel(...)")
    return LPVModel.load(p)


def model_noise(model: LPVModel) -> BiasNoise:
    """The bias noise figures of ``model`` (its ``metadata["bias_noise"]``), else
    :data:`agents.estimation.DEFAULT_NOISE`."""
    raw = model.metadata.get("bias_noise")
    return DEFAULT_NOISE if raw is None else BiasNoise.from_dict(raw, "model bias_noise")


class ModelAgent(BaseAgent):
    """Base of the agents that plan on an :class:`LPVModel` (module docstring).

    :param model: the LPV model, or a path to its ``.npz``; None: :data:`DEFAULT_MODEL_PATH`.
    :param target_depth: d_ref, m (default ``ProcessConfig.target_depth``, 30 um).
    :param power_min, power_max: u_min, u_max, W (default the env's 100 and 150 W).
    :param estimator: ``"kalman"`` (default) or ``"off"`` (:data:`ESTIMATORS`).
    :param noise: the filter's noise figures (default the model's, :func:`model_noise`).
    :param layer_thickness: m, the depth the nominal power must melt through.
    :param horizon: N, segments per layer (default 40).
    :param masks: optional (n_layers, N) bool laser-on sets, used when an ``info``
        carries no ``next_mask`` (then ``info["next_layer"]`` indexes them).
    """

    name = "model agent"

    def __init__(self, model: LPVModel | str | Path | None = None,
                 target_depth: float | None = None, power_min: float | None = None,
                 power_max: float | None = None, estimator: str = "kalman", *,
                 noise: BiasNoise | None = None, layer_thickness: float | None = None,
                 horizon: int | None = None, masks: np.ndarray | None = None) -> None:
        proc = ProcessConfig()
        if model is None or isinstance(model, str | Path):
            model = load_model(model)
        if not isinstance(model, LPVModel):
            raise TypeError(f"model must be an LPVModel or a path, got {type(model).__name__}")
        self.model = model
        self.power_min = float(proc.power_min if power_min is None else power_min)
        self.power_max = float(proc.power_max if power_max is None else power_max)
        if not 0.0 < self.power_min < self.power_max:
            raise ValueError(f"need 0 < power_min < power_max, got {self.power_min}, "
                             f"{self.power_max}")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator={estimator!r}; choose one of {ESTIMATORS}")
        self.estimator = estimator
        self.noise = model_noise(model) if noise is None else noise
        self.bias = BiasKalman(self.noise)
        self.layer_thickness = float(proc.layer_thickness if layer_thickness is None
                                     else layer_thickness)
        if not self.layer_thickness > 0.0:
            raise ValueError(f"layer_thickness={self.layer_thickness} m must be positive")
        self.horizon = int(proc.n_controls if horizon is None else horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon={self.horizon} must be at least 1")
        n_model = model.metadata.get("n_controls")
        if n_model is not None and int(n_model) != self.horizon:
            raise ValueError(f"horizon={self.horizon} but the model was identified with "
                             f"n_controls={n_model} segments per layer")
        self.masks = None if masks is None else np.asarray(masks, dtype=bool)
        if self.masks is not None and (self.masks.ndim != 2
                                       or self.masks.shape[1] != self.horizon):
            raise ValueError(f"masks must have shape (n_layers, {self.horizon}), "
                             f"got {self.masks.shape}")
        d_ref = float(proc.target_depth if target_depth is None else target_depth)
        if not d_ref > 0.0:
            raise ValueError(f"target_depth={d_ref} m must be positive")
        self._target_depth = d_ref
        self.mismatches: list[tuple[str, Any, Any]] = []
        """Fields in which the model's identification and the env of :meth:`from_env`
        differ (field, model's value, env's value); empty for a matching model."""
        self.last: dict[str, Any] = {}
        self.history: list[dict[str, Any]] = []
        self._pending: dict[str, Any] | None = None
        self._layer = 0
        # the knots as contiguous arrays for the compiled model pieces (agents.lpv.fast)
        self._knots = tuple(np.ascontiguousarray(a, dtype=np.float64)
                            for a in (model.thetas, model.A, model.B, model.c))
        self._all_on = np.ones(self.horizon, dtype=bool)
        # compile (or load from the Numba cache) the per-layer pieces now, not in a layer
        zeros = np.zeros(self.horizon)
        layer_bias(*self._knots, float(model.thetas[0]), zeros, zeros, self._all_on, True)
        self.nominal_power(float(model.thetas[0]))

    # ----------------------------------------------------------------- construction

    @classmethod
    def _env_settings(cls, env: Any) -> dict[str, Any]:
        base = getattr(env, "unwrapped", env)
        cfg = getattr(base, "cfg", None)
        if cfg is None:
            raise TypeError(f"{type(env).__name__} has no lpbf-gym configuration (cfg)")
        p = cfg.process
        geometry = getattr(base, "geometry", None)
        masks = None if geometry is None else np.asarray(geometry.masks, dtype=bool)
        return {"target_depth": p.target_depth, "power_min": p.power_min,
                "power_max": p.power_max, "layer_thickness": p.layer_thickness,
                "horizon": p.n_controls, "masks": masks}

    @classmethod
    def from_env(cls, env: Any, model: LPVModel | str | Path | None = None,
                 **kwargs: Any) -> ModelAgent:
        """The agent of ``env``: N, power bounds, target depth, layer thickness and the
        geometry's masks from its configuration, and the model of its plant.

        :param model: None (default): the shipped model whose fidelity, dx, melt pool
            measure and plant version match the env's, else one of an earlier version of
            the same plant with a :class:`ModelMismatchWarning` naming both versions
            (``ValueError`` naming the field if none matches fidelity, dx and measure,
            :func:`agents.lpv.shipped.select_model`); a model or path: used as given,
            with a :class:`ModelMismatchWarning` naming every field in which it differs
            from the env (its plant, or the layer thickness and absorptivity it was
            identified at), also kept in ``agent.mismatches``.
        """
        if model is None:
            _, model = select_model(env)
        agent = cls(model=model, **{**cls._env_settings(env), **kwargs})
        agent.mismatches = model_mismatches(agent.model, env)
        if (agent.estimator == "kalman" and "noise" not in kwargs
                and "bias_noise" not in agent.model.metadata):
            warnings.warn(f"{cls.__name__}: the LPV model carries no measured bias_noise; "
                          "the filter uses DEFAULT_NOISE, the thermal dx = 7 um model's "
                          "figures (scripts/studies/estimator_noise.py measures them for "
                          "this plant)", UserWarning, stacklevel=2)
        if agent.mismatches:
            warnings.warn(f"{cls.__name__}: the LPV model was not identified on this env's "
                          f"plant and process: {describe(agent.mismatches)}",
                          ModelMismatchWarning, stacklevel=2)
        return agent

    def _settings_pairs(self, env: Any) -> dict[str, tuple[Any, Any]]:
        p = getattr(env, "unwrapped", env).cfg.process
        return {"n_controls": (p.n_controls, self.horizon),
                "power_min": (p.power_min, self.power_min),
                "power_max": (p.power_max, self.power_max),
                "target_depth": (p.target_depth, self._target_depth),
                "layer_thickness": (p.layer_thickness, self.layer_thickness)}

    def check_env(self, env: Any) -> list[tuple[str, Any, Any]]:
        """Compare the agent with ``env``.

        :raises ValueError: naming every setting in which they differ (N, bounds, target
            depth, layer thickness and, for the MPC, the weights), and every plant field
            (fidelity, dx, melt pool measure) in which the model's identification
            differs from the env's plant.
        :return: the plant version (a model of an earlier version of the same plant)
            and the process conditions (layer thickness, absorptivity) in which the
            model's identification differs from the env: a mismatch, not an error.
        """
        bad = [f"{k}: env {a!r}, agent {b!r}" for k, (a, b) in self._settings_pairs(env).items()
               if a != b]
        plant = [m for m in model_mismatches(self.model, env, PLANT_FIELDS)
                 if m[0] not in VERSION_FIELDS]
        if plant:
            bad.append("model of another plant (" + describe(plant) + ")")
        if bad:
            raise ValueError(f"the agent does not match the env (build it with "
                             f"{type(self).__name__}.from_env): " + "; ".join(bad))
        return model_mismatches(self.model, env, VERSION_FIELDS + PROCESS_FIELDS)

    def set_noise(self, noise: BiasNoise) -> None:
        """Use other noise figures for the bias filter (it restarts from its prior)."""
        if not isinstance(noise, BiasNoise):
            raise TypeError(f"noise must be a BiasNoise, got {type(noise).__name__}")
        self.noise = noise
        self.bias = BiasKalman(noise)

    # ----------------------------------------------------------------- properties

    @property
    def target_depth(self) -> float:
        """d_ref, m."""
        return self._target_depth

    @target_depth.setter
    def target_depth(self, value: float) -> None:
        value = float(value)
        if not value > 0.0:
            raise ValueError(f"target_depth={value} m must be positive")
        self._target_depth = value

    @property
    def disturbance(self) -> float:
        """The bias estimate the next plan uses, m (0 with the estimator off)."""
        return self.bias.estimate if self.estimator == "kalman" else 0.0

    @property
    def lit_form(self) -> bool:
        """Each lit run starts from x = 0 (the model's identification form)."""
        return True

    # ----------------------------------------------------------------- shared work

    def reset(self) -> None:
        """Forget the print: bias estimate (back to its prior), pending layer, history."""
        self.bias.reset()
        self._pending = None
        self._layer = 0
        self.history = []
        self.last = {}

    def nominal_power(self, theta: float) -> float:
        """Constant power (W) whose model steady-state depth at ``theta`` (K), with the
        current bias estimate, is d_ref; clipped to the bounds, raised to u_max if the
        model's steady depth at that power stays below the layer thickness (it would not
        melt through the new layer)."""
        A, B, c, _ = model_at(*self._knots, float(theta))
        c[0] += self.disturbance
        gain, offset = steady_gain_offset(A, B, c)
        u = (self._target_depth - offset) / gain if gain > 0 else self.power_max
        u = min(max(u if math.isfinite(u) else self.power_max, self.power_min),
                self.power_max)
        # melt-through is judged on the depth the layer settles at (a run starts from
        # x = 0, so its mean lies below the steady depth whatever the power)
        if gain * u + offset < self.layer_thickness * (1.0 - 1e-9):
            u = self.power_max
        return float(u)

    def _begin(self, observation: np.ndarray, info: Mapping[str, Any] | None
               ) -> tuple[float, np.ndarray]:
        """theta and mask of the layer to plan, after the estimate took the layer ``info``
        reports."""
        theta = self.check_observation(observation, type(self).__name__)
        mask = self._mask(info)
        self._update_estimate(info)
        return theta, mask

    def _clamped(self, theta: float) -> bool:
        """theta (K) lies outside the model's knots (its edge model is used)."""
        th = self._knots[0]
        return bool(theta < th[0] or theta > th[-1])

    def _finish(self, rec: dict[str, Any], theta: float, mask: np.ndarray) -> None:
        self._pending = {"theta": theta, "mask": mask, "layer": self._layer}
        self._layer += 1
        self.last = rec
        self.history.append(rec)
        if len(self.history) > MAX_HISTORY:
            del self.history[:len(self.history) - MAX_HISTORY]

    def _update_estimate(self, info: Mapping[str, Any] | None) -> None:
        """One filter update from the layer ``info`` reports (the one planned last)."""
        pending, self._pending = self._pending, None
        if (self.estimator == "off" or pending is None or info is None
                or info.get("depth") is None or info.get("power") is None):
            return
        depth = self._trace(info, "depth")
        power = self._trace(info, "power")
        theta = pending["theta"] if info.get("theta") is None else self._scalar(info, "theta")
        if not (math.isfinite(theta) and theta > 0.0):
            raise ValueError(f"{type(self).__name__}: info['theta']={theta} K is not a "
                             "finite absolute temperature")
        if pending["layer"] < self.noise.skip_layers:
            return
        measured, ok = layer_bias(*self._knots, float(theta), power, depth, pending["mask"],
                                  self.lit_form)
        if ok:
            self.bias.update(measured)

    def _trace(self, info: Mapping[str, Any], key: str) -> np.ndarray:
        """``info[key]``, a per-segment trace of the layer just printed, as float (N,);
        ``ValueError`` if it is not N finite numbers."""
        who = type(self).__name__
        try:
            arr = np.asarray(info[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{who}: info[{key!r}] is not numeric") from None
        if arr.shape != (self.horizon,):
            raise ValueError(f"{who}: info[{key!r}] has shape {arr.shape}, expected "
                             f"({self.horizon},)")
        # a NaN or an infinity makes the sum non-finite (finite depths and powers cannot
        # overflow it), which is cheaper to test than every entry
        if not math.isfinite(float(arr.sum())):
            raise ValueError(f"{who}: info[{key!r}] holds non-finite values")
        return arr

    def _scalar(self, info: Mapping[str, Any], key: str) -> float:
        who = type(self).__name__
        try:
            arr = np.asarray(info[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{who}: info[{key!r}] is not numeric") from None
        if arr.size != 1:
            raise ValueError(f"{who}: info[{key!r}] must be one number, got shape "
                             f"{arr.shape}")
        return float(arr.reshape(-1)[0])

    def _mask(self, info: Mapping[str, Any] | None) -> np.ndarray:
        who = type(self).__name__
        try:
            mask = self.check_mask(info, self.horizon, who)
        except ValueError as exc:
            raise ValueError(f"{exc} (build the agent with {who}.from_env(env))") from None
        if mask is None and self.masks is not None and info is not None \
                and info.get("next_layer") is not None:
            layer = self._scalar(info, "next_layer")
            if layer != int(layer) or layer < 0:
                raise ValueError(f"{who}: info['next_layer']={layer} is not a layer index")
            if int(layer) < self.masks.shape[0]:
                mask = self.masks[int(layer)].copy()
        return np.ones(self.horizon, dtype=bool) if mask is None else mask


__all__ = ["DEFAULT_MODEL_PATH", "ESTIMATORS", "MAX_HISTORY", "ModelAgent",
           "ModelMismatchWarning", "load_model", "model_noise"]
