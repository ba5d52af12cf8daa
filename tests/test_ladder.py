"""The fidelity ladder: errors and floors, the Pareto front, recommend, the file check, and
the ladder and the report end to end on the quick preset."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scripts_loader import load_script

from lpbf_env import ladder as lad

ROOT = Path(__file__).resolve().parents[1]


_script = load_script


# ----------------------------------------------------------------------------- statistics


def test_pareto_front_on_a_synthetic_set():
    costs = [1.0, 2.0, 3.0, 4.0, 5.0, 2.0, np.nan]
    errors = [5.0, 3.0, 4.0, 1.0, 1.0, 3.0, 0.0]
    # 2 is beaten by 1 (cheaper and better), 4 by 3 (same error, cheaper), 5 ties 1 and
    # stays; the nan-cost point is left out
    assert lad.pareto_front(costs, errors) == [0, 1, 5, 3]
    assert lad.pareto_front([1.0], [2.0]) == [0]
    assert lad.pareto_front([], []) == []


def test_paired_error_and_floor_on_known_values():
    draws = lad._boot_draws(3, np.random.default_rng(0))
    ref = np.zeros((2, 3, 4))
    res = lad.paired_error(ref + 2.0, ref, draws)
    assert res["error"] == pytest.approx(2.0) and res["bias"] == pytest.approx(2.0)
    assert res["lo"] == pytest.approx(2.0) and res["hi"] == pytest.approx(2.0)
    assert res["n"] == 24
    # seed s of the reference at s: pair differences 1, 2, 1 -> RMS sqrt(2)
    ref2 = np.broadcast_to(np.arange(3.0)[None, :, None], (2, 3, 4)).copy()
    fl, _ = lad.seed_floor(ref2, draws)
    assert fl["error"] == pytest.approx(math.sqrt(2.0))
    assert 1.0 <= fl["lo"] <= fl["hi"] <= 2.0
    # scatter without bias: a zero-mean rung against a zero reference
    noise = np.array([1.0, -1.0, 1.0])[None, :, None] * np.ones((2, 3, 4))
    res = lad.paired_error(noise, ref, draws)
    assert res["error"] == pytest.approx(1.0) and res["bias"] == pytest.approx(1 / 3)
    # nan values (a rung that stopped early) are left out, not counted as zero
    part = ref + 2.0
    part[:, :, 2:] = np.nan
    res = lad.paired_error(part, ref, draws)
    assert res["n"] == 12 and res["coverage"] == pytest.approx(0.5)
    # the ratio to the floor on the same draws: a rung 1 um off, seeds sqrt(2) apart
    fl, fboot = lad.seed_floor(ref2, draws)
    res = lad.paired_error(ref2 + 1.0, ref2, draws, fboot, fl["error"])
    assert res["ratio"] == pytest.approx(1 / math.sqrt(2.0))
    assert res["ratio_lo"] <= res["ratio"] <= res["ratio_hi"]
    # two seeds: one pair, no interval
    two, _ = lad.seed_floor(ref2[:, :2], lad._boot_draws(2, np.random.default_rng(0)))
    assert two["error"] == pytest.approx(1.0) and math.isnan(two["lo"])


def _print(rung, seed, depth_um, theta, *, remelt=True, cpu=1.0, geometry="brick",
           inp="const125", n_layers=3, stop=None):
    mask = np.zeros((n_layers, 4), dtype=bool)
    mask[:, 1:3] = True
    depth = np.where(mask, depth_um * 1e-6, 0.0)
    return {"rung": rung, "env": {"fidelity": "thermal", "dx": 7e-6}, "geometry": geometry,
            "input": inp, "seed": seed, "mask": mask, "depth": depth, "length": depth * 4,
            "remelt": np.where(mask, 5e-6, 0.0) if remelt else np.full((n_layers, 4), np.nan),
            "power": np.where(mask, 125.0, 0.0), "theta": np.array([293.0, theta, theta + 50]),
            "unmelted": np.full(n_layers, 0.1 if remelt else np.nan),
            "cpu_s": np.full(n_layers, cpu), "wall_s": np.full(n_layers, cpu),
            "peak_rss_mib": 300.0, "stability_error": stop}


def _synthetic_prints(crashed=False):
    prints = []
    for s in range(3):
        prints.append(_print("ref", s, 30.0 + s, 600.0 + 10 * s, cpu=100.0))
        prints.append(_print("close", s, 30.5 + s, 601.0 + 10 * s, cpu=10.0))
        prints.append(_print("far", s, 35.0 + s, 700.0 + 10 * s, cpu=1.0))
        prints.append(_print("nomelt", s, 30.0 + s, 600.0 + 10 * s, remelt=False, cpu=0.1))
        if crashed:  # exact on the layers it has, stopped on seed 2
            p = _print("crash", s, 30.0 + s, 600.0 + 10 * s, cpu=0.01,
                       stop="layer 2: diverged" if s == 2 else None)
            if s == 2:
                for k in ("depth", "length", "remelt", "mask", "power"):
                    p[k] = p[k][:1]
                for k in ("theta", "unmelted", "cpu_s", "wall_s"):
                    p[k] = p[k][:1]
            prints.append(p)
    return prints


def test_build_ladder_errors_floors_costs():
    doc = lad.build_ladder(_synthetic_prints(), "ref")
    lad.Ladder.from_dict(doc)  # the summary passes its own check
    floor = doc["floors"]["depth_layer"]["error"]
    assert floor == pytest.approx(math.sqrt(2.0) * 1e-6)  # seeds 1 um apart
    close = doc["rungs"]["close"]["metrics"]["depth_layer"]
    assert close["error"] == pytest.approx(0.5e-6) and close["bias"] == pytest.approx(0.5e-6)
    assert doc["rungs"]["far"]["metrics"]["depth_layer"]["error"] == pytest.approx(5e-6)
    assert "remelt_layer" not in doc["rungs"]["nomelt"]["metrics"]  # not modelled: absent
    assert doc["rungs"]["ref"]["metrics"]["depth_layer"]["is_reference"]
    assert doc["rungs"]["close"]["metrics"]["depth_layer"]["ratio"] == pytest.approx(
        0.5 / math.sqrt(2.0))
    with pytest.raises(ValueError, match="predictor 'far' has the name of a rung"):
        lad.build_ladder(_synthetic_prints(), "ref", predicted={"far": []})
    cost = doc["rungs"]["close"]["cost"]
    assert cost["cpu_s_per_print"] == pytest.approx(10.0 * lad.LAYERS_PER_PRINT)
    with pytest.raises(ValueError, match="reference rung 'nope'"):
        lad.build_ladder(_synthetic_prints(), "nope")


def _closed(per_seed_far, per_seed_close):
    """Closed-loop entries as scripts/ladder.py reduces them (mean, interval, paired)."""
    ladder_script = _script("scripts/ladder.py")
    eps = []
    for rung, values in (("far", per_seed_far), ("close", per_seed_close)):
        for s, v in enumerate(values):
            depth = np.full((10, 4), 30e-6 + v)  # a constant error of v on every layer
            eps.append({"agent": f"mpc@{rung}", "seed": s, "depth_m": depth,
                        "power_W": np.full((10, 4), 125.0), "target_depth_m": 30e-6,
                        "n_layers_done": 10, "n_layers_planned": 10})
    return ladder_script.reduce_closed_loop(eps, ["far", "close"], {"far": {}, "close": {}},
                                            (3, 10))


def _ladder(closed=False, crashed=False, predicted=None):
    cl = _closed([1.8e-6, 2.0e-6, 2.2e-6], [1.0e-6, 1.2e-6, 1.4e-6]) if closed else None
    return lad.Ladder.from_dict(lad.build_ladder(_synthetic_prints(crashed), "ref",
                                                 closed_loop=cl, predicted=predicted))


def test_recommend_returns_the_cheapest_rung_within_the_floor():
    ladder = _ladder()
    rec = lad.recommend("quick-look", ladder=ladder)
    assert rec.rung == "nomelt"  # cheapest, and its depth is the reference's
    rec = lad.recommend("melt-pool-physics", ladder=ladder)
    assert rec.rung == "close"  # "nomelt" does not model remelt, "far" is 5 um off
    assert [r for r, _ in rec.rejected] == ["nomelt", "far"]
    assert "not measured" in rec.rejected[0][1] and "not within the tolerance" in rec.rejected[1][1]
    assert rec.evidence["depth_segment"]["error"] <= rec.evidence["depth_segment"]["tolerance"]
    # a looser tolerance lets the cheap, far rung in; one number for one unit
    assert lad.recommend("quick-look", tolerance=6e-6, ladder=ladder).rung == "nomelt"
    loose = {"depth_segment": 6e-6, "remelt_layer": 1e-6, "unmelted_layer": 0.1}
    assert lad.recommend("melt-pool-physics", tolerance=loose, ladder=ladder).rung == "far"


def test_recommend_refuses_what_it_has_no_evidence_for():
    ladder = _ladder()
    with pytest.raises(LookupError, match="no evidence for metric 'closed_loop'"):
        lad.recommend("controller-tuning", ladder=ladder)
    with pytest.raises(ValueError, match="job 'tuning' unknown"):
        lad.recommend("tuning", ladder=ladder)
    tiny = {"depth_segment": 1e-9, "remelt_layer": 1e-9, "unmelted_layer": 1e-9}
    # below every cheaper rung's error only the reference, the standard, is left
    rec = lad.recommend("melt-pool-physics", tolerance=tiny, ladder=ladder)
    assert rec.rung == "ref" and len(rec.rejected) == 3
    with pytest.raises(ValueError, match="one number for metrics of units"):
        lad.recommend("rl-training", tolerance=1e-6, ladder=ladder)
    with pytest.raises(ValueError, match="no value for metric 'theta_layer'"):
        lad.recommend("rl-training", tolerance={"depth_layer": 1e-6}, ladder=ladder)
    # the reference alone: it serves what it measured, at its own floor
    only_ref = lad.build_ladder([p for p in _synthetic_prints() if p["rung"] == "ref"], "ref")
    rec = lad.recommend("quick-look", ladder=lad.Ladder.from_dict(only_ref))
    assert rec.rung == "ref" and rec.evidence["depth_layer"]["rule"] == "the reference itself"
    # one seed: no floor, no evidence
    one = lad.build_ladder([p for p in _synthetic_prints() if p["seed"] == 0], "ref")
    with pytest.raises(LookupError, match="no evidence for metric 'depth_layer'"):
        lad.recommend("quick-look", ladder=lad.Ladder.from_dict(one))
    for bad in (True, "2e-6", -1.0, float("nan"), [1e-6]):
        with pytest.raises(ValueError, match="tolerance"):
            lad.recommend("quick-look", tolerance=bad, ladder=ladder)
    with pytest.raises(ValueError, match=r"\['theta_layr'\] are not metrics of this job"):
        lad.recommend("rl-training", ladder=ladder, tolerance={
            "depth_layer": 1e-6, "theta_layer": 5.0, "theta_layr": 5.0})


def test_recommend_turns_down_predictors_stopped_and_incomplete_rungs():
    pred = [dict(p, rung="lpv") for p in _synthetic_prints() if p["rung"] == "ref"]
    for p in pred:
        p["cpu_s"] = np.full(3, 1e-4)
        p["theta"] = np.full(3, np.nan)
    ladder = _ladder(crashed=True, predicted={"lpv": pred})
    crash = ladder.rungs["crash"]
    assert crash["metrics"]["depth_layer"]["error"] == pytest.approx(0.0)  # exact where it ran
    assert crash["metrics"]["depth_layer"]["coverage"] < 1.0
    rec = lad.recommend("quick-look", ladder=ladder)
    assert rec.rung == "nomelt"
    reasons = dict(rec.rejected)
    assert "predictor" in reasons["lpv"] and "stopped 1 of its 3 prints" in reasons["crash"]


def test_recommend_controller_tuning_from_the_closed_loop():
    ladder = _ladder(closed=True)
    assert ladder.rungs["close"]["metrics"]["closed_loop"]["error"] == pytest.approx(1.2e-6)
    assert ladder.rungs["far"]["metrics"]["closed_loop"]["vs_best"]["rung"] == "close"
    rec = lad.recommend("controller-tuning", ladder=ladder)
    # "far" (cost 30 s, 2.0 um) is above the interval of the best measured ("close",
    # 300 s, 1.2 um [1.0, 1.4]); the reference has no closed loop of its own
    assert rec.rung == "close"
    assert [r for r, _ in rec.rejected] == ["nomelt", "far"]
    assert lad.recommend("controller-tuning", tolerance=2.5e-6, ladder=ladder).rung == "far"
    # an MPC whose print the reference plant stopped is not judged on its other seeds
    cl = _closed([1.8e-6, 2.0e-6, 2.2e-6], [1.0e-6, 1.2e-6, 1.4e-6])
    assert cl["far"]["stopped"] == 0
    ladder_script = _script("scripts/ladder.py")
    eps = [{"agent": "mpc@close", "seed": s, "depth_m": np.full((10, 4), 31e-6),
            "power_W": np.full((10, 4), 125.0), "target_depth_m": 30e-6,
            "n_layers_done": 4 if s == 0 else 10, "n_layers_planned": 10} for s in range(3)]
    red = ladder_script.reduce_closed_loop(eps, ["close"], {"close": {}}, (3, 10))
    assert red["close"]["stopped"] == 1 and red["close"]["n"] == 2
    doc = lad.build_ladder(_synthetic_prints(), "ref", closed_loop=red)
    with pytest.raises(ValueError, match="stopped on the reference on 1 seeds"):
        lad.recommend("controller-tuning", ladder=lad.Ladder.from_dict(doc))
    with pytest.raises(ValueError, match="no rung within"):
        lad.recommend("controller-tuning", tolerance=1e-6, ladder=ladder)


def test_ladder_file_is_checked_on_load(tmp_path):
    doc = lad.build_ladder(_synthetic_prints(), "ref")
    good = tmp_path / "ladder.json"
    lad.save_ladder(doc, good)
    assert lad.load_ladder(good).reference == "ref"
    bad = json.loads(good.read_text())
    bad["rungs"]["far"]["cost"]["cpu_s_per_print"] = -1.0
    (tmp_path / "neg.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"rungs\.far\.cost\.cpu_s_per_print"):
        lad.load_ladder(tmp_path / "neg.json")
    bad = json.loads(good.read_text())
    bad["rungs"]["far"]["metrics"]["depth_wobble"] = bad["rungs"]["far"]["metrics"]["depth_layer"]
    (tmp_path / "metric.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="metric 'depth_wobble' unknown"):
        lad.load_ladder(tmp_path / "metric.json")
    bad = json.loads(good.read_text())
    bad["reference"] = "gone"
    (tmp_path / "ref.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="reference 'gone' is not a rung"):
        lad.load_ladder(tmp_path / "ref.json")
    for field, value, message in (("env", "thermal", r"rungs\.far\.env must be an object"),
                                  ("kind", "oracle", r"rungs\.far\.kind='oracle'"),
                                  ("stability_errors", [1], "stability_errors must be a list")):
        bad = json.loads(good.read_text())
        bad["rungs"]["far"][field] = value
        (tmp_path / "f.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=message):
            lad.load_ladder(tmp_path / "f.json")
    for key, value in (("peak_rss_mib", "big"), ("cpu_s_per_print", True),
                       ("wall_s_per_print", 10 ** 400)):
        bad = json.loads(good.read_text())
        bad["rungs"]["far"]["cost"][key] = value
        (tmp_path / "c.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=rf"rungs\.far\.cost\.{key}"):
            lad.load_ladder(tmp_path / "c.json")
    bad = json.loads(good.read_text())
    bad["rungs"]["far"]["metrics"]["depth_layer"]["lo"] = 1.0
    (tmp_path / "lohi.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="lo=1.0 above hi"):
        lad.load_ladder(tmp_path / "lohi.json")
    bad = json.loads(good.read_text())
    bad["reference"] = ["ref"]
    (tmp_path / "list.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="field 'reference' must be a rung's name"):
        lad.load_ladder(tmp_path / "list.json")
    (tmp_path / "text.json").write_text("not json")
    with pytest.raises(ValueError, match="text.json: not JSON"):
        lad.load_ladder(tmp_path / "text.json")
    with pytest.raises(FileNotFoundError, match="no ladder summary"):
        lad.load_ladder(tmp_path / "missing.json")


def test_shipped_ladder_answers_every_job_or_says_why():
    if not lad.DATA_FILE.exists():
        pytest.skip("no shipped ladder summary")
    ladder = lad.load_ladder()
    assert ladder.reference in ladder.rungs
    for job in lad.JOBS:
        try:
            rec = lad.recommend(job, ladder=ladder)
        except LookupError as exc:
            assert "no evidence" in str(exc)
            continue
        except ValueError as exc:  # only the closed loop can leave every rung out
            assert job == "controller-tuning" and "no rung within" in str(exc)
            continue
        assert rec.rung in ladder.rungs
        for e in rec.evidence.values():
            assert e["error"] <= e["tolerance"]


# ----------------------------------------------------------------------------- end to end


def test_report_quick_runs_the_ladder_and_every_stage(tmp_path, capsys):
    report = _script("scripts/report.py")
    out = report.main(["--quick", "--out-dir", str(tmp_path), "--workers", "1"])
    text = out.read_text()
    for heading in ("The fidelity ladder (quick preset)", "Which plant a job needs",
                    "What the accuracy is for", "Stability map", "Where the models fail",
                    "Where the controllers fail", "The controllers' chart"):
        assert heading in text, heading
    for name in ("ladder_depth_layer_cost.png", "ladder_depth_segment_cost.png",
                 "stability_map.png", "controllers_chart.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 1000, name
    ladder = lad.load_ladder(tmp_path / "ladder_run" / "ladder.json")
    assert set(ladder.rungs) == {"thermal-packing-dx14", "thermal-packing-dx18", "surrogate",
                                 "lpv-thermal-dx7"}
    assert "closed_loop" in ladder.rungs["thermal-packing-dx18"]["metrics"]
    # the surrogate and the predictor model no remelt: absent, not zero
    assert "remelt_layer" not in ladder.rungs["surrogate"]["metrics"]
    assert "theta_layer" not in ladder.rungs["lpv-thermal-dx7"]["metrics"]
    # a second run reads the cached prints: the same summary
    before = json.loads((tmp_path / "ladder_run" / "ladder.json").read_text())
    report.main(["--quick", "--out-dir", str(tmp_path), "--workers", "1", "--rerun-ladder"])
    after = json.loads((tmp_path / "ladder_run" / "ladder.json").read_text())
    assert before["rungs"]["thermal-packing-dx18"]["metrics"] == \
        after["rungs"]["thermal-packing-dx18"]["metrics"]
    # a changed task list (one input fewer) keeps the prints it has and runs none
    capsys.readouterr()
    ladder_script = _script("scripts/ladder.py")
    ladder_script.main(["--preset", "quick", "--run-dir", str(tmp_path / "ladder_run"),
                        "--workers", "1", "--resume", "--inputs", "const125",
                        "--stages", "prints,summary", "--out", str(tmp_path / "one.json")])
    assert "kept 6 finished results" in capsys.readouterr().out
    one = json.loads((tmp_path / "one.json").read_text())
    assert one["n_prints"] == one["n_prints_planned"] == 6
    with pytest.raises(SystemExit):  # a quick ladder never ships
        ladder_script.main(["--preset", "quick", "--run-dir", str(tmp_path / "ladder_run"),
                            "--stages", "summary", "--ship", "--out", str(tmp_path / "x.json")])
