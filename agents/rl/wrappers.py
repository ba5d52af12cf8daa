"""Gymnasium wrappers that give a learning agent the same information as the LPV-MPC.

The env's observation is ``[theta]`` (K) and its action the (N,) power profile in W.
A policy network learns faster from a few O(1) features and a few O(1) outputs,
so the RL baseline sees the env through two wrappers. Neither adds information
the MPC lacks: the MPC reads theta from the observation and the laser-on set
from ``info["next_mask"]``; the layer index is ``info["next_layer"]``.

:class:`LayerObservation`
    observation ``[theta, layer / n_layers]`` (K, dimensionless), optionally
    followed by the N entries of the next layer's laser-on mask (0 or 1).

:class:`KnotPowerAction`
    action: K knot powers in W, ``Box(u_min, u_max, (K,))``. The profile is the
    piecewise-linear interpolation of the knots, spread evenly over the laser-on
    segments of the next layer (in scan order), and 0 W where the laser is off.
    Every profile it produces is inside the power bounds. With K = N on a layer
    where the laser is on everywhere the knots are the profile itself.

Both transformations are also plain functions (:func:`layer_features`,
:func:`knots_to_profile`) so that :class:`agents.rl.RLAgent` answers the
``act(observation, info)`` call of every agent without an env.

Stack them as ``RescaleAction(KnotPowerAction(env), -1, 1)`` and
``LayerObservation(...)``; :func:`agents.rl.wrap_env` does exactly that.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

THETA_HIGH = 6000.0
"""Upper bound of theta in the observation space, K (the env's own bound, ``T_CAP``)."""


def layer_features(observation: np.ndarray, info: Mapping[str, Any], n_layers: int,
                   mask_in_obs: bool = False, layer_in_obs: bool = True) -> np.ndarray:
    """Policy input from the env's observation and info.

    :param observation: ``[theta]``, K (one finite value, else ``ValueError``).
    :param info: the env's info; ``next_layer`` (index of the layer to print) and,
        if ``mask_in_obs``, ``next_mask`` (bool (N,)) are read.
    :param n_layers: layers of the part, to scale the layer index to [0, 1].
    :param layer_in_obs: include the layer index (False: theta and the mask only).
    :return: float32 ``[theta(, next_layer / n_layers)(, mask...)]``.
    """
    if layer_in_obs and "next_layer" not in info:
        raise ValueError("info has no 'next_layer' entry (the layer index the policy needs)")
    obs = np.asarray(observation, dtype=np.float64).reshape(-1)
    if obs.size != 1 or not np.isfinite(obs[0]):
        raise ValueError(f"observation {obs.tolist()} must be one finite theta, K")
    theta = float(obs[0])
    feats = [theta] + ([float(info["next_layer"]) / float(n_layers)] if layer_in_obs else [])
    if mask_in_obs:
        feats.extend(np.asarray(info["next_mask"], dtype=np.float64).tolist())
    return np.asarray(feats, dtype=np.float32)


def knots_to_profile(knots: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Power profile (W, (N,)) from K knot powers (W) over the laser-on segments ``mask``.

    The knots sit at evenly spaced positions from the first to the last laser-on
    segment (counted along the on-segments only); each on-segment takes the
    linear interpolation of its position, each off-segment 0 W. With a single
    knot, or a single on-segment, the profile is constant.
    """
    knots = np.asarray(knots, dtype=np.float64).reshape(-1)
    mask = np.asarray(mask, dtype=bool).reshape(-1)
    out = np.zeros(mask.size)
    n_on = int(mask.sum())
    if n_on == 0:
        return out
    if knots.size == 1 or n_on == 1:
        out[mask] = knots.mean()
        return out
    pos = np.linspace(0.0, n_on - 1.0, knots.size)
    out[mask] = np.interp(np.arange(n_on, dtype=np.float64), pos, knots)
    return out


class _FeatureObservation(gym.Wrapper):
    """An observation wrapper whose observation is ``self._features(obs, info)`` of the
    env's (the info passed on unchanged)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._features(obs, info), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._features(obs, info), reward, terminated, truncated, info


class LayerObservation(_FeatureObservation, gym.utils.RecordConstructorArgs):
    """Observation ``[theta (K), next_layer / n_layers]`` (+ the next layer's mask).

    ``Box([0, 0(, 0...)], [6000, 1(, 1...)], float32)``. The layer index and the
    mask come from the env's info, which the MPC reads too; the info is passed on
    unchanged.

    :param mask_in_obs: append the N entries of ``info["next_mask"]`` (0/1).
    :param layer_in_obs: include the layer index (default True); without it the
        policy sees theta (and the mask) only.
    """

    def __init__(self, env: gym.Env, mask_in_obs: bool = False, layer_in_obs: bool = True):
        gym.utils.RecordConstructorArgs.__init__(self, mask_in_obs=mask_in_obs,
                                                 layer_in_obs=layer_in_obs)
        gym.Wrapper.__init__(self, env)
        p = env.unwrapped.cfg.process
        self.n_layers = int(p.n_layers)
        self.mask_in_obs = bool(mask_in_obs)
        self.layer_in_obs = bool(layer_in_obs)
        n = 1 + int(self.layer_in_obs) + (p.n_controls if self.mask_in_obs else 0)
        low = np.zeros(n, dtype=np.float32)
        high = np.ones(n, dtype=np.float32)
        high[0] = THETA_HIGH
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

    def _features(self, obs, info):
        return layer_features(obs, info, self.n_layers, self.mask_in_obs, self.layer_in_obs)



class KnotPowerAction(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Action: K knot powers in W, interpolated over the next layer's laser-on segments.

    ``Box(u_min, u_max, (K,), float32)``; see :func:`knots_to_profile`. The mask
    is the ``info["next_mask"]`` of the last ``reset``/``step``, the same one the
    MPC plans for.

    :param n_knots: K, 1 <= K <= N.
    """

    def __init__(self, env: gym.Env, n_knots: int = 4):
        gym.utils.RecordConstructorArgs.__init__(self, n_knots=n_knots)
        gym.Wrapper.__init__(self, env)
        p = env.unwrapped.cfg.process
        if not 1 <= int(n_knots) <= p.n_controls:
            raise ValueError(f"n_knots={n_knots} must be in [1, N={p.n_controls}]")
        self.n_knots = int(n_knots)
        self.action_space = spaces.Box(p.power_min, p.power_max, (self.n_knots,), np.float32)
        self._mask = np.ones(p.n_controls, dtype=bool)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._mask = np.asarray(info["next_mask"], dtype=bool)
        return obs, info

    def step(self, action):
        knots = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low,
                        self.action_space.high)
        obs, reward, terminated, truncated, info = self.env.step(
            knots_to_profile(knots, self._mask))
        self._mask = np.asarray(info["next_mask"], dtype=bool)
        return obs, reward, terminated, truncated, info


# --------------------------------------------------------------------------- the control recipe
# The wrappers below are the training recipe of docs/rl.md: a policy that sees what a
# control engineer would feed back (the last layer's error and power) and the next
# layer's shape, a reward on the quantity it is judged on, a residual on top of the
# nominal agent, and plants drawn at random around the nominal one.

CONTROL_FEATURES = ("theta/1000K", "next_layer/n_layers", "last_error/d_ref",
                    "last_power", "next_lit_fraction", "next_first_lit/N", "next_last_lit/N")
"""The policy input of :func:`control_features`, in order (all O(1), dimensionless)."""


def lit_means(info: Mapping[str, Any]) -> tuple[float, float] | None:
    """(mean depth m, mean power W) over the lit segments (``info["power"]`` > 0) of the
    layer an info reports, or None when it reports none (after ``reset``) or none was lit."""
    if "depth" not in info or "power" not in info:
        return None
    power = np.asarray(info["power"], dtype=np.float64).reshape(-1)
    lit = power > 0.0
    if not lit.any():
        return None
    depth = np.asarray(info["depth"], dtype=np.float64).reshape(-1)
    return float(depth[lit].mean()), float(power[lit].mean())


def control_features(observation: np.ndarray, info: Mapping[str, Any], n_layers: int,
                     target_depth: float, power_min: float, power_max: float) -> np.ndarray:
    """Policy input (:data:`CONTROL_FEATURES`) from the env's observation and info.

    theta / 1000 K; the index of the layer to print over ``n_layers``; the last layer's
    mean depth error over its lit segments (``info["depth"]`` where ``info["power"]`` >
    0) divided by the target depth d_ref (0 before the first layer); its mean lit power
    mapped from [u_min, u_max] to [-1, 1] (0 before the first layer); the next layer's
    lit fraction and the positions of its first and last lit segments over N (0 for an
    unlit layer).

    :param observation: ``[theta]``, K.
    :param info: the env's info (``next_layer``, ``next_mask``; after a step also
        ``depth``, m, and ``power``, W).
    :return: float32 (7,), each clipped to [-10, 10] (the observation space).
    """
    obs = np.asarray(observation, dtype=np.float64).reshape(-1)
    if obs.size != 1 or not np.isfinite(obs[0]):
        raise ValueError(f"observation {obs.tolist()} must be one finite theta, K")
    for key in ("next_layer", "next_mask"):
        if key not in info:
            raise ValueError(f"info has no {key!r} entry (the policy input needs it)")
    mask = np.asarray(info["next_mask"], dtype=bool).reshape(-1)
    err, pw = 0.0, 0.0
    last_layer = lit_means(info)
    if last_layer is not None:
        err = (last_layer[0] - target_depth) / target_depth
        pw = 2.0 * (last_layer[1] - power_min) / (power_max - power_min) - 1.0
    on = np.flatnonzero(mask)
    n = max(mask.size, 1)
    first, last = (on[0] / n, (on[-1] + 1) / n) if on.size else (0.0, 0.0)
    x = np.array([obs[0] / 1000.0, float(info["next_layer"]) / float(n_layers), err, pw,
                  on.size / n, first, last], dtype=np.float32)
    return np.clip(x, -10.0, 10.0)


class ControlObservation(_FeatureObservation, gym.utils.RecordConstructorArgs):
    """Observation :func:`control_features` (7 values, see :data:`CONTROL_FEATURES`).

    ``Box(-10, 10, (7,), float32)``; the info is passed on unchanged.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self.observation_space = spaces.Box(-10.0, 10.0, (len(CONTROL_FEATURES),), np.float32)

    def _features(self, obs, info):
        p = self.env.unwrapped.cfg.process
        return control_features(obs, info, p.n_layers, p.target_depth, p.power_min,
                                p.power_max)


def layer_mean_reward(info: Mapping[str, Any], prev_power: float | None, target_depth: float,
                      power_min: float, power_max: float, rate: float) -> float:
    """``-((mean lit depth - d_ref) / d_ref)^2 - rate ((P - P_prev) / (u_max - u_min))^2``
    of one printed layer (dimensionless): the squared layer-mean error the policy is
    scored on, and a small charge on the change of the layer's mean lit power P (W)
    from the layer before (none on the first layer, ``prev_power`` None)."""
    means = lit_means(info)
    if means is None:
        return 0.0
    err = (means[0] - target_depth) / target_depth
    du = 0.0 if prev_power is None else (means[1] - prev_power) / (power_max - power_min)
    return -(err ** 2) - rate * du ** 2


class LayerMeanReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Training reward :func:`layer_mean_reward` in place of the env's (which stays the
    paper's cost, in ``info["env_reward"]``).

    :param rate: weight of the power-change term (-), default 0.05 (the env's r).
    """

    def __init__(self, env: gym.Env, rate: float = 0.05):
        gym.utils.RecordConstructorArgs.__init__(self, rate=rate)
        gym.Wrapper.__init__(self, env)
        if not (np.isfinite(rate) and rate >= 0):
            raise ValueError(f"rate={rate} must be finite and >= 0")
        self.rate = float(rate)
        self._prev: float | None = None

    def reset(self, **kwargs):
        self._prev = None
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        p = self.env.unwrapped.cfg.process
        r = layer_mean_reward(info, self._prev, p.target_depth, p.power_min, p.power_max,
                              self.rate)
        means = lit_means(info)
        self._prev = means[1] if means is not None else self._prev
        return obs, r, terminated, truncated, {**info, "env_reward": reward}


def nominal_base(env: gym.Env) -> Any:
    """The base agent of a residual policy on ``env``: the ``nominal`` agent built for
    it (:meth:`agents.nominal.NominalAgent.from_env`) on the shipped LPV model of its
    plant, or, where none is shipped (e.g. the thermal plant at dx = 14 um), on the
    default model (:data:`agents.model_agent.DEFAULT_MODEL_PATH`), the mismatch kept in
    ``agent.mismatches``. A randomised plant is a deliberate mismatch: not warned."""
    import warnings

    from agents.model_agent import DEFAULT_MODEL_PATH, ModelMismatchWarning
    from agents.nominal import NominalAgent

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ModelMismatchWarning)
        try:
            return NominalAgent.from_env(env)
        except ValueError:  # no shipped model of this plant
            return NominalAgent.from_env(env, model=DEFAULT_MODEL_PATH)


def residual_profile(base: np.ndarray, action: np.ndarray, mask: np.ndarray, span: float,
                     power_min: float, power_max: float) -> np.ndarray:
    """``base`` (W, (N,)) plus ``span`` (W) times the knots ``action`` (in [-1, 1]^K)
    interpolated over the lit segments, clipped to the bounds; 0 W where ``mask`` is off."""
    a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
    mask = np.asarray(mask, dtype=bool)
    out = np.asarray(base, dtype=np.float64) + knots_to_profile(span * a, mask)
    return np.where(mask, np.clip(out, power_min, power_max), 0.0)


class ResidualAction(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Action: K values in [-1, 1], a residual of up to ``span_W`` W on the power of a
    base agent (default the ``nominal`` agent built for the env,
    :class:`agents.nominal.NominalAgent`), interpolated over the next layer's lit
    segments (:func:`residual_profile`). The base agent sees every observation and
    info, as it would running alone (its bias filter included), and is reset with the env.

    :param n_knots: K, 1 <= K <= N.
    :param span_W: the largest residual, W.
    """

    def __init__(self, env: gym.Env, n_knots: int = 2, span_W: float = 25.0, base: Any = None):
        gym.utils.RecordConstructorArgs.__init__(self, n_knots=n_knots, span_W=span_W)
        gym.Wrapper.__init__(self, env)
        p = env.unwrapped.cfg.process
        if not 1 <= int(n_knots) <= p.n_controls:
            raise ValueError(f"n_knots={n_knots} must be in [1, N={p.n_controls}]")
        if not (np.isfinite(span_W) and span_W > 0):
            raise ValueError(f"span_W={span_W} must be a positive power, W")
        self.n_knots, self.span = int(n_knots), float(span_W)
        self.action_space = spaces.Box(-1.0, 1.0, (self.n_knots,), np.float32)
        self._base_given = base
        self.base = base
        self._obs = None
        self._info: Mapping[str, Any] = {}

    def _make_base(self):
        return self._base_given if self._base_given is not None else nominal_base(self.env)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        # rebuilt per print: a randomised env may have changed its masks and bounds
        self.base = self._make_base()
        self.base.reset()
        self._obs, self._info = obs, info
        return obs, info

    def step(self, action):
        p = self.env.unwrapped.cfg.process
        mask = np.asarray(self._info["next_mask"], dtype=bool)
        base = self.base.act(self._obs, self._info)
        u = residual_profile(base, action, mask, self.span, p.power_min, p.power_max)
        obs, reward, terminated, truncated, info = self.env.step(u)
        self._obs, self._info = obs, info
        return obs, reward, terminated, truncated, info


def random_part(rng: np.random.Generator, n_layers: int, n_controls: int) -> np.ndarray:
    """A random trapezoid (bool (n_layers, N)): a base of 50-100 % of the track (the
    lit fractions the surrogate was fitted on, brick and overhang), at a random place,
    each side moving out or in by 0 or 1 segment per layer (drawn per side), never
    narrower than half the track. The brick is one of its shapes; the overhang is
    close to one."""
    half = n_controls // 2
    base = int(rng.integers(half, n_controls + 1))
    lo = int(rng.integers(0, n_controls - base + 1))
    hi = lo + base
    dlo, dhi = int(rng.integers(-1, 2)), int(rng.integers(-1, 2))
    masks = np.zeros((n_layers, n_controls), dtype=bool)
    for k in range(n_layers):
        a = min(max(0, lo - dlo * k), n_controls - half)
        b = max(min(n_controls, hi + dhi * k), a + half)
        masks[k, a:b] = True
    return masks


_DR_STREAM = 0x5D0
"""Spawn key that keeps the randomisation's draws apart from the env's own stream."""


class DomainRandomization(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Every print on a plant drawn around the nominal one: at each ``reset`` the
    absorptivity (-) and the layer thickness (m) are drawn uniformly from their ranges
    and the part from ``parts`` ("brick", "overhang", "random": :func:`random_part`),
    and the env is rebuilt with them (:meth:`lpbf_env.env.LPBFLayerEnv.reconfigure`).
    The draws come from a generator seeded by the first ``reset(seed=...)``; what was
    drawn is ``info["randomized"]``.

    :param absorptivity: (low, high), default 0.27 +- 15 % (the surrogate's absorptivity
        scaling was measured at 0.24 and 0.30: the ends are a short extrapolation).
    :param layer_thickness: (low, high), m, default 20-30 um.
    :param parts: the shapes to draw from, with equal probability.
    """

    def __init__(self, env: gym.Env, absorptivity: tuple[float, float] = (0.2295, 0.3105),
                 layer_thickness: tuple[float, float] = (20e-6, 30e-6),
                 parts: tuple[str, ...] = ("brick", "overhang", "random")):
        gym.utils.RecordConstructorArgs.__init__(self, absorptivity=absorptivity,
                                                 layer_thickness=layer_thickness, parts=parts)
        gym.Wrapper.__init__(self, env)
        for name, (lo, hi) in (("absorptivity", absorptivity),
                               ("layer_thickness", layer_thickness)):
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
                raise ValueError(f"{name}=({lo}, {hi}) must be a positive range")
        bad = [p for p in parts if p not in ("brick", "overhang", "random")]
        if bad or not parts:
            raise ValueError(f"parts={parts!r}: choose from 'brick', 'overhang', 'random'")
        self.ranges = {"absorptivity": tuple(map(float, absorptivity)),
                       "layer_thickness": tuple(map(float, layer_thickness))}
        self.parts = tuple(parts)
        self._rng: np.random.Generator | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None or self._rng is None:
            # a stream of its own: default_rng(seed) would repeat the env's np_random
            self._rng = np.random.default_rng(
                None if seed is None else np.random.SeedSequence([int(seed), _DR_STREAM]))
        base = self.env.unwrapped
        p = base.cfg.process
        draw = {k: float(self._rng.uniform(lo, hi)) for k, (lo, hi) in self.ranges.items()}
        part = self.parts[int(self._rng.integers(len(self.parts)))]
        geometry = (random_part(self._rng, p.n_layers, p.n_controls) if part == "random"
                    else part)
        base.reconfigure(geometry=geometry, **draw)
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, {**info, "randomized": {**draw, "part": part}}
