"""The RL agent: a trained policy (:mod:`agents.rl.policy_files`) behind the
``act(observation, info) -> power`` call of the MPC and open-loop agents."""

from __future__ import annotations

import numbers
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from agents.base import BaseAgent
from agents.rl.policy_files import (
    ALGOS,
    DEFAULT_POLICY_DIR,
    MODEL_FILE,
    NETWORK_FILE,
    NORM_FILE,
    WEIGHTS_FILE,
    _load_network,
    _obs_size,
    _policy_dir,
    _sb3_layers,
    load_normalization,
)
from agents.rl.wrappers import (
    THETA_HIGH,
    control_features,
    knots_to_profile,
    layer_features,
    nominal_base,
    residual_profile,
)
from lpbf_env.config import ProcessConfig


def _load_sb3(model_path: Path, algo: str):
    """SB3's own loader (unpickles ``model.zip``: trusted files only)."""
    from stable_baselines3 import PPO, SAC

    cls = {"sac": SAC, "ppo": PPO}.get(algo)
    if cls is None:
        raise ValueError(f"policy metadata field 'algo'={algo!r}; expected one of {ALGOS}")
    if not model_path.is_file():
        raise FileNotFoundError(f"SB3 model file {model_path} not found")
    try:
        return cls.load(model_path, device="cpu")
    except Exception as exc:  # SB3 raises many kinds on a corrupt archive
        raise ValueError(f"{model_path} is not a valid SB3 {algo.upper()} model "
                         f"({type(exc).__name__}: {exc})") from exc


def _check_number(field: str, value: Any, integer: bool = False) -> float:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
    if not ok or not np.isfinite(float(value)) or (integer and float(value) != int(value)):
        raise ValueError(f"info[{field!r}] = {value!r} must be a finite "
                         f"{'integer' if integer else 'number'}")
    return float(value)


