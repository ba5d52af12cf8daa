"""Training of the RL baseline: stable-baselines3 PPO and SAC on the layer-to-layer env,
and the tools that turn a run into the shipped policy.

Training (:func:`train`, ``scripts/run/train_rl.py``) follows the rl-zoo3 recipe: the
hyperparameters come from a YAML file in the rl-zoo3 format
(``agents/rl/hyperparams/{sac,ppo}.yml``, one entry per env id), the envs run in
``SubprocVecEnv`` processes started with ``spawn``, each inside a ``Monitor``;
observations are normalised by ``VecNormalize``; an evaluation callback prints
held-apart seeds and records the RMS depth error of layers 3-10; checkpoints are
written as training goes (a run can be resumed) and TensorBoard logs beside them.
Every file is written through :func:`lpbf_env.io.atomic_write` or
:func:`lpbf_env.io.atomic_dir`.
"""

from __future__ import annotations

import ast
import copy
import json
import os
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import lpbf_env  # noqa: F401  (registers the envs)
from agents.metrics import rms_depth_error
from agents.rl.agent import RLAgent
from agents.rl.policy_files import (
    ALGOS,
    DEFAULT_POLICY_DIR,
    MODEL_FILE,
    NETWORK_FILE,
    NORM_FILE,
    WEIGHTS_FILE,
    YAML_FILE,
    _policy_dir,
    _sb3_layers,
    _sha256,
    _write_policy_files,
    load_normalization,
    save_policy,
)
from agents.rl.wrappers import (
    CONTROL_FEATURES,
    ControlObservation,
    DomainRandomization,
    KnotPowerAction,
    LayerMeanReward,
    LayerObservation,
    ResidualAction,
    nominal_base,
)
from lpbf_env.config import ProcessConfig, make_config
from lpbf_env.io import atomic_dir, atomic_write, read_npz
from lpbf_env.rollout import run_episode
from lpbf_env.versions import plant_version
from lpbf_env.warmup import warm_kernels

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
"""rl-zoo3-format YAML files, one per algorithm."""

# Keys of an rl-zoo3 entry that are not keyword arguments of the SB3 algorithm.
_ZOO_KEYS = ("n_envs", "n_timesteps", "policy", "normalize", "env_wrapper", "env_kwargs",
             "policy_kwargs")
_WRAPPERS = {"agents.rl.wrappers.KnotPowerAction": {"n_knots"},
             "agents.rl.wrappers.LayerObservation": {"mask_in_obs", "layer_in_obs"},
             "agents.rl.wrappers.ControlObservation": set(),
             "agents.rl.wrappers.LayerMeanReward": {"rate"},
             "agents.rl.wrappers.ResidualAction": {"n_knots", "span_W"},
             "agents.rl.wrappers.DomainRandomization": {"absorptivity", "layer_thickness",
                                                        "parts"}}
"""The wrappers an rl-zoo3 entry may name, with the keyword arguments each takes."""


# --------------------------------------------------------------------------- small helpers


