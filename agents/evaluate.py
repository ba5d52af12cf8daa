"""One evaluator for every agent: the same env, seed and metrics for MPC, RL and open loop.

Every print goes through :func:`run_print` (one agent spec on one part and seed); many
prints through :func:`run_prints` (cached, on the sweep runner); :func:`evaluate_agents`
is every agent on every geometry, plant and seed, :func:`closed_loop_study` the LPV-MPC
against open loop on one part with its figures.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents import protocol
from agents.lpv.shipped import SHIPPED_DIR
from agents.metrics import layer_depth_error, solve_time_stats, tracking_metrics
from agents.model_agent import DEFAULT_MODEL_PATH, ESTIMATORS, ModelAgent, ModelMismatchWarning
from agents.mpc import SOLVERS, LPVMPCAgent
from agents.nominal import NominalAgent
from agents.open_loop import OpenLoopAgent
from agents.rl import DEFAULT_POLICY_DIR, RLAgent
from agents.sweep import one_numba_thread, run_sweep
from lpbf_env import ENV_IDS
from lpbf_env.io import atomic_write
from lpbf_env.plots import plot_layer_averages, plot_time_series, save_figure
from lpbf_env.rollout import EpisodeRecord, run_episode
from lpbf_env.sph.stability import StabilityError
from lpbf_env.warmup import warm_kernels
from lpbf_env.wrappers import ThetaNoise

WRAPPER_KEYS = ("theta_noise",)
"""Keys of a print's env overrides that :func:`make_env` takes for a wrapper, not the plant."""


def make_env(geometry: str = "brick", **overrides: Any) -> gym.Env:
    """``gym.make`` of the env of ``geometry`` with ``max_episode_steps = n_layers``;
    ``theta_noise`` (K, a standard deviation) wraps it in
    :class:`lpbf_env.wrappers.ThetaNoise` (sensor noise on the observed theta)."""
    noise = overrides.pop("theta_noise", None)
    n_layers = int(overrides.get("n_layers", 10))
    env = gym.make(ENV_IDS[geometry], max_episode_steps=n_layers, **overrides)
    return env if noise is None else ThetaNoise(env, noise)


def compare(agents: Mapping[str, Any], geometry: str = "brick", seed: int = 0,
            progress: bool = True, **overrides: Any) -> dict[str, EpisodeRecord]:
    """Print the same part (same env settings and seed) once per agent (objects)."""
    out = {}
    for label, agent in agents.items():
        env = make_env(geometry, **overrides)
        out[label] = run_episode(env, agent, seed=seed, label=label, progress=progress)
        env.close()
    return out


# --------------------------------------------------------------------------- agents

_NAMES = ("mpc", "mpc-fast", "mpc-daqp", "mpc-cvxpy", "mpc-paper", "nominal", "open-loop", "rl")
_MODEL_NAMES = ("mpc", "mpc-fast", "mpc-daqp", "mpc-cvxpy", "mpc-paper", "nominal")
FAILURES = ("primary", "all")
"""``fail=`` of an MPC spec: an injected failure of every solve of the primary solver
(the chain then takes the other solver), or of every solver (the chain then takes the
last good plan, else the nominal power)."""
_OPTIONS: dict[str, tuple[str, ...] | None] = {"estimator": ESTIMATORS,
                                                "measurement_std": None, "process_std": None,
                                                "fail": FAILURES}
"""Options of a model-based spec: the estimator, the bias filter's noise figures
(m, overriding the model's ``bias_noise``; None: a number) and, for an MPC, an injected
solver failure (:data:`FAILURES`)."""
_SPEC_HELP = ("use mpc[:model], mpc-daqp[:model], mpc-cvxpy[:model], mpc-paper[:model], "
              "nominal[:model], open-loop[:W] or rl[:policy dir]; an MPC or nominal agent "
              "optionally with ?estimator=kalman|off,measurement_std=<m>,process_std=<m>; "
              "an MPC with fail=primary|all (an injected solver failure)")


def _parse_spec(spec: str) -> tuple[str, str, dict[str, str]]:
    """(name, argument, options) of an agent spec ``name[:argument][?key=value,...]``;
    ``ValueError`` naming the spec for an unknown name or option or a bad value."""
    if not isinstance(spec, str):
        raise ValueError(f"agent spec {spec!r} must be a string")
    base, sep, query = spec.partition("?")
    name, _, arg = base.partition(":")
    if name not in _NAMES:
        raise ValueError(f"agent spec {spec!r}: {_SPEC_HELP}")
    if name == "open-loop" and arg:
        try:
            w = float(arg)
        except ValueError:
            raise ValueError(f"agent spec {spec!r}: {arg!r} is not a power in W") from None
        if not (math.isfinite(w) and w >= 0.0):
            raise ValueError(f"agent spec {spec!r}: power {w} W must be finite and >= 0")
    options: dict[str, str] = {}
    for item in query.split(",") if sep else []:
        key, eq, value = item.partition("=")
        if name not in _MODEL_NAMES or key not in _OPTIONS or not eq:
            raise ValueError(f"agent spec {spec!r}: option {item!r} is not one of "
                             f"{list(_OPTIONS) if name in _MODEL_NAMES else []}")
        choices = _OPTIONS[key]
        if choices is None:
            try:
                num = float(value)
            except ValueError:
                raise ValueError(f"agent spec {spec!r}: option {key}={value!r} is not a "
                                 "number (m)") from None
            if not (math.isfinite(num) and 0.0 <= num <= 1e-4) or (
                    key == "measurement_std" and num == 0.0):
                raise ValueError(f"agent spec {spec!r}: option {key}={value} m must lie in "
                                 f"{'(0' if key == 'measurement_std' else '[0'}, 1e-4]")
        elif value not in choices:
            raise ValueError(f"agent spec {spec!r}: option {key}={value!r}; choose one of "
                             f"{list(choices)}")
        options[key] = value
    if name == "mpc-paper" and options.get("estimator", "off") != "off":
        raise ValueError(f"agent spec {spec!r}: mpc-paper is the MPC without an estimator")
    if name == "nominal" and "fail" in options:
        raise ValueError(f"agent spec {spec!r}: fail= is for an MPC (nominal runs no solver)")
    return name, arg, options


class InjectedSolverFailure(RuntimeError):
    """The failure ``fail=`` injects into an MPC's solves."""


