"""RL baseline: wrappers, a short training run end to end, reloading, clear errors."""

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agents.rl import (
    MODEL_FILE,
    NETWORK_FILE,
    NORM_FILE,
    WEIGHTS_FILE,
    RLAgent,
    load_hyperparams,
    parse_hyperparams,
    train,
    wrap_env,
)
from agents.rl.wrappers import knots_to_profile, layer_features

TINY = {"dx": 18e-6, "n_layers": 2}


def tiny_hyperparams(algo: str, n_envs: int = 1) -> dict:
    hp = load_hyperparams(f"agents/rl/hyperparams/{algo}.yml", "LPBF-Brick-v0")
    # the plain form (knot powers over the bounds, theta and the layer index) on a tiny
    # thermal plant; the shipped recipe's wrappers are tested in test_rl_recipe.py
    hp.update(n_envs=n_envs, env_kwargs=dict(TINY), env_wrapper=[
        {"agents.rl.wrappers.KnotPowerAction": {"n_knots": 2}},
        {"agents.rl.wrappers.LayerObservation": {"mask_in_obs": False}}])
    if algo == "sac":
        hp.update(learning_starts=8, batch_size=16, gradient_steps=1)
    else:
        hp.update(n_steps=8, batch_size=8, n_epochs=2)
    return hp


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")
@pytest.mark.parametrize("mask_in_obs", [False, True])
def test_wrapped_env_passes_check_env(mask_in_obs):
    env = wrap_env(gym.make("LPBF-Brick-v0", max_episode_steps=2, **TINY), n_knots=4,
                   mask_in_obs=mask_in_obs)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (42 if mask_in_obs else 2,)
    assert env.action_space.shape == (4,)
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    obs, info = env.reset(seed=3)
    assert obs[0] == pytest.approx(293.0, abs=1.0) and obs[1] == 0.0
    _, _, _, _, info = env.step(np.array([1.0, 1.0, -1.0, -1.0], dtype=np.float32))
    # knots 150, 150, 100, 100 W interpolated over 40 segments
    assert info["power"][0] == pytest.approx(150.0) and info["power"][-1] == pytest.approx(100.0)
    assert np.all(np.diff(info["power"]) <= 1e-12)
    env.close()


def test_knots_to_profile_stays_in_bounds_and_off_where_masked():
    mask = np.zeros(40, dtype=bool)
    mask[10:30] = True
    u = knots_to_profile(np.array([100.0, 150.0]), mask)
    assert np.all(u[~mask] == 0.0)
    np.testing.assert_allclose(u[mask], np.linspace(100.0, 150.0, 20))
    full = np.ones(40, dtype=bool)
    knots = np.linspace(101.0, 149.0, 40)
    np.testing.assert_allclose(knots_to_profile(knots, full), knots)  # K = N: the profile
    assert np.all(knots_to_profile(np.array([120.0]), mask)[mask] == 120.0)
    assert not knots_to_profile(np.array([120.0, 130.0]), np.zeros(40, bool)).any()


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")
def test_theta_only_observation_passes_check_env():
    env = wrap_env(gym.make("LPBF-Brick-v0", max_episode_steps=2, **TINY), n_knots=2,
                   layer_in_obs=False)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (1,)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1,) and obs[0] == pytest.approx(293.0, abs=1.0)
    env.close()


def test_layer_features_need_the_layer_index():
    with pytest.raises(ValueError, match="next_layer"):
        layer_features(np.array([500.0]), {"next_mask": np.ones(40, bool)}, 10)
    f = layer_features(np.array([500.0]), {"next_layer": 5, "next_mask": np.ones(40, bool)}, 10)
    np.testing.assert_array_equal(f, np.array([500.0, 0.5], dtype=np.float32))


def test_hyperparams_parse_in_rl_zoo_format():
    hp = parse_hyperparams(load_hyperparams("agents/rl/hyperparams/sac.yml", "LPBF-Brick-v0"))
    assert hp["policy"] == "MlpPolicy" and hp["n_envs"] >= 1
    assert hp["normalize"]["norm_obs"] is True
    assert hp["algo_kwargs"]["policy_kwargs"]["net_arch"] == [64, 64]
    assert hp["wrapper"]["n_knots"] == 2
    with pytest.raises(ValueError, match="no entry"):
        load_hyperparams("agents/rl/hyperparams/sac.yml", "LPBF-Nothing-v0")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("sac")
    meta = train("sac", tiny_hyperparams("sac"), out, n_timesteps=24, eval_freq=12,
                 eval_seeds=(500,), eval_layers=(1, 2), checkpoint_freq=12, progress=False)
    return out, meta