def git_revision(repo: str | os.PathLike | None = None) -> str:
    """``git describe --always --dirty`` of the source tree, or ``"unknown"``."""
    cwd = Path(repo) if repo is not None else Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"],
                             cwd=cwd, capture_output=True, text=True, timeout=10, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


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
        kwargs = dict(kwargs or {})
        bad = sorted(set(kwargs) - _WRAPPERS[name])
        if bad:
            raise ValueError(f"env_wrapper {name!r}: unknown arguments {bad}; it takes "
                             f"{sorted(_WRAPPERS[name])}")
        short = name.rsplit(".", 1)[1]
        if short == "ControlObservation":
            wrapper["features"] = "control"
        elif short == "LayerMeanReward":
            wrapper["reward_rate"] = float(kwargs.get("rate", 0.05))
        elif short == "ResidualAction":
            wrapper["n_knots"] = int(kwargs.get("n_knots", 2))
            wrapper["residual_span_W"] = float(kwargs.get("span_W", 25.0))
        elif short == "DomainRandomization":
            wrapper["randomize"] = {k: (tuple(v) if isinstance(v, list) else v)
                                    for k, v in kwargs.items()}
        else:
            wrapper.update(kwargs)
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
             layer_in_obs: bool = True, features: str = "layer",
             reward_rate: float | None = None, residual_span_W: float | None = None,
             randomize: Mapping[str, Any] | None = None) -> gym.Env:
    """The training env of a recipe (docs/rl.md), innermost first:
    ``DomainRandomization`` (if ``randomize``, its keyword arguments), the action
    (``ResidualAction`` on the nominal agent if ``residual_span_W``, else
    ``RescaleAction(KnotPowerAction(n_knots), -1, 1)``), ``LayerMeanReward`` (if
    ``reward_rate`` is not None) and the observation (``ControlObservation`` for
    ``features="control"``, else ``LayerObservation``)."""
    if randomize is not None:
        env = DomainRandomization(env, **dict(randomize))
    if residual_span_W is not None:
        env = ResidualAction(env, n_knots=n_knots, span_W=residual_span_W)
    else:
        env = KnotPowerAction(env, n_knots=n_knots)
        ones = np.ones(env.action_space.shape, dtype=np.float32)
        env = gym.wrappers.RescaleAction(env, -ones, ones)
    if reward_rate is not None:
        env = LayerMeanReward(env, rate=reward_rate)
    if features == "control":
        return ControlObservation(env)
    if features != "layer":
        raise ValueError(f"features={features!r}; choose 'layer' or 'control'")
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



# --------------------------------------------------------------------------- policies to ship


def convert_policy(src: str | os.PathLike, dest: str | os.PathLike | None = None,
                   keep_sb3_zip: bool = False) -> Path:
    """Write the pickle-free files of an SB3 policy directory (``model.zip`` +
    ``normalization.npz``, the layout before ``policy.json``/``policy.npz``).

    Unpickles ``src/model.zip`` through SB3: **trusted files only**.

    :param dest: where to write (default: ``src`` itself, replaced as one).
    :param keep_sb3_zip: keep a copy of ``model.zip`` in ``dest`` (for resuming).
    """
    src = _policy_dir(src)
    dest = Path(dest) if dest is not None else src
    agent = RLAgent(src, trusted=True,
                    **_bounds_of(load_normalization(src / NORM_FILE)["metadata"]))
    stats = load_normalization(src / NORM_FILE)
    activation, linears, out_act = _sb3_layers(agent.model)
    meta = dict(stats["metadata"])
    meta["converted_from_sb3_zip_sha256"] = _sha256((src / MODEL_FILE).read_bytes())
    zbytes = (src / MODEL_FILE).read_bytes()
    yml = (src / YAML_FILE).read_bytes() if (src / YAML_FILE).is_file() else None
    with atomic_dir(dest) as d:
        _write_policy_files(d, str(meta["algo"]), activation, linears, out_act, stats, meta,
                            None)
        if yml is not None:
            (d / YAML_FILE).write_bytes(yml)
        if keep_sb3_zip:
            (d / MODEL_FILE).write_bytes(zbytes)
    return dest


def _bounds_of(meta: Mapping[str, Any]) -> dict[str, Any]:
    return {"n_controls": meta.get("n_controls"), "power_min": meta.get("power_min"),
            "power_max": meta.get("power_max")}


# --------------------------------------------------------------------------- training


class _LiveAgent(RLAgent):
    """The policy being trained, with a snapshot of its normalisation, as an agent: the
    input and output of :class:`RLAgent` (one code path), the forward pass SB3's."""

    def __init__(self, model, mean, var, clip_obs, epsilon, meta: Mapping[str, Any]):
        self.path = Path("<training>")
        self.model, self._mean, self._std = model, mean, np.sqrt(var + epsilon)
        self._clip = clip_obs
        self.metadata = dict(meta)
        self.n_controls = int(meta["n_controls"])
        self.power_min, self.power_max = float(meta["power_min"]), float(meta["power_max"])
        self.n_knots, self.n_layers = int(meta["n_knots"]), int(meta["n_layers"])
        self._set_recipe(meta, None)
        self.last, self.history = {}, []

    def policy_action(self, z: np.ndarray) -> np.ndarray:
        a, _ = self.model.predict(z, deterministic=True)
        return np.clip(np.asarray(a, dtype=np.float64).reshape(-1), -1.0, 1.0)


