"""The evaluator: same seeds give the same numbers, metrics match their definitions."""

import numpy as np
import pytest

from agents.evaluate import (
    evaluate_agents,
    markdown_comparisons,
    markdown_table,
    plot_agent_layer_averages,
    plot_comparisons,
    summarize,
)
from agents.metrics import rms_depth_error
from lpbf_env.rollout import EpisodeRecord

TINY = {"tiny dx=18um": {"fidelity": "thermal", "dx": 18e-6}}
SHIPPED = "agents/data/lpv_thermal_dx7.npz"
"""The shipped model, named: the tiny plant has none of its own (a recorded mismatch)."""


def _run(seeds, agents=None):
    agents = agents or {"open loop 125 W": "open-loop:125", "MPC fast": f"mpc-fast:{SHIPPED}"}
    return evaluate_agents(agents, geometries=("brick",), seeds=seeds, fidelities=TINY,
                           layers=(1, 2), progress=False, n_layers=2)


def _numbers(res):
    return [{k: v for k, v in r.items() if not k.startswith("act_")} for r in res["summary"]]


@pytest.fixture(scope="module")
def twice():
    return _run((0, 1)), _run((0, 1))


def test_identical_seeds_give_identical_numbers(twice):
    a, b = twice
    assert _numbers(a) == _numbers(b)
    assert [r["agent"] for r in a["summary"]] == ["open loop 125 W", "MPC fast"]
    row = a["summary"][0]
    assert len(row["rms_depth_error_m"]) == 2 and row["seeds"] == [0, 1]
    # different powder beds: the seeds do matter, so equality above is not trivial
    assert row["rms_depth_error_m"][0] != row["rms_depth_error_m"][1]
    assert row["bound_violations"] == 0
    # 125 W on all 40 segments for 1.333 ms: E = 125 * 2e-3 / 1.5 J per layer
    assert row["energy_per_layer_J"] == pytest.approx(125.0 * 2e-3 / 1.5, rel=1e-12)
    assert row["n_actions"] == 4 and row["act_median_s"] > 0


def test_rms_over_selected_layers_matches_its_definition(twice):
    ep = twice[0]["episodes"][0]
    err = np.array(ep["layer_error_m"])
    row = twice[0]["summary"][0]
    assert row["rms_depth_error_m"][0] == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=1e-12)
    rec = EpisodeRecord("x", 1.0, 1.0)
    for d in (20e-6, 28e-6, 33e-6, 30e-6):
        rec.infos.append({"depth": np.full(40, d), "power": np.full(40, 125.0)})
    assert rms_depth_error(rec, 30e-6, (3, 10)) == pytest.approx(np.sqrt((9e-12 + 0) / 2))
    with pytest.raises(ValueError, match="selects no layer"):
        rms_depth_error(rec, 30e-6, (5, 10))


def test_bound_violations_are_counted():
    res = _run((0,), {"open loop 160 W": "open-loop:160"})
    row = res["summary"][0]
    assert row["bound_violations"] == 2 * 40  # every on-segment of both layers clipped
    assert summarize(res["episodes"], (1, 2))[0]["bound_violations"] == 80


def test_table_and_figure(twice, tmp_path):
    table = markdown_table(twice[0]["summary"], (1, 2))
    assert table.count("\n") == 6 and "| tiny dx=18um | brick | MPC fast | 2 |" in table
    assert "mean over seeds of the per-print RMS over layers 1-2" in table
    res = twice[0]
    assert {(c["a"], c["b"]) for c in res["comparisons"]} == {("open loop 125 W", "MPC fast")}
    assert res["floors"][0]["agent"] == "open loop 125 W"
    text = markdown_comparisons(res["comparisons"], res["floors"])
    assert "| brick | open loop 125 W (tiny dx=18um) | MPC fast (tiny dx=18um) |" in text
    assert plot_comparisons(res["comparisons"], tmp_path / "c.png").stat().st_size > 1000
    path = plot_agent_layer_averages(twice[0]["summary"], "brick", "tiny dx=18um",
                                     tmp_path / "f.png")
    assert path.stat().st_size > 1000
    with pytest.raises(ValueError, match="no results"):
        plot_agent_layer_averages(twice[0]["summary"], "overhang", "tiny dx=18um",
                                  tmp_path / "g.png")


