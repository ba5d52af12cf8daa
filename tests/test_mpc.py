"""LPV-MPC: DPP form, agreement of the two solvers, bounds, optimality, tracking, fallback."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

import agents.mpc as mpc
from agents.base import Agent
from agents.lpv import LPVModel, synthetic_model
from agents.mpc import LPVMPCAgent, solve_condensed
from lpbf_env.config import ControlWeights

N = 40
D_REF = 30e-6


@pytest.fixture(scope="module")
def model() -> LPVModel:
    return synthetic_model()


@pytest.fixture(scope="module")
def pair(model):
    """One agent per solver, shared by the read-only tests of this module."""
    return LPVMPCAgent(model, solver="cvxpy"), LPVMPCAgent(model, solver="fast")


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


def _reference_solution(model, theta, mask, d_ref, q, r, u_min, u_max) -> np.ndarray:
    """The OCP solved as a bounded linear least squares with SciPy, independently of
    both controller paths: depth responses are obtained by simulating impulses."""
    Q = q / d_ref**2
    R = r / (u_max - u_min) ** 2
    du = u_max - u_min
    on = np.flatnonzero(mask)
    base = model.simulate(theta, np.zeros(N))[:, 0]
    cols = []
    for j in on:
        e = np.zeros(N)
        e[j] = du
        cols.append(model.simulate(theta, e)[:, 0] - base)
    phi = np.column_stack(cols)  # depth per unit of (u / du) on the free segments
    # Residuals: sqrt(Q) (d - d_ref) for i = 1..N, sqrt(R) (u_i - u_{i-1}) for i = 0..N-1,
    # unknowns w = u_on / du in [u_min/du, u_max/du].
    diff = np.eye(N) - np.eye(N, k=-1)
    rows_d = np.sqrt(Q) * phi
    rhs_d = np.sqrt(Q) * (d_ref - base)
    rows_u = np.sqrt(R) * du * diff[:, on]
    rhs_u = np.zeros(N)
    rhs_u[0] = np.sqrt(R) * u_min
    M = np.vstack([rows_d, rows_u])
    y = np.concatenate([rhs_d, rhs_u])
    res = lsq_linear(M, y, bounds=(u_min / du, u_max / du), method="bvls", tol=1e-14)
    u = np.zeros(N)
    u[on] = res.x * du
    return u


# --------------------------------------------------------------------------- structure


def test_cvxpy_problem_is_dpp(pair):
    cvx, _ = pair
    assert cvx.problem.is_dpp()
    names = {p.name() for p in cvx.problem.parameters()}
    assert {"A", "B", "c", "mask", "d_ref_inv"} <= names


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


def test_solution_matches_independent_reference(pair, model):
    cvx, fast = pair
    for theta, mask in _random_problems(9, seed=2, model=model):
        theta32 = float(np.float32(theta))  # what the agent reads from a float32 observation
        ref = _reference_solution(model, theta32, mask, D_REF, 1.0, 0.05, 100.0, 150.0)
        for agent in (cvx, fast):
            u = agent.act(np.array([theta32]), {"next_mask": mask})
            assert np.linalg.norm(u - ref) / np.linalg.norm(ref) < 1e-4
            assert agent.cost(theta32, u) <= agent.cost(theta32, ref) * (1 + 1e-6)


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
    assert agent.cost(theta, agent.fallback_profile(mask)) > j_star


def test_scaled_objective_equals_si_cost(model):
    # The condensed objective (scaled units) must be the paper's SI cost of the plan.
    agent = LPVMPCAgent(model, solver="fast")
    theta = 480.0
    mask = np.ones(N, dtype=bool)
    mask[30:] = False
    A, B, c, _ = model.at(theta)
    As, bv, cv, lo, hi, dinv = agent._scaled(A, B, c, mask)
    v, status, _, obj = solve_condensed(As, bv, cv, dinv, 1.0, 0.05, lo, hi, np.zeros(N))
    assert status == 0
    u = agent._to_power(v, mask)
    assert obj == pytest.approx(agent.cost(theta, u), rel=1e-9)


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
def test_forced_solver_failure_takes_fallback(model, solver, options):
    agent = LPVMPCAgent(model, solver=solver, solver_options=options)
    mask = np.ones(N, dtype=bool)
    mask[-5:] = False
    u = agent.act(np.array([600.0]), {"next_mask": mask})
    assert agent.last["fallback"] is not None
    assert "status" in agent.last["fallback"]
    assert agent.last["status"] != "optimal"
    np.testing.assert_array_equal(u, np.where(mask, 100.0, 0.0))


def test_solver_exception_takes_fallback(model, monkeypatch):
    agent = LPVMPCAgent(model, solver="fast", fallback_power=110.0)

    def broken(*args, **kwargs):
        raise RuntimeError("injected failure")

    monkeypatch.setattr(agent, "_solve", broken)
    mask = np.ones(N, dtype=bool)
    u = agent.act(np.array([600.0]), {"next_mask": mask})
    assert agent.last["fallback"] == "RuntimeError: injected failure"
    np.testing.assert_array_equal(u, np.full(N, 110.0))
    assert agent.last["predicted_depth"].shape == (N,)  # the plan is still predicted


def test_cvxpy_inaccurate_solution_is_checked(model, monkeypatch):
    # A solver claiming success with an infeasible answer must not be applied.
    agent = LPVMPCAgent(model, solver="cvxpy")
    real = agent._problem.solve

    def lying_solve(*args, **kwargs):
        out = real(*args, **kwargs)
        agent._var_v.value = agent._var_v.value + 0.5  # violates the upper bound
        return out

    monkeypatch.setattr(agent._problem, "solve", lying_solve)
    u = agent.act(np.array([400.0]), {"next_mask": np.ones(N, dtype=bool)})
    assert "check failed" in agent.last["fallback"]
    np.testing.assert_array_equal(u, np.full(N, 100.0))


def test_non_finite_theta_takes_fallback(model):
    agent = LPVMPCAgent(model, solver="fast")
    u = agent.act(np.array([np.nan]), {"next_mask": np.ones(N, dtype=bool)})
    assert "not finite" in agent.last["fallback"]
    np.testing.assert_array_equal(u, np.full(N, 100.0))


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
        LPVMPCAgent(model, solver="fast", fallback_power=90.0)
    agent = LPVMPCAgent(model, solver="fast")
    with pytest.raises(ValueError):
        agent.act(np.array([500.0]), {"next_mask": np.ones(N - 1, dtype=bool)})


def test_missing_default_model_names_the_command(tmp_path, monkeypatch):
    monkeypatch.setattr(mpc, "DEFAULT_MODEL_PATH", tmp_path / "absent.npz")
    with pytest.raises(FileNotFoundError, match=r"python scripts/identify\.py"):
        LPVMPCAgent()


def test_model_from_path(model, tmp_path):
    path = model.save(tmp_path / "m.npz")
    agent = LPVMPCAgent(str(path), solver="fast")
    np.testing.assert_array_equal(agent.model.A, model.A)