def inject_solver_failure(agent: LPVMPCAgent, which: str) -> LPVMPCAgent:
    """Make ``agent``'s solves fail (:data:`FAILURES`): ``"primary"`` every solve of its
    own solver, ``"all"`` every solve; through the seam :meth:`LPVMPCAgent._solve`, so
    the agent's fallback chain handles them as it would a real failure."""
    if which not in FAILURES:
        raise ValueError(f"fail={which!r}; choose one of {FAILURES}")
    solve = agent._solve

    def failing(theta, delta, mask, solver=None):
        if which == "all" or (solver or agent.solver) == agent.solver:
            raise InjectedSolverFailure(f"injected failure of the {solver or agent.solver} "
                                        "solve")
        return solve(theta, delta, mask, solver)

    agent._solve = failing
    return agent


def make_agent(spec: str, env: gym.Env | None = None) -> Any:
    """An agent from a short spec.

    - ``"mpc"`` (alias ``"mpc-fast"``): the default LPV-MPC, the compiled condensed-QP
      path with the Kalman bias estimate (:mod:`agents.estimation`);
      ``"mpc-daqp"``/``"mpc-cvxpy"``: the same controller through DAQP or CVXPY + OSQP;
      ``"mpc-paper"``: the paper's controller, no estimator;
    - ``"nominal"``: the model's steady-state power at theta, constant over the layer,
      with the same estimate (:class:`agents.nominal.NominalAgent`);
    - each of these with ``":<model .npz>"``, ``"?estimator=kalman|off"`` and the bias
      filter's noise figures ``"?measurement_std=<m>,process_std=<m>"`` (over the
      model's ``bias_noise``); an MPC with ``"?fail=primary|all"``, an injected solver
      failure (:func:`inject_solver_failure`);
    - ``"open-loop"`` or ``"open-loop:<W>"`` (125 W by default);
    - ``"rl"`` (the shipped policy) or ``"rl:<policy directory>"``.

    :param env: the env the agent will print on. A model-based agent is then built for
        it (``from_env``: N, bounds, target depth, weights, layer thickness, masks, and
        the shipped model of its plant unless the spec names one); without an env, with
        the constructor's defaults.
    """
    name, arg, options = _parse_spec(spec)
    if name in _MODEL_NAMES:
        noise = {k: float(options.pop(k)) for k in ("measurement_std", "process_std")
                 if k in options}
        fail = options.pop("fail", None)
        kw: dict[str, Any] = {"model": arg or None, **options}
        if name == "nominal":
            cls: Any = NominalAgent
        else:
            cls = LPVMPCAgent
            kw["solver"] = {"mpc-daqp": "daqp", "mpc-cvxpy": "cvxpy"}.get(name, "fast")
            if name == "mpc-paper":
                kw["estimator"] = "off"
        if env is None:
            agent = cls(**kw)
        else:
            with warnings.catch_warnings():
                # a deliberate mismatch (an explicit model, a changed process) is recorded
                # in agent.mismatches and in the print's result
                warnings.simplefilter("ignore", ModelMismatchWarning)
                agent = cls.from_env(env, **kw)
        if noise:
            agent.set_noise(dataclasses.replace(agent.noise, **noise,
                                                source=f"agent spec {spec!r}"))
        return agent if fail is None else inject_solver_failure(agent, fail)
    if name == "open-loop":
        return OpenLoopAgent(float(arg) if arg else 125.0)
    if env is not None:  # a residual policy's base agent is built for the env
        return RLAgent.from_env(env, arg or None, trusted=False)
    return RLAgent(arg or None, trusted=False)  # pickle-free files only, never model.zip


class _TimedAgent:
    """Wraps an agent and records the wall time of every ``act`` call, s."""

    def __init__(self, agent: Any):
        self.agent = agent
        self.times: list[float] = []

    def reset(self) -> None:
        if callable(getattr(self.agent, "reset", None)):
            self.agent.reset()

    def act(self, observation, info):
        t0 = time.perf_counter()
        u = self.agent.act(observation, info)
        self.times.append(time.perf_counter() - t0)
        return u


_AGENT_CACHE: dict[tuple[str, str], Any] = {}
"""Agents that do not depend on the env (open loop) built in this process, by
(spec, :func:`agent_digest`). Model agents and policies are built for each print's env
(a policy file that changed on disk is read again)."""


def _agent_for(spec: str, digest: str | None, env: gym.Env) -> Any:
    """The agent of ``spec`` for a print on ``env`` (``digest``: the :func:`agent_digest`
    of ``spec``, computed if None and needed); :func:`run_episode` resets it."""
    if _parse_spec(spec)[0] in (*_MODEL_NAMES, "rl"):
        # built for the print's env: a model agent gets its plant's model, a policy is
        # checked against the env (bounds, layers, plant version) and its residual base
        # built for it
        return make_agent(spec, env)
    digest = agent_digest(spec) if digest is None else digest
    if (spec, digest) not in _AGENT_CACHE:
        _AGENT_CACHE[(spec, digest)] = make_agent(spec)
    return _AGENT_CACHE[(spec, digest)]


