"""The Gymnasium contract of LPBFLayerEnv."""

import gymnasium as gym
import numpy as np
import pytest
from conftest import SMALL
from gymnasium.utils.env_checker import check_env as gym_check_env

from lpbf_env.env import LPBFLayerEnv

INFO_KEYS = {"depth", "length", "peak_temperature", "theta", "power", "layer", "next_mask",
             "timings", "energy_balance"}


def test_gymnasium_check_env():
    env = gym.make("LPBF-Brick-v0", **SMALL)
    gym_check_env(env.unwrapped, skip_render_check=True)


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env

    env = LPBFLayerEnv(dx=14e-6, n_layers=2)
    with pytest.warns(UserWarning):  # SB3 recommends a [-1, 1] action space; ours is in W
        check_env(env, warn=True)


def test_spaces_and_info_contract(small_env):
    obs, info = small_env.reset(seed=3)
    assert small_env.action_space.shape == (40,)
    assert small_env.action_space.low[0] == 100.0 and small_env.action_space.high[0] == 150.0
    assert obs.shape == (1,) and obs.dtype == np.float32
    assert obs[0] == pytest.approx(293.0)
    assert info["next_mask"].dtype == bool and info["next_mask"].shape == (40,)
    obs2, reward, terminated, truncated, info = small_env.step(np.full(40, 125.0, np.float32))
    assert INFO_KEYS <= set(info)
    for key in ("depth", "length", "peak_temperature", "power"):
        assert info[key].shape == (40,), key
    assert info["layer"] == 0 and info["theta"] == pytest.approx(293.0)
    assert obs2[0] > 293.0  # the part heated up
    assert np.isfinite(reward) and reward <= 0.0
    assert not terminated and not truncated
    assert set(info["timings"]) >= {"powder", "scan", "cool", "measure", "total"}
    _, _, terminated, truncated, info = small_env.step(np.full(40, 125.0))
    assert terminated  # the TimeLimit (max_episode_steps = n_layers) may also set truncated
    assert not info["next_mask"].any()
    with pytest.raises(RuntimeError):
        small_env.step(np.full(40, 125.0))


def test_determinism():
    def rollout(seed):
        env = gym.make("LPBF-Brick-v0", **SMALL)
        obs, _ = env.reset(seed=seed)
        out = [obs.copy()]
        rng = np.random.default_rng(0)
        for _ in range(2):
            obs, r, *_ , info = env.step(rng.uniform(100, 150, 40))
            out += [obs.copy(), np.array([r]), info["depth"]]
        return np.concatenate([np.ravel(o) for o in out])

    a, b, c = rollout(7), rollout(7), rollout(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)  # a different seed gives a different powder bed


def test_reward_is_tracking_plus_smoothness(small_env):
    small_env.reset(seed=0)
    u = np.full(40, 130.0)
    _, reward, *_, info = small_env.step(u)
    cfg = small_env.unwrapped.cfg
    dref = cfg.process.target_depth
    du = np.diff(np.concatenate([[100.0], u])) / 50.0
    expected = -(cfg.weights.q * np.mean(((info["depth"] - dref) / dref) ** 2)
                 + cfg.weights.r * np.mean(du ** 2))
    assert reward == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("bad", [np.full(39, 125.0), np.full((1, 40), 125.0),
                                 np.r_[np.full(39, 125.0), np.nan],
                                 np.r_[np.full(39, 125.0), np.inf]])
def test_bad_actions_raise_and_leave_state(small_env, bad):
    small_env.reset(seed=1)
    plant = small_env.unwrapped.plant
    before = (plant.layer, plant.particles.n, plant.particles.H.copy())
    with pytest.raises(ValueError):
        small_env.step(bad)
    assert plant.layer == before[0] and plant.particles.n == before[1]
    np.testing.assert_array_equal(plant.particles.H, before[2])


def test_out_of_bounds_are_clipped_and_counted(small_env):
    small_env.reset(seed=1)
    u = np.full(40, 125.0)
    u[:3] = 500.0
    u[3:5] = 10.0
    obs, _, _, _, info = small_env.step(u)
    assert info["n_clipped"] == 5
    assert info["power"].max() == 150.0 and info["power"].min() == 100.0
    assert np.isfinite(obs).all()


def test_overhang_forces_power_off_and_reports():
    env = gym.make("LPBF-Overhang-v0", **SMALL)
    _, info = env.reset(seed=0)
    mask = info["next_mask"]
    assert 0 < mask.sum() < 40
    _, _, _, _, info = env.step(np.full(40, 120.0))
    assert info["n_forced_off"] == int((~mask).sum())
    assert np.all(info["power"][~mask] == 0.0) and np.all(info["power"][mask] == 120.0)
    assert info["next_mask"].sum() > mask.sum()  # the trapezoid widens


def test_overrides_and_errors():
    env = gym.make("LPBF-Brick-v0", dx=14e-6, n_layers=3, target_depth=25e-6,
                   absorptivity=0.3, powder={"coverage": 0.8}, max_episode_steps=3)
    cfg = env.unwrapped.cfg
    assert cfg.resolution.dx == 14e-6 and cfg.process.n_layers == 3
    assert cfg.process.target_depth == 25e-6 and cfg.laser.absorptivity == 0.3
    assert cfg.powder.coverage == 0.8
    with pytest.raises(TypeError, match="unknown configuration key"):
        gym.make("LPBF-Brick-v0", not_a_field=1)
    with pytest.raises(ValueError, match="fidelity"):
        gym.make("LPBF-Brick-v0", fidelity="quantum")


def test_custom_mask_geometry():
    mask = np.zeros((2, 40), dtype=bool)
    mask[0, 10:20] = True
    mask[1, 5:25] = True
    env = gym.make("LPBF-Brick-v0", dx=14e-6, geometry=mask, max_episode_steps=2)
    assert env.unwrapped.cfg.process.n_layers == 2
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["next_mask"], mask[0])


def test_episode_length_follows_n_layers():
    env = gym.make("LPBF-Brick-v0", dx=14e-6, n_layers=3, max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.full(40, 110.0))[2] for _ in range(3)]
    assert flags == [False, False, True]


def test_render_rgb_array():
    env = gym.make("LPBF-Brick-v0", render_mode="rgb_array", **SMALL)
    env.reset(seed=0)
    env.step(np.full(40, 140.0))
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    assert img.std() > 10  # not a blank frame