def test_unknown_agent_spec_is_rejected():
    from agents.evaluate import make_agent

    with pytest.raises(ValueError, match="agent spec"):
        make_agent("dqn")


def test_model_agent_specs_build_the_agent_they_name():
    from agents.evaluate import make_agent
    from agents.mpc import LPVMPCAgent
    from agents.nominal import NominalAgent

    paper = make_agent("mpc-paper")
    assert isinstance(paper, LPVMPCAgent) and paper.estimator == "off"
    assert make_agent("mpc-daqp").solver == "daqp"
    nom = make_agent("nominal?estimator=off")
    assert isinstance(nom, NominalAgent) and nom.estimator == "off"
    drift = make_agent("mpc?measurement_std=1e-6,process_std=1e-6")
    assert (drift.noise.measurement_std, drift.noise.process_std) == (1e-6, 1e-6)
    assert drift.bias.noise is drift.noise and drift.noise.steady_gain > 0.5
    for bad, what in (("mpc-paper?estimator=kalman", "without an estimator"),
                      ("mpc?process_std=-1e-6", "must lie in"),
                      ("mpc?measurement_std=0", "must lie in"),
                      ("nominal?process_std=many", "not a number"),
                      ("open-loop?estimator=off", "is not one of")):
        with pytest.raises(ValueError, match=what):
            make_agent(bad)


def test_evaluation_runs_on_the_sweep_runner_and_resumes(tmp_path, twice):
    agents = {"open loop 125 W": "open-loop:125"}
    kw = dict(geometries=("brick",), seeds=(0, 1), fidelities=TINY, layers=(1, 2),
              progress=False, n_layers=2, out=tmp_path)
    first = evaluate_agents(agents, **kw)
    sweeps = list((tmp_path / "sweeps").iterdir())
    assert len(sweeps) == 1 and len(list(sweeps[0].glob("task_*.npz"))) == 2
    # the same numbers as without an output directory, and again when read back
    assert _numbers(first) == _numbers(twice[0])[:1]
    for f in sweeps[0].glob("task_*.npz"):
        f.unlink()  # a second call must not need the sweep: the prints are kept
    assert _numbers(evaluate_agents(agents, **kw)) == _numbers(first)


def test_a_print_the_plant_stops_keeps_its_finished_layers(monkeypatch):
    """A StabilityError in a layer ends that print: its finished layers are scored, the
    message is kept, the other seeds are unaffected and the table says so."""
    from lpbf_env.env import LPBFLayerEnv
    from lpbf_env.sph.stability import StabilityError

    full = _run((0, 1), {"open loop 125 W": "open-loop:125"})
    reset, step = LPBFLayerEnv.reset, LPBFLayerEnv.step

    def seeded_reset(self, *, seed=None, options=None):
        self.test_seed = seed
        return reset(self, seed=seed, options=options)

    def failing_step(self, action):  # the plant of seed 1 diverges in its second layer
        if self.test_seed == 1 and self.plant.layer == 1:
            raise StabilityError("layer 1: peak flow speed 33 m/s exceeds c0 / 10")
        return step(self, action)

    monkeypatch.setattr(LPBFLayerEnv, "reset", seeded_reset)
    monkeypatch.setattr(LPBFLayerEnv, "step", failing_step)
    res = evaluate_agents({"open loop 125 W": "open-loop:125"}, geometries=("brick",),
                          seeds=(0, 1), fidelities=TINY, layers=(1, 2), progress=False,
                          n_layers=2)
    a, b = res["episodes"]
    assert a["stability_error"] is None and a["n_layers_done"] == 2
    assert b["n_layers_done"] == 1 and "33 m/s" in b["stability_error"]
    assert b["layer_error_m"] == full["episodes"][1]["layer_error_m"][:1]
    row = res["summary"][0]
    assert row["stopped"] == [{"seed": 1, "layers_done": 1, "message": b["stability_error"]}]
    # seed 0 as before; seed 1 over its one finished layer of the window
    assert row["rms_depth_error_m"][0] == full["summary"][0]["rms_depth_error_m"][0]
    assert row["rms_depth_error_m"][1] == pytest.approx(abs(b["layer_error_m"][0]), rel=1e-12)
    assert row["layer_error_mean_m"][1] == full["episodes"][0]["layer_error_m"][1]
    assert "| seed 1 after 1 layers |" in markdown_table(res["summary"], (1, 2))
    alone = summarize([b], (2, 2))  # the stopped print alone, scored on layer 2 only
    assert np.isnan(alone[0]["rms_mean_m"])
    assert "| 0 of 1 (the others stopped before the window) | - | - |" in markdown_table(
        alone, (2, 2))


