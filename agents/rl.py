"""Reinforcement-learning baseline: stable-baselines3 PPO and SAC on the layer-to-layer env.

Training (:func:`train`, ``scripts/train_rl.py``) follows the rl-zoo3 recipe: the
hyperparameters come from a YAML file in the rl-zoo3 format
(``agents/hyperparams/{sac,ppo}.yml``, one entry per env id), the envs run in
``SubprocVecEnv`` processes started with ``spawn``, each inside a ``Monitor``;
observations are normalised by ``VecNormalize``; an evaluation callback prints
held-apart seeds and records the RMS depth error of layers 3-10; checkpoints are
written as training goes (a run can be resumed) and TensorBoard logs beside them.

What the policy sees and does (:mod:`agents.wrappers`): observation
``[theta, layer / n_layers]``, action K knot powers rescaled to [-1, 1]
(``RescaleAction``) and interpolated over the next layer's laser-on segments.

A trained policy is a directory holding

* ``model.zip``: the SB3 model;
* ``normalization.npz``: the ``VecNormalize`` observation statistics (mean, var,
  count, clip, epsilon) and a JSON ``metadata`` block: algorithm, env id, env and
  wrapper settings, N, power bounds, the YAML entry, the git revision, seeds,
  environment steps and wall time of training;
* ``hyperparams.yml``: the YAML entry it was trained with.

:class:`RLAgent` loads one (by default the shipped ``agents/data/rl``) and answers
``act(observation, info)`` like the MPC and open-loop agents.
"""

from __future__ import annotations

import ast
import copy
import datetime as _dt
import json
import os
import shutil
import subprocess
import tempfile
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import lpbf_env  # noqa: F401  (registers the envs)
from agents.base import BaseAgent
from agents.wrappers import KnotPowerAction, LayerObservation, knots_to_profile, layer_features
from lpbf_env.config import ProcessConfig
from lpbf_env.warmup import warm_kernels

DEFAULT_POLICY_DIR = Path(__file__).resolve().parent / "data" / "rl"
"""The shipped policy (SAC on the brick)."""

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
"""rl-zoo3-format YAML files, one per algorithm."""

ALGOS = ("sac", "ppo")

MODEL_FILE = "model.zip"
NORM_FILE = "normalization.npz"
YAML_FILE = "hyperparams.yml"

# Keys of an rl-zoo3 entry that are not keyword arguments of the SB3 algorithm.
_ZOO_KEYS = ("n_envs", "n_timesteps", "policy", "normalize", "env_wrapper", "env_kwargs",
             "policy_kwargs")
_WRAPPERS = {"agents.wrappers.KnotPowerAction": "n_knots",
             "agents.wrappers.LayerObservation": "mask_in_obs"}


# --------------------------------------------------------------------------- small helpers