def run_print(spec: str, geometry: str, env_kwargs: Mapping[str, Any], seed: int,
              label: str | None = None, digest: str | None = None, progress: bool = False,
              stop_on: tuple[type[BaseException], ...] = (StabilityError,)
              ) -> tuple[EpisodeRecord, Any, list[float], Any, list[str]]:
    """One print of the agent of ``spec`` on ``geometry`` with the ``gym.make`` overrides
    ``env_kwargs`` and ``seed``.

    :param digest: the :func:`agent_digest` of ``spec`` (computed if None).
    :param stop_on: exceptions of the plant that end the print (its finished layers
        count) instead of propagating; by default a diverging plant.
    :return: the record, the agent, the wall time of every ``act`` call (s), the
        env's :class:`lpbf_env.config.ProcessConfig` and the warnings the agent and the
        print issued (``"Category: message"``, each once, in order).
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = make_env(geometry, **env_kwargs)
        agent = _agent_for(spec, digest, env)
        timed = _TimedAgent(agent)
        try:
            rec = run_episode(env, timed, seed=seed, label=label or spec, progress=progress,
                              stop_on=stop_on)
        finally:
            env.close()
    issued = list(dict.fromkeys(f"{w.category.__name__}: {w.message}" for w in caught))
    for w in caught:  # recorded, and still shown as they would have been
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return rec, agent, timed.times, env.unwrapped.cfg.process, issued


def episode_result(rec: EpisodeRecord, agent: Any, act_times: Sequence[float], process: Any,
                   label: str, spec: str, geometry: str, fidelity: str,
                   env_kwargs: Mapping[str, Any], seed: int,
                   issued: Sequence[str] = ()) -> dict[str, Any]:
    """The JSON-able result of one print (m, W, J, K, s): per-layer means over the
    laser-on segments of the depth (and of the bounding-box depth ``depth_box`` where the
    plant reports it), power, error, energy, theta, clipped requests, act times; for an
    LPV-MPC also its fallbacks, clamped layers, solve times and disturbance estimates; the
    warnings ``issued`` during the print."""
    power = rec.stack("power").reshape(rec.n_layers, process.n_controls)
    out = {
        "agent": label, "spec": spec, "geometry": geometry, "fidelity": fidelity,
        "env_kwargs": dict(env_kwargs), "seed": int(seed),
        "target_depth_m": process.target_depth,
        "layer_mean_depth_m": rec.layer_mean("depth").tolist(),
        "depth_m": rec.stack("depth").reshape(rec.n_layers, process.n_controls).tolist(),
        "power_W": power.tolist(),
        "layer_error_m": layer_depth_error(rec, process.target_depth).tolist(),
        "layer_mean_power_W": rec.layer_mean("power").tolist(),
        "energy_per_layer_J": (power.sum(axis=1) * process.segment_time).tolist(),
        "theta_K": rec.stack("theta").tolist(),
        "n_clipped": int(sum(i["n_clipped"] for i in rec.infos)),
        "n_forced_off": int(sum(i["n_forced_off"] for i in rec.infos)),
        "act_time_s": list(act_times),
        "return": float(np.sum(rec.rewards)),
        "n_layers_planned": int(process.n_layers), "n_layers_done": rec.n_layers,
        "stability_error": rec.error,
        "warnings": list(issued),
    }
    if rec.infos and all("depth_box" in i for i in rec.infos):
        out["layer_mean_depth_box_m"] = rec.layer_mean("depth_box").tolist()
    if isinstance(agent, ModelAgent):
        out["model"] = {"theta_range_K": [float(t) for t in agent.model.theta_range],
                        "estimator": agent.estimator,
                        "plant_version": agent.model.metadata.get("plant_version"),
                        "mismatches": [[f, a, b] for f, a, b in agent.mismatches],
                        "disturbance_m": [h["disturbance"] for h in agent.history],
                        "clamped_layers": [i for i, h in enumerate(agent.history)
                                           if h["clamped"]]}
    if isinstance(agent, LPVMPCAgent):
        hist = agent.history
        out["mpc"] = {"fallbacks": [h["fallback"] for h in hist],
                      "clamped_layers": [i for i, h in enumerate(hist) if h["clamped"]],
                      "status": [h["status"] for h in hist],
                      "solve_time_s": [h["solve_time_s"] for h in hist],
                      "disturbance_m": [h["disturbance"] for h in hist],
                      "model_theta_range_K": [float(t) for t in agent.model.theta_range]}
    return out


# --------------------------------------------------------------------------- one part


DEMO_AGENTS = {"LPV-MPC": "mpc", "nominal": "nominal", "open loop 125 W": "open-loop:125",
               "RL (shipped)": "rl"}
"""The arms of :func:`closed_loop_study`: the default MPC, its ablation without shaping,
the paper's open-loop reference and the shipped policy."""


def closed_loop_study(geometry: str, dx: float, fidelity: str, solver: str, model: str | None,
                      seed: int, n_layers: int, target_depth: float, out: Path,
                      progress: bool = True, agents: Mapping[str, str] | None = None,
                      layers: tuple[int, int] = (3, 10)) -> dict:
    """The LPV-MPC, the nominal agent, open loop 125 W and the shipped RL policy on the
    same part, plant and seed (one :func:`run_print` each); figures, traces and
    ``summary.json`` go to ``out``. Returns the summary: per arm the tracking metrics and
    the layer-mean and per-segment RMS over ``layers`` (:mod:`agents.protocol`); for
    the MPC its solve times, fallbacks and clamped layers."""
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r}; choose one of {SOLVERS}")
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = {"dx": dx, "fidelity": fidelity, "n_layers": n_layers,
                  "target_depth": target_depth}
    specs = dict(agents or DEMO_AGENTS)
    for label, spec in specs.items():
        name, arg, options = _parse_spec(spec)
        if name in ("mpc", "mpc-fast") and solver != "fast":
            name = f"mpc-{solver}"
        if name in _MODEL_NAMES and not arg and model:
            arg = str(model)
        query = ",".join(f"{k}={v}" for k, v in options.items())
        specs[label] = name + (f":{arg}" if arg else "") + (f"?{query}" if query else "")
    runs = {label: run_print(spec, geometry, env_kwargs, seed, label=label, progress=progress,
                             stop_on=()) for label, spec in specs.items()}
    summary: dict[str, Any] = {
        "geometry": geometry, "dx": dx, "fidelity": fidelity, "solver": solver,
        "seed": seed, "target_depth_m": target_depth, "layers": list(layers),
        "arms": list(specs), "specs": specs}
    for label, (rec, agent, _, proc, _) in runs.items():
        summary[label] = tracking_metrics(rec, target_depth)
        summary[label].update(protocol.print_scores(
            rec.stack("depth").reshape(rec.n_layers, proc.n_controls),
            rec.stack("power").reshape(rec.n_layers, proc.n_controls), target_depth, layers))
        stem = "".join(c if c.isalnum() else "_" for c in label.lower()).strip("_")
        rec.save(out / f"{stem}.npz")
        if isinstance(agent, LPVMPCAgent) or _parse_spec(specs[label])[0] == "open-loop":
            plot_time_series(rec, out / f"timeseries_{stem}.png", target_depth)
        if isinstance(agent, LPVMPCAgent):
            hist = agent.history
            summary[label]["solve_time"] = solve_time_stats(hist)
            summary[label]["fallbacks"] = [h["fallback"] for h in hist]
            summary[label]["clamped_layers"] = [i for i, h in enumerate(hist) if h["clamped"]]
            summary[label]["status"] = [h["status"] for h in hist]
            summary[label]["model_theta_range_K"] = list(agent.model.theta_range)
    plot_layer_averages([r[0] for r in runs.values()], out / "layer_averages.png",
                        target_depth)
    with atomic_write(out / "summary.json") as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=1))
    return summary