# --------------------------------------------------------------------------- cache keys

TINY_KW = dict(geometries=("brick",), seeds=(0,), fidelities=TINY, layers=(1, 1),
               progress=False, n_layers=1, track_length=0.5e-3)


def _rms(res):
    return [(r["agent"], r["rms_mean_m"]) for r in res["summary"]]


def test_a_replaced_model_file_runs_the_print_again(tmp_path):
    from agents.evaluate import agent_digest
    from agents.lpv import synthetic_model

    model = tmp_path / "model.npz"
    synthetic_model().save(model)
    spec = f"mpc:{model}"
    first = evaluate_agents({"M": spec}, out=tmp_path / "out", **TINY_KW)
    digest = agent_digest(spec)
    synthetic_model(depth_gain=0.1e-6).save(model)  # another model under the same name
    assert agent_digest(spec) != digest
    second = evaluate_agents({"M": spec}, out=tmp_path / "out", **TINY_KW)
    assert _rms(second) != _rms(first)  # not the cached table of the old model
    assert len(list((tmp_path / "out" / "episodes").iterdir())) == 2
    model.write_bytes(b"garbage" * 100)
    with pytest.raises(ValueError, match="model.npz"):
        evaluate_agents({"M": spec}, out=tmp_path / "out", **TINY_KW)


def test_cache_names_cannot_collide_or_overflow(tmp_path):
    from agents.evaluate import episode_file_name, episode_key

    a = evaluate_agents({"rl:a/b": "open-loop:125"}, out=tmp_path, **TINY_KW)
    b = evaluate_agents({"rl:a_b": "open-loop:125"}, out=tmp_path, **TINY_KW)
    assert _rms(a)[0][0] == "rl:a/b" and _rms(b)[0][0] == "rl:a_b"
    assert len(list((tmp_path / "episodes").iterdir())) == 2
    long = "x" * 200
    c = evaluate_agents({long: "open-loop:125"}, out=tmp_path, **TINY_KW)
    assert _rms(c) == [(long, _rms(a)[0][1])]
    names = [episode_file_name(episode_key(lab, "open-loop:125", "brick", "f", {}, 0, ""))
             for lab in ("rl:a/b", "rl:a_b", long, "../..", "")]
    assert len(set(names)) == 5 and max(map(len, names)) <= 82
    assert all("/" not in n and not n.startswith(".") for n in names)


def test_cache_file_holding_another_key_is_not_used(tmp_path):
    first = evaluate_agents({"O": "open-loop:125"}, out=tmp_path, **TINY_KW)
    (f,) = (tmp_path / "episodes").iterdir()
    import json

    data = json.loads(f.read_text())
    data["key"]["seed"] = 7  # as a file copied in from another evaluation would be
    data["result"]["return"] = 123.0
    f.write_text(json.dumps(data))
    again = evaluate_agents({"O": "open-loop:125"}, out=tmp_path, **TINY_KW)
    assert again["episodes"][0]["return"] == first["episodes"][0]["return"] != 123.0


def test_code_revision_covers_both_packages(tmp_path, monkeypatch):
    import agents.evaluate as ev

    rev = ev.code_revision()
    assert len(rev) == 64 and ev.code_revision() is rev  # once per process
    key = ev.episode_key("O", "open-loop:125", "brick", "f", {}, 0, "")
    ev.code_revision.cache_clear()
    monkeypatch.setattr(ev, "_PACKAGES", ("lpbf_env",))
    try:
        assert ev.code_revision() != rev
        assert ev.episode_key("O", "open-loop:125", "brick", "f", {}, 0, "") != key
    finally:
        ev.code_revision.cache_clear()


