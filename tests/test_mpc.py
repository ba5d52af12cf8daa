"""LPV-MPC: DPP form, agreement of the two solvers, lit and paper forms against a brute-force
QP, bounds, optimality, offset-free tracking, the fallback chain, coupling to the env."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

import agents.model_agent as model_agent
from agents.base import Agent
from agents.estimation import BiasNoise
from agents.lpv import LPVModel, run_starts, simulate_affine, synthetic_model
from agents.mpc import LPVMPCAgent, solve_condensed
from agents.nominal import NominalAgent
from lpbf_env.config import ControlWeights

N = 40
D_REF = 30e-6


@pytest.fixture(scope="module")
def model() -> LPVModel:
    return synthetic_model()


@pytest.fixture(scope="module")
def pair(model):
    """One agent per solver, shared by the read-only tests of this module."""
    return (LPVMPCAgent(model, solver="cvxpy", estimator="off"),
            LPVMPCAgent(model, solver="fast", estimator="off"))


def _overhang_mask(rng: np.random.Generator) -> np.ndarray:
    """Laser on over a random contiguous window (possibly the whole track)."""
    a, b = sorted(rng.integers(0, N + 1, size=2))
    if b - a < 2:
        a, b = 0, N
    mask = np.zeros(N, dtype=bool)
    mask[a:b] = True
    return mask


def _random_problems(n: int, seed: int, model: LPVModel):
    rng = np.random.default_rng(seed)
    lo, hi = model.theta_range
    out = []
    for k in range(n):
        theta = float(rng.uniform(lo, hi))
        if k % 3 == 0:
            mask = np.ones(N, dtype=bool)
        elif k % 3 == 1:
            mask = _overhang_mask(rng)
        else:
            mask = rng.random(N) < 0.7  # scattered off segments
        out.append((theta, mask))
    return out


def _residuals(model, theta, u, mask, d_ref, q, r, u_min, u_max, form, anchor=True):
    """Residual vector whose squared norm is the OCP cost, written from the cost's
    definition (simulation of the model, no condensing). ``anchor=False`` drops the
    rate term of the first lit segment (as if u^{-1} were free)."""
    Q, R = q / d_ref**2, r / (u_max - u_min) ** 2
    if form == "lit":
        d = model.simulate(theta, u, mask)[:, 0]
        starts = mask & ~np.concatenate([[False], mask[:-1]])
        prev = np.where(starts, u_min, np.concatenate([[u_min], u[:-1]]))
        rate = np.sqrt(R) * (u - prev)
        if not anchor:
            rate[np.flatnonzero(mask)[0]] = 0.0
        return np.concatenate([np.sqrt(Q) * (d[mask] - d_ref), rate[mask]])
    d = model.simulate(theta, u)[:, 0]
    prev = np.concatenate([[u_min], u[:-1]])
    rate = np.sqrt(R) * (u - prev)
    if not anchor:
        rate[0] = 0.0
    return np.concatenate([[np.sqrt(Q) * d_ref], np.sqrt(Q) * (d - d_ref), rate])


def _reference_solution(model, theta, mask, d_ref, q, r, u_min, u_max,
                        form="lit", disturbance=0.0, anchor=True) -> np.ndarray:
    """The OCP solved as a bounded linear least squares with SciPy, independently of
    both controller paths: the residuals are affine in the lit powers, so their
    Jacobian is read off by evaluating them at unit powers (brute force)."""
    if disturbance:
        A, B, c, _ = model.at(theta)
        model = LPVModel([theta], A[None], B[None], c[None] + np.array([disturbance, 0.0]))
    du = u_max - u_min
    on = np.flatnonzero(mask)

    def res(w):
        u = np.zeros(N)
        u[on] = w * du
        return _residuals(model, theta, u, mask, d_ref, q, r, u_min, u_max, form, anchor)

    base = res(np.zeros(on.size))
    J = np.column_stack([res(np.eye(on.size)[j]) - base for j in range(on.size)])
    out = lsq_linear(J, -base, bounds=(u_min / du, u_max / du), method="bvls", tol=1e-14)
    u = np.zeros(N)
    u[on] = out.x * du
    return u


# --------------------------------------------------------------------------- structure


def test_cvxpy_problem_is_dpp(pair):
    cvx, _ = pair
    assert cvx.problem.is_dpp()
    names = {p.name() for p in cvx.problem.parameters()}
    assert {"A", "B", "c", "d_ref_inv"} <= names


def test_agents_follow_protocol(pair):
    for agent in pair:
        assert isinstance(agent, Agent)


def test_weights_in_si(model):
    agent = LPVMPCAgent(model, solver="fast", weights=ControlWeights(q=2.0, r=0.1))
    assert agent.Q == pytest.approx(2.0 / D_REF**2)
    assert agent.R == pytest.approx(0.1 / 50.0**2)


# --------------------------------------------------------------------------- solutions


def test_paths_agree_on_random_problems(pair, model):
    cvx, fast = pair
    worst = 0.0
    for theta, mask in _random_problems(30, seed=1, model=model):
        info = {"next_mask": mask}
        u_c = cvx.act(np.array([theta], dtype=np.float32), info)
        u_f = fast.act(np.array([theta], dtype=np.float32), info)
        assert cvx.last["fallback"] is None and fast.last["fallback"] is None
        assert cvx.last["status"] == "optimal" and fast.last["status"] == "optimal"
        worst = max(worst, np.linalg.norm(u_c - u_f) / np.linalg.norm(u_c))
    assert worst < 1e-4


@pytest.mark.parametrize("form", ["lit", "paper"])
def test_solution_matches_independent_reference(model, form):
    w = ControlWeights(laser_off_cost=form)
    agents = [LPVMPCAgent(model, solver=s, weights=w, estimator="off")
              for s in ("cvxpy", "fast")]
    for theta, mask in _random_problems(9, seed=2, model=model):
        theta32 = float(np.float32(theta))  # what the agent reads from a float32 observation
        ref = _reference_solution(model, theta32, mask, D_REF, 1.0, 0.05, 100.0, 150.0, form)
        for agent in agents:
            u = agent.act(np.array([theta32]), {"next_mask": mask})
            assert np.linalg.norm(u - ref) / np.linalg.norm(ref) < 1e-4
            assert agent.cost(theta32, u, mask) <= agent.cost(theta32, ref, mask) * (1 + 1e-6)


def test_lit_form_on_a_mask_with_holes_against_brute_force(model):
    # three lit runs; the lit form restarts each from x = 0 and u_min, so every run
    # opens with the same transient, which the paper's form would not give
    mask = np.zeros(N, dtype=bool)
    mask[2:12] = mask[17:30] = mask[33:39] = True
    theta = 650.0
    ref = _reference_solution(model, theta, mask, D_REF, 1.0, 0.05, 100.0, 150.0, "lit")
    paper = _reference_solution(model, theta, mask, D_REF, 1.0, 0.05, 100.0, 150.0, "paper")
    assert np.linalg.norm(ref - paper) / np.linalg.norm(ref) > 1e-2  # the forms differ here
    for solver in ("cvxpy", "fast"):
        agent = LPVMPCAgent(model, solver=solver, estimator="off")
        u = agent.act(np.array([theta]), {"next_mask": mask})
        assert agent.last["fallback"] is None
        assert np.linalg.norm(u - ref) / np.linalg.norm(ref) < 1e-5
        # the first segments of the three runs see the same problem
        np.testing.assert_allclose(u[2:5], u[17:20], rtol=1e-5)
        np.testing.assert_allclose(u[17:20], u[33:36], rtol=1e-5)


@pytest.mark.parametrize("form", ["lit", "paper"])
def test_first_move_is_charged_against_u_min_with_an_interior_plan(model, form):
    # A heavy rate weight makes the optimal first power interior (neither bound), so
    # the rate term u^0 - u^{-1} with u^{-1} = u_min shapes it: a solver that dropped
    # that term or took u^{-1} = u^0 would give another plan.
    w = ControlWeights(q=1.0, r=3.0, laser_off_cost=form)
    mask = np.ones(N, dtype=bool)
    if form == "lit":
        mask[:3] = False  # the anchor then sits at the start of the lit run
    first = int(np.flatnonzero(mask)[0])
    theta = 600.0
    ref = _reference_solution(model, theta, mask, D_REF, 1.0, 3.0, 100.0, 150.0, form)
    assert 101.0 < ref[first] < 149.0  # interior first lit power
    for solver in ("cvxpy", "fast"):
        agent = LPVMPCAgent(model, solver=solver, weights=w, estimator="off")
        u = agent.act(np.array([theta]), {"next_mask": mask})
        assert abs(u[first] - ref[first]) < 1e-3
        assert np.linalg.norm(u - ref) / np.linalg.norm(ref) < 1e-5
    # without the u_min anchor the first power is another one: the test can tell
    free = _reference_solution(model, theta, mask, D_REF, 1.0, 3.0, 100.0, 150.0, form,
                               anchor=False)
    assert abs(free[first] - ref[first]) > 1.0


def test_solution_respects_bounds_and_mask(pair, model):
    for theta, mask in _random_problems(12, seed=3, model=model):
        for agent in pair:
            u = agent.act(np.array([theta]), {"next_mask": mask})
            assert u.shape == (N,) and u.dtype == np.float64
            assert np.all(u[~mask] == 0.0)
            assert np.all((u[mask] >= 100.0) & (u[mask] <= 150.0))


def test_solution_is_a_local_minimum(model):
    agent = LPVMPCAgent(model, solver="fast")
    rng = np.random.default_rng(4)
    theta = 700.0
    mask = np.ones(N, dtype=bool)
    mask[:8] = False
    u = agent.act(np.array([theta]), {"next_mask": mask})
    j_star = agent.cost(theta, u)
    for _ in range(50):
        trial = u + rng.normal(0.0, 0.5, N)
        trial = np.where(mask, np.clip(trial, 100.0, 150.0), 0.0)
        assert agent.cost(theta, trial) >= j_star - 1e-9 * j_star
    assert agent.cost(theta, np.where(mask, 100.0, 0.0)) > j_star


def test_scaled_objective_equals_si_cost(model):
    # The condensed objective (scaled units) must be the paper's SI cost of the plan.
    agent = LPVMPCAgent(model, solver="fast")
    theta = 480.0
    mask = np.ones(N, dtype=bool)
    mask[30:] = False
    A, B, c, _ = model.at(theta)
    As, bv, cv, lo, hi, dinv = agent._scaled(A, B, c, mask)
    v, status, _, obj = solve_condensed(As, bv, cv, dinv, 1.0, 0.05, lo, hi, np.zeros(N),
                                        lit=mask)
    assert status == 0
    u = agent._to_power(v, mask)
    assert obj == pytest.approx(agent.cost(theta, u, mask), rel=1e-9)
    paper = LPVMPCAgent(model, solver="fast", weights=ControlWeights(laser_off_cost="paper"))
    v, status, _, obj = solve_condensed(As, bv, cv, dinv, 1.0, 0.05, lo, hi, np.zeros(N))
    assert status == 0
    assert obj == pytest.approx(paper.cost(theta, agent._to_power(v, mask), mask), rel=1e-9)


def test_all_off_layer_gives_zero_power(pair):
    for agent in pair:
        u = agent.act(np.array([500.0]), {"next_mask": np.zeros(N, dtype=bool)})
        assert np.all(u == 0.0) and agent.last["fallback"] is None


def test_deeper_target_needs_more_power(model):
    for solver in ("cvxpy", "fast"):
        agent = LPVMPCAgent(model, solver=solver)
        obs, info = np.array([600.0]), {"next_mask": np.ones(N, dtype=bool)}
        u30 = agent.act(obs, info)
        agent.target_depth = 34e-6
        u34 = agent.act(obs, info)
        assert agent.Q == pytest.approx(1.0 / 34e-6**2)
        assert np.mean(u34[10:]) > np.mean(u30[10:]) + 5.0
        assert np.mean(agent.last["predicted_depth"][10:]) == pytest.approx(34e-6, abs=0.5e-6)
    fast_u = LPVMPCAgent(model, solver="fast", target_depth=34e-6).act(obs, info)
    assert np.linalg.norm(fast_u - u34) / np.linalg.norm(u34) < 1e-4


# --------------------------------------------------------------------------- closed loop


@pytest.mark.parametrize("solver", ["cvxpy", "fast"])
def test_closed_loop_tracks_reference_on_mismatched_plant(model, solver):
    """Layer-to-layer loop on a synthetic plant that heats up with the energy put in.

    The plant's pool is 1 um deeper and 5 % more sensitive to power than the model;
    hotter layers melt deeper, so holding the depth needs less power as the part heats.
    """
    plant = synthetic_model(target_depth=31e-6, depth_gain=0.42e-6)
    agent = LPVMPCAgent(model, solver=solver)
    mask = np.ones(N, dtype=bool)

    def run(policy):
        theta, errors, powers = 350.0, [], []
        for _ in range(10):
            u = policy(theta)
            d = plant.simulate(theta, u)[:, 0]
            errors.append(np.mean(np.abs(d[10:] - D_REF)))  # after the start-up transient
            powers.append(np.mean(u[10:]))
            theta = theta + 25.0 + 1.0 * (np.mean(u) - 100.0)  # more energy, hotter part
        return np.array(errors), np.array(powers)

    err_mpc, p_mpc = run(lambda th: agent.act(np.array([th]), {"next_mask": mask}))
    err_const, _ = run(lambda th: np.full(N, 125.0))
    assert all(rec["fallback"] is None for rec in agent.history)
    assert np.max(err_mpc) < 0.06 * D_REF  # within 1.8 um in every layer
    assert np.max(err_const) > 2.0 * np.max(err_mpc)
    assert p_mpc[-1] < p_mpc[0] - 5.0  # the controller backs off as the part heats up


# --------------------------------------------------------------------------- failures


@pytest.mark.parametrize(
    "solver, options", [("cvxpy", {"max_iter": 1}), ("fast", {"max_iter": 0})]
)
def test_failed_solve_falls_back_to_the_other_solver(model, solver, options):
    agent = LPVMPCAgent(model, solver=solver, solver_options=options, estimator="off")
    mask = np.ones(N, dtype=bool)
    mask[-5:] = False
    u = agent.act(np.array([600.0]), {"next_mask": mask})
    assert agent.last["fallback"] == "other_solver"
    assert agent.last["status"] != "optimal"
    assert agent.last["attempts"][1][1] == "optimal"
    ref = LPVMPCAgent(model, solver="fast", estimator="off").act(
        np.array([600.0]), {"next_mask": mask})
    np.testing.assert_allclose(u, ref, rtol=1e-4)
    assert np.isfinite(agent.last["solve_time_s"])


def test_fallback_chain_last_plan_then_nominal(model, monkeypatch):
    agent = LPVMPCAgent(model, solver="fast", estimator="off")
    mask = np.ones(N, dtype=bool)
    good = agent.act(np.array([600.0]), {"next_mask": mask})

    def broken(*args, **kwargs):
        raise RuntimeError("injected failure")

    monkeypatch.setattr(agent, "_solve", broken)
    # both solvers fail: the last good plan, with the nominal power on newly lit segments
    mask2 = mask.copy()
    u = agent.act(np.array([610.0]), {"next_mask": mask2})
    assert agent.last["fallback"] == "last_plan"
    assert [a[0] for a in agent.last["attempts"]] == ["fast", "cvxpy", "last_plan"]
    assert "injected failure" in agent.last["attempts"][0][1]
    np.testing.assert_array_equal(u, good)
    assert agent.last["predicted_depth"].shape == (N,)  # the plan is still predicted
    # a new print has no last plan: the nominal power, which the model says fuses the layer
    agent.reset()
    u = agent.act(np.array([600.0]), {"next_mask": mask})
    assert agent.last["fallback"] == "nominal"
    p_nom = agent.nominal_power(600.0)
    np.testing.assert_array_equal(u, np.full(N, p_nom))
    A, B, c, _ = model.at(600.0)
    x_ss = np.linalg.solve(np.eye(2) - A, B * p_nom + c)
    assert x_ss[0] == pytest.approx(D_REF, rel=1e-9)  # interior: steady depth = target
    assert np.mean(model.simulate(600.0, u)[:, 0]) > agent.layer_thickness
    stats = [h["solve_time_s"] for h in agent.history]
    assert all(t is not None and np.isfinite(t) for t in stats)


def test_cvxpy_inaccurate_solution_is_checked(model, monkeypatch):
    # A solver claiming success with an infeasible answer must not be applied.
    agent = LPVMPCAgent(model, solver="cvxpy", estimator="off")
    entry = agent._build_cvxpy(None)
    real = entry["problem"].solve

    def lying_solve(*args, **kwargs):
        out = real(*args, **kwargs)
        entry["v"].value = entry["v"].value + 0.5  # violates the upper bound
        return out

    monkeypatch.setattr(entry["problem"], "solve", lying_solve)
    u = agent.act(np.array([400.0]), {"next_mask": np.ones(N, dtype=bool)})
    assert "check failed" in agent.last["status"]
    assert agent.last["fallback"] == "other_solver"
    assert np.all((u >= 100.0) & (u <= 150.0))


@pytest.mark.parametrize("obs, match", [
    (np.array([np.nan]), "not finite"), (np.array([np.inf]), "not finite"),
    (np.array([500.0, 1.0]), r"shape \(1,\)"), (np.float64(500.0), r"shape \(1,\)"),
    (np.array([[500.0]]), r"shape \(1,\)"), (np.array([-5.0]), "> 0 K"),
    (np.array(["hot"]), "not numeric")])
def test_bad_observation_is_refused_not_planned_around(model, obs, match):
    agent = LPVMPCAgent(model, solver="fast")
    with pytest.raises(ValueError, match=match):
        agent.act(obs, {"next_mask": np.ones(N, dtype=bool)})
    assert agent.history == []  # nothing was planned or recorded


def test_bad_mask_and_layer_traces_are_refused(model):
    agent = LPVMPCAgent(model, solver="fast")
    obs = np.array([600.0])
    with pytest.raises(ValueError, match="next_mask"):
        agent.act(obs, {"next_mask": np.full(N, 0.5)})
    u = agent.act(obs, {"next_mask": np.ones(N, dtype=bool)})
    depth = model.simulate(600.0, u)[:, 0]
    bad = depth.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match=r"info\['depth'\] holds non-finite"):
        agent.act(obs, {"next_mask": np.ones(N, dtype=bool), "depth": bad, "power": u})
    agent.act(obs, {"next_mask": np.ones(N, dtype=bool)})
    with pytest.raises(ValueError, match=r"info\['power'\] has shape"):
        agent.act(obs, {"next_mask": np.ones(N, dtype=bool), "depth": depth, "power": u[:5]})


# --------------------------------------------------------------------------- offset-free


def test_offset_free_estimator_removes_a_constant_bias(model):
    """Synthetic LPV plant = the model plus a constant bias on the depth equation."""
    delta = 1.5e-6  # m per segment on c_depth: a ~3 um steady depth offset
    mask = np.ones(N, dtype=bool)
    mask[:4] = False
    noise = BiasNoise(measurement_std=0.3e-6, process_std=0.0, prior_std=2e-6)

    def plant(theta, u):
        A, B, c, _ = model.at(theta)
        return simulate_affine(A, B, c + np.array([delta, 0.0]), u, run_starts(mask))[:, 0]

    def loop(estimator):
        agent = LPVMPCAgent(model, solver="fast", estimator=estimator, noise=noise)
        info = {"next_mask": mask}
        errors = []
        for k in range(12):
            theta = 500.0 + 30.0 * k
            u = agent.act(np.array([theta]), info)
            d = plant(theta, u)
            errors.append(np.mean(d[mask][10:]) - D_REF)
            info = {"next_mask": mask, "depth": d, "power": u, "theta": theta}
        return agent, np.array(errors)

    agent, err_on = loop("kalman")
    _, err_off = loop("off")
    # noiseless measurements of a constant: the filter converges to it
    assert agent.disturbance == pytest.approx(delta, rel=0.05)
    assert abs(err_off[-1]) > 2e-6  # without it the bias stays
    assert abs(err_on[-1]) < 0.05 * abs(err_off[-1])
    # layers 1 and 2 are planned before a measurement is used (layer 1 is skipped)
    np.testing.assert_allclose(err_on[:2], err_off[:2], atol=1e-12)
    assert agent.bias.n_updates == 11 - noise.skip_layers


def test_kalman_filter_gain_follows_its_noise_figures():
    from agents.estimation import BiasKalman

    noise = BiasNoise(measurement_std=1e-6, process_std=0.2e-6, prior_std=3e-6)
    f = BiasKalman(noise)
    gains = [f.update(0.0) for _ in range(200)]
    assert gains[0] == pytest.approx(9.0 / 10.0)  # p0 / (p0 + r)
    assert gains[-1] == pytest.approx(noise.steady_gain, rel=1e-9)
    assert all(g1 >= g2 for g1, g2 in zip(gains, gains[1:], strict=False))
    # q = 0: the estimate is the prior-weighted running mean of the measurements
    g = BiasKalman(BiasNoise(measurement_std=1e-6, process_std=0.0, prior_std=1e3))
    xs = np.array([1.0, 3.0, 2.0, 6.0]) * 1e-6
    for x in xs:
        g.update(x)
    assert g.estimate == pytest.approx(xs.mean(), rel=1e-9)
    with pytest.raises(ValueError, match="measurement_std"):
        BiasNoise(measurement_std=0.0, process_std=0.0, prior_std=1e-6)
    with pytest.raises(ValueError, match="process_std"):
        BiasNoise(measurement_std=1e-6, process_std=float("nan"), prior_std=1e-6)


def test_noise_fit_recovers_the_generating_figures():
    from agents.estimation import fit_bias_noise

    rng = np.random.default_rng(3)
    q, r = 0.5e-6, 0.5e-6
    seqs = []
    for _ in range(80):
        b = rng.normal(0.0, 2e-6)
        seq = []
        for _ in range(12):
            seq.append(b + rng.normal(0.0, r))
            b += rng.normal(0.0, q)
        seqs.append(np.array(seq))
    noise, report = fit_bias_noise(seqs, prior_std=2e-6)
    assert noise.measurement_std == pytest.approx(r, rel=0.1)
    assert noise.process_std == pytest.approx(q, rel=0.2)
    assert report["likelihood_ratio"] > 10.0  # a drift is detected
    # white noise about a constant per print: no drift found
    flat = [np.full(9, rng.normal(0.0, 2e-6)) + rng.normal(0.0, r, 9) for _ in range(60)]
    noise0, report0 = fit_bias_noise(flat, prior_std=2e-6)
    assert noise0.process_std < 0.1 * r and report0["likelihood_ratio"] < 4.0


def test_bias_measurement_is_exact_on_a_biased_model(model):
    agent = LPVMPCAgent(model, solver="fast",
                        noise=BiasNoise(measurement_std=1e-12, process_std=0.0,
                                        prior_std=1e-3, skip_layers=0))
    mask = np.ones(N, dtype=bool)
    u = agent.act(np.array([600.0]), {"next_mask": mask})
    A, B, c, _ = model.at(600.0)
    d = simulate_affine(A, B, c + np.array([-0.7e-6, 0.0]), u)[:, 0]
    agent.act(np.array([620.0]), {"next_mask": mask, "depth": d, "power": u, "theta": 600.0})
    assert agent.disturbance == pytest.approx(-0.7e-6, rel=1e-6)
    agent.reset()
    assert agent.disturbance == 0.0 and agent.history == []


def test_compiled_model_pieces_match_the_reference(model):
    from agents.estimation import bias_measurement
    from agents.lpv.fast import bias_ls, depth_run, model_at

    rng = np.random.default_rng(0)
    for theta in (100.0, 450.0, 777.7, 5000.0):
        A, B, c, cl = model.at(theta)
        A2, B2, c2, cl2 = model_at(model.thetas, model.A, model.B, model.c, theta)
        np.testing.assert_allclose(A2, A, rtol=1e-14)
        np.testing.assert_allclose(c2, c, rtol=1e-14)
        assert cl == cl2
        mask = rng.random(N) > 0.3
        u = np.where(mask, rng.uniform(100, 150, N), 0.0)
        d = rng.uniform(10e-6, 40e-6, N)
        for lit in (True, False):
            ref = simulate_affine(A, B, c, u, run_starts(mask) if lit else None)[:, 0]
            np.testing.assert_allclose(depth_run(A, B, c, u, mask, lit), ref, rtol=1e-12)
            # the bias's least squares written out: the depth response to a unit bias on
            # the depth equation, against the residual on the lit segments
            reset = run_starts(mask) if lit else None
            sens = simulate_affine(A, np.zeros(2), np.array([1.0, 0.0]), u, reset)[:, 0]
            want = np.linalg.lstsq(sens[mask, None], (d - ref)[mask], rcond=None)[0][0]
            got, ok = bias_ls(A, B, c, u, d, mask, lit)
            assert ok and got == pytest.approx(want, rel=1e-10)
            assert bias_measurement(A, B, c, u, d, mask, lit) == got
        assert bias_measurement(A, B, c, u, d, np.zeros(N, dtype=bool)) is None
        from agents.lpv.fast import free_run_layers
        dd, ll = free_run_layers(model.thetas, model.A, model.B, model.c, np.array([theta]),
                                 u[None, :], mask[None, :])
        full = simulate_affine(A, B, c, u, run_starts(mask))
        np.testing.assert_allclose(dd[0][mask], full[mask, 0], rtol=1e-12)
        np.testing.assert_allclose(ll[0][mask], full[mask, 1], rtol=1e-12)
        assert np.all(dd[0][~mask] == 0.0)


# --------------------------------------------------------------------------- env coupling


def test_from_env_takes_settings_from_the_env_and_its_plants_model():
    import gymnasium as gym

    import lpbf_env  # noqa: F401

    env = gym.make("LPBF-Overhang-v0", dx=7e-6, n_layers=3, target_depth=25e-6,
                   power_min=90.0, power_max=140.0, r=0.1, laser_off_cost="paper")
    agent = LPVMPCAgent.from_env(env)
    meta = agent.model.metadata
    assert (meta["fidelity"], meta["dx"], meta["melt_pool_measure"]) == ("thermal", 7e-6,
                                                                          "liquidus")
    assert meta["plant_version"] == env.unwrapped.plant_version
    assert agent.mismatches == []
    assert agent.target_depth == 25e-6
    assert (agent.power_min, agent.power_max) == (90.0, 140.0)
    assert agent.weights.r == 0.1 and not agent.lit_form
    assert agent.solver == "fast"
    np.testing.assert_array_equal(agent.masks, env.unwrapped.geometry.masks)
    assert agent.check_env(env) == []  # consistent: no error, no process mismatch
    u = agent.act(np.array([600.0]), {"next_layer": 0})  # mask taken from the geometry
    assert np.all(u[~agent.masks[0]] == 0.0) and np.all(u[agent.masks[0]] >= 90.0)
    other = LPVMPCAgent(agent.model)  # defaults: 30 um, 100-150 W
    with pytest.raises(ValueError, match="power_min.*target_depth"):
        other.check_env(env)
    env.close()
    box = gym.make("LPBF-Brick-v0", dx=7e-6, n_layers=2, melt_pool_measure="box")
    assert LPVMPCAgent.from_env(box).model.metadata["melt_pool_measure"] == "box"
    fluid = gym.make("LPBF-Brick-v0", dx=7e-6, n_layers=2, fidelity="thermofluid",
                     powder="rainfall")
    assert NominalAgent.from_env(fluid).model.metadata["fidelity"] == "thermofluid"


def test_from_env_refuses_a_plant_without_a_model_and_warns_on_an_explicit_one():
    import gymnasium as gym

    import lpbf_env  # noqa: F401
    from agents.model_agent import ModelMismatchWarning

    env = gym.make("LPBF-Brick-v0", dx=14e-6, n_layers=2)
    with pytest.raises(ValueError, match=r"dx: model 7e-06, env 1.4e-05"):
        LPVMPCAgent.from_env(env)
    with pytest.raises(ValueError, match=r"dx: model"):
        NominalAgent.from_env(env)
    with pytest.warns(ModelMismatchWarning, match=r"dx: model 7e-06, env 1.4e-05"):
        agent = LPVMPCAgent.from_env(env, model=model_agent.DEFAULT_MODEL_PATH)
    assert [m[0] for m in agent.mismatches] == ["dx"]
    with pytest.raises(ValueError, match="model of another plant"):
        agent.check_env(env)
    # a changed process is a mismatch the agent reports, not an error
    thin = gym.make("LPBF-Brick-v0", dx=7e-6, n_layers=2, layer_thickness=20e-6,
                    absorptivity=0.3)
    with pytest.warns(ModelMismatchWarning, match="layer_thickness"):
        agent = LPVMPCAgent.from_env(thin)
    fields = [m[0] for m in agent.check_env(thin)]
    assert fields == ["layer_thickness", "absorptivity"]


def test_a_model_of_an_earlier_plant_version_is_used_with_a_warning(tmp_path):
    """A model identified on an earlier version of the same plant (fidelity, dx and
    measure the env's) is selected, and the agent warns naming both versions; check_env
    reports it beside the process mismatches instead of refusing."""
    import dataclasses

    import gymnasium as gym

    import lpbf_env  # noqa: F401
    from agents.lpv.shipped import select_model
    from agents.model_agent import ModelMismatchWarning

    env = gym.make("LPBF-Brick-v0", dx=7e-6, n_layers=2)
    current = env.unwrapped.plant_version
    _, shipped = select_model(env)
    old = dataclasses.replace(shipped, metadata={**shipped.metadata, "plant_version": "thermal-0"})
    old.save(tmp_path / "lpv_old.npz")
    path, model = select_model(env, directory=tmp_path)
    assert path.name == "lpv_old.npz" and model.metadata["plant_version"] == "thermal-0"
    with pytest.warns(ModelMismatchWarning,
                      match=f"plant_version: model 'thermal-0', env '{current}'"):
        agent = NominalAgent.from_env(env, model=tmp_path / "lpv_old.npz")
    assert agent.check_env(env) == [("plant_version", "thermal-0", current)]
    # another dx still refuses
    coarse = gym.make("LPBF-Brick-v0", dx=14e-6, n_layers=2)
    with pytest.raises(ValueError, match="dx: model"):
        select_model(coarse, directory=tmp_path)
    # a model of the current version at another dx, named to sort first, does not win
    # over the earlier version of this env's plant ...
    other_dx = dataclasses.replace(shipped, metadata={**shipped.metadata, "dx": 1e-5,
                                                      "plant_version": current})
    other_dx.save(tmp_path / "lpv_a_dx10.npz")
    assert select_model(env, directory=tmp_path)[0].name == "lpv_old.npz"
    # ... and the exact version wins over the earlier one
    dataclasses.replace(shipped, metadata={**shipped.metadata, "plant_version": current}).save(
        tmp_path / "lpv_z_current.npz")
    assert select_model(env, directory=tmp_path)[0].name == "lpv_z_current.npz"
    # a model that names no plant version is not taken for this plant's
    bare = tmp_path / "bare"
    bare.mkdir()
    meta = {k: v for k, v in shipped.metadata.items() if k != "plant_version"}
    dataclasses.replace(shipped, metadata=meta).save(bare / "lpv_bare.npz")
    with pytest.raises(ValueError, match="plant_version: model None"):
        select_model(env, directory=bare)


def test_horizon_mismatch_with_model_or_env_is_an_error(model):
    shipped = model_agent.load_model()
    with pytest.raises(ValueError, match="n_controls"):
        LPVMPCAgent(shipped, horizon=20)
    agent = LPVMPCAgent(model, solver="fast")
    with pytest.raises(ValueError, match="from_env"):
        agent.act(np.array([500.0]), {"next_mask": np.ones(N - 1, dtype=bool)})


def test_clamped_theta_is_reported(model):
    agent = LPVMPCAgent(model, solver="fast")
    lo, hi = model.theta_range
    mask = np.ones(N, dtype=bool)
    agent.act(np.array([hi + 100.0]), {"next_mask": mask})
    assert agent.last["clamped"] is True and agent.last["fallback"] is None
    agent.act(np.array([lo - 10.0]), {"next_mask": mask})
    assert agent.last["clamped"] is True
    agent.act(np.array([0.5 * (lo + hi)]), {"next_mask": mask})
    assert agent.last["clamped"] is False
    assert [h["clamped"] for h in agent.history] == [True, True, False]


def test_records(model):
    agent = LPVMPCAgent(model, solver="cvxpy")
    u = agent.act(np.array([555.0]), {"next_mask": np.ones(N, dtype=bool)})
    rec = agent.last
    for key in ("status", "solve_time_s", "clamped", "theta", "fallback", "predicted_depth"):
        assert key in rec
    assert rec["theta"] == 555.0 and rec["solve_time_s"] > 0.0
    np.testing.assert_allclose(rec["predicted_depth"], model.simulate(555.0, u)[:, 0])
    assert len(agent.history) == 1 and agent.history[0] is rec


def test_bad_inputs_are_rejected(model):
    with pytest.raises(ValueError):
        LPVMPCAgent(model, solver="nope")
    with pytest.raises(ValueError):
        LPVMPCAgent(model, solver="fast", estimator="proportional")
    agent = LPVMPCAgent(model, solver="fast")
    with pytest.raises(ValueError):
        agent.act(np.array([500.0]), {"next_mask": np.ones(N - 1, dtype=bool)})


def test_missing_default_model_names_the_command(tmp_path, monkeypatch):
    monkeypatch.setattr(model_agent, "DEFAULT_MODEL_PATH", tmp_path / "absent.npz")
    with pytest.raises(FileNotFoundError, match=r"python scripts/run/identify\.py"):
        LPVMPCAgent()


def test_model_from_path(model, tmp_path):
    path = model.save(tmp_path / "m.npz")
    agent = LPVMPCAgent(str(path), solver="fast")
    np.testing.assert_array_equal(agent.model.A, model.A)


def test_n_layers_override_needs_no_time_limit_and_config_ranges_are_checked():
    import gymnasium as gym

    import lpbf_env  # noqa: F401
    from lpbf_env.config import make_config

    env = gym.make("LPBF-Brick-v0", dx=14e-6, n_layers=15)
    assert env.spec.max_episode_steps is None  # the env ends itself after n_layers
    assert env.unwrapped.cfg.process.n_layers == 15
    env.close()
    for key, value in (("absorptivity", 0.0), ("absorptivity", 1.2), ("target_depth", -1e-6),
                       ("layer_thickness", 0.0), ("q", 0.0), ("laser_off_cost", "some"),
                       ("melt_pool_measure", "area"), ("emissivity", 1.5)):
        with pytest.raises(ValueError, match=key):
            make_config(**{key: value})