def print_study_table(summary: dict, reference: Mapping[str, Any] | None = None) -> None:
    """Per-layer table of :func:`closed_loop_study`, each arm's RMS depth errors and a
    sentence that holds whatever the numbers: which arm was lowest on this seed, and,
    with ``reference`` (the paired multi-seed evaluation: its floors and comparisons),
    whether that difference is one the paired seeds resolve."""
    arms = summary["arms"]
    lo, hi = summary["layers"]
    print(f"\n{summary['geometry']}, {summary['fidelity']}, dx = {summary['dx'] * 1e6:.0f} um, "
          f"target {summary['target_depth_m'] * 1e6:.0f} um, seed {summary['seed']}; "
          "layer-mean depth (um) and power (W)")
    print(f"{'layer':>5} {'theta K':>8} " + " ".join(f"{a[:14]:>15}" for a in arms))
    first = summary[arms[0]]
    for i in range(len(first["theta_K"])):
        cells = [f"{summary[a]['layer_mean_depth_um'][i]:6.2f} "
                 f"{summary[a]['layer_mean_power_W'][i]:6.1f}" for a in arms]
        print(f"{i + 1:5d} {first['theta_K'][i]:8.0f} " + " ".join(f"{c:>15}" for c in cells))
    hi = min(hi, len(first["theta_K"]))
    print(f"\nRMS depth error over layers {lo}-{hi} (um): layer-mean / per-segment")
    for a in arms:
        print(f"  {a:<18} {summary[a]['layer_rms'] * 1e6:6.2f} / "
              f"{summary[a]['segment_rms'] * 1e6:6.2f}")
    best = min(arms, key=lambda a: summary[a]["layer_rms"])
    mpc = next((a for a in arms if "solve_time" in summary[a]), None)
    if mpc is not None:
        st = summary[mpc]["solve_time"]
        print(f"{mpc}: solve median {st['median_s'] * 1e3:.3f} ms; fallbacks "
              f"{sum(f is not None for f in summary[mpc]['fallbacks'])}; powers within "
              f"bounds: {summary[mpc]['power_within_bounds']}")
    sentence = (f"On this one seed the lowest layer-mean error is {best}'s. One print cannot "
                "rank controllers whose differences are below the seed-to-seed scatter")
    plant = (reference or {}).get("summary", [{}])[0].get("fidelity")
    floors_ = [f for f in (reference or {}).get("floors", [])
               if f["geometry"] == summary["geometry"] and f["plant"] == plant]
    if floors_:
        sentence += f" (here {floors_[0]['layer']['value'] * 1e6:.2f} um on the layer mean)"
    sentence += "; the paired 10-seed comparison is in docs/control.md"
    comp = [c for c in (reference or {}).get("comparisons", [])
            if c["kind"] == "agents" and c["geometry"] == summary["geometry"]
            and c["plant"] == plant and {c["a"], c["b"]} == {"LPV-MPC", "nominal"}]
    if comp:
        c = comp[0]["layer_rms"]
        mpc_first = comp[0]["a"] == "LPV-MPC"
        d = c["diff"] if mpc_first else -c["diff"]
        lo_, hi_ = (c["diff_lo"], c["diff_hi"]) if mpc_first else (-c["diff_hi"], -c["diff_lo"])
        verdict = ("the MPC is lower" if hi_ < 0 else "the MPC is higher" if lo_ > 0
                   else "no difference is resolved")
        sentence += (f": MPC minus nominal {d * 1e6:+.2f} um [{lo_ * 1e6:+.2f}, "
                     f"{hi_ * 1e6:+.2f}], {verdict}")
    print(sentence + ".")


# --------------------------------------------------------------------------- many agents


DEFAULT_FIDELITIES: dict[str, dict[str, Any]] = {"thermal dx=7um": {"fidelity": "thermal",
                                                                     "dx": 7e-6}}
"""The default plant, the one every agent is judged on."""

MISMATCHES: dict[str, dict[str, float]] = {
    "absorptivity 0.24": {"absorptivity": 0.24},
    "absorptivity 0.30": {"absorptivity": 0.30},
    "layer thickness 20 um": {"layer_thickness": 20e-6},
    "layer thickness 30 um": {"layer_thickness": 30e-6}}
"""The mismatched plants of the controller study (``gym.make`` overrides over the
default plant): the shipped model was identified at absorptivity 0.27 and 25 um
layers (docs/control.md)."""


_PACKAGES = ("lpbf_env", "agents")
_EPISODE_FORMAT = "lpbf-gym evaluation print v3"


