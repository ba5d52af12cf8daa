"""LPV model: least squares, interpolation, clamping, storage, RMSE, data generation."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from agents.lpv import LPVModel, fit_layer, simulate_affine, synthetic_model
from agents.lpv.identification import IdentificationData, generate_dataset, identification_profile
from agents.lpv.plots import plot_validation
from lpbf_env.sph.stability import StabilityError
from lpbf_env.sph.thermal_plant import ThermalPlant

N = 40


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def _true_system() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    A = np.array([[0.62, 0.04], [0.31, 0.71]])
    B = np.array([2.9e-7, 8.3e-7])  # m/W
    c = np.array([-4.1e-6, 1.7e-6])  # m
    return A, B, c


def _synthetic_dataset(model: LPVModel, thetas: np.ndarray, seed: int = 0,
                       masks: np.ndarray | None = None) -> IdentificationData:
    """Layers simulated on ``model`` itself with the paper's excitation, every lit run
    from x = 0 (the lit-segment reading of a layer with holes)."""
    rng = np.random.default_rng(seed)
    k = thetas.size
    masks = np.ones((k, N), dtype=bool) if masks is None else masks
    power = np.stack([identification_profile(rng, masks[i]) for i in range(k)])
    states = np.stack([model.simulate(thetas[i], power[i], masks[i]) for i in range(k)])
    return IdentificationData(
        theta=thetas,
        depth=states[:, :, 0],
        length=states[:, :, 1],
        power=power,
        print_index=np.arange(k) // 5,
        layer=np.arange(k) % 5,
        mask=masks,
        metadata={"fidelity": "synthetic", "dx": 7e-6, "seeds": [seed]},
    )


# --------------------------------------------------------------------------- excitation


def test_identification_profile_sections_bounds_and_mask():
    rng = np.random.default_rng(3)
    mask = np.ones(N, dtype=bool)
    mask[:5] = False
    mask[-3:] = False
    u = identification_profile(rng, mask, 100.0, 150.0, sections=3)
    assert u.shape == (N,)
    assert np.all(u[~mask] == 0.0)
    on = u[mask]
    assert np.all((on >= 100.0) & (on <= 150.0))
    # Three contiguous constant parts of sizes 14, 13, 13 (as equal as N = 40 allows).
    full = identification_profile(np.random.default_rng(3), np.ones(N, dtype=bool))
    levels, starts = np.unique(full, return_index=True)
    assert levels.size == 3
    assert sorted(np.diff(np.r_[np.sort(starts), N]).tolist()) == [13, 13, 14]
    # The masked profile is the full one with the off segments zeroed: the random
    # stream does not depend on the geometry.
    np.testing.assert_array_equal(u[mask], full[mask])


# --------------------------------------------------------------------------- least squares


@pytest.mark.parametrize("excitation", ["random", "sections"])
def test_fit_layer_recovers_known_system(excitation):
    A, B, c = _true_system()
    rng = np.random.default_rng(11)
    if excitation == "random":
        u = rng.uniform(100.0, 150.0, N)
    else:
        u = identification_profile(rng, np.ones(N, dtype=bool))
    x = simulate_affine(A, B, c, u)
    A_hat, B_hat, c_hat = fit_layer(x, u)
    assert A_hat.shape == (2, 2) and B_hat.shape == (2,) and c_hat.shape == (2,)
    assert _rel(A_hat, A) < 1e-8
    assert _rel(B_hat, B) < 1e-8
    assert _rel(c_hat, c) < 1e-8


def test_fit_layer_uses_zero_initial_state():
    # If x^0 = 0 were not prepended, the first sample would be dropped or misaligned
    # and a system whose first step matters could not be recovered exactly.
    A, B, c = _true_system()
    c = np.array([12e-6, 40e-6])  # large jump in the first step
    u = np.random.default_rng(5).uniform(100.0, 150.0, N)
    x = simulate_affine(A, B, c, u)
    A_hat, B_hat, c_hat = fit_layer(x, u)
    assert _rel(c_hat, c) < 1e-8
    pred = simulate_affine(A_hat, B_hat, c_hat, u)
    assert np.max(np.abs(pred - x)) < 1e-12


def test_fit_layer_warns_when_not_excited():
    A, B, c = _true_system()
    u = np.full(N, 125.0)  # constant power: the input and the constant are collinear
    x = simulate_affine(A, B, c, u)
    with pytest.warns(RuntimeWarning, match="rank-deficient"):
        fit_layer(x, u)


def test_fit_layer_rejects_bad_shapes():
    with pytest.raises(ValueError):
        fit_layer(np.zeros((N, 3)), np.zeros(N))
    with pytest.raises(ValueError):
        fit_layer(np.zeros((N, 2)), np.zeros(N - 1))


# --------------------------------------------------------------------------- interpolation


def test_at_grid_point_returns_that_model():
    m = synthetic_model()
    for k in range(m.n_points):
        A, B, c, clamped = m.at(m.thetas[k])
        np.testing.assert_array_equal(A, m.A[k])
        np.testing.assert_array_equal(B, m.B[k])
        np.testing.assert_array_equal(c, m.c[k])
        assert clamped is False


def test_at_between_grid_points_is_linear_blend():
    m = synthetic_model()
    for j, w in [(0, 0.25), (2, 0.5), (5, 0.9)]:
        theta = (1 - w) * m.thetas[j] + w * m.thetas[j + 1]
        A, B, c, clamped = m.at(theta)
        assert not clamped
        np.testing.assert_allclose(A, (1 - w) * m.A[j] + w * m.A[j + 1], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(B, (1 - w) * m.B[j] + w * m.B[j + 1], rtol=1e-12, atol=1e-20)
        np.testing.assert_allclose(c, (1 - w) * m.c[j] + w * m.c[j + 1], rtol=1e-12, atol=1e-20)


def test_at_outside_range_is_clamped_and_flagged():
    m = synthetic_model()
    lo, hi = m.theta_range
    for theta, k in [(lo - 50.0, 0), (hi + 1e-3, -1), (hi + 500.0, -1)]:
        A, B, c, clamped = m.at(theta)
        assert clamped is True
        np.testing.assert_array_equal(A, m.A[k])
        np.testing.assert_array_equal(B, m.B[k])
        np.testing.assert_array_equal(c, m.c[k])
    assert m.at(lo)[3] is False and m.at(hi)[3] is False
    with pytest.raises(ValueError):
        m.at(float("nan"))


def test_model_sorts_points_and_rejects_duplicates():
    m = synthetic_model()
    order = np.arange(m.n_points)[::-1]
    r = LPVModel(m.thetas[order], m.A[order], m.B[order], m.c[order])
    np.testing.assert_array_equal(r.thetas, m.thetas)
    np.testing.assert_array_equal(r.A, m.A)
    with pytest.raises(ValueError, match="distinct"):
        LPVModel(np.array([500.0, 500.0]), m.A[:2], m.B[:2], m.c[:2])


# --------------------------------------------------------------------------- storage


def test_model_save_load_round_trip(tmp_path):
    m = synthetic_model(metadata={"seeds": [1, 2, 3], "dx": 7e-6, "note": "round trip"})
    path = tmp_path / "sub" / "model.npz"
    assert m.save(path) == path
    # No temporary file is left behind and the file holds no pickled objects.
    assert sorted(os.listdir(path.parent)) == ["model.npz"]
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"format", "thetas", "A", "B", "c", "metadata"}
        json.loads(str(z["metadata"]))
    r = LPVModel.load(path)
    for name in ("thetas", "A", "B", "c"):
        np.testing.assert_array_equal(getattr(r, name), getattr(m, name))
    assert r.metadata == json.loads(json.dumps(m.metadata))
    assert r.metadata["seeds"] == [1, 2, 3]


def test_model_save_overwrites_atomically(tmp_path):
    path = tmp_path / "model.npz"
    synthetic_model().save(path)
    other = synthetic_model(target_depth=40e-6)
    other.save(path)
    np.testing.assert_array_equal(LPVModel.load(path).c, other.c)
    assert sorted(os.listdir(tmp_path)) == ["model.npz"]


def test_model_load_rejects_foreign_npz(tmp_path):
    path = tmp_path / "x.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(ValueError, match="not an LPV model"):
        LPVModel.load(path)


def test_dataset_save_load_round_trip(tmp_path):
    m = synthetic_model()
    masks = np.ones((10, N), dtype=bool)
    masks[3, :7] = False
    ds = _synthetic_dataset(m, np.linspace(320, 880, 10), masks=masks)
    ds.metadata["env_kwargs"] = {"dx": 7e-6, "n_layers": 5}
    path = tmp_path / "ident.h5"
    ds.save(path)
    assert sorted(os.listdir(tmp_path)) == ["ident.h5"]
    r = IdentificationData.load(path)
    for name in IdentificationData._ARRAYS:
        np.testing.assert_array_equal(getattr(r, name), getattr(ds, name))
    assert r.mask.dtype == bool
    assert r.metadata == ds.metadata


def test_dataset_validates_shapes():
    with pytest.raises(ValueError):
        IdentificationData(
            theta=np.zeros(2), depth=np.zeros((2, N)), length=np.zeros((2, N)),
            power=np.zeros((2, N - 1)), print_index=np.zeros(2), layer=np.zeros(2),
            mask=np.ones((2, N), dtype=bool),
        )


# --------------------------------------------------------------------------- fit and RMSE


def test_rmse_true_model_zero_perturbed_positive():
    truth = synthetic_model()
    ds = _synthetic_dataset(truth, np.random.default_rng(2).uniform(300, 900, 20))
    err = truth.rmse(ds)
    assert err["depth"] < 1e-15 and err["length"] < 1e-15
    assert err["n_samples"] == 20 * N
    perturbed = LPVModel(truth.thetas, truth.A, truth.B * 1.05, truth.c)
    err_p = perturbed.rmse(ds)
    # 5 % more gain at ~125 W moves the steady depth by ~2 um.
    assert err_p["depth"] > 5e-7
    assert err_p["length"] > 5e-7


def test_rmse_is_open_loop_not_one_step():
    # A model with the right one-step map but a wrong pole is only caught by a free run;
    # check that the RMSE equals the free-run error computed by hand.
    truth = synthetic_model()
    ds = _synthetic_dataset(truth, np.array([450.0, 650.0]))
    wrong = LPVModel(truth.thetas, truth.A * 0.9, truth.B, truth.c)
    err = wrong.rmse(ds)
    by_hand = np.concatenate(
        [wrong.simulate(ds.theta[k], ds.power[k])[:, 0] - ds.depth[k] for k in range(2)]
    )
    assert err["depth"] == pytest.approx(np.sqrt(np.mean(by_hand**2)), rel=1e-12)


def test_fit_recovers_lpv_family_and_pools_equal_thetas():
    truth = synthetic_model()
    rng = np.random.default_rng(7)
    # Five prints whose first layer starts at the same theta (same ambient state).
    thetas = np.concatenate([[293.0, *rng.uniform(320, 880, 4)] for _ in range(5)])
    masks = np.ones((thetas.size, N), dtype=bool)
    masks[1::4, :6] = False  # some overhang-like layers
    ds = _synthetic_dataset(truth, thetas, masks=masks)
    model = LPVModel.fit(ds)
    assert model.n_points == thetas.size - 4  # the five 293 K layers pooled into one point
    for t in np.unique(thetas):
        A, B, c, _ = model.at(t)
        A0, B0, c0, _ = truth.at(t)
        assert _rel(A, A0) < 1e-7 and _rel(B, B0) < 1e-7 and _rel(c, c0) < 1e-7
    err = model.rmse(ds)
    assert err["depth"] < 1e-12 and err["length"] < 1e-12
    md = model.metadata
    assert md["fidelity"] == "synthetic" and md["dx"] == 7e-6
    assert "code_version" in md and "date" in md and "training_rmse" in md


def test_joint_fit_recovers_a_theta_varying_model_and_clamps_only_outside_the_data():
    # Truth linear in theta between 300 and 900 K: every hat-function model holds it
    # exactly, and the smoothness penalty (slope differences) is zero on it.
    full = synthetic_model()
    truth = LPVModel(full.thetas[[0, -1]], full.A[[0, -1]], full.B[[0, -1]], full.c[[0, -1]])
    rng = np.random.default_rng(11)
    thetas = np.concatenate([[293.0, *np.sort(rng.uniform(350, 850, 5))] for _ in range(6)])
    masks = np.ones((thetas.size, N), dtype=bool)
    masks[2::5, 10:15] = False  # holes: lit runs restart from x = 0
    ds = _synthetic_dataset(truth, thetas, masks=masks)
    ds.print_index = np.repeat(np.arange(6), 6)
    model = LPVModel.fit_joint(ds, knot_grid=(3, 5), smoothness_grid=(0.0, 1.0), folds=3)
    assert len(model.metadata["cross_validation"]) == 4
    for t in np.linspace(thetas[thetas > 293].min(), thetas.max(), 9):
        A, B, c, clamped = model.at(t)
        A0, B0, c0, _ = truth.at(t)
        assert not clamped
        assert _rel(A, A0) < 1e-6 and _rel(B, B0) < 1e-6 and _rel(c, c0) < 1e-6
    # knots at the data's extremes: clamped exactly outside [min theta, max theta]
    assert model.theta_range == (293.0, float(thetas.max()))
    assert model.at(thetas.max() + 1.0)[3] and not model.at(thetas.max())[3]
    assert model.rmse(ds)["depth"] < 1e-12


def test_joint_fit_is_not_a_fit_then_interpolate():
    # With data scattered in theta, the joint fit minimises the error of the
    # interpolated model itself; fitting per layer and interpolating does not.
    truth = synthetic_model()  # quadratic in theta between its points
    rng = np.random.default_rng(5)
    thetas = rng.uniform(320, 880, 30)
    ds = _synthetic_dataset(truth, thetas)
    ds.depth = ds.depth + rng.normal(0, 0.5e-6, ds.depth.shape)  # measurement noise
    ds.print_index = np.arange(30) // 5
    joint = LPVModel.fit_joint(ds, n_knots=4, smoothness=0.0)
    test = _synthetic_dataset(truth, rng.uniform(330, 870, 20), seed=9)
    per_layer = LPVModel.fit(ds)
    assert joint.rmse(test)["depth"] < per_layer.rmse(test)["depth"]


def test_shipped_model_loads_and_covers_the_closed_loop_range():
    from agents.mpc import DEFAULT_MODEL_PATH

    model = LPVModel.load(DEFAULT_MODEL_PATH)
    md = model.metadata
    assert md["fidelity"] == "thermal" and md["dx"] == pytest.approx(7e-6)
    assert md["n_controls"] == N and md["melt_pool_measure"] == "liquidus"
    # the overhang reaches ~1290 K at layer 10 in closed loop: inside the identified range
    assert model.theta_range[0] <= 293.0 and model.theta_range[1] >= 1290.0
    assert md["validation_rmse"]["depth"] < 5e-6  # measured 4.79 um (liquidus measure)


def test_subset_and_prints():
    ds = _synthetic_dataset(synthetic_model(), np.linspace(300, 900, 10))
    sub = ds.prints([1])
    assert sub.n_layers == 5 and np.all(sub.print_index == 1)
    np.testing.assert_array_equal(sub.depth, ds.depth[5:])


def test_plot_validation_writes_png(tmp_path):
    truth = synthetic_model()
    ds = _synthetic_dataset(truth, np.linspace(320, 880, 10))
    out = plot_validation(truth, ds, tmp_path / "fig" / "validation.png", print_index=1)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


# --------------------------------------------------------------------------- data generation


def _env_available() -> bool:
    try:
        import gymnasium as gym

        import lpbf_env  # noqa: F401

        return "LPBF-Brick-v0" in gym.registry
    except Exception:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not _env_available(), reason="LPBF-Brick-v0 is not registered")
def test_generate_dataset_smoke(tmp_path):
    t0 = time.perf_counter()
    kwargs = {"dx": 14e-6, "n_layers": 2}
    ds = generate_dataset(2, seed=4, env_kwargs=kwargs, processes=2, progress=False)
    assert ds.n_layers == 4 and ds.n_controls == N
    np.testing.assert_array_equal(ds.print_index, [0, 0, 1, 1])
    np.testing.assert_array_equal(ds.layer, [0, 1, 0, 1])
    assert np.all(np.isfinite(ds.depth)) and np.all(ds.depth >= 0.0)
    assert np.all((ds.power[ds.mask] >= 100.0 - 1e-3) & (ds.power[ds.mask] <= 150.0 + 1e-3))
    md = ds.metadata
    assert md["dx"] == pytest.approx(14e-6) and len(md["seeds"]) == 2
    assert md["env_kwargs"] == kwargs and "code_version" in md and "date" in md
    # Reproducible and independent of the number of processes.
    again = generate_dataset(2, seed=4, env_kwargs=kwargs, processes=1, progress=False)
    np.testing.assert_array_equal(again.power, ds.power)
    np.testing.assert_allclose(again.depth, ds.depth)
    ds.save(tmp_path / "ident.h5")
    model = LPVModel.fit(IdentificationData.load(tmp_path / "ident.h5"))
    assert np.isfinite(model.rmse(ds)["depth"])
    print(f"generate_dataset smoke: {time.perf_counter() - t0:.1f} s")


def test_a_print_cut_short_by_instability_keeps_its_layers(monkeypatch):
    """A print whose second layer raises StabilityError keeps its first layer in the
    data set, the other print is whole, and the metadata names the failure."""
    original = ThermalPlant.print_layer
    calls = {"n": 0}

    def print_layer(self, power):
        calls["n"] += 1
        if calls["n"] == 2:  # the first print's second layer
            raise StabilityError("peak flow speed 33 m/s exceeds c0 / 10 (test)")
        return original(self, power)

    monkeypatch.setattr(ThermalPlant, "print_layer", print_layer)
    ds = generate_dataset(2, seed=4, env_kwargs={"dx": 14e-6, "n_layers": 2}, processes=1,
                          progress=False)
    np.testing.assert_array_equal(ds.print_index, [0, 1, 1])
    np.testing.assert_array_equal(ds.layer, [0, 0, 1])
    assert ds.depth.shape == (3, N)
    assert list(ds.metadata["stability_errors"]) == ["0"]
    assert "33 m/s" in ds.metadata["stability_errors"]["0"]


def _output_noise_data(n_prints: int, seed: int):
    """Prints of the synthetic model with the noise on the measured output (the
    output-error setting): three-section powers, theta rising with the layer."""
    from agents.lpv.identification import IdentificationData

    m = synthetic_model()
    rng = np.random.default_rng(seed)
    th, dep, le, pw, pi, la, mk = [], [], [], [], [], [], []
    for p in range(n_prints):
        theta = 293.0
        for layer in range(8):
            u = np.repeat(rng.uniform(100, 150, 3), [14, 13, 13])
            mask = np.ones(40, dtype=bool)
            x = m.simulate(theta, u, mask)
            dep.append(x[:, 0] + rng.normal(0, 2e-6, 40))
            le.append(x[:, 1] + rng.normal(0, 10e-6, 40))
            th.append(theta)
            pw.append(u)
            pi.append(p)
            la.append(layer)
            mk.append(mask)
            theta = 293.0 + 80.0 * (layer + 1) + rng.normal(0, 10)
    meta = {"fidelity": "synthetic", "dx": 7e-6, "melt_pool_measure": "liquidus"}
    return m, IdentificationData(np.array(th), np.array(dep), np.array(le), np.array(pw),
                                 np.array(pi), np.array(la), np.array(mk), meta)


def test_output_error_fit_beats_the_equation_error_start_on_its_own_criterion():
    from agents.lpv.output_error import fit_output_error, select_knots

    truth, data = _output_noise_data(8, 0)
    _, held_out = _output_noise_data(4, 1)
    eq = LPVModel.fit_joint(data, n_knots=3, smoothness=1e-2)
    oe = fit_output_error(data, n_knots=3, max_nfev=200)
    info = oe.metadata["identification"]
    assert info["kept"] == "output_error" and info["cost_end"] < info["cost_start"]
    assert oe.rmse(data)["depth"] < eq.rmse(data)["depth"]
    # on separate prints it is at the noise (2 um) and no worse than the start
    assert oe.rmse(held_out)["depth"] <= eq.rmse(held_out)["depth"] * 1.01
    assert oe.rmse(held_out)["depth"] < 2.1e-6
    A, B, _, _ = oe.at(600.0)
    At, Bt, _, _ = truth.at(600.0)
    gain = np.linalg.solve(np.eye(2) - A, B)[0]
    assert gain == pytest.approx(np.linalg.solve(np.eye(2) - At, Bt)[0], rel=0.03)
    # a flat error surface: the one-standard-error rule takes the fewest knots
    chosen, table = select_knots(data, knot_grid=(2, 4), folds=2)
    assert chosen == 2 and [r["n_knots"] for r in table] == [2, 4]