def test_short_sac_run_saves_reloads_and_acts_identically(trained):
    out, meta = trained
    assert meta["timesteps"] == 24 and meta["algo"] == "sac"
    for sub in ("final", "best", "checkpoint"):
        assert {p.name for p in (out / sub).iterdir()} == {
            NETWORK_FILE, WEIGHTS_FILE, NORM_FILE, MODEL_FILE, "hyperparams.yml"}
    with np.load(out / "evaluations.npz") as z:
        assert z["timesteps"].tolist() == [0, 12, 24]
        assert np.all(np.isfinite(z["rms_depth_error_m"]))
    a, b = RLAgent(out / "final"), RLAgent(out / "final" / NETWORK_FILE)
    t = RLAgent(out / "final", trusted=True)  # SB3's own loader: the run's own files
    assert a.model is None and t.model is not None
    obs = np.array([812.5], dtype=np.float32)
    info = {"next_layer": 1, "next_mask": np.ones(40, bool)}
    ua, ub = a.act(obs, info), b.act(obs, info)
    np.testing.assert_array_equal(ua, ub)
    np.testing.assert_array_equal(ua, t.act(obs, info))  # the saved weights are SB3's
    # The agent gives what SB3's own predict gives on the normalised input (float32 actions).
    z = a.normalize(layer_features(obs, info, a.n_layers, a.mask_in_obs, a.layer_in_obs))
    act, _ = t.model.predict(z, deterministic=True)
    knots = 100.0 + 0.5 * (np.clip(act.astype(np.float64), -1, 1) + 1.0) * 50.0
    np.testing.assert_allclose(ua, knots_to_profile(knots, info["next_mask"]), rtol=0,
                               atol=1e-5)
    assert np.all((ua >= 100.0) & (ua <= 150.0))
    for theta in (293.0, 700.0, 1200.0):  # NumPy forward pass == the torch network
        z = a.normalize(layer_features(np.array([theta]), info, a.n_layers, a.mask_in_obs,
                                          a.layer_in_obs))
        np.testing.assert_allclose(a.policy_action(z), t.torch_action(z), rtol=0, atol=1e-6)
    mask = np.zeros(40, bool)
    mask[5:15] = True
    u = a.act(obs, {"next_layer": 1, "next_mask": mask})
    assert np.all(u[~mask] == 0.0) and np.all(u[mask] >= 100.0)
    stats = json.loads(str(np.load(out / "final" / NORM_FILE)["metadata"]))
    assert stats["git_revision"] and stats["n_controls"] == 40


def test_same_seed_trains_the_same_policy(trained, tmp_path):
    out, _ = trained
    train("sac", tiny_hyperparams("sac"), tmp_path, n_timesteps=24, eval_freq=12,
          eval_seeds=(500,), eval_layers=(1, 2), checkpoint_freq=12, progress=False)
    a, b = RLAgent(out / "final"), RLAgent(tmp_path / "final")
    for theta in (293.0, 650.0, 1100.0):
        info = {"next_layer": 2, "next_mask": np.ones(40, bool)}
        np.testing.assert_array_equal(a.act(np.array([theta]), info),
                                      b.act(np.array([theta]), info))
    with np.load(out / "evaluations.npz") as za, np.load(tmp_path / "evaluations.npz") as zb:
        np.testing.assert_array_equal(za["rms_depth_error_m"], zb["rms_depth_error_m"])


def _ppo_run(tmp_path, n_envs):
    meta = train("ppo", tiny_hyperparams("ppo", n_envs=n_envs), tmp_path, n_timesteps=16,
                 eval_freq=100, eval_seeds=(500,), eval_layers=(1, 2), progress=False)
    assert meta["timesteps"] == 16 and meta["n_envs"] == n_envs
    u = RLAgent(tmp_path / "final").act(np.array([600.0]), {"next_layer": 1,
                                                            "next_mask": np.ones(40, bool)})
    assert u.shape == (40,) and np.all((u >= 100.0) & (u <= 150.0))


def test_short_ppo_run(tmp_path):
    _ppo_run(tmp_path, n_envs=1)


@pytest.mark.slow
def test_short_ppo_run_in_spawned_subprocesses(tmp_path):
    _ppo_run(tmp_path, n_envs=2)


def test_corrupt_or_mismatched_policy_gives_clear_errors(trained, tmp_path):
    out, _ = trained
    with pytest.raises(ValueError, match="n_controls"):
        RLAgent(out / "final", n_controls=20)
    with pytest.raises(ValueError, match="power_max"):
        RLAgent(out / "final", power_max=200.0)
    with pytest.raises(FileNotFoundError, match="normalisation"):
        shutil.copyfile(out / "final" / MODEL_FILE, tmp_path / MODEL_FILE)
        RLAgent(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copyfile(out / "final" / NORM_FILE, bad / NORM_FILE)
    (bad / MODEL_FILE).write_bytes(b"this is not a zip archive")
    with pytest.raises(FileNotFoundError, match="trusted=True"):  # the zip is never read
        RLAgent(bad)
    with pytest.raises(ValueError, match="not a valid SB3 SAC model"):
        RLAgent(bad, trusted=True)
    (bad / NORM_FILE).write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a valid normalisation statistics file"):
        RLAgent(bad)
    agent = RLAgent(out / "final")
    with pytest.raises(ValueError, match="n_controls=40"):
        agent.act(np.array([500.0]), {"next_layer": 0, "next_mask": np.ones(20, bool)})


def test_a_policy_of_an_earlier_plant_version_warns_naming_both(monkeypatch):
    """The shipped policy names the plant version it was trained on; once that plant's
    version moves on, loading the policy warns with both versions."""
    import warnings

    from agents.rl import RLAgent
    from lpbf_env.versions import PLANT_VERSIONS

    env = gym.make("LPBF-Brick-v0", fidelity="surrogate")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        agent = RLAgent.from_env(env)  # the current plant: no warning
    trained_on = agent.metadata["plant_version"]
    monkeypatch.setitem(PLANT_VERSIONS, "surrogate", "surrogate-next")
    with pytest.warns(UserWarning, match=f"trained on plant version '{trained_on}'; "
                                         "that plant is now 'surrogate-next'"):
        RLAgent.from_env(env)