def _evaluation_agent(model, venv, meta: Mapping[str, Any], env) -> _LiveAgent:
    """The live policy for the evaluation print on ``env`` (a residual policy's base
    built for that env)."""
    agent = _LiveAgent(model, np.array(venv.obs_rms.mean), np.array(venv.obs_rms.var),
                       venv.clip_obs, venv.epsilon, meta)
    if agent.residual_span is not None:
        agent.base = nominal_base(env)
    return agent


def _callbacks(out: Path, eval_env_id: str, eval_env_kwargs: Mapping[str, Any],
               eval_seeds: Sequence[int], eval_freq: int, checkpoint_freq: int,
               total: int, progress: bool, save_meta: Callable[[], dict], wrapper: dict,
               process: ProcessConfig, hyperparams: Mapping[str, Any],
               eval_layers: tuple[int, int]):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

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
                z = read_npz(self.log_path, "learning curve")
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
            rms, rets = [], []
            meta = save_meta()
            for s in eval_seeds:
                env = make_base_env(eval_env_id, eval_env_kwargs)
                agent = _evaluation_agent(self.model, venv, meta, env)
                rec = run_episode(env, agent, seed=int(s), progress=False)
                env.close()
                rms.append(rms_depth_error(rec, process.target_depth, eval_layers))
                rets.append(float(np.sum(rec.rewards)))
            self.steps.append(int(self.num_timesteps))
            self.rms.append(rms)
            self.returns.append(rets)
            with atomic_write(self.log_path) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, timesteps=np.array(self.steps),
                         rms_depth_error_m=np.array(self.rms), returns=np.array(self.returns),
                         eval_seeds=np.array(list(eval_seeds)),
                         metadata=np.array(json.dumps({"eval_env_id": eval_env_id,
                                                       "eval_env_kwargs": dict(eval_env_kwargs),
                                                       "layers": list(eval_layers)},
                                                      default=str)))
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
          progress: bool = True, init_from: str | os.PathLike | None = None
          ) -> dict[str, Any]:
    """Train ``algo`` ("sac" or "ppo") with an rl-zoo3 entry; write the run to ``out``.

    ``out`` receives ``final/`` and ``best/`` (policy directories, see the module
    docstring), ``checkpoint/``, ``evaluations.npz`` (learning curve: env steps,
    RMS depth error of layers 3-10 per evaluation seed, m), ``monitor/`` and
    ``tb/`` (TensorBoard). The training envs are reset first with seeds
    ``1000 (seed + 1) + i``, disjoint from the evaluation seeds.

    :param eval_env_kwargs: plant of the evaluation callback (default: the
        training plant, ``hyperparams["env_kwargs"]``).
    :param eval_layers: layers (1-based, inclusive) of the evaluation RMS depth error.
    :param resume: continue from ``out/checkpoint`` if it exists. This reads the
        checkpoint's SB3 ``model.zip`` with SB3's loader, which unpickles it: resume
        only from a run directory you trust (your own).
    :param init_from: fine-tune: start from the final policy of another run (its
        directory; ``final/model.zip`` and its normalisation statistics) on this run's
        plant, counting steps from 0. Unpickles that ``model.zip``: your own runs only.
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
    wrapper = {"n_knots": 4, "mask_in_obs": False, "layer_in_obs": True, "features": "layer",
               "reward_rate": None, "residual_span_W": None, "randomize": None,
               **hp["wrapper"]}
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
    start = None
    if resume and (ckpt / MODEL_FILE).is_file():
        start = ckpt
    elif init_from is not None:
        start = Path(init_from) / "final"
        if not (start / MODEL_FILE).is_file():
            raise FileNotFoundError(f"init_from: {start / MODEL_FILE} not found (keep "
                                    "model.zip of the run to fine-tune)")
    gamma = hp["algo_kwargs"].get("gamma", 0.99)
    if start is not None:
        stats = load_normalization(start / NORM_FILE)  # checked: finite, var >= 0, ...
        # the return statistics are not saved: they restart, with the run's discount
        venv = VecNormalize(venv, gamma=gamma, **hp["normalize"])
        venv.obs_rms.mean, venv.obs_rms.var = stats["mean"], stats["var"]
        venv.obs_rms.count = float(stats["count"])
        # a fine-tune takes this entry's settings (learning_starts, n_steps, rates, ...):
        # SB3 applies them before it builds the model; the network comes from the file
        settings = ({} if start == ckpt else
                    {k: v for k, v in hp["algo_kwargs"].items() if k != "policy_kwargs"})
        if start != ckpt:
            _check_finetune_budget(algo, settings, total)
        model = cls.load(start / MODEL_FILE, env=venv, device="cpu",
                         tensorboard_log=str(out / "tb"), **settings)
        wall_before = float(stats["metadata"].get("train_wall_s", 0.0))
        if start != ckpt:  # a fine-tune counts its own steps; the source's wall time stays
            model.num_timesteps = 0
    else:
        venv = VecNormalize(venv, gamma=gamma, **hp["normalize"])
        model = cls(hp["policy"], venv, seed=int(seed), device="cpu", verbose=0,
                    tensorboard_log=str(out / "tb"), **hp["algo_kwargs"])
    # SB3 seeds the envs with the model's seed (set_random_seed): give them back theirs,
    # disjoint from the evaluation seeds
    venv.seed(train_seed)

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
                "obs": (list(CONTROL_FEATURES) if wrapper["features"] == "control" else
                        ["theta_K"] + (["next_layer/n_layers"] if wrapper["layer_in_obs"]
                                       else []) + (
                            ["next_mask"] if wrapper["mask_in_obs"] else [])),
                "plant_version": plant_version(make_config(**env_kwargs).fidelity),
                **wrapper}

    cbs = _callbacks(out, env_id, eval_kw, eval_seeds, eval_freq, checkpoint_freq, total,
                     progress, meta, wrapper, process, hyperparams, tuple(eval_layers))
    remaining = max(0, total - int(model.num_timesteps))
    model.learn(remaining, callback=cbs, reset_num_timesteps=start is None,
                tb_log_name=algo)
    final = meta()
    save_policy(model, venv.obs_rms, venv.clip_obs, venv.epsilon, out / "final", final,
                hyperparams)
    save_policy(model, venv.obs_rms, venv.clip_obs, venv.epsilon, ckpt, final, hyperparams)
    venv.close()
    return final


def _check_finetune_budget(algo: str, settings: Mapping[str, Any], total: int) -> None:
    """``ValueError`` when a fine-tune of ``total`` steps would never update the policy."""
    if algo == "sac" and total <= int(settings.get("learning_starts", 100)):
        raise ValueError(f"fine-tune of {total} steps with learning_starts="
                         f"{settings.get('learning_starts', 100)}: SAC would only explore "
                         "(set learning_starts below the budget)")
    if algo == "ppo" and total < int(settings.get("n_steps", 2048)):
        raise ValueError(f"fine-tune of {total} steps with n_steps="
                         f"{settings.get('n_steps', 2048)}: PPO would not update once")


def ship_policy(src: str | os.PathLike, dest: str | os.PathLike = DEFAULT_POLICY_DIR) -> Path:
    """Copy a policy directory to ``dest`` (the shipped one), replacing it as one.

    ``src`` is loaded and checked first (:class:`RLAgent`, nothing unpickled); only
    the pickle-free files are copied (``policy.json``, ``policy.npz``,
    ``normalization.npz``, ``hyperparams.yml``), never ``model.zip``.
    """
    src, dest = _policy_dir(src), Path(dest)
    RLAgent(src, **_bounds_of(load_normalization(src / NORM_FILE)["metadata"]))
    files = {name: (src / name).read_bytes() for name in (NETWORK_FILE, WEIGHTS_FILE, NORM_FILE,
                                                          YAML_FILE) if (src / name).is_file()}
    with atomic_dir(dest) as d:
        for name, data in files.items():
            (d / name).write_bytes(data)
    return dest
