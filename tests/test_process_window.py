"""The process-window study's scoring (scripts/studies/process_window.py) and the LPV
model's steady-state power it reads."""


import numpy as np
import pytest
from scripts_loader import load_script

from agents.lpv.model import synthetic_model


def _study():
    return load_script("scripts/studies/process_window.py")


def test_steady_power_is_the_fixed_point_the_model_settles_at():
    model = synthetic_model()
    for theta in (300.0, 455.0, 900.0):
        u = model.steady_power(theta, 30e-6)
        # iterate the model at that constant power to its fixed point
        A, B, c, _ = model.at(theta)
        x = np.zeros(2)
        for _ in range(2000):
            x = A @ x + B * u + c
        assert x[0] == pytest.approx(30e-6, rel=1e-9)
    # by construction the synthetic model needs 125 W at 600 K for its target
    assert model.steady_power(600.0, 30e-6) == pytest.approx(125.0, rel=1e-9)
    # a hotter part needs less power
    assert model.steady_power(800.0, 30e-6) < model.steady_power(400.0, 30e-6)


def test_steady_power_without_positive_gain_is_unreachable():
    model = synthetic_model()
    model.B[:] = 0.0
    assert model.steady_power(600.0, 30e-6) == np.inf


def _print(mask, depth, remelt, theta, power=125.0, steady=None):
    n = len(mask)
    return {"mask": mask, "depth": depth, "remelt": remelt, "theta": theta,
            "power": [[power] * len(mask[0])] * n, "steady_power": steady or [],
            "stability_error": None}


TASK = {"fidelity": "thermal", "dx": 1e-5, "powder": "", "n_layers": 3, "geometry": "brick",
        "seed": 0}
LIT = [[True, True, True, True]] * 3
# 50 % of layer 2's segments remelt, all of layer 3's: 6 of 8 after layer 1
REMELT = [[-1e-6] * 4, [1e-6, 1e-6, -1e-6, -1e-6], [1e-6] * 4]


def test_summary_finds_the_least_power_with_a_pool_in_every_layer():
    mod = _study()
    tasks = [{**TASK, "kind": "constant", "power": 60.0},
             {**TASK, "kind": "constant", "power": 80.0},
             {**TASK, "kind": "constant", "power": 100.0},
             {**TASK, "kind": "identification"},
             {**TASK, "kind": "closed", "model": ""}]
    # 60 W: no pool in layer 2; 80 W: a pool in 3 of 4 segments of layer 3 (75 %);
    # 100 W: every segment
    d60 = [[1e-5] * 4, [0.0] * 4, [1e-5] * 4]
    d80 = [[1e-5] * 4, [1e-5] * 4, [1e-5, 1e-5, 1e-5, 0.0]]
    d100 = [[2e-5] * 4] * 3
    results = [_print(LIT, d60, REMELT, [293.0, 500.0, 700.0]),
               _print(LIT, d80, REMELT, [293.0, 500.0, 700.0]),
               _print(LIT, d100, REMELT, [293.0, 500.0, 700.0]),
               _print(LIT, d100, REMELT, [293.0, 600.0, 900.0]),
               _print(LIT, [[3e-5] * 4, [3e-5] * 4, [3.2e-5] * 4], REMELT,
                      [293.0, 650.0, 950.0], steady=[140.0, None, 120.0])]
    s = mod.summarise(tasks, results)["geometries"]["brick"]
    assert s["a_min_power_W"] == 100.0
    assert s["a_bracket_W"] == [80.0, 100.0]
    assert s["a_verdict"] == "undecided"  # the threshold lies in (80, 100]: below 90 or not
    assert s["a_by_power"]["80"]["worst_layer_pool_share"] == pytest.approx(0.75)
    assert s["b_steady_power_W"] == [120.0, 140.0]
    assert s["b_unreachable_layers"] == 1
    assert s["b_verdict"] == "missed"  # a layer no power reaches
    assert s["b_theta_K"] == [293.0, 950.0]
    assert s["b_closed_loop_rms_um_layers3_on"] == [pytest.approx(2.0)]
    assert s["c_theta_layer10_K"] == []  # only prints of 10 layers or more have a layer 10
    assert s["c_verdict"] is None
    assert s["d_remelt_share"]["identification"]["all"]["mean"] == pytest.approx(0.75)
    assert s["d_verdict"] == "missed"
    assert s["stopped"] == []


def test_a_power_fails_if_one_seed_fails_and_is_undecided_if_one_stopped():
    mod = _study()
    good = [[2e-5] * 4] * 3
    bad = [[2e-5] * 4, [2e-5] * 4, [0.0] * 4]
    tasks = [{**TASK, "kind": "constant", "power": 90.0, "seed": s} for s in (0, 1)]
    tasks += [{**TASK, "kind": "constant", "power": 105.0, "seed": s} for s in (0, 1)]
    stopped = _print(LIT[:1], good[:1], REMELT[:1], [293.0])
    stopped["stability_error"] = "layer 2: c0 < 10 v_peak"
    results = [_print(LIT, good, REMELT, [293.0] * 3), _print(LIT, bad, REMELT, [293.0] * 3),
               _print(LIT, good, REMELT, [293.0] * 3), stopped]
    s = mod.summarise(tasks, results)["geometries"]["brick"]
    assert s["a_by_power"]["90"]["passes"] is False  # seed 1's layer 3 has no pool
    assert s["a_by_power"]["90"]["worst_by_seed"] == {0: 1.0, 1: 0.0}
    assert s["a_by_power"]["105"]["passes"] is None  # seed 1 stopped after one layer
    assert s["a_min_power_W"] is None
    assert s["a_verdict"] == "undecided"
    assert s["stopped"] == ["constant 105.0 seed 1: layer 2"]