@functools.lru_cache(maxsize=1)
def code_revision() -> str:
    """SHA-256 (hex) of the sources of the plant and the agents: every file of the
    ``lpbf_env`` and ``agents`` packages (path and content), less ``__pycache__`` and
    ``agents/data`` (the shipped models and policies enter the key of the agent that
    uses them, :func:`agent_digest`). Computed once per process (~1 MB of files)."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent.parent
    for pkg in _PACKAGES:
        base = root / pkg
        for f in sorted(base.rglob("*")):
            rel = f.relative_to(root).as_posix()
            if (not f.is_file() or "__pycache__" in f.parts or f.suffix == ".pyc"
                    or rel.startswith("agents/data/")):
                continue
            h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def agent_files(spec: str) -> list[Path]:
    """The files an agent of ``spec`` is built from: the LPV model ``.npz`` a
    model-based agent names, or every shipped model (``agents/data/lpv_*.npz``: the one
    used depends on the print's plant) if it names none; every file of an RL policy
    directory; none for open loop. ``FileNotFoundError`` naming the spec if one is
    missing."""
    name, arg, _ = _parse_spec(spec)
    if name == "open-loop":
        return []
    if name in _MODEL_NAMES and not arg:
        files = sorted(SHIPPED_DIR.glob("lpv_*.npz"))
        if not files:
            raise FileNotFoundError(f"agent spec {spec!r}: no shipped model in {SHIPPED_DIR}")
        return files
    if name == "rl":
        path = Path(arg) if arg else Path(DEFAULT_POLICY_DIR)
    else:
        path = Path(arg)
    if not path.exists():
        raise FileNotFoundError(f"agent spec {spec!r}: {path} not found")
    if path.is_dir():
        files = sorted(f for f in path.rglob("*") if f.is_file())
        if not files:
            raise FileNotFoundError(f"agent spec {spec!r}: policy directory {path} is empty")
        return files
    return [path]


def agent_digest(spec: str) -> str:
    """SHA-256 (hex) of the content of :func:`agent_files` (with each file's name
    within its directory): what the evaluation cache keys an agent on, beside its spec."""
    h = hashlib.sha256()
    files = agent_files(spec)
    if not files:
        return h.hexdigest()
    base = files[0].parent if len(files) == 1 else Path(os.path.commonpath(files))
    for f in files:
        h.update(f.relative_to(base).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def episode_key(label: str, spec: str, geometry: str, fidelity: str,
                env_kwargs: Mapping[str, Any], seed: int, digest: str) -> dict[str, Any]:
    """Everything one cached print depends on: the agent (label, spec, digest of its
    files), the plant (geometry, fidelity label, ``gym.make`` overrides, seed) and the
    code (:func:`code_revision`)."""
    return {"format": _EPISODE_FORMAT, "label": label, "spec": spec, "agent_digest": digest,
            "geometry": geometry, "fidelity": fidelity,
            "env_kwargs": json.loads(json.dumps(dict(env_kwargs), sort_keys=True,
                                                default=str)),
            "seed": int(seed), "code_revision": code_revision()}


def episode_file_name(key: Mapping[str, Any]) -> str:
    """File name of a cached print: a readable prefix (the label's first 40 characters,
    letters, digits, ``-`` and ``.`` kept, the rest ``_``) and 32 hex digits of the
    SHA-256 of the whole key, so two keys never share a file however alike their labels
    and no name exceeds 82 characters."""
    prefix = "".join(c if c.isalnum() or c in "-." else "_" for c in key["label"][:40])
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
    return f"{prefix.strip('.') or 'agent'}-{digest}.json"


def _warm_up(tasks: Sequence[Mapping[str, Any]]) -> None:
    """Compile, in this process, the kernels the workers of ``tasks`` will run: the
    plants' (:func:`lpbf_env.warmup.warm_kernels`) and each agent's (the LPV-MPC's
    fast path is Numba too), the latter on a two-layer thermal brick at dx = 18 um."""
    # the keys make_env takes off before gym.make (a wrapper's) are not the plant's
    warm_kernels([{k: v for k, v in t["env_kwargs"].items() if k not in WRAPPER_KEYS}
                  for t in tasks])
    for spec in dict.fromkeys(t["spec"] for t in tasks):
        env = make_env("brick", dx=18e-6, n_layers=2)
        name, arg, _ = _parse_spec(spec)
        if name in _MODEL_NAMES and not arg:  # the tiny plant has no model of its own
            spec = spec.replace(name, f"{name}:{DEFAULT_MODEL_PATH}", 1)
        run_episode(env, make_agent(spec, env), seed=0, progress=False)


def _episode_job(job: tuple) -> dict[str, Any]:
    """One print of one agent (module level: runs in spawned workers). ``job``: label,
    spec, geometry, fidelity label, env overrides, seed and, optionally, the
    :func:`agent_digest` the parent keyed the print on."""
    label, spec, geometry, fid_label, env_kwargs, seed = job[:6]
    digest = job[6] if len(job) > 6 else None
    # a plant that diverges ends the print; its finished layers count
    rec, agent, times, process, issued = run_print(spec, geometry, env_kwargs, seed,
                                                   label=label, digest=digest)
    return episode_result(rec, agent, times, process, label, spec, geometry, fid_label,
                          env_kwargs, seed, issued)


def evaluate_agents(agents: Mapping[str, str], geometries: Sequence[str] = ("brick",),
                    seeds: Sequence[int] = (0, 1, 2, 3, 4),
                    fidelities: Mapping[str, Mapping[str, Any]] | None = None,
                    layers: tuple[int, int] = (3, 10), processes: int = 1,
                    out: Path | None = None, progress: bool = True,
                    backend: str = "process", address: str | None = None,
                    **overrides: Any) -> dict[str, Any]:
    """Print every geometry with every agent, seed and fidelity; the same seeds for all.

    :param agents: label -> agent spec (:func:`make_agent`); specs, not objects, so
        that the prints can run in spawned worker processes.
    :param fidelities: label -> ``gym.make`` overrides of that plant (default
        :data:`DEFAULT_FIDELITIES`, thermal at dx = 7 um).
    :param layers: layers (1-based, inclusive) of the RMS depth error.
    :param processes, out, progress, backend, address: as for :func:`run_prints`.
    :param overrides: ``gym.make`` overrides common to all prints (``n_layers``, ...).
    :return: ``{"episodes": [...], "summary": [...]}``; see :func:`summarize`.

    Arguments are checked before anything runs (``ValueError``/``FileNotFoundError``
    naming the argument): labels and specs, seeds, geometries, and ``layers`` against
    ``n_layers``.
    """
    fidelities = dict(fidelities or DEFAULT_FIDELITIES)
    _check_arguments(agents, geometries, seeds, fidelities, layers, overrides)
    jobs = [(label, spec, g, fl, {**overrides, **dict(fk)}, int(s))
            for fl, fk in fidelities.items() for g in geometries
            for label, spec in agents.items() for s in seeds]
    episodes = run_prints(jobs, processes=processes, out=out, progress=progress,
                          backend=backend, address=address)
    return {"episodes": episodes, "layers": list(layers), "seeds": [int(s) for s in seeds],
            **score(episodes, layers)}


def score(episodes: Sequence[Mapping[str, Any]], layers: tuple[int, int] = (3, 10)
          ) -> dict[str, Any]:
    """Everything the protocol says of a set of prints: ``summary`` (:func:`summarize`),
    ``aggregation``, ``comparisons`` (:func:`agents.protocol.compare_arms`) and
    ``floors`` (:func:`floors`)."""
    return {"summary": summarize(episodes, layers),
            "aggregation": protocol.AGGREGATION.format(lo=layers[0], hi=layers[1]),
            "comparisons": protocol.compare_arms(episodes, layers),
            "floors": floors(episodes, layers)}


def floors(episodes: Sequence[Mapping[str, Any]], layers: tuple[int, int] = (3, 10)
           ) -> list[dict[str, Any]]:
    """The floor (:func:`agents.protocol.floor`) of every plant and geometry on which an
    open-loop agent printed at least two seeds (the first such agent)."""
    out = []
    done = set()
    for ep in episodes:
        key = (ep["fidelity"], ep["geometry"])
        if key in done or not ep["spec"].startswith("open-loop"):
            continue
        eps = [e for e in episodes if (e["fidelity"], e["geometry"]) == key
               and e["agent"] == ep["agent"] and e["n_layers_done"] == e["n_layers_planned"]]
        if len(eps) < 2:
            continue
        done.add(key)
        f = protocol.floor([e["depth_m"] for e in eps], [e["power_W"] for e in eps],
                           ep["target_depth_m"], layers)
        out.append({"plant": key[0], "geometry": key[1], "agent": ep["agent"], **f})
    return out


def run_prints(jobs: Sequence[tuple], processes: int = 1, out: Path | None = None,
               progress: bool = True, backend: str = "process", address: str | None = None,
               cached_only: bool = False) -> list[dict[str, Any]]:
    """The result (:func:`episode_result`) of every print of ``jobs``, in order.

    :param jobs: ``(label, spec, geometry, fidelity label, gym.make overrides, seed)``
        each; checked before anything runs (``ValueError``/``FileNotFoundError`` naming
        the job's field).
    :param processes: workers (spawn processes, or CPUs of a local Ray instance), one
        Numba thread each; 1 runs here.
    :param out: if given, every finished print is kept as ``out/episodes/*.json``
        and reused by any later call; the prints still to run go through
        :func:`agents.sweep.run_sweep` in ``out/sweeps/<hash of the prints>``, so a
        killed evaluation resumes from its last finished print.
    :param backend: ``"process"`` or ``"ray"`` (:func:`agents.sweep.run_sweep`).
    :param address: Ray cluster to join; Ray only.
    :param cached_only: run nothing; the prints not in ``out/episodes`` are left out.

    The cache keys every print on :func:`episode_key`: the agent's label, spec and the
    SHA-256 of its files (model ``.npz``, every file of a policy directory), the plant's
    geometry, overrides and seed, and :func:`code_revision`. A changed model file or a
    changed line of ``lpbf_env`` or ``agents`` therefore runs the print again. A cached
    file is used only if it holds exactly that key.
    """
    jobs = [tuple(j) for j in jobs]
    for job in jobs:
        _check_job(job)
    if processes < 1:
        raise ValueError(f"processes={processes} must be at least 1")
    digests = {spec: agent_digest(spec) for spec in dict.fromkeys(j[1] for j in jobs)}
    keys = [episode_key(*job, digests[job[1]]) for job in jobs]
    cache = out / "episodes" if out is not None else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)

    def path(i: int) -> Path:
        return cache / episode_file_name(keys[i])

    results: list[dict[str, Any] | None] = [None] * len(jobs)
    todo = []
    for i in range(len(jobs)):
        results[i] = _read_cached(path(i), keys[i]) if cache is not None else None
        if results[i] is None:
            todo.append(i)

    def keep(i: int, res: dict[str, Any]) -> None:
        results[i] = res
        if cache is not None:
            with atomic_write(path(i)) as tmp:
                Path(tmp).write_text(json.dumps({"key": keys[i], "result": res}))

    if todo and not cached_only:
        import tempfile

        # the digests make the sweep's task keys, hence its run directory, change
        # with the agents' files and the code as the cache does
        tasks = [{**dict(zip(_TASK_KEYS, jobs[i], strict=True)),
                  "agent_digest": keys[i]["agent_digest"],
                  "code_revision": keys[i]["code_revision"]} for i in todo]
        digest = hashlib.sha1(json.dumps(tasks, sort_keys=True, default=str).encode())
        with tempfile.TemporaryDirectory() as scratch:
            run_dir = (out / "sweeps" / digest.hexdigest()[:16] if out is not None
                       else Path(scratch))
            done = run_sweep(_episode_task, tasks, run_dir, backend=backend,
                             workers=processes, address=address, resume=run_dir.exists(),
                             initializer=_single_thread_worker,
                             warmup=partial(_warm_up, tasks),
                             progress=progress,
                             desc="evaluation prints", unit="print")
        for i, res in zip(todo, done, strict=True):
            keep(i, dict(res))
    return [r for r in results if r is not None]


_TASK_KEYS = ("label", "spec", "geometry", "fidelity", "env_kwargs", "seed")


def _episode_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """One evaluation print as a sweep task (a JSON-able dict of :data:`_TASK_KEYS`,
    plus the parent's ``agent_digest``)."""
    job = tuple(task[k] for k in _TASK_KEYS)
    return _episode_job(job + ((task["agent_digest"],) if "agent_digest" in task else ()))


def _read_cached(path: Path, key: Mapping[str, Any]) -> dict[str, Any] | None:
    """The cached result in ``path`` if the file holds exactly ``key``, else None (a
    missing, unreadable or foreign file, or another key: the print runs again)."""
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        warnings.warn(f"{path}: unreadable cached print ({exc}); it runs again",
                      RuntimeWarning, stacklevel=3)
        return None
    if not isinstance(data, dict) or data.get("key") != key or not isinstance(
            data.get("result"), dict):
        return None
    return data["result"]


def _check_job(job: tuple) -> None:
    """``ValueError`` naming the field of a :func:`run_prints` job that cannot work."""
    if len(job) != len(_TASK_KEYS):
        raise ValueError(f"print job {job!r} must be ({', '.join(_TASK_KEYS)})")
    label, spec, geometry, _, env_kwargs, seed = job
    if not isinstance(label, str) or not label.strip():
        raise ValueError(f"agent label {label!r} must be a non-empty string")
    _parse_spec(spec)
    if geometry not in ENV_IDS:
        raise ValueError(f"geometry {geometry!r}: choose from {sorted(ENV_IDS)}")
    if not isinstance(env_kwargs, Mapping):
        raise ValueError(f"env overrides {env_kwargs!r} of {label!r} must be a mapping")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed {seed!r} of {label!r} must be an integer >= 0")


def _check_arguments(agents, geometries, seeds, fidelities, layers, overrides) -> None:
    """``ValueError`` naming the argument of :func:`evaluate_agents` that cannot work
    (labels, specs and the worker count: :func:`run_prints`)."""
    if not isinstance(agents, Mapping) or not agents:
        raise ValueError("agents must be a non-empty mapping label -> spec")
    geometries = list(geometries)
    unknown = [g for g in geometries if g not in ENV_IDS]
    if not geometries or unknown:
        raise ValueError(f"geometries={geometries!r}: choose from {sorted(ENV_IDS)}")
    seeds = list(seeds)
    if not seeds or any(isinstance(s, bool) or int(s) != s or s < 0 for s in seeds):
        raise ValueError(f"seeds={seeds!r} must be a non-empty list of integers >= 0")
    if len(set(int(s) for s in seeds)) != len(seeds):
        raise ValueError(f"seeds={seeds!r} holds a seed twice")
    if not fidelities:
        raise ValueError("fidelities must name at least one plant")
    lo, hi = layers
    if int(lo) != lo or int(hi) != hi or not 1 <= lo <= hi:
        raise ValueError(f"layers={layers!r} must be 1-based integers with first <= last")
    counts = {int(dict(fk).get("n_layers", overrides.get("n_layers", 10)))
              for fk in fidelities.values()}
    if lo > min(counts):
        raise ValueError(f"layers={tuple(layers)} selects no layer of a {min(counts)}-layer "
                         "print (n_layers)")


def _single_thread_worker() -> None:
    # One Numba thread and one torch thread per worker: more would oversubscribe the cores.
    one_numba_thread()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _padded(eps: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    """Per-layer entry ``key`` of the prints ``eps`` as (prints, planned layers), NaN
    after the last layer a stopped print finished."""
    n = max(e.get("n_layers_planned", len(e[key])) for e in eps)
    out = np.full((len(eps), n), np.nan)
    for k, e in enumerate(eps):
        out[k, :len(e[key])] = e[key]
    return out


def _nan_stat(stat, a: np.ndarray, min_n: int = 1) -> np.ndarray:
    """``stat(a, axis=0)`` over the finite entries of each column (NaN where a column
    has fewer than ``min_n``, without numpy's empty-slice warning)."""
    out = np.full(a.shape[1], np.nan)
    cols = np.isfinite(a).sum(axis=0) >= min_n
    if cols.any():
        out[cols] = stat(a[:, cols], axis=0)
    return out


def summarize(episodes: Sequence[Mapping[str, Any]],
              layers: tuple[int, int] = (3, 10)) -> list[dict[str, Any]]:
    """Per (fidelity, geometry, agent): RMS depth error of ``layers`` (mean, std, min, max
    over seeds, m), bound violations (requested powers outside the bounds where the laser
    is on, ``n_clipped``, plus non-zero requests where it is off, ``n_forced_off``), energy
    per layer (J, mean over layers and seeds) and act time (median, p95, s).

    A print the plant stopped (``stability_error``) counts with its finished layers:
    its missing layers are NaN, its RMS is over the finished layers of ``layers`` (NaN
    if none), the means over seeds skip NaN, and the row lists it under ``stopped``
    (seed, layers done, message).
    """
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for ep in episodes:
        groups.setdefault((ep["fidelity"], ep["geometry"], ep["agent"]), []).append(ep)
    rows = []
    for (fid, geom, label), eps in groups.items():
        eps = sorted(eps, key=lambda e: e["seed"])
        err = _padded(eps, "layer_error_m")
        lo, hi = max(1, layers[0]), min(err.shape[1], layers[1])
        if hi < lo:
            raise ValueError(f"layers={layers} selects no layer of a {err.shape[1]}-layer print")
        window = err[:, lo - 1:hi]
        done = np.isfinite(window).sum(axis=1)
        rms = np.full(len(eps), np.nan)
        rms[done > 0] = np.sqrt(np.nanmean(window[done > 0] ** 2, axis=1))
        ok = rms[np.isfinite(rms)]
        t = np.concatenate([e["act_time_s"] for e in eps])
        scores = [protocol.print_scores(np.asarray(e["depth_m"]), np.asarray(e["power_W"]),
                                        e["target_depth_m"], layers) for e in eps]
        rows.append({
            "layer_rms": protocol.bootstrap_mean([sc["layer_rms"] for sc in scores]),
            "segment_rms": protocol.bootstrap_mean([sc["segment_rms"] for sc in scores]),
            "segment_rms_per_seed_m": [sc["segment_rms"] for sc in scores],
            "fidelity": fid, "geometry": geom, "agent": label, "seeds": [e["seed"] for e in eps],
            "rms_depth_error_m": rms.tolist(),
            "rms_mean_m": float(ok.mean()) if ok.size else float("nan"),
            "rms_std_m": float(ok.std(ddof=1)) if ok.size > 1 else 0.0,
            "rms_min_m": float(ok.min()) if ok.size else float("nan"),
            "rms_max_m": float(ok.max()) if ok.size else float("nan"),
            "layer_error_mean_m": _nan_stat(np.nanmean, err).tolist(),
            "layer_error_std_m": (_nan_stat(lambda a, axis: np.nanstd(a, axis=axis, ddof=1),
                                            err, 2) if len(eps) > 1
                                  else np.zeros(err.shape[1])).tolist(),
            "layer_mean_depth_mean_m": _nan_stat(np.nanmean,
                                                 _padded(eps, "layer_mean_depth_m")).tolist(),
            "layer_mean_power_mean_W": _nan_stat(np.nanmean,
                                                 _padded(eps, "layer_mean_power_W")).tolist(),
            "stopped": [{"seed": e["seed"], "layers_done": e["n_layers_done"],
                         "message": e["stability_error"]}
                        for e in eps if e.get("stability_error")],
            "bound_violations": int(sum(e["n_clipped"] + e["n_forced_off"] for e in eps)),
            "energy_per_layer_J": float(np.mean(np.concatenate(
                [e["energy_per_layer_J"] for e in eps]))),
            "act_median_s": float(np.median(t)), "act_p95_s": float(np.percentile(t, 95)),
            "n_actions": int(t.size),
        })
    return rows


def _ci(b: Mapping[str, Any], scale: float = 1e6, fmt: str = ".2f") -> str:
    if not np.isfinite(b.get("mean", b.get("value", np.nan))):
        return "-"
    v = b.get("mean", b.get("value"))
    return f"{v * scale:{fmt}} [{b['lo'] * scale:{fmt}}, {b['hi'] * scale:{fmt}}]"


def markdown_table(summary: Sequence[Mapping[str, Any]],
                   layers: tuple[int, int] = (3, 10)) -> str:
    """The evaluation summary as a Markdown table (micrometres, joules, milliseconds):
    per plant, geometry and agent the layer-mean and per-segment RMS depth error over
    ``layers`` (:mod:`agents.protocol`: mean over seeds of the per-print RMS, with its
    95 % bootstrap interval), bound violations, energy, act time, stopped prints."""
    agg = protocol.AGGREGATION.format(lo=layers[0], hi=layers[1])
    head = (f"Aggregation: {agg}; [95 % bootstrap interval over seeds].\n\n"
            "| plant | geometry | agent | seeds | layer-mean RMS (um) | per-segment RMS (um) "
            "| bound violations | energy per layer (J) | act median (ms) | act p95 (ms) "
            "| prints stopped by the plant |\n"
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n")

    def stopped(r) -> str:
        return ", ".join(f"seed {s['seed']} after {s['layers_done']} layers"
                         for s in r.get("stopped", [])) or "none"

    def seeds(r) -> str:
        n = r["layer_rms"].get("n", len(r["seeds"]))
        total = len(r["seeds"])
        return f"{n}" if n == total else f"{n} of {total} (the others stopped before the window)"

    lines = [f"| {r['fidelity']} | {r['geometry']} | {r['agent']} | {seeds(r)} | "
             f"{_ci(r['layer_rms'])} | {_ci(r['segment_rms'])} | {r['bound_violations']} | "
             f"{r['energy_per_layer_J']:.4f} | {r['act_median_s'] * 1e3:.3f} | "
             f"{r['act_p95_s'] * 1e3:.3f} | {stopped(r)} |" for r in summary]
    return head + "\n".join(lines) + "\n"


def markdown_comparisons(comparisons: Sequence[Mapping[str, Any]],
                         floors_: Sequence[Mapping[str, Any]] = ()) -> str:
    """The paired comparisons (:func:`agents.protocol.compare_arms`) and floors as
    Markdown: difference (um) and ratio with 95 % bootstrap intervals, and the share of
    seeds on which the first arm was below the second."""
    out = []
    if floors_:
        out.append("Floor (seed-to-seed scatter at a constant input, same quantity as the "
                   "error) and the seeds' shared layer pattern beyond a quadratic trend:\n\n"
                   "| plant | geometry | from | layer-mean floor (um) | per-segment floor (um) "
                   "| shared pattern RMS (um) | its lag-1 autocorrelation |\n"
                   "| --- | --- | --- | --- | --- | --- | --- |")
        out += [f"| {f['plant']} | {f['geometry']} | {f['agent']} ({f['n_seeds']} seeds) | "
                f"{_ci(f['layer'])} | {_ci(f['segment'])} | {f['pattern_rms'] * 1e6:.2f} | "
                f"{f.get('pattern_lag1', float('nan')):+.2f} |" for f in floors_]
        out.append("")
    out.append("Paired comparisons (same seeds): a - b and a / b of the mean per-print RMS, "
               "[95 % bootstrap interval]; 'a < b' the share of seeds on which a was "
               "lower.\n\n"
               "| geometry | a (plant) | b (plant) | layer-mean a - b (um) | ratio | a < b "
               "| per-segment a - b (um) | ratio |\n"
               "| --- | --- | --- | --- | --- | --- | --- | --- |")
    for c in comparisons:
        la, sg = c["layer_rms"], c["segment_rms"]
        out.append(
            f"| {c['geometry']} | {c['a']} ({c['plant']}) | {c['b']} ({c['plant_b']}) | "
            f"{la['diff'] * 1e6:+.2f} [{la['diff_lo'] * 1e6:+.2f}, {la['diff_hi'] * 1e6:+.2f}] | "
            f"{la['ratio']:.2f} [{la['ratio_lo']:.2f}, {la['ratio_hi']:.2f}] | "
            f"{la['a_below_b']:.0%} | "
            f"{sg['diff'] * 1e6:+.2f} [{sg['diff_lo'] * 1e6:+.2f}, {sg['diff_hi'] * 1e6:+.2f}] | "
            f"{sg['ratio']:.2f} [{sg['ratio_lo']:.2f}, {sg['ratio_hi']:.2f}] |")
    return "\n".join(out) + "\n"


def plot_comparisons(comparisons: Sequence[Mapping[str, Any]], path: str | Path,
                     metric: str = "layer_rms", kind: str = "agents") -> Path:
    """Paired differences a - b (um) with their 95 % intervals, one row per comparison
    of ``kind``; zero drawn: an interval that crosses it is no difference."""
    import matplotlib.pyplot as plt

    rows = [c for c in comparisons if c["kind"] == kind]
    if not rows:
        raise ValueError(f"no comparisons of kind {kind!r}")
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(rows) + 1.2))
    for k, c in enumerate(rows):
        m = c[metric]
        ax.errorbar(m["diff"] * 1e6, k, xerr=[[(m["diff"] - m["diff_lo"]) * 1e6],
                                               [(m["diff_hi"] - m["diff"]) * 1e6]],
                    fmt="o", color="C0" if m["diff_hi"] < 0 else
                    ("C3" if m["diff_lo"] > 0 else "C7"), capsize=3)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([f"{c['geometry']}: {c['a']} - {c['b']}" + (
        "" if kind == "agents" else f" ({c['plant']} - {c['plant_b']})") for c in rows],
        fontsize=7)
    ax.axvline(0.0, color="k", lw=0.8)
    what = "layer-mean" if metric == "layer_rms" else "per-segment"
    ax.set_xlabel(f"a - b, {what} RMS depth error (um)\n(paired seeds, 95 % bootstrap; "
                  "blue: a lower, red: a higher, grey: not resolved)", fontsize=8)
    ax.invert_yaxis()
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_agent_layer_averages(summary: Sequence[Mapping[str, Any]], geometry: str,
                              fidelity: str,
                              path: str | Path, target_depth: float = 30e-6) -> Path:
    """Closed-loop layer averages of every agent on one geometry and plant: layer-mean
    depth (mean over seeds, band: +- one std) and layer-mean power."""
    import matplotlib.pyplot as plt

    rows = [r for r in summary if r["geometry"] == geometry and r["fidelity"] == fidelity]
    if not rows:
        raise ValueError(f"no results for geometry={geometry!r}, fidelity={fidelity!r}")
    fig, (ax_d, ax_p) = plt.subplots(1, 2, figsize=(11, 3.8))
    for k, r in enumerate(rows):
        d = np.array(r["layer_mean_depth_mean_m"]) * 1e6
        s = np.array(r["layer_error_std_m"]) * 1e6
        layers = np.arange(1, d.size + 1)
        ax_d.plot(layers, d, marker="o", color=f"C{k}",
                  label=f"{r['agent']} (RMS {r['rms_mean_m'] * 1e6:.2f} um)")
        ax_d.fill_between(layers, d - s, d + s, color=f"C{k}", alpha=0.15)
        ax_p.plot(layers, r["layer_mean_power_mean_W"], marker="o", color=f"C{k}",
                  label=r["agent"])
    ax_d.axhline(target_depth * 1e6, ls="--", color="k", lw=1.0, label="target")
    ax_d.set_ylabel("layer-mean melt pool depth (um)")
    ax_p.set_ylabel("layer-mean laser power (W)")
    for ax in (ax_d, ax_p):
        ax.set_xlabel("layer")
        ax.grid(alpha=0.3)
    ax_d.legend(fontsize=8)
    n = len(rows[0]["seeds"])
    fig.suptitle(f"{geometry}, {fidelity}: mean over {n} seeds (band: +- 1 std)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_learning_curve(runs: Sequence[str | Path], path: str | Path,
                        baselines: Mapping[str, float] | None = None) -> Path:
    """RMS depth error of the evaluation seeds (m -> um) against environment steps, one line
    per training run (``<run>/evaluations.npz``), their mean in black, and ``baselines``
    (label -> RMS, m; e.g. MPC, open loop on the same seeds and plant) as horizontal lines."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    curves = []
    for k, run in enumerate(runs):
        with np.load(Path(run) / "evaluations.npz") as z:
            steps, rms = z["timesteps"], z["rms_depth_error_m"].mean(axis=1)
        curves.append((steps, rms))
        ax.plot(steps, rms * 1e6, color=f"C{k}", alpha=0.6, lw=1, label=f"{Path(run).name}")
    n = min(c[0].size for c in curves)
    if n and all(np.array_equal(c[0][:n], curves[0][0][:n]) for c in curves):
        ax.plot(curves[0][0][:n], np.mean([c[1][:n] for c in curves], axis=0) * 1e6, color="k",
                lw=2, label=f"mean of {len(curves)} seeds")
    for j, (lab, v) in enumerate((baselines or {}).items()):
        ax.axhline(v * 1e6, ls="--", color=f"C{len(runs) + j}", label=lab)
    ax.set_xlabel("environment steps (layers printed)")
    ax.set_ylabel("RMS depth error, layers 3-10 (um)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
