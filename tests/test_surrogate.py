"""The surrogate plant (fidelity="surrogate"): env contract, its fit recovers what it
simulates, its scaling, and files checked at the door."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lpbf_env  # noqa: F401
import lpbf_env.surrogate as surrogate
from agents.lpv.identification import IdentificationData, identification_profile
from agents.lpv.model import LPVModel
from agents.lpv.surrogate_fit import ar1_mean_variance, fit_surrogate, free_run, validate
from agents.nominal import NominalAgent
from lpbf_env.config import ProcessConfig
from lpbf_env.rollout import run_episode
from lpbf_env.surrogate import UNMODELLED, SurrogateModel, load_surrogate
from lpbf_env.versions import plant_version


def test_surrogate_env_passes_check_env_and_is_deterministic():
    env = gym.make("LPBF-Brick-v0", fidelity="surrogate")
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=4)
    assert info["plant_version"] == plant_version("surrogate")
    assert obs[0] == pytest.approx(293.0, abs=1)
    _, _, _, _, info = env.step(np.full(40, 125.0))
    assert not set(UNMODELLED) & set(info)  # what it does not model is not there
    assert np.all(np.isfinite(info["depth"])) and info["depth"].min() >= 0.0

    def trajectory(seed):
        e = gym.make("LPBF-Brick-v0", fidelity="surrogate", geometry="overhang")
        e.reset(seed=seed)
        return np.array([e.step(np.full(40, 120.0))[4]["depth"] for _ in range(10)])

    np.testing.assert_array_equal(trajectory(1), trajectory(1))
    assert not np.array_equal(trajectory(1), trajectory(2))
    over = trajectory(1)
    mask = lpbf_env.geometry.overhang().masks
    assert np.all(over[~mask] == 0.0)  # depth 0 where the laser is off, as the plant's


def test_surrogate_refuses_what_it_cannot_be():
    with pytest.raises(ValueError, match="dx="):
        gym.make("LPBF-Brick-v0", fidelity="surrogate", dx=10e-6)
    with pytest.raises(ValueError, match="melt_pool_measure"):
        gym.make("LPBF-Brick-v0", fidelity="surrogate", melt_pool_measure="box")
    with pytest.raises(ValueError, match="no particles"):
        gym.make("LPBF-Brick-v0", fidelity="surrogate", render_mode="rgb_array")
    with pytest.raises(ValueError, match="scan_speed"):  # a plant it was not fitted to
        gym.make("LPBF-Brick-v0", fidelity="surrogate", scan_speed=0.75)
    with pytest.raises(ValueError, match="n_layers=12"):  # past its prints' layers
        gym.make("LPBF-Brick-v0", fidelity="surrogate", n_layers=12)
    env = gym.make("LPBF-Brick-v0", fidelity="surrogate")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="keeps no checkpoints"):
        env.unwrapped.save_checkpoint("/tmp/never.npz")
    with pytest.raises(ValueError, match="cannot change"):
        env.unwrapped.reconfigure(fidelity="thermal")


def test_agents_on_the_surrogate_use_the_model_of_the_plant_it_stands_for():
    env = gym.make("LPBF-Brick-v0", fidelity="surrogate")
    agent = NominalAgent.from_env(env)
    assert agent.model.metadata["fidelity"] == "thermal"
    assert agent.model.metadata["dx"] == pytest.approx(7e-6)
    assert agent.mismatches == []


def _quiet(sur: SurrogateModel, **kw) -> SurrogateModel:
    return dataclasses.replace(sur, **{"seed_std": 0.0, "layer_std": 0.0, "segment_std": 0.0,
                                       "theta_std": 0.0, **kw})


def test_noise_free_surrogate_is_its_free_run_and_scales_with_absorptivity(tmp_path,
                                                                          monkeypatch):
    sur = _quiet(load_surrogate())
    path = sur.save(tmp_path / "quiet.npz")
    monkeypatch.setattr(surrogate, "DEFAULT_SURROGATE", path)
    rng = np.random.default_rng(0)
    power = rng.uniform(100, 150, (10, 40))

    def depths(**kw):
        env = gym.make("LPBF-Brick-v0", fidelity="surrogate", **kw)
        env.reset(seed=0)
        return np.array([env.step(power[k])[4]["depth"] for k in range(10)])

    run = free_run(sur, power, np.ones((10, 40), bool))
    np.testing.assert_allclose(depths(), run["depth"], rtol=0, atol=1e-15)
    # absorbed power is what counts: 0.30 at P is 0.27 at P 0.30 / 0.27
    hot = free_run(sur, power, np.ones((10, 40), bool), absorptivity_ratio=0.30 / 0.27)
    np.testing.assert_allclose(depths(absorptivity=0.30), hot["depth"], rtol=0, atol=1e-15)
    assert np.mean(hot["depth"]) > np.mean(run["depth"]) + 1e-6
    thick = depths(layer_thickness=30e-6)
    # the first layer is the same layer model shifted; later ones also see the thicker
    # layers' theta (the transition's thickness and height terms)
    np.testing.assert_allclose(thick[0] - run["depth"][0], sur.thickness_gain * 5e-6,
                               atol=1e-12)
    np.testing.assert_allclose(thick, free_run(sur, power, np.ones((10, 40), bool),
                                               thickness_offset=5e-6)["depth"], atol=1e-15)


def _surrogate_prints(sur: SurrogateModel, n: int, seed: int, tmp_path, monkeypatch,
                      geometry: str = "brick") -> IdentificationData:
    path = sur.save(tmp_path / f"s{seed}.npz")
    monkeypatch.setattr(surrogate, "DEFAULT_SURROGATE", path)
    rows = {k: [] for k in ("theta", "depth", "length", "power", "layer", "mask",
                            "print_index")}
    rng = np.random.default_rng(seed)
    for p in range(n):
        env = gym.make("LPBF-Brick-v0", fidelity="surrogate", geometry=geometry)
        obs, info = env.reset(seed=seed * 1000 + p)
        for k in range(10):
            mask = info["next_mask"]
            u = identification_profile(rng, mask)
            rows["theta"].append(float(obs[0]))
            obs, _, _, _, info = env.step(u)
            for key in ("depth", "length", "power"):
                rows[key].append(info[key])
            rows["layer"].append(k)
            rows["mask"].append(mask)
            rows["print_index"].append(p)
    return IdentificationData(**{k: np.array(v) for k, v in rows.items()})


def test_the_fit_recovers_the_noise_and_transition_a_surrogate_simulates(tmp_path,
                                                                        monkeypatch):
    """Prints of a known surrogate, fitted again: the figures come back. The check can
    fail: prints with the AR sign flipped fit a negative coefficient, and prints without
    a print offset fit none (asserted below)."""
    truth = dataclasses.replace(load_surrogate(), seed_std=1.0e-6, layer_std=0.8e-6,
                                segment_std=4.0e-6, segment_ar=0.6, theta_std=5.0)
    brick = _surrogate_prints(truth, 30, 1, tmp_path, monkeypatch)
    over = _surrogate_prints(truth, 30, 2, tmp_path, monkeypatch, "overhang")
    model = LPVModel(truth.knots, truth.A, truth.B, truth.c,
                     metadata={"fidelity": "thermal", "dx": 7e-6})
    sets = {"b": (brick, 0.27, 25e-6), "o": (over, 0.27, 25e-6)}
    fit, rep = fit_surrogate(model, sets, ["b", "o"], truth.stands_for)
    assert fit.segment_std == pytest.approx(4.0e-6, rel=0.05)
    assert fit.segment_ar == pytest.approx(0.6, abs=0.05)
    assert fit.layer_std == pytest.approx(0.8e-6, rel=0.35)
    assert fit.seed_std == pytest.approx(1.0e-6, rel=0.5)
    assert fit.depth_offset == pytest.approx(truth.depth_offset, abs=0.5e-6)
    assert fit.theta_std == pytest.approx(5.0, rel=0.25)
    # the features are nearly collinear, so the weights are not identified one by one:
    # the transition they give is (one-step theta on the prints, K)
    from agents.lpv.surrogate_fit import _features
    X, _ = _features(brick, 1.0, 0.0, ProcessConfig().segment_time, 25e-6)
    assert np.sqrt(np.mean((X @ fit.transition - X @ truth.transition) ** 2)) < 2.0
    val = validate(fit, brick)
    # noise-free run against noisy prints: the error sits at the noise floor
    ratio = np.array(val["layer_mean_depth_rms_m"][2:]) / np.array(
        val["noise_floor_layer_mean_m"][2:])
    assert 0.5 < np.mean(ratio) < 1.6
    # without a print offset the fit finds none (the random-effects split at work)
    none = dataclasses.replace(truth, seed_std=0.0, layer_std=1.5e-6)
    b0 = _surrogate_prints(none, 30, 4, tmp_path, monkeypatch)
    f0, _ = fit_surrogate(model, {"b": (b0, 0.27, 25e-6)}, ["b"], truth.stands_for)
    assert f0.seed_std < 0.3e-6 and f0.layer_std == pytest.approx(1.5e-6, rel=0.15)
    # the check fails when the physics it guards is wrong
    flat = dataclasses.replace(truth, segment_ar=-0.6)
    wrong = _surrogate_prints(flat, 10, 3, tmp_path, monkeypatch)
    fw, _ = fit_surrogate(model, {"w": (wrong, 0.27, 25e-6)}, ["w"], truth.stands_for)
    assert fw.segment_ar < 0.0


def test_ar1_mean_variance_matches_simulation():
    rng = np.random.default_rng(0)
    phi, sig, n = 0.6, 1.0, 40
    e = rng.standard_normal((20000, n))
    w = np.empty_like(e)
    w[:, 0] = e[:, 0]
    for i in range(1, n):
        w[:, i] = phi * w[:, i - 1] + np.sqrt(1 - phi**2) * e[:, i]
    assert np.var(w.mean(axis=1)) == pytest.approx(ar1_mean_variance(sig, phi, n), rel=0.05)


@pytest.mark.parametrize("field,value,match", [
    ("segment_ar", 1.2, "segment_ar"),
    ("layer_std", -1e-6, "layer_std"),
    ("theta0", np.nan, "theta0"),
])
def test_a_bad_surrogate_is_refused_naming_the_field(tmp_path, field, value, match):
    good = load_surrogate()
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(good, **{field: value})


def test_a_corrupt_surrogate_file_is_refused_naming_file_and_entry(tmp_path):
    good = load_surrogate()
    path = good.save(tmp_path / "s.npz")
    with np.load(path) as z:
        arrays = dict(z)
    bad = dict(arrays)
    bad["A"] = np.full_like(arrays["A"], np.nan)
    np.savez(tmp_path / "nan.npz", **bad)
    with pytest.raises(ValueError, match="nan.npz.*A"):
        SurrogateModel.load(tmp_path / "nan.npz")
    del bad["A"]
    np.savez(tmp_path / "missing.npz", **bad)
    with pytest.raises(ValueError, match="missing.npz.*lacks"):
        SurrogateModel.load(tmp_path / "missing.npz")
    unstable = dict(arrays)
    unstable["A"] = arrays["A"] * 0 + np.eye(2) * 1.5
    np.savez(tmp_path / "unstable.npz", **unstable)
    with pytest.raises(ValueError, match="spectral radius"):
        SurrogateModel.load(tmp_path / "unstable.npz")


def test_the_shipped_surrogate_is_validated_on_prints_it_was_not_fitted_to():
    sur = load_surrogate()
    assert set(sur.metadata["validation_sets"]) <= set(sur.validation)
    for name in sur.metadata["validation_sets"]:
        v = sur.validation[name]
        assert len(v["layer_mean_depth_rms_m"]) == 10
        assert max(v["theta_rms_K"]) < 100.0  # K: the transition holds over 10 layers
    assert sur.stands_for["fidelity"] == "thermal" and sur.stands_for["dx"] == 7e-6


def test_an_episode_on_the_surrogate_runs_in_milliseconds_worth_of_work():
    env = gym.make("LPBF-Brick-v0", fidelity="surrogate")
    rec = run_episode(env, NominalAgent.from_env(env), seed=0, progress=False)
    assert rec.n_layers == 10 and rec.error is None
    assert "peak_temperature" not in rec.infos[0]
    rec.summary()  # the record copes with what the surrogate leaves out