class RLAgent(BaseAgent):
    """A trained policy behind the ``act(observation, info) -> power`` call.

    :param path: policy directory (or one of its files); ``None`` loads the shipped
        policy :data:`DEFAULT_POLICY_DIR`.
    :param n_controls: N the caller's env uses (default ``ProcessConfig().n_controls``).
    :param power_min, power_max: the caller's power bounds, W (default the
        ``ProcessConfig`` ones). A policy trained for another N or other bounds
        raises ``ValueError`` naming the field.
    :param trusted: read the network from SB3's ``model.zip`` with SB3's own loader,
        which unpickles it and so can run any code the file holds: **trusted files
        only** (your own training runs). Then :attr:`model` is the SB3 model. By
        default (False) nothing is unpickled: the network comes from ``policy.json``
        and ``policy.npz`` and ``model.zip`` is never opened.

    Every file is checked on load (``ValueError`` naming the file and the entry or
    field): the network against its description and the metadata, the weights and
    the statistics finite, the variance >= 0, the files from one save (sha256).

    ``act`` normalises ``[theta(, next_layer / n_layers)]`` with the saved statistics,
    takes the deterministic action of the policy (K values in [-1, 1]), maps it to
    K knot powers in W and interpolates them over ``info["next_mask"]``
    (:func:`agents.rl.wrappers.knots_to_profile`). It refuses (``ValueError``) an
    observation that is not a finite ``[theta]`` of shape (1,) in [0, 6000] K and an
    ``info`` whose ``next_mask`` is not N booleans (or 0/1) or whose ``next_layer``
    is not a non-negative integer; it never returns NaN. ``last`` holds the record of
    the last call (``solve_time_s``, ``power``, ``knots``), ``history`` all of them.
    """

    def __init__(self, path: str | os.PathLike | None = None, *, n_controls: int | None = None,
                 power_min: float | None = None, power_max: float | None = None,
                 trusted: bool = False, base: BaseAgent | None = None):
        defaults = ProcessConfig()
        self.path = Path(path) if path is not None else DEFAULT_POLICY_DIR
        d = _policy_dir(self.path)
        norm_path = d / NORM_FILE
        if not norm_path.is_file():
            raise FileNotFoundError(
                f"normalisation statistics file {norm_path} not found; a policy directory "
                f"holds {NETWORK_FILE}, {WEIGHTS_FILE} and {NORM_FILE} (train one with "
                "`python scripts/run/train_rl.py`)")
        stats = load_normalization(norm_path)  # metadata checked, shapes those of the input
        meta = stats["metadata"]
        n_obs = _obs_size(meta)
        self.metadata = meta
        expected = {"n_controls": n_controls if n_controls is not None else defaults.n_controls,
                    "power_min": power_min if power_min is not None else defaults.power_min,
                    "power_max": power_max if power_max is not None else defaults.power_max}
        for key, want in expected.items():
            if not np.isclose(float(meta[key]), float(want)):
                raise ValueError(f"policy {self.path} was trained for {key}={meta[key]}, "
                                 f"but {key}={want} was asked for")
        self.n_controls = int(meta["n_controls"])
        self.power_min, self.power_max = float(meta["power_min"]), float(meta["power_max"])
        self.n_knots = int(meta["n_knots"])
        self.n_layers = int(meta["n_layers"])
        self._set_recipe(meta, base)
        self._mean = stats["mean"]
        self._std = np.sqrt(stats["var"] + stats["epsilon"])
        self._clip = stats["clip_obs"]
        self.trusted = bool(trusted)
        self.model = None
        if self.trusted:
            self.model = _load_sb3(d / MODEL_FILE, str(meta["algo"]))
            obs_shape = tuple(self.model.observation_space.shape)
            act_shape = tuple(self.model.action_space.shape)
            if obs_shape != (n_obs,):
                raise ValueError(f"{d / MODEL_FILE}: observation shape {obs_shape} does not "
                                 f"match the metadata ({n_obs},)")
            if act_shape != (self.n_knots,):
                raise ValueError(f"{d / MODEL_FILE}: action shape {act_shape} does not match "
                                 f"n_knots={self.n_knots}")
            self.model.policy.set_training_mode(False)
            activation, lin, out_act = _sb3_layers(self.model)
            linears = [(w.astype(np.float64), b.astype(np.float64)) for _, w, b in lin]
        else:
            activation, linears, out_act, desc = _load_network(d, str(meta["algo"]), n_obs,
                                                                self.n_knots)
            sums = desc["sha256"]
            if sums[NORM_FILE] != stats["sha256"]:
                raise ValueError(f"{norm_path}: sha256 {stats['sha256'][:12]}... differs from "
                                 f"the one in {d / NETWORK_FILE} ({str(sums[NORM_FILE])[:12]}"
                                 "...): the files are not from one save")
        self._layers: list[tuple[str, np.ndarray | None, np.ndarray | None]] = []
        for i, (w, b) in enumerate(linears):
            self._layers.append(("linear", w, b))
            act = activation if i < len(linears) - 1 else out_act
            if act != "identity":
                self._layers.append((act, None, None))
        self.last: dict[str, Any] = {}
        self.history: list[dict[str, Any]] = []

    def _set_recipe(self, meta: Mapping[str, Any], base: BaseAgent | None) -> None:
        """The policy's input and output form from its metadata (see docs/rl.md)."""
        self.mask_in_obs = bool(meta.get("mask_in_obs", False))
        self.layer_in_obs = bool(meta.get("layer_in_obs", True))
        self.features = str(meta.get("features", "layer"))
        if self.features not in ("layer", "control"):
            raise ValueError(f"policy {self.path}: metadata field 'features'="
                             f"{self.features!r}; expected 'layer' or 'control'")
        self.target_depth = float(meta.get("target_depth", ProcessConfig().target_depth))
        span = meta.get("residual_span_W")
        self.residual_span = None if span is None else _check_number("residual_span_W", span)
        self._base = base

    @property
    def base(self) -> BaseAgent | None:
        """A residual policy's base agent (None for a plain policy). Without one given
        (``base=``, :meth:`from_env`): the default plant's ``nominal`` agent at the
        policy's target, built when first needed."""
        if self._base is None and self.residual_span is not None:
            from agents.nominal import NominalAgent

            self._base = NominalAgent(power_min=self.power_min, power_max=self.power_max,
                                      target_depth=self.target_depth)
        return self._base

    @base.setter
    def base(self, agent: BaseAgent | None) -> None:
        self._base = agent

    @classmethod
    def from_env(cls, env: Any, path: str | os.PathLike | None = None,
                 trusted: bool = False) -> RLAgent:
        """The policy for ``env``: its N and bounds checked against the policy's, and a
        residual policy's base agent (``nominal``) built for the env
        (:meth:`agents.nominal.NominalAgent.from_env`). Warns if the plant it was
        trained on has a newer version since (naming both)."""
        import warnings

        from lpbf_env.config import make_config
        from lpbf_env.versions import plant_version

        p = env.unwrapped.cfg.process
        agent = cls(path, n_controls=p.n_controls, power_min=p.power_min,
                    power_max=p.power_max, trusted=trusted)
        trained_on = agent.metadata.get("plant_version")
        if trained_on is not None:
            now = plant_version(make_config(**agent.metadata.get("env_kwargs", {})).fidelity)
            if trained_on != now:
                warnings.warn(f"policy {agent.path} was trained on plant version "
                              f"{trained_on!r}; that plant is now {now!r}", UserWarning,
                              stacklevel=2)
        if agent.features == "control" and not np.isclose(agent.target_depth, p.target_depth):
            raise ValueError(f"policy {agent.path} was trained for target_depth="
                             f"{agent.target_depth} m, the env's is {p.target_depth} m")
        if p.n_layers != agent.n_layers:
            warnings.warn(f"policy {agent.path} was trained on {agent.n_layers}-layer prints, "
                          f"the env prints {p.n_layers}: its layer-index input leaves the "
                          "range it saw", UserWarning, stacklevel=2)
        if agent.residual_span is not None:
            agent.base = nominal_base(env)
        return agent

    def reset(self) -> None:
        """Forget the print (the base agent's estimate, the history)."""
        if self._base is not None and hasattr(self._base, "reset"):
            self._base.reset()
        self.history = []
        self.last = {}

    def normalize(self, features: np.ndarray) -> np.ndarray:
        """``clip((x - mean) / sqrt(var + eps), -clip, clip)`` as ``VecNormalize`` does."""
        return np.clip((features - self._mean) / self._std, -self._clip,
                       self._clip).astype(np.float32)

    def policy_action(self, z: np.ndarray) -> np.ndarray:
        """Deterministic action in [-1, 1]^K of the normalised input ``z`` (NumPy forward
        pass of the policy network; :meth:`torch_action` is the same through torch)."""
        x = np.asarray(z, dtype=np.float64).reshape(-1)
        for kind, w, b in self._layers:
            if kind == "linear":
                x = w @ x + b
            elif kind == "relu":
                x = np.maximum(x, 0.0)
            else:
                x = np.tanh(x)
        return np.clip(x, -1.0, 1.0)

    def torch_action(self, z: np.ndarray) -> np.ndarray:
        """Deterministic action of SB3's own policy network (torch), for checks; needs an
        agent loaded with ``trusted=True``."""
        if self.model is None:
            raise RuntimeError("torch_action needs the SB3 model: load with trusted=True")
        import torch as th

        with th.no_grad():
            a = self.model.policy._predict(th.as_tensor(z.reshape(1, -1)), deterministic=True)
        return np.clip(a.numpy().reshape(-1).astype(np.float64), -1.0, 1.0)

    def check_inputs(self, observation: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        """Validate what :meth:`act` reads; return ``info["next_mask"]`` as bool (N,).

        :raises ValueError: naming the input: the observation not a finite real
            ``[theta]`` of shape (1,) in [0, 6000] K (the env's observation space);
            ``info`` not a mapping, ``next_mask`` missing, not of shape (N,), or not
            booleans / 0-1 values; ``next_layer`` (if the policy reads it) missing or
            not a non-negative integer.
        """
        try:
            obs = np.asarray(observation)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"observation is not an array ({exc})") from exc
        if obs.shape != (1,) or obs.dtype.kind not in "fiu":
            raise ValueError(f"observation has dtype {obs.dtype} shape {obs.shape}; expected "
                             "[theta] of shape (1,), K")
        theta = float(obs[0])
        if not (np.isfinite(theta) and 0.0 <= theta <= THETA_HIGH):
            raise ValueError(f"observation theta = {theta} K must be finite and in "
                             f"[0, {THETA_HIGH}] K")
        if not isinstance(info, Mapping):
            raise ValueError(f"info must be a mapping, got {type(info).__name__}")
        if "next_mask" not in info:
            raise ValueError("info has no 'next_mask' entry (the laser-on segments)")
        raw = np.asarray(info["next_mask"])
        if raw.shape != (self.n_controls,):
            raise ValueError(f"info['next_mask'] has shape {raw.shape}; policy {self.path} "
                             f"was trained for n_controls={self.n_controls}")
        if raw.dtype.kind != "b" and not (raw.dtype.kind in "fiu" and np.all((raw == 0)
                                                                            | (raw == 1))):
            raise ValueError(f"info['next_mask'] (dtype {raw.dtype}) must hold booleans or "
                             "0/1 values")
        if self.layer_in_obs:
            if "next_layer" not in info:
                raise ValueError("info has no 'next_layer' entry (the layer index the policy "
                                 "needs)")
            if _check_number("next_layer", info["next_layer"], integer=True) < 0:
                raise ValueError(f"info['next_layer'] = {info['next_layer']} must be >= 0")
        return raw.astype(bool)

    def act(self, observation: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        t0 = time.perf_counter()
        mask = self.check_inputs(observation, info)
        z = self.normalize(self.policy_input(observation, {**info, "next_mask": mask}))
        a = self.policy_action(z)
        if not np.all(np.isfinite(a)):  # finite weights can still overflow
            raise ValueError(f"policy {self.path} gave a non-finite action {a.tolist()}")
        power, knots = self.profile(a, observation, info, mask)
        self.last = {"solve_time_s": time.perf_counter() - t0, "power": power, "knots": knots}
        self.history.append(self.last)
        return power

    def policy_input(self, observation: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        """The policy's input before normalisation (its metadata's ``features``)."""
        if self.features == "control":
            return control_features(observation, info, self.n_layers, self.target_depth,
                                    self.power_min, self.power_max)
        return layer_features(observation, info, self.n_layers, self.mask_in_obs,
                              self.layer_in_obs)

    def profile(self, a: np.ndarray, observation: np.ndarray, info: Mapping[str, Any],
                mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(power W (N,), knots) of the policy's action ``a`` in [-1, 1]^K: K knot powers
        over the bounds, or, for a residual policy, the base agent's power plus
        ``residual_span_W`` times the knots."""
        if self.residual_span is not None:
            base = self.base.act(observation, info)
            knots = self.residual_span * np.clip(a, -1.0, 1.0)
            return residual_profile(base, a, mask, self.residual_span, self.power_min,
                                    self.power_max), knots
        knots = self.power_min + 0.5 * (a + 1.0) * (self.power_max - self.power_min)
        return knots_to_profile(knots, mask), knots

    def __repr__(self) -> str:
        return f"RLAgent({str(self.path)!r}, algo={self.metadata.get('algo')})"

