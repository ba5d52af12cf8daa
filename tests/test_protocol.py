"""The evaluation protocol (agents.protocol) on synthetic prints whose answers are known,
and the agents' hygiene: the nominal agent, reset between prints, bounded history."""

from __future__ import annotations

import numpy as np
import pytest

from agents import protocol
from agents.lpv import synthetic_model
from agents.model_agent import MAX_HISTORY
from agents.mpc import LPVMPCAgent
from agents.nominal import NominalAgent

N = 40


def test_print_scores_on_a_known_print():
    depth = np.full((10, N), 30e-6)
    power = np.full((10, N), 120.0)
    depth[4] += 2e-6  # layer 5: +2 um everywhere
    depth[6, :20] += 4e-6  # layer 7: +4 um on half the segments (layer mean +2 um)
    power[8, 30:] = 0.0  # layer 9: 10 segments off, their depth ignored
    depth[8, 30:] = 1.0
    s = protocol.print_scores(depth, power, 30e-6, (3, 10))
    assert s["layer_rms"] == pytest.approx(np.sqrt((2**2 + 2**2) / 8) * 1e-6, rel=1e-9)
    seg = np.concatenate([np.full(40, 2.0), np.full(20, 4.0)])
    n_lit = 8 * 40 - 10
    assert s["segment_rms"] == pytest.approx(np.sqrt(np.sum(seg**2) / n_lit) * 1e-6, rel=1e-9)
    # a print stopped before the window scores NaN, it does not raise
    assert np.isnan(protocol.print_scores(depth[:2], power[:2], 30e-6, (3, 10))["layer_rms"])


def test_bootstrap_interval_covers_the_mean_at_its_level():
    rng = np.random.default_rng(0)
    hits = 0
    for k in range(200):
        x = rng.normal(1.0, 0.3, 10)
        b = protocol.bootstrap_mean(x, n_boot=2000, seed=k)
        hits += b["lo"] <= 1.0 <= b["hi"]
        assert b["lo"] <= b["mean"] <= b["hi"]
    # percentile bootstrap with 10 samples under-covers a little: 0.85-0.99
    assert 0.85 <= hits / 200 <= 0.99


def test_paired_difference_resolves_what_the_unpaired_scatter_hides():
    rng = np.random.default_rng(1)
    seed_effect = rng.normal(0.0, 1.0, 12)  # large seed-to-seed scatter, shared
    a = 5.0 + seed_effect
    b = 5.2 + seed_effect + rng.normal(0.0, 0.02, 12)
    p = protocol.paired(a, b)
    assert p["diff_hi"] < 0.0 and p["a_below_b"] == 1.0  # a is lower on every seed
    ua, ub = protocol.bootstrap_mean(a), protocol.bootstrap_mean(b)
    assert ua["hi"] > ub["lo"]  # the unpaired intervals overlap
    same = protocol.paired(a, a + rng.normal(0.0, 0.02, 12))
    assert same["diff_lo"] < 0.0 < same["diff_hi"]
    with pytest.raises(ValueError, match="same seeds"):
        protocol.paired(a, b[:5])


def test_floor_measures_the_seed_scatter_and_the_shared_pattern():
    rng = np.random.default_rng(2)
    n_seeds, sigma = 40, 1.0e-6
    pattern = 0.75e-6 * (-1.0) ** np.arange(10)  # the same alternation on every seed
    trend = 30e-6 + 0.5e-6 * np.arange(10)
    depths, powers = [], []
    for _ in range(n_seeds):
        layer = trend + pattern + rng.normal(0.0, sigma, 10)
        depths.append(np.repeat(layer[:, None], N, axis=1) + rng.normal(0.0, 2e-6, (10, N)))
        powers.append(np.full((10, N), 125.0))
    f = protocol.floor(depths, powers, 30e-6, (3, 10), n_boot=200)
    assert f["layer"]["value"] == pytest.approx(np.sqrt(sigma**2 + 4e-12 / N), rel=0.15)
    assert f["segment"]["value"] == pytest.approx(np.sqrt(sigma**2 + 4e-12), rel=0.1)
    assert f["pattern_rms"] == pytest.approx(0.75e-6, rel=0.25)
    assert f["pattern_lag1"] < -0.6  # a period-2 alternation
    # without the pattern the same check finds none
    flat = [d - np.repeat(pattern[:, None], N, axis=1) for d in depths]
    assert protocol.floor(flat, powers, 30e-6, (3, 10), n_boot=50)["pattern_rms"] < 0.15e-6


def test_nominal_agent_is_the_mpc_without_shaping():
    model = synthetic_model()
    nom, mpc = NominalAgent(model, estimator="off"), LPVMPCAgent(model, estimator="off")
    mask = np.ones(N, dtype=bool)
    mask[:6] = False
    u = nom.act(np.array([650.0]), {"next_mask": mask})
    assert np.all(u[~mask] == 0.0)
    assert np.all(u[mask] == u[mask][0]) and u[mask][0] == nom.nominal_power(650.0)
    A, B, c, _ = model.at(650.0)
    x_ss = np.linalg.solve(np.eye(2) - A, B * u[mask][0] + c)
    assert x_ss[0] == pytest.approx(30e-6, rel=1e-9)
    assert nom.nominal_power(650.0) == pytest.approx(mpc.nominal_power(650.0), rel=1e-12)
    assert repr(nom) == "NominalAgent(estimator='off')"


def test_rollout_resets_the_agent_and_history_is_bounded(monkeypatch):
    import gymnasium as gym

    import lpbf_env  # noqa: F401
    from lpbf_env.rollout import run_episode

    model = synthetic_model()
    agent = LPVMPCAgent(model)
    env = gym.make("LPBF-Brick-v0", dx=18e-6, n_layers=2)
    run_episode(env, agent, seed=0, progress=False)
    first = [h["power"].copy() for h in agent.history]
    run_episode(env, agent, seed=0, progress=False)  # reused: reset, same print again
    assert len(agent.history) == 2
    for a, b in zip(first, agent.history, strict=True):
        np.testing.assert_array_equal(a, b["power"])
    monkeypatch.setattr("agents.model_agent.MAX_HISTORY", 5)
    for k in range(12):
        agent.act(np.array([600.0 + k]), {"next_mask": np.ones(N, dtype=bool)})
    assert len(agent.history) == 5 and agent.history[-1]["theta"] == 611.0
    assert MAX_HISTORY >= 1000


def test_alternation_resolves_a_shared_period_two_pattern_and_not_noise():
    """A +-0.5 um alternation every seed shares is found (interval off zero, value about
    +0.5 um with the sign of layer 2); white noise of 1 um alone leaves an interval on
    zero. The check can fail: the same noise with the pattern added is resolved."""
    rng = np.random.default_rng(0)
    layers = np.arange(1, 11)
    trend = 25e-6 + 0.4e-6 * layers
    noise = rng.normal(0.0, 1e-6, (10, 10))
    quiet = protocol.alternation(trend + noise)
    assert quiet["lo"] < 0.0 < quiet["hi"]
    loud = protocol.alternation(trend + noise + 0.5e-6 * (-1.0) ** layers)
    assert loud["lo"] > 0.0 and abs(loud["mean"] - 0.5e-6) < 0.3e-6