@pytest.mark.parametrize("status, verdict, bracket", [
    ({85.0: False, 95.0: True}, "undecided", [85.0, 95.0]),
    ({90.0: False, 100.0: True, 125.0: True}, "met", [90.0, 100.0]),
    ({60.0: False, 80.0: True, 100.0: True}, "missed", [60.0, 80.0]),
    ({80.0: True}, "missed", [None, 80.0]),
    ({100.0: False, 125.0: False}, "missed", [125.0, None]),  # the threshold lies above 125
    ({80.0: False, 100.0: False}, "undecided", [100.0, None]),
    ({110.0: False, 125.0: True}, "missed", [110.0, 125.0]),
    ({90.0: False, 95.0: None, 100.0: True}, "undecided", [90.0, 100.0]),
])
def test_the_window_verdict_reads_the_bracket(status, verdict, bracket):
    mod = _study()
    by_power = {f"{p:g}": {"passes": v} for p, v in status.items()}
    out = mod.window_verdict(by_power, sorted(status), 90.0, 105.0)
    assert out["a_verdict"] == verdict
    assert out["a_bracket_W"] == bracket


def test_theta_at_layer_10_is_the_observation_before_the_tenth_layer():
    mod = _study()
    n = 12
    lit = [[True, True]] * n
    theta = [293.0 + 100.0 * k for k in range(n)]  # 1193 K before layer 10
    res = _print(lit, [[2e-5, 2e-5]] * n, [[1e-6, 1e-6]] * n, theta)
    task = {**TASK, "n_layers": n, "kind": "identification"}
    s = mod.summarise([task], [res])["geometries"]["brick"]
    assert s["c_theta_layer10_K"] == [1193.0]
    assert s["c_verdict"] == "missed"  # below 0.9 x 1340 = 1206 K


def test_the_remelt_share_counts_segments_and_the_supported_ones_apart():
    mod = _study()
    # layer 2 has 1 lit segment (remelted), layer 3 three (none remelted): 1 of 4
    # counted over segments, where a mean of the layers' shares would give 0.5
    mask = [[True, False, False], [True, False, False], [True, True, True]]
    remelt = [[0.0] * 3, [1e-6, 0.0, 0.0], [-1e-6] * 3]
    res = _print(mask, [[1e-5] * 3] * 3, remelt, [293.0] * 3)
    assert mod.remelt_share(res) == pytest.approx(0.25)
    # supported: lit in the layer below too -> layer 2's segment and layer 3's first
    assert mod.remelt_share(res, supported=True) == pytest.approx(0.5)


def test_a_print_widens_the_bounds_to_its_power_and_drops_an_unfinished_layer(monkeypatch):
    import gymnasium

    from lpbf_env.sph.stability import StabilityError

    mod = _study()
    made = {}

    class FakeEnv:
        def __init__(self, **kw):
            made.update(kw)
            self.layer = 0

        def reset(self, seed=None):
            return np.array([293.0]), {"next_mask": np.ones(4, bool)}

        def step(self, u):
            if self.layer == 1:
                raise StabilityError("layer 2 stopped")
            self.layer += 1
            info = {"depth": np.full(4, 1e-5), "remelt_depth": np.zeros(4),
                    "theta": 293.0, "power": np.asarray(u, float), "plant_version": "x",
                    "next_mask": np.ones(4, bool)}
            return np.array([400.0]), 0.0, False, False, info

        def close(self):
            pass

    monkeypatch.setattr(gymnasium, "make", lambda _id, **kw: FakeEnv(**kw))
    task = {**TASK, "kind": "constant", "power": 60.0}
    out = mod.run_print(task)
    assert made["power_min"] == 60.0 and made["power_max"] == 150.0
    assert out["power"] == [[60.0] * 4]  # the one finished layer, at the power asked for
    assert out["stability_error"] == "layer 2 stopped"

    class FakeModel:
        metadata = {}

        def steady_power(self, theta, depth):
            return 120.0

    class FakeAgent:
        model, mismatches = FakeModel(), []

        def reset(self):
            pass

        def act(self, obs, info):
            return np.full(4, 130.0)

    from agents.nominal import NominalAgent
    monkeypatch.setattr(NominalAgent, "from_env", classmethod(lambda cls, env, model: FakeAgent()))
    made.clear()
    out = mod.run_print({**TASK, "kind": "closed", "model": ""})
    assert "power_min" not in made  # the closed loop keeps the paper's bounds
    assert out["steady_power"] == [120.0]  # one entry per finished layer
    assert len(out["theta"]) == 1


def test_the_arms_choose_the_prints_and_an_unknown_arm_is_refused():
    mod = _study()
    t = mod.tasks("thermal", 1e-5, "", [0, 1], [90.0, 100.0], ["brick"], 10, "", ("constant",))
    assert [(x["kind"], x["power"], x["seed"]) for x in t] == [
        ("constant", 90.0, 0), ("constant", 100.0, 0), ("constant", 90.0, 1),
        ("constant", 100.0, 1)]
    assert len(mod.tasks("thermal", 1e-5, "", [0], [90.0], ["brick", "overhang"], 10, "")) == 6
    with pytest.raises(ValueError, match="closedloop"):
        mod.tasks("thermal", 1e-5, "", [0], [90.0], ["brick"], 10, "", ("closedloop",))
    # a study of constant powers alone scores (a) and (d) and leaves (b) and (c) empty
    lit = [[True, True]] * 2
    res = _print(lit, [[2e-5, 2e-5]] * 2, [[1e-6, 1e-6]] * 2, [293.0, 500.0])
    s = mod.summarise(t[:1], [res])["geometries"]["brick"]
    assert s["b_steady_power_W"] is None and s["b_verdict"] is None
    assert s["c_verdict"] is None
    assert s["d_verdict"] == "met"