@pytest.mark.parametrize("kwargs, match", [
    ({"agents": {}}, "non-empty"), ({"agents": {"x": "dqn"}}, "agent spec"),
    ({"agents": {"x": "open-loop:hot"}}, "not a power"),
    ({"agents": {"x": "mpc:/nonexistent/m.npz"}}, "not found"),
    ({"seeds": ()}, "seeds"), ({"seeds": (0, 0)}, "twice"), ({"seeds": (-1,)}, "seeds"),
    ({"geometries": ("cube",)}, "geometries"), ({"layers": (3, 10), "n_layers": 2},
                                                "selects no layer"),
    ({"layers": (2, 1)}, "first <= last"), ({"processes": 0}, "processes")])
def test_evaluation_arguments_are_checked_before_any_print(kwargs, match):
    kw = {**TINY_KW, "agents": {"O": "open-loop:125"}, **kwargs}
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        evaluate_agents(**kw)


def test_command_line_is_checked_before_any_print(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).parent.parent / "scripts" / "run" / "evaluate.py"
    base = ["--agents", "open-loop:125", "--geometries", "brick", "--seeds", "0",
            "--fidelities", "thermal:18e-6", "--out", str(tmp_path / "o")]
    for extra, match in ((["--n-layers", "2"], "--n-layers 2 leaves no layer"),
                         (["--n-layers", "0"], "--n-layers 0"),
                         (["--seeds", "4-2"], "--seeds"),
                         (["--agents", "mpc:/nonexistent.npz"], "not found"),
                         (["--fidelities", "plasma:7e-6"], "unknown fidelity"),
                         (["--address", "auto"], "--backend ray")):
        r = subprocess.run([sys.executable, str(script), *base, *extra], capture_output=True,
                           text=True, cwd=script.parent.parent, timeout=120)
        assert r.returncode == 2 and match in r.stderr, (extra, r.stderr[-300:])
        assert r.stdout == "" and not (tmp_path / "o").exists()


def test_table_heading_states_the_scored_layers(tmp_path):
    import argparse

    sys_path = __import__("sys").path
    from pathlib import Path

    sys_path.insert(0, str(Path(__file__).parent.parent / "scripts" / "run"))
    try:
        import evaluate as cli
    finally:
        sys_path.pop(0)
    assert cli.parse_layers("3-10", 4) == (3, 4)
    args = argparse.Namespace(n_layers=4, processes=1, address=None, backend="process",
                              layers="3-10", agents="open-loop:125", geometries="brick",
                              seeds="0-1", fidelities="thermal:18e-6", learning_curve=None)
    plan = cli.check_arguments(args)
    assert plan["layers"] == (3, 4) and plan["seeds"] == [0, 1]
    ci = {"mean": 1e-6, "lo": 1e-6, "hi": 1e-6, "n": 2}
    row = {"fidelity": "f", "geometry": "brick", "agent": "a", "seeds": [0, 1],
           "layer_rms": ci, "segment_rms": ci, "bound_violations": 0,
           "energy_per_layer_J": 0.1, "act_median_s": 1e-3, "act_p95_s": 1e-3}
    assert "per-print RMS over layers 3-4;" in markdown_table([row], plan["layers"])


def test_rescore_writes_the_tables_again_without_printing(twice, tmp_path):
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent.parent / "scripts" / "run"))
    try:
        import evaluate as cli
    finally:
        sys.path.pop(0)
    src = tmp_path / "part_evaluation.json"
    src.write_text(json.dumps(twice[0]))
    figures = cli.rescore(src, tmp_path / "again", "part")
    table = (tmp_path / "again" / "part_table.md").read_text()
    assert "| tiny dx=18um | brick | MPC fast | 2 |" in table and "Paired comparisons" in table
    assert all(f.exists() for f in figures)
    again = json.loads((tmp_path / "again" / "part_evaluation.json").read_text())
    assert again["summary"] == json.loads(json.dumps(twice[0]["summary"]))