def git_revision(repo: str | os.PathLike | None = None) -> str:
    """``git describe --always --dirty`` of the source tree, or ``"unknown"``."""
    cwd = Path(repo) if repo is not None else Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"],
                             cwd=cwd, capture_output=True, text=True, timeout=10, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _atomic_savez(path: Path, **arrays: Any) -> None:
    """``np.savez`` to a temporary name in the same directory, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    os.close(fd)
    np.savez(tmp, **arrays)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; a shipped file must be world-readable
    os.replace(tmp, path)


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _literal_call(text: str) -> dict[str, Any]:
    """Parse an rl-zoo3 string such as ``"dict(net_arch=[64, 64])"`` or ``"{'a': 1}"``
    without ``eval``: only literals inside ``dict(...)`` or ``{...}`` are accepted."""
    node = ast.parse(text.strip(), mode="eval").body
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict":
        if node.args:
            raise ValueError(f"{text!r}: only keyword arguments are supported in dict(...)")
        return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords}
    value = ast.literal_eval(node)
    if not isinstance(value, dict):
        raise ValueError(f"{text!r} is not a dict")
    return value


# --------------------------------------------------------------------------- hyperparameters


def load_hyperparams(path: str | os.PathLike, env_id: str) -> dict[str, Any]:
    """The entry for ``env_id`` of an rl-zoo3-format YAML file, as a plain dict."""
    import yaml

    path = Path(path)
    with open(path) as fh:
        table = yaml.safe_load(fh)
    if not isinstance(table, dict) or env_id not in table:
        keys = list(table) if isinstance(table, dict) else []
        raise ValueError(f"{path}: no entry for env id {env_id!r} (entries: {keys})")
    return copy.deepcopy(table[env_id])


def parse_hyperparams(hp: Mapping[str, Any]) -> dict[str, Any]:
    """Split an rl-zoo3 entry into the pieces :func:`train` needs.

    Returns a dict with ``n_envs``, ``n_timesteps``, ``policy``, ``normalize``
    (kwargs of ``VecNormalize``), ``wrapper`` (kwargs of :func:`wrap_env`),
    ``env_kwargs`` (of ``gym.make``) and ``algo_kwargs`` (of the SB3 class,
    ``policy_kwargs`` parsed).
    """
    hp = dict(hp)
    normalize = hp.get("normalize", False)
    if isinstance(normalize, str):
        normalize = _literal_call(normalize)
    elif normalize is True:
        normalize = {"norm_obs": True, "norm_reward": True}
    elif not normalize:
        normalize = {}
    wrapper: dict[str, Any] = {}
    for item in hp.get("env_wrapper") or []:
        name, kwargs = (item, {}) if isinstance(item, str) else next(iter(item.items()))
        if name not in _WRAPPERS:
            raise ValueError(f"env_wrapper {name!r} is not supported; use {list(_WRAPPERS)}")
        wrapper.update(kwargs or {})
    algo_kwargs = {k: v for k, v in hp.items() if k not in _ZOO_KEYS}
    pk = hp.get("policy_kwargs")
    if pk:
        algo_kwargs["policy_kwargs"] = _literal_call(pk) if isinstance(pk, str) else dict(pk)
    return {"n_envs": int(hp.get("n_envs", 1)), "n_timesteps": int(float(hp["n_timesteps"])),
            "policy": hp.get("policy", "MlpPolicy"), "normalize": normalize,
            "wrapper": wrapper, "env_kwargs": dict(hp.get("env_kwargs") or {}),
            "algo_kwargs": algo_kwargs}


# --------------------------------------------------------------------------- envs


def wrap_env(env: gym.Env, n_knots: int = 4, mask_in_obs: bool = False,
             layer_in_obs: bool = True) -> gym.Env:
    """``LayerObservation(RescaleAction(KnotPowerAction(env, n_knots), -1, 1))``."""
    env = KnotPowerAction(env, n_knots=n_knots)
    ones = np.ones(env.action_space.shape, dtype=np.float32)
    env = gym.wrappers.RescaleAction(env, -ones, ones)
    return LayerObservation(env, mask_in_obs=mask_in_obs, layer_in_obs=layer_in_obs)


def make_base_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> gym.Env:
    """``gym.make(env_id, max_episode_steps=n_layers, **env_kwargs)``."""
    kw = dict(env_kwargs or {})
    return gym.make(env_id, max_episode_steps=int(kw.get("n_layers", 10)), **kw)


def _make_monitored(env_id: str, env_kwargs: dict, wrapper: dict, monitor_file: str | None):
    # Module-level so that SubprocVecEnv can pickle it for spawned processes.
    import torch

    torch.set_num_threads(1)
    from stable_baselines3.common.monitor import Monitor

    return Monitor(wrap_env(make_base_env(env_id, env_kwargs), **wrapper), filename=monitor_file)


def make_vec_env(env_id: str, env_kwargs: Mapping[str, Any], wrapper: Mapping[str, Any],
                 n_envs: int, seed: int, monitor_dir: Path | None = None):
    """``n_envs`` monitored, wrapped envs; ``SubprocVecEnv`` (spawn) if ``n_envs > 1``.

    Env ``i`` is first reset with seed ``seed + i`` and then draws every later
    print from its own generator, so a run is reproducible from ``seed``.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [partial(_make_monitored, env_id, dict(env_kwargs), dict(wrapper),
                   str(monitor_dir / f"{i}") if monitor_dir is not None else None)
           for i in range(n_envs)]
    if monitor_dir is not None:
        monitor_dir.mkdir(parents=True, exist_ok=True)
    if n_envs > 1:
        # the subprocesses would compile the plant at the same time (lpbf_env.warmup)
        warm_kernels([env_kwargs])
    venv = SubprocVecEnv(fns, start_method="spawn") if n_envs > 1 else DummyVecEnv(fns)
    venv.seed(seed)
    return venv


