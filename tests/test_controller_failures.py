"""Controllers under failure: sensor noise on theta, injected solver failures, warnings
recorded by the evaluator, and the study's bookkeeping (scripts/studies/controller_failures.py)."""


import gymnasium as gym
import numpy as np
import pytest
from scripts_loader import load_script

from agents.evaluate import (
    FAILURES,
    InjectedSolverFailure,
    evaluate_agents,
    inject_solver_failure,
    make_agent,
    make_env,
)
from lpbf_env.wrappers import ThetaNoise

SURROGATE = {"surrogate": {"fidelity": "surrogate"}}
SHIPPED = "agents/data/lpv_thermal_dx7.npz"
"""The shipped model, named: the tiny plant below has none of its own (a recorded mismatch)."""


# ------------------------------------------------------------------ sensor noise
def test_theta_noise_is_seeded_and_leaves_the_plant_alone():
    def thetas(sd, seed):
        env = make_env("brick", fidelity="surrogate", theta_noise=sd)
        obs, info = env.reset(seed=seed)
        out, true = [float(obs[0])], []
        for _ in range(4):
            seen = float(obs[0])
            obs, _, _, _, info = env.step(np.full(40, 125.0))
            # the info's theta is the noisy one the agent acted on, the truth beside it
            assert info["theta"] == seen
            out.append(float(obs[0]))
            true.append(info.get("theta_true", info["theta"]))
        return np.array(out), np.array(true)

    clean, true0 = thetas(0.0, 3)
    a, true_a = thetas(50.0, 3)
    b, _ = thetas(50.0, 3)
    c, _ = thetas(50.0, 4)
    np.testing.assert_array_equal(a, b)  # same seed, same noise
    np.testing.assert_array_equal(true_a, true0)  # the plant did not change
    noise = a - clean
    assert np.all(noise != 0.0) and np.std(noise) > 5.0
    assert not np.array_equal(a - clean, c - thetas(0.0, 4)[0])  # another seed, other noise


def test_theta_noise_is_validated():
    env = gym.make("LPBF-Brick-v0", fidelity="surrogate")
    with pytest.raises(ValueError, match="theta_noise"):
        ThetaNoise(env, -1.0)
    with pytest.raises(ValueError, match="theta_noise"):
        ThetaNoise(env, float("nan"))
    with pytest.raises(TypeError, match="theta_noise"):
        ThetaNoise(env, "50")


# ------------------------------------------------------------------ solver failures
def test_injected_primary_failure_takes_the_other_solver():
    env = make_env("brick", fidelity="thermal", dx=18e-6, n_layers=2)
    agent = make_agent(f"mpc:{SHIPPED}?fail=primary", env)
    obs, info = env.reset(seed=0)
    u = agent.act(obs, info)
    assert agent.last["fallback"] == "other_solver"
    assert agent.last["attempts"][0][1].startswith("InjectedSolverFailure")
    assert np.all((u[info["next_mask"]] >= 100.0) & (u[info["next_mask"]] <= 150.0))


def test_injected_failure_of_every_solver_falls_back_to_nominal_then_last_plan():
    env = make_env("brick", fidelity="thermal", dx=18e-6, n_layers=2)
    good = make_agent(f"mpc:{SHIPPED}", env)
    agent = make_agent(f"mpc:{SHIPPED}?fail=all", env)
    obs, info = env.reset(seed=0)
    u = agent.act(obs, info)
    assert agent.last["fallback"] == "nominal"
    lit = info["next_mask"]
    np.testing.assert_allclose(u[lit], agent.nominal_power(float(obs[0])))
    # with a good plan in hand, the chain reuses it
    agent._last_good = good.act(obs, info)
    agent.act(obs, info)
    assert agent.last["fallback"] == "last_plan"


def test_noisy_evaluation_runs_on_two_processes(tmp_path):
    # the workers' warm-up builds the plants from the overrides: a wrapper's key is not
    # the plant's
    res = evaluate_agents({"nominal": "nominal"}, geometries=("brick",), seeds=(0, 1),
                          fidelities={"noisy": {"fidelity": "surrogate", "theta_noise": 5.0}},
                          layers=(1, 2), processes=2, progress=False, n_layers=2,
                          out=tmp_path)
    assert len(res["episodes"]) == 2


def test_fail_option_is_checked():
    assert FAILURES == ("primary", "all")
    with pytest.raises(ValueError, match="fail"):
        make_agent("mpc?fail=sometimes")
    with pytest.raises(ValueError, match="nominal runs no solver"):
        make_agent("nominal?fail=all")
    with pytest.raises(ValueError, match="fail="):
        inject_solver_failure(make_agent("mpc"), "never")
    assert issubclass(InjectedSolverFailure, RuntimeError)


# ------------------------------------------------------------------ the evaluator records
def test_evaluator_records_warnings_and_fallbacks():
    # the shipped policy was trained on 10-layer prints: on 3 it warns, and the print
    # records it; the failing MPC records its fallbacks
    res = evaluate_agents({"RL": "rl", "MPC failing": "mpc?fail=all"}, geometries=("brick",),
                          seeds=(0,), fidelities=SURROGATE, layers=(1, 3), progress=False,
                          n_layers=3)
    by = {e["agent"]: e for e in res["episodes"]}
    assert any("3" in w and "layer" in w for w in by["RL"]["warnings"])
    # no solve ever succeeds, so there is never a good plan to reuse: nominal every layer
    assert by["MPC failing"]["mpc"]["fallbacks"] == ["nominal"] * 3


def _study():
    return load_script("scripts/studies/controller_failures.py")


def test_study_describes_what_each_method_did():
    mod = _study()
    ep = {"seed": 0, "layer_mean_power_W": [150.0, 149.5, 120.0, 100.2, 130.0],
          "model": {"clamped_layers": [0, 3, 4], "mismatches": [["dx", 7e-6, 1e-5]]},
          "mpc": {"fallbacks": ["nominal", "nominal", "last_plan", None, "last_plan"]},
          "warnings": ["UserWarning: x"], "n_clipped": 2, "n_forced_off": 1,
          "n_layers_done": 5, "stability_error": None}
    d = mod.describe([ep], (2, 5))
    assert d["layers_at_bound"] == 2 and d["layers_scored"] == 4  # 149.5 and 100.2 W
    assert d["clamped_layers"] == 2  # layers 4 and 5 (indices 3, 4) of the window
    assert d["fallbacks"] == {"nominal": 1, "last_plan": 2}  # layer 1's is outside
    assert d["bound_violations"] == 3 and d["warnings"] == {"UserWarning: x": 1}
    assert d["stopped"] == [] and d["mismatches"] == ["dx"]
