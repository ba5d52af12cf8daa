"""The RL training recipe: control features, the layer-mean reward, the residual on the
nominal agent, domain randomisation, and a short run of the shipped recipe end to end."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lpbf_env  # noqa: F401
from agents.nominal import NominalAgent
from agents.protocol import bootstrap_iqm, iqm
from agents.rl import RLAgent, load_hyperparams, train, wrap_env
from agents.rl.training import make_base_env
from agents.rl.wrappers import (
    CONTROL_FEATURES,
    DomainRandomization,
    LayerMeanReward,
    ResidualAction,
    control_features,
    layer_mean_reward,
    random_part,
    residual_profile,
)
from lpbf_env.rollout import run_episode
from lpbf_env.versions import plant_version

SUR = {"fidelity": "surrogate"}


def test_control_features_read_the_last_layer_and_the_next_mask():
    mask = np.zeros(40, bool)
    mask[10:30] = True
    info = {"next_layer": 5, "next_mask": mask}
    f0 = control_features(np.array([600.0]), info, 10, 30e-6, 100.0, 150.0)
    assert f0.shape == (len(CONTROL_FEATURES),)
    np.testing.assert_allclose(f0, [0.6, 0.5, 0.0, 0.0, 0.5, 0.25, 0.75], rtol=1e-6)
    power = np.where(mask, 140.0, 0.0)
    depth = np.where(mask, 33e-6, 0.0)
    f1 = control_features(np.array([600.0]), {**info, "power": power, "depth": depth}, 10,
                          30e-6, 100.0, 150.0)
    assert f1[2] == pytest.approx(0.1, rel=1e-5)   # (33 - 30) / 30 on the lit segments
    assert f1[3] == pytest.approx(0.6, rel=1e-5)   # 140 W on [100, 150] -> [-1, 1]
    with pytest.raises(ValueError, match="next_mask"):
        control_features(np.array([600.0]), {"next_layer": 1}, 10, 30e-6, 100.0, 150.0)


def test_layer_mean_reward_is_the_squared_layer_error_and_a_rate_term():
    mask = np.ones(40, bool)
    info = {"power": np.full(40, 130.0), "depth": np.full(40, 27e-6)}
    assert layer_mean_reward(info, None, 30e-6, 100, 150, 0.05) == pytest.approx(-0.01)
    r = layer_mean_reward(info, 120.0, 30e-6, 100, 150, 0.05)
    assert r == pytest.approx(-0.01 - 0.05 * 0.2 ** 2)
    assert layer_mean_reward({"power": np.zeros(40), "depth": np.zeros(40)}, None, 30e-6,
                             100, 150, 0.05) == 0.0
    env = LayerMeanReward(gym.make("LPBF-Brick-v0", **SUR))
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.full(40, 125.0))
    assert "env_reward" in info and info["env_reward"] != r
    d = info["depth"][mask].mean()
    assert r == pytest.approx(-((d - 30e-6) / 30e-6) ** 2)


def test_residual_profile_is_the_base_plus_the_knots_within_bounds():
    base = np.full(40, 140.0)
    mask = np.zeros(40, bool)
    mask[5:35] = True
    np.testing.assert_array_equal(residual_profile(base, [0.0, 0.0], mask, 25.0, 100, 150)[mask],
                                  140.0)
    u = residual_profile(base, [1.0, 1.0], mask, 25.0, 100, 150)
    assert np.all(u[mask] == 150.0) and np.all(u[~mask] == 0.0)


def test_a_zero_residual_prints_exactly_what_the_nominal_agent_prints():
    env = ResidualAction(gym.make("LPBF-Brick-v0", geometry="overhang", **SUR))
    env.reset(seed=3)
    got = [env.step(np.zeros(2, np.float32))[4]["depth"] for _ in range(10)]
    plain = gym.make("LPBF-Brick-v0", geometry="overhang", **SUR)
    rec = run_episode(plain, NominalAgent.from_env(plain), seed=3, progress=False)
    np.testing.assert_array_equal(np.array(got), rec.stack("depth"))


def test_domain_randomization_draws_inside_its_ranges_reproducibly():
    def draws(seed):
        env = DomainRandomization(gym.make("LPBF-Brick-v0", **SUR))
        out = [env.reset(seed=seed)[1]["randomized"]]
        out += [env.reset()[1]["randomized"] for _ in range(20)]
        return out

    a = draws(7)
    assert a == draws(7) and a != draws(8)
    assert all(0.2295 <= d["absorptivity"] <= 0.3105 for d in a)
    assert all(20e-6 <= d["layer_thickness"] <= 30e-6 for d in a)
    assert {d["part"] for d in a} == {"brick", "overhang", "random"}
    rng = np.random.default_rng(0)
    for _ in range(50):
        m = random_part(rng, 10, 40)
        assert m.shape == (10, 40) and np.all(m.sum(axis=1) >= 20)  # the fitted fractions
        for row in m:  # one contiguous lit run per layer
            assert np.count_nonzero(np.diff(row.astype(int)) == 1) + row[0] <= 1
    with pytest.raises(ValueError, match="parts"):
        DomainRandomization(gym.make("LPBF-Brick-v0", **SUR), parts=("cube",))


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")
def test_the_recipe_env_passes_check_env():
    env = wrap_env(make_base_env("LPBF-Brick-v0", SUR), n_knots=2, features="control",
                   reward_rate=0.05, residual_span_W=25.0, randomize={})
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (len(CONTROL_FEATURES),)
    assert env.action_space.shape == (2,)


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm([1, 2, 3, 4]) == pytest.approx(2.5)
    assert iqm([0, 1, 1, 1, 100]) == pytest.approx(1.0)
    b = bootstrap_iqm([1.0, 1.1, 0.9, 1.05, 0.95])
    assert b["lo"] <= b["iqm"] <= b["hi"] and b["n"] == 5


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_a_short_run_of_the_shipped_recipe_reloads_and_acts_as_trained(algo, tmp_path):
    hp = load_hyperparams(f"agents/rl/hyperparams/{algo}.yml", "LPBF-Brick-v0")
    assert hp["env_kwargs"]["fidelity"] == "surrogate"
    if algo == "sac":
        hp.update(learning_starts=20, batch_size=16)
    else:
        hp.update(n_steps=20, batch_size=10, n_epochs=1)
    meta = train(algo, hp, tmp_path, n_timesteps=40, eval_freq=20, eval_seeds=(500,),
                 checkpoint_freq=40, progress=False)
    assert meta["features"] == "control" and meta["residual_span_W"] == 25.0
    assert meta["plant_version"] == plant_version("surrogate")
    env = gym.make("LPBF-Brick-v0", **SUR)
    agent = RLAgent.from_env(env, tmp_path / "final")
    trusted = RLAgent.from_env(env, tmp_path / "final", trusted=True)
    a = run_episode(env, agent, seed=11, progress=False).stack("depth")
    b = run_episode(env, trusted, seed=11, progress=False).stack("depth")
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)  # NumPy forward = SB3's network
    assert isinstance(agent.base, NominalAgent)
    # a residual policy without an env gets the default nominal agent at its target
    alone = RLAgent(tmp_path / "final")
    assert isinstance(alone.base, NominalAgent) and alone.base.target_depth == 30e-6
    with pytest.raises(ValueError, match="target_depth"):
        RLAgent.from_env(gym.make("LPBF-Brick-v0", target_depth=25e-6, **SUR),
                         tmp_path / "final")
    # what the agent feeds its network is what the training env showed the policy
    wrapped = wrap_env(make_base_env("LPBF-Brick-v0", SUR), n_knots=2, features="control",
                       reward_rate=0.05, residual_span_W=25.0)
    obs, info = wrapped.reset(seed=5)
    raw = wrapped.unwrapped
    for _ in range(5):
        theta = np.array([raw.plant.theta], dtype=np.float32)
        np.testing.assert_array_equal(agent.policy_input(theta, info), obs)
        obs, _, _, _, info = wrapped.step(np.zeros(2, np.float32))


def test_a_fine_tune_that_could_not_learn_is_refused(tmp_path):
    hp = load_hyperparams("agents/rl/hyperparams/sac.yml", "LPBF-Brick-v0")
    hp.update(learning_starts=10, batch_size=8)
    train("sac", hp, tmp_path / "src", n_timesteps=20, eval_freq=20, eval_seeds=(500,),
          checkpoint_freq=20, progress=False)
    hp.update(learning_starts=100)
    with pytest.raises(ValueError, match="learning_starts"):
        train("sac", hp, tmp_path / "ft", n_timesteps=50, eval_freq=50, eval_seeds=(500,),
              progress=False, init_from=tmp_path / "src")
    hp.update(learning_starts=10)
    meta = train("sac", hp, tmp_path / "ft", n_timesteps=30, eval_freq=30,
                 eval_seeds=(500,), checkpoint_freq=30, progress=False,
                 init_from=tmp_path / "src")
    assert meta["timesteps"] == 30
    assert meta["train_env_seeds"] == [1000]