# --------------------------------------------------------------------------- saving / loading


def save_policy(model, obs_rms, clip_obs: float, epsilon: float, out: str | os.PathLike,
                metadata: Mapping[str, Any], hyperparams: Mapping[str, Any] | None = None) -> Path:
    """Write ``model.zip``, ``normalization.npz`` (+ metadata) and ``hyperparams.yml``."""
    import yaml

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out, prefix=".model.", suffix=".zip")
    os.close(fd)
    model.save(tmp)
    os.chmod(tmp, 0o644)
    os.replace(tmp, out / MODEL_FILE)
    meta = dict(metadata)
    meta.setdefault("saved_utc", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    _atomic_savez(out / NORM_FILE, mean=np.asarray(obs_rms.mean, dtype=np.float64),
                  var=np.asarray(obs_rms.var, dtype=np.float64),
                  count=np.float64(obs_rms.count), clip_obs=np.float64(clip_obs),
                  epsilon=np.float64(epsilon),
                  metadata=np.array(json.dumps(meta, sort_keys=True, default=str)))
    if hyperparams is not None:
        _atomic_write_text(out / YAML_FILE, yaml.safe_dump(
            {meta.get("env_id", "env"): dict(hyperparams)}, sort_keys=True))
    return out


def _policy_files(path: str | os.PathLike) -> tuple[Path, Path]:
    p = Path(path)
    if p.is_dir():
        model, norm = p / MODEL_FILE, p / NORM_FILE
    elif p.suffix == ".zip":
        model, norm = p, p.with_name(NORM_FILE)
    else:
        raise ValueError(f"policy path {p} must be a policy directory or its {MODEL_FILE}")
    for f, what in ((model, "SB3 model"), (norm, "normalisation statistics")):
        if not f.is_file():
            raise FileNotFoundError(
                f"{what} file {f} not found; a policy directory holds {MODEL_FILE} and "
                f"{NORM_FILE} (train one with `python scripts/train_rl.py`)")
    return model, norm


def load_normalization(path: str | os.PathLike) -> dict[str, Any]:
    """Statistics and metadata of a ``normalization.npz``; ``ValueError`` if malformed."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            stats = {k: z[k] for k in ("mean", "var", "count", "clip_obs", "epsilon")}
            meta = json.loads(str(z["metadata"]))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not a valid normalisation file ({exc})") from exc
    stats["metadata"] = meta
    return stats


def _load_sb3(model_path: Path, algo: str):
    from stable_baselines3 import PPO, SAC

    cls = {"sac": SAC, "ppo": PPO}.get(algo)
    if cls is None:
        raise ValueError(f"policy metadata field 'algo'={algo!r}; expected one of {ALGOS}")
    try:
        return cls.load(model_path, device="cpu")
    except Exception as exc:  # SB3 raises many kinds on a corrupt archive
        raise ValueError(f"{model_path} is not a valid SB3 {algo.upper()} model "
                         f"({type(exc).__name__}: {exc})") from exc


def _numpy_layers(model) -> list[tuple[str, np.ndarray | None, np.ndarray | None]]:
    """The deterministic actor of an SB3 SAC or PPO MLP policy as a list of NumPy layers.

    SAC: ``actor.latent_pi`` then ``actor.mu`` then tanh (the squashing);
    PPO: ``mlp_extractor.policy_net`` then ``action_net`` (the mean, clipped by the caller).
    A torch call costs about 0.1-0.2 ms per action; this costs a few microseconds.
    """
    import torch.nn as nn

    pol = model.policy
    if hasattr(pol, "actor"):  # SAC
        if getattr(pol.actor, "use_sde", False):
            raise ValueError("gSDE policies are not supported by RLAgent")
        mods = list(pol.actor.latent_pi) + [pol.actor.mu, nn.Tanh()]
    else:  # PPO (ActorCriticPolicy)
        mods = list(pol.mlp_extractor.policy_net) + [pol.action_net]
    layers: list[tuple[str, np.ndarray | None, np.ndarray | None]] = []
    for m in mods:
        if isinstance(m, nn.Linear):
            layers.append(("linear", m.weight.detach().double().numpy().copy(),
                           m.bias.detach().double().numpy().copy()))
        elif isinstance(m, nn.ReLU):
            layers.append(("relu", None, None))
        elif isinstance(m, nn.Tanh):
            layers.append(("tanh", None, None))
        else:
            raise ValueError(f"policy layer {type(m).__name__} is not supported by RLAgent")
    return layers


class RLAgent(BaseAgent):
    """A trained SB3 policy behind the ``act(observation, info) -> power`` call.

    :param path: policy directory (or its ``model.zip``); ``None`` loads the
        shipped policy :data:`DEFAULT_POLICY_DIR`.
    :param n_controls: N the caller's env uses (default ``ProcessConfig().n_controls``).
    :param power_min, power_max: the caller's power bounds, W (default the
        ``ProcessConfig`` ones). A policy trained for another N or other bounds
        raises ``ValueError`` naming the field.

    ``act`` normalises ``[theta, next_layer / n_layers]`` with the saved statistics,
    takes the deterministic action of the policy (K values in [-1, 1]), maps it to
    K knot powers in W and interpolates them over ``info["next_mask"]``
    (:func:`agents.wrappers.knots_to_profile`). ``last`` holds the record of the
    last call (``solve_time_s``, ``power``, ``knots``), ``history`` all of them.
    """

    def __init__(self, path: str | os.PathLike | None = None, *, n_controls: int | None = None,
                 power_min: float | None = None, power_max: float | None = None):
        import torch

        defaults = ProcessConfig()
        self.path = Path(path) if path is not None else DEFAULT_POLICY_DIR
        model_path, norm_path = _policy_files(self.path)
        stats = load_normalization(norm_path)
        meta = stats["metadata"]
        self.metadata = meta
        for key in ("algo", "n_controls", "power_min", "power_max", "n_knots", "n_layers"):
            if key not in meta:
                raise ValueError(f"{norm_path}: metadata has no field {key!r}")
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
        self.mask_in_obs = bool(meta.get("mask_in_obs", False))
        self.layer_in_obs = bool(meta.get("layer_in_obs", True))
        self._mean = stats["mean"].astype(np.float64)
        self._std = np.sqrt(stats["var"].astype(np.float64) + float(stats["epsilon"]))
        self._clip = float(stats["clip_obs"])
        self.model = _load_sb3(model_path, str(meta["algo"]))
        n_obs = 1 + int(self.layer_in_obs) + (self.n_controls if self.mask_in_obs else 0)
        obs_shape = tuple(self.model.observation_space.shape)
        act_shape = tuple(self.model.action_space.shape)
        if obs_shape != (n_obs,) or self._mean.shape != (n_obs,):
            raise ValueError(f"policy {self.path}: observation shape {obs_shape} and statistics "
                             f"shape {self._mean.shape} do not match the metadata ({n_obs},)")
        if act_shape != (self.n_knots,):
            raise ValueError(f"policy {self.path}: action shape {act_shape} does not match "
                             f"n_knots={self.n_knots}")
        self._torch = torch
        self.model.policy.set_training_mode(False)
        self._layers = _numpy_layers(self.model)
        self.last: dict[str, Any] = {}
        self.history: list[dict[str, Any]] = []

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
        """Deterministic action of SB3's own policy network (torch), for checks."""
        th = self._torch
        with th.no_grad():
            a = self.model.policy._predict(th.as_tensor(z.reshape(1, -1)), deterministic=True)
        return np.clip(a.numpy().reshape(-1).astype(np.float64), -1.0, 1.0)

    def act(self, observation: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        t0 = time.perf_counter()
        mask = np.asarray(info["next_mask"], dtype=bool)
        if mask.shape != (self.n_controls,):
            raise ValueError(f"info['next_mask'] has shape {mask.shape}; policy {self.path} "
                             f"was trained for n_controls={self.n_controls}")
        z = self.normalize(layer_features(observation, info, self.n_layers, self.mask_in_obs,
                                          self.layer_in_obs))
        a = self.policy_action(z)
        knots = self.power_min + 0.5 * (a + 1.0) * (self.power_max - self.power_min)
        power = knots_to_profile(knots, mask)
        self.last = {"solve_time_s": time.perf_counter() - t0, "power": power, "knots": knots}
        self.history.append(self.last)
        return power

    def __repr__(self) -> str:
        return f"RLAgent({str(self.path)!r}, algo={self.metadata.get('algo')})"


# --------------------------------------------------------------------------- training


def _frozen_agent(model, obs_rms, clip_obs: float, epsilon: float, n_knots: int,
                  mask_in_obs: bool, n_layers: int, process: ProcessConfig,
                  layer_in_obs: bool = True) -> _LiveAgent:
    agent = _LiveAgent(model, np.array(obs_rms.mean), np.array(obs_rms.var), clip_obs, epsilon,
                       n_knots, mask_in_obs, n_layers, process)
    agent.layer_in_obs = layer_in_obs
    return agent


class _LiveAgent(BaseAgent):
    """The policy being trained, with a snapshot of its normalisation, as an agent."""

    def __init__(self, model, mean, var, clip_obs, epsilon, n_knots, mask_in_obs, n_layers,
                 process: ProcessConfig):
        self.model, self.mean, self.std = model, mean, np.sqrt(var + epsilon)
        self.clip, self.n_knots, self.mask_in_obs, self.n_layers = (
            clip_obs, n_knots, mask_in_obs, n_layers)
        self.lo, self.hi = process.power_min, process.power_max

    def act(self, observation, info):
        x = layer_features(observation, info, self.n_layers, self.mask_in_obs,
                           getattr(self, "layer_in_obs", True))
        z = np.clip((x - self.mean) / self.std, -self.clip, self.clip).astype(np.float32)
        a, _ = self.model.predict(z, deterministic=True)
        a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
        return knots_to_profile(self.lo + 0.5 * (a + 1.0) * (self.hi - self.lo),
                                np.asarray(info["next_mask"], dtype=bool))


def _callbacks(out: Path, eval_env_id: str, eval_env_kwargs: Mapping[str, Any],
               eval_seeds: Sequence[int], eval_freq: int, checkpoint_freq: int,
               total: int, progress: bool, save_meta: Callable[[], dict], wrapper: dict,
               process: ProcessConfig, hyperparams: Mapping[str, Any],
               eval_layers: tuple[int, int]):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    from agents.evaluate import rms_depth_error
    from lpbf_env.rollout import run_episode

    class DepthEval(BaseCallback):
        """Every ``eval_freq`` env steps: print the held-apart seeds with the current
        deterministic policy on the evaluation plant, log the RMS depth error of
        layers 3-10 (mean over seeds, m) and keep the best policy in ``best/``."""

        def __init__(self):
            super().__init__()
            self.log_path = out / "evaluations.npz"
            self.steps: list[int] = []
            self.rms: list[list[float]] = []
            self.returns: list[list[float]] = []
            self.best = np.inf
            self._next = 0
            if self.log_path.exists():  # resumed run: keep the curve so far
                with np.load(self.log_path) as z:
                    self.steps = z["timesteps"].tolist()
                    self.rms = z["rms_depth_error_m"].tolist()
                    self.returns = z["returns"].tolist()
                self.best = float(np.min(np.mean(self.rms, axis=1))) if self.rms else np.inf

        def _on_training_start(self) -> None:
            if not self.steps:
                self.evaluate()  # the untrained policy: the start of the learning curve
            self._next = (self.num_timesteps // eval_freq + 1) * eval_freq

        def _on_step(self) -> bool:
            if self.num_timesteps >= self._next:
                self._next += eval_freq
                self.evaluate()
            return True

        def _on_training_end(self) -> None:
            if not self.steps or self.steps[-1] != self.num_timesteps:
                self.evaluate()

        def evaluate(self) -> None:
            venv = self.model.get_env()
            rms_env = venv.obs_rms
            agent = _frozen_agent(self.model, rms_env, venv.clip_obs, venv.epsilon,
                                  wrapper.get("n_knots", 4), wrapper.get("mask_in_obs", False),
                                  process.n_layers, process,
                                  wrapper.get("layer_in_obs", True))
            rms, rets = [], []
            for s in eval_seeds:
                env = make_base_env(eval_env_id, eval_env_kwargs)
                rec = run_episode(env, agent, seed=int(s), progress=False)
                env.close()
                rms.append(rms_depth_error(rec, process.target_depth, eval_layers))
                rets.append(float(np.sum(rec.rewards)))
            self.steps.append(int(self.num_timesteps))
            self.rms.append(rms)
            self.returns.append(rets)
            _atomic_savez(self.log_path, timesteps=np.array(self.steps),
                          rms_depth_error_m=np.array(self.rms), returns=np.array(self.returns),
                          eval_seeds=np.array(list(eval_seeds)),
                          metadata=np.array(json.dumps({"eval_env_id": eval_env_id,
                                                        "eval_env_kwargs": dict(eval_env_kwargs),
                                                        "layers": list(eval_layers)}, default=str)))
            m = float(np.mean(rms))
            self.logger.record("eval/rms_depth_error_um", m * 1e6)
            self.logger.record("eval/mean_return", float(np.mean(rets)))
            self.logger.dump(self.num_timesteps)
            if m < self.best:
                self.best = m
                meta = save_meta()
                meta.update(best_eval_rms_depth_error_m=m, best_at_timesteps=self.num_timesteps)
                save_policy(self.model, rms_env, venv.clip_obs, venv.epsilon, out / "best", meta,
                            hyperparams)

    class Checkpoint(BaseCallback):
        """Model and statistics every ``checkpoint_freq`` env steps in ``checkpoint/``."""

        def __init__(self):
            super().__init__()
            self._next = 0

        def _init_callback(self) -> None:
            self._next = (self.num_timesteps // checkpoint_freq + 1) * checkpoint_freq

        def _on_step(self) -> bool:
            if self.num_timesteps >= self._next:
                self._next += checkpoint_freq
                venv = self.model.get_env()
                save_policy(self.model, venv.obs_rms, venv.clip_obs, venv.epsilon,
                            out / "checkpoint", save_meta(), hyperparams)
            return True

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, initial=self.num_timesteps, unit="step",
                            desc="training", disable=not progress)

        def _on_step(self) -> bool:
            self.bar.n = self.num_timesteps
            self.bar.refresh()
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return [Progress(), Checkpoint(), DepthEval()]


def train(algo: str, hyperparams: Mapping[str, Any], out: str | os.PathLike,
          env_id: str = "LPBF-Brick-v0", seed: int = 0, n_timesteps: int | None = None,
          eval_seeds: Sequence[int] = (500, 501, 502), eval_freq: int = 500,
          eval_env_kwargs: Mapping[str, Any] | None = None, checkpoint_freq: int = 1000,
          eval_layers: tuple[int, int] = (3, 10), resume: bool = False,
          progress: bool = True) -> dict[str, Any]:
    """Train ``algo`` ("sac" or "ppo") with an rl-zoo3 entry; write the run to ``out``.

    ``out`` receives ``final/`` and ``best/`` (policy directories, see the module
    docstring), ``checkpoint/``, ``evaluations.npz`` (learning curve: env steps,
    RMS depth error of layers 3-10 per evaluation seed, m), ``monitor/`` and
    ``tb/`` (TensorBoard). The training envs are reset first with seeds
    ``1000 (seed + 1) + i``, disjoint from the evaluation seeds.

    :param eval_env_kwargs: plant of the evaluation callback (default: the
        training plant, ``hyperparams["env_kwargs"]``).
    :param eval_layers: layers (1-based, inclusive) of the evaluation RMS depth error.
    :param resume: continue from ``out/checkpoint`` if it exists.
    :return: the metadata of the final policy.
    """
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecNormalize

    algo = algo.lower()
    if algo not in ALGOS:
        raise ValueError(f"algo={algo!r}; choose one of {ALGOS}")
    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hp = parse_hyperparams(hyperparams)
    total = int(n_timesteps) if n_timesteps is not None else hp["n_timesteps"]
    env_kwargs = hp["env_kwargs"]
    eval_kw = dict(eval_env_kwargs) if eval_env_kwargs is not None else dict(env_kwargs)
    wrapper = {"n_knots": 4, "mask_in_obs": False, "layer_in_obs": True, **hp["wrapper"]}
    process = make_base_env(env_id, env_kwargs).unwrapped.cfg.process
    train_seed = 1000 * (int(seed) + 1)
    if set(int(s) for s in eval_seeds) & set(range(train_seed, train_seed + hp["n_envs"])):
        raise ValueError(f"eval_seeds {list(eval_seeds)} overlap the training seeds")
    venv = make_vec_env(env_id, env_kwargs, wrapper, hp["n_envs"], train_seed,
                        out / "monitor")
    cls = {"sac": SAC, "ppo": PPO}[algo]
    ckpt = out / "checkpoint"
    started = time.time()
    wall_before = 0.0
    if resume and (ckpt / MODEL_FILE).is_file():
        stats = load_normalization(ckpt / NORM_FILE)
        venv = VecNormalize(venv, **hp["normalize"])
        venv.obs_rms.mean, venv.obs_rms.var = stats["mean"], stats["var"]
        venv.obs_rms.count = float(stats["count"])
        model = cls.load(ckpt / MODEL_FILE, env=venv, device="cpu",
                         tensorboard_log=str(out / "tb"))
        wall_before = float(stats["metadata"].get("train_wall_s", 0.0))
    else:
        venv = VecNormalize(venv, gamma=hp["algo_kwargs"].get("gamma", 0.99), **hp["normalize"])
        model = cls(hp["policy"], venv, seed=int(seed), device="cpu", verbose=0,
                    tensorboard_log=str(out / "tb"), **hp["algo_kwargs"])

    revision = git_revision()  # the code that trains, not the one at the time of a save

    def meta() -> dict[str, Any]:
        return {"algo": algo, "env_id": env_id, "env_kwargs": dict(env_kwargs),
                "n_controls": process.n_controls, "power_min": process.power_min,
                "power_max": process.power_max, "n_layers": process.n_layers,
                "target_depth": process.target_depth, "seed": int(seed),
                "train_env_seeds": [train_seed + i for i in range(hp["n_envs"])],
                "eval_seeds": [int(s) for s in eval_seeds], "eval_env_kwargs": eval_kw,
                "n_envs": hp["n_envs"], "timesteps": int(model.num_timesteps),
                "train_wall_s": wall_before + time.time() - started,
                "git_revision": revision, "hyperparams": dict(hyperparams),
                "obs": ["theta_K"] + (["next_layer/n_layers"] if wrapper["layer_in_obs"]
                                      else []) + (
                    ["next_mask"] if wrapper["mask_in_obs"] else []), **wrapper}

    cbs = _callbacks(out, env_id, eval_kw, eval_seeds, eval_freq, checkpoint_freq, total,
                     progress, meta, wrapper, process, hyperparams, tuple(eval_layers))
    remaining = max(0, total - int(model.num_timesteps))
    model.learn(remaining, callback=cbs, reset_num_timesteps=not resume, tb_log_name=algo)
    final = meta()
    save_policy(model, venv.obs_rms, venv.clip_obs, venv.epsilon, out / "final", final,
                hyperparams)
    save_policy(model, venv.obs_rms, venv.clip_obs, venv.epsilon, ckpt, final, hyperparams)
    venv.close()
    return final


def ship_policy(src: str | os.PathLike, dest: str | os.PathLike = DEFAULT_POLICY_DIR) -> Path:
    """Copy a policy directory (model, statistics, YAML) to ``dest`` (the shipped one)."""
    src, dest = Path(src), Path(dest)
    _policy_files(src)
    dest.mkdir(parents=True, exist_ok=True)
    for name in (MODEL_FILE, NORM_FILE, YAML_FILE):
        if (src / name).is_file():
            shutil.copyfile(src / name, dest / name)
    return dest
