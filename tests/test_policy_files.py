"""RL policy files: loaded without unpickling, checked entry by entry, written as one.

Every crafted file below must raise ``ValueError`` (or ``FileNotFoundError``) naming
the file and the entry or field; a crafted pickle must never run.
"""

import base64
import json
import os
import pickle
import shutil
import stat
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import lpbf_env.io as lio
from agents.evaluate import make_agent
from agents.rl import (
    DEFAULT_POLICY_DIR,
    MODEL_FILE,
    NETWORK_FILE,
    NORM_FILE,
    WEIGHTS_FILE,
    RLAgent,
    load_normalization,
    save_policy,
    ship_policy,
)
from agents.rl import policy_files as rl
from agents.rl.wrappers import CONTROL_FEATURES

REFERENCE = Path(__file__).parent / "data" / "rl_shipped_actions.npz"
INFO = {"next_layer": 3, "next_mask": np.ones(40, bool)}


class _Touch:
    """Unpickling this creates ``path``: the marker of code run on load."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _malicious_zip(path: Path, marker: Path) -> None:
    """An SB3-style model.zip whose ``data`` holds one extra ":serialized:" entry."""
    payload = base64.b64encode(pickle.dumps(_Touch(marker))).decode()
    data = {"extra": {":type:": "<class 'object'>", ":serialized:": payload}}
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data", json.dumps(data))
        zf.writestr("_stable_baselines3_version", "2.9.2")


def _npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _write_npz(path: Path, **arrays) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.fixture
def policy(tmp_path) -> Path:
    """A copy of the shipped policy to tamper with."""
    d = tmp_path / "policy"
    shutil.copytree(DEFAULT_POLICY_DIR, d)
    return d


def _synthetic(d: Path, layer_in_obs: bool = True, algo: str = "sac") -> Path:
    """A small policy written by the module's own writer (no training, no SB3 model)."""
    rng = np.random.default_rng(0)
    n_obs = 1 + int(layer_in_obs)
    linears = [("l0", rng.normal(size=(8, n_obs)).astype(np.float32),
                rng.normal(size=8).astype(np.float32)),
               ("l1", rng.normal(size=(2, 8)).astype(np.float32),
                rng.normal(size=2).astype(np.float32))]
    meta = {"algo": algo, "n_controls": 40, "power_min": 100.0, "power_max": 150.0,
            "n_knots": 2, "n_layers": 10, "layer_in_obs": layer_in_obs, "mask_in_obs": False}
    norm = {"mean": np.full(n_obs, 500.0) if n_obs == 1 else np.array([800.0, 0.5]),
            "var": np.full(n_obs, 4e4) if n_obs == 1 else np.array([4e4, 0.1]),
            "count": 100.0, "clip_obs": 10.0, "epsilon": 1e-8}
    with lio.atomic_dir(d) as tmp:
        rl._write_policy_files(tmp, algo, "relu", linears, rl._OUTPUT_ACT[algo], norm, meta,
                               None)
    return d


# --------------------------------------------------------------------------- shipped policy


def test_shipped_policy_reproduces_the_sb3_loaded_actions_bit_for_bit():
    """The act() outputs recorded with the SB3-zip loader before the conversion
    (``scripts/run/ship_policy.py``)."""
    ref = _npz(REFERENCE)
    assert sorted(os.listdir(DEFAULT_POLICY_DIR)) == ["hyperparams.yml", NORM_FILE,
                                                      NETWORK_FILE, WEIGHTS_FILE]
    agent = RLAgent()
    assert agent.model is None  # nothing of SB3 loaded
    assert len(ref["theta"]) >= 50 and (~ref["next_mask"]).any()
    for th, layer, mask, power, knots in zip(ref["theta"], ref["next_layer"], ref["next_mask"],
                                             ref["power"], ref["knots"], strict=True):
        agent.reset()  # each recorded action from a fresh print (the base agent's filter)
        u = agent.act(np.array([th]), {"next_layer": int(layer), "next_mask": mask})
        np.testing.assert_array_equal(u, power)
        np.testing.assert_array_equal(agent.last["knots"], knots)
    meta = json.loads(str(ref["metadata"]))
    assert agent.metadata["converted_from_sb3_zip_sha256"] == meta["model_zip_sha256"]


# --------------------------------------------------------------------------- no unpickling


def test_malicious_model_zip_runs_nothing_without_trusted(policy, tmp_path):
    marker = tmp_path / "marker"
    _malicious_zip(policy / MODEL_FILE, marker)
    RLAgent(policy).act(np.array([700.0]), INFO)
    RLAgent(policy / MODEL_FILE)  # a path to the zip still reads the pickle-free files
    make_agent(f"rl:{policy}").act(np.array([700.0]), INFO)
    assert not marker.exists()
    # A directory holding only the (old-format) zip is refused, still without unpickling.
    old = tmp_path / "old"
    old.mkdir()
    shutil.copyfile(policy / MODEL_FILE, old / MODEL_FILE)
    shutil.copyfile(policy / NORM_FILE, old / NORM_FILE)
    with pytest.raises(FileNotFoundError, match="trusted=True"):
        RLAgent(old)
    with pytest.raises(FileNotFoundError, match=NETWORK_FILE):
        make_agent(f"rl:{old}")
    assert not marker.exists()
    # The check can fail: SB3's own loader (trusted=True) does run the payload.
    with pytest.raises(ValueError, match="not a valid SB3 SAC model"):
        RLAgent(policy, trusted=True)
    assert marker.exists()


def test_pickled_weight_entry_is_refused_and_not_run(policy, tmp_path):
    marker = tmp_path / "marker"
    w = _npz(policy / WEIGHTS_FILE)
    w["mu.bias"] = np.array([_Touch(marker), 0.0], dtype=object)
    np.savez(policy / WEIGHTS_FILE, allow_pickle=True, **w)
    with pytest.raises(ValueError, match=r"policy\.npz: entry 'mu\.bias'.*not a readable"):
        RLAgent(policy)
    w.pop("mu.bias")
    w["evil"] = np.array([_Touch(marker)], dtype=object)
    np.savez(policy / WEIGHTS_FILE, **w)
    with pytest.raises(ValueError, match=r"policy\.npz: .*no entry 'mu\.bias'"):
        RLAgent(policy)
    assert not marker.exists()


# --------------------------------------------------------------------------- crafted weights


@pytest.mark.parametrize("case, match", [
    ("missing", r"policy\.npz: policy weights file has no entry 'mu\.bias'"),
    ("extra", r"policy\.npz: policy weights file has unexpected entry 'extra'"),
    ("shape", r"policy\.npz: entry 'mu\.weight' has dtype float32 shape \(64, 2\)"),
    ("dtype", r"policy\.npz: entry 'latent_pi\.0\.bias' has dtype int64"),
    ("nan", r"policy\.npz: entry 'latent_pi\.2\.weight' holds non-finite"),
    ("inf", r"policy\.npz: entry 'mu\.bias' holds non-finite"),
    ("truncated", r"policy\.npz is not a valid policy weights file"),
    ("garbage", r"policy\.npz is not a valid policy weights file"),
    ("npy", r"policy\.npz is not a valid policy weights file \(BadZipFile"),
    ("other_save", r"policy\.npz: sha256 .* the files are not from one save"),
])
def test_crafted_weights_are_refused(policy, case, match):
    path = policy / WEIGHTS_FILE
    w = _npz(path)
    if case == "missing":
        del w["mu.bias"]
    elif case == "extra":
        w["extra"] = np.zeros(3)
    elif case == "shape":
        w["mu.weight"] = w["mu.weight"].T.copy()
    elif case == "dtype":
        w["latent_pi.0.bias"] = w["latent_pi.0.bias"].astype(np.int64)
    elif case == "nan":
        w["latent_pi.2.weight"][3, 5] = np.nan
    elif case == "inf":
        w["mu.bias"][0] = np.inf
    elif case == "other_save":
        w["mu.bias"] = w["mu.bias"] + np.float32(0.01)
    if case == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "garbage":
        path.write_bytes(b"\x80\x04K\x01.")  # a pickle, not an npz
    elif case == "npy":
        np.save(path.with_suffix(".npy"), np.zeros(3))
        path.with_suffix(".npy").replace(path)
    else:
        _write_npz(path, **w)
    with pytest.raises(ValueError, match=match):
        RLAgent(policy)


def test_missing_weights_or_description_name_the_file(policy):
    (policy / WEIGHTS_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=r"policy weights file .*policy\.npz"):
        RLAgent(policy)
    (policy / NETWORK_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=r"network description .*policy\.json"):
        RLAgent(policy)


# --------------------------------------------------------------------------- crafted description


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(algo="ppo"), r"field 'algo' = 'ppo'; expected 'sac'"),
    (lambda d: d.update(obs_size=2), r"field 'obs_size' = 2; expected 7"),
    (lambda d: d.update(action_size=3), r"field 'action_size' = 3; expected 2"),
    (lambda d: d.update(activation="sigmoid"), r"field 'activation' = 'sigmoid'"),
    (lambda d: d.update(output_activation="identity"), r"field 'output_activation'"),
    (lambda d: d.update(version=2), r"field 'version' = 2"),
    (lambda d: d.update(format="sb3"), r"field 'format' = 'sb3'"),
    (lambda d: d.update(dtype="object"), r"field 'dtype' = 'object'"),
    (lambda d: d.update(pickle="yes"), r"field 'pickle' = 'yes'; expected no such field"),
    (lambda d: d.pop("layers"), r"the network description has no field 'layers'"),
    (lambda d: d["layers"][1].update({"in": 32}), r"field 'layers\[1\]\.in' = 32; expected 64"),
    (lambda d: d["layers"][2].update(out=3), r"field 'layers\[2\]\.out' = 3"),
    (lambda d: d["layers"][1].update(name="latent_pi.0"), r"field 'layers\[1\]\.name'"),
    (lambda d: d["layers"][0].update(extra=1), r"field 'layers\[0\]'"),
    (lambda d: d.update(layers=[]), r"field 'layers' = \[\]"),
    (lambda d: d["sha256"].pop(NORM_FILE), r"field 'sha256'"),
])
def test_crafted_description_is_refused(policy, edit, match):
    desc = json.loads((policy / NETWORK_FILE).read_text())
    edit(desc)
    (policy / NETWORK_FILE).write_text(json.dumps(desc))
    with pytest.raises(ValueError, match=r"policy\.json: " + match):
        RLAgent(policy)


def test_description_that_is_not_a_json_object_is_refused(policy):
    (policy / NETWORK_FILE).write_text("[1, 2")
    with pytest.raises(ValueError, match=r"policy\.json is not valid JSON"):
        RLAgent(policy)
    (policy / NETWORK_FILE).write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"policy\.json: .* must be a JSON object"):
        RLAgent(policy)


# --------------------------------------------------------------------------- crafted statistics


@pytest.mark.parametrize("field, value, match", [
    ("mean", np.array([np.nan] * 7), r"field 'mean' holds non-finite"),
    ("mean", np.array([np.inf] * 7), r"field 'mean' holds non-finite"),
    ("mean", np.array([1.0, 2.0]), r"field 'mean' has .* shape \(2,\); expected .* \(7,\)"),
    ("mean", np.array(["a"]), r"field 'mean' has dtype <U1"),
    ("var", np.array([-1.0] * 7), r"field 'var' holds negative"),
    ("var", np.array([np.nan] * 7), r"field 'var' holds non-finite"),
    ("var", np.array([1.0, 1.0]), r"field 'var' has .* shape \(2,\); expected .* \(7,\)"),
    ("count", np.float64(0.0), r"field 'count' = 0.0 must be finite and > 0"),
    ("count", np.float64(np.nan), r"field 'count' = nan"),
    ("clip_obs", np.float64(0.0), r"field 'clip_obs' = 0.0 must be finite and > 0"),
    ("clip_obs", np.array([10.0]), r"field 'clip_obs' must be a real scalar"),
    ("epsilon", np.float64(-1e-8), r"field 'epsilon' = -1e-08 must be finite and > 0"),
    ("metadata", np.array("{not json"), r"field 'metadata' is not valid JSON"),
    ("metadata", np.array("[1]"), r"field 'metadata' must be a JSON object"),
    ("metadata", np.array(json.dumps({"algo": "sac"})), r"metadata has no field 'n_controls'"),
])
def test_crafted_statistics_are_refused(policy, field, value, match):
    z = _npz(policy / NORM_FILE)
    z[field] = value
    _write_npz(policy / NORM_FILE, **z)
    with pytest.raises(ValueError, match=r"normalization\.npz: " + match):
        RLAgent(policy)


@pytest.mark.parametrize("key, value", [("algo", "dqn"), ("n_knots", 0), ("n_knots", 41),
                                        ("n_layers", 2.5), ("power_min", 200.0),
                                        ("layer_in_obs", "no"), ("n_controls", True)])
def test_crafted_metadata_is_refused(policy, key, value):
    z = _npz(policy / NORM_FILE)
    meta = json.loads(str(z["metadata"]))
    meta[key] = value
    z["metadata"] = np.array(json.dumps(meta))
    _write_npz(policy / NORM_FILE, **z)
    with pytest.raises(ValueError, match=rf"normalization\.npz: metadata field.*'{key}'"):
        RLAgent(policy)


def test_statistics_structure_and_provenance_are_checked(policy, tmp_path):
    z = _npz(policy / NORM_FILE)
    _write_npz(policy / NORM_FILE, **{k: v for k, v in z.items() if k != "var"})
    with pytest.raises(ValueError, match=r"normalization\.npz: .* no entry 'var'"):
        RLAgent(policy)
    _write_npz(policy / NORM_FILE, extra=np.zeros(1), **z)
    with pytest.raises(ValueError, match=r"normalization\.npz: .* unexpected entry 'extra'"):
        RLAgent(policy)
    data = (DEFAULT_POLICY_DIR / NORM_FILE).read_bytes()
    (policy / NORM_FILE).write_bytes(data[:-100])
    with pytest.raises(ValueError, match=r"normalization\.npz is not a valid normalisation"):
        RLAgent(policy)
    z["mean"] = z["mean"] + 1.0  # valid statistics, but not the ones saved with the network
    _write_npz(policy / NORM_FILE, **z)
    with pytest.raises(ValueError, match=r"normalization\.npz: sha256 .* not from one save"):
        RLAgent(policy)
    (policy / NORM_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="normalisation statistics file"):
        RLAgent(policy)
    assert load_normalization(DEFAULT_POLICY_DIR / NORM_FILE,
                              n_obs=len(CONTROL_FEATURES))["count"] > 0


# --------------------------------------------------------------------------- act() inputs


@pytest.mark.parametrize("obs, match", [
    (np.array([700.0, 5.0]), r"shape \(2,\)"),
    (np.array(700.0), r"shape \(\)"),
    (np.array([[700.0]]), r"shape \(1, 1\)"),
    (np.array([np.nan]), "theta = nan"),
    (np.array([np.inf]), "theta = inf"),
    (np.array([-1.0]), r"theta = -1.0 K must be finite and in \[0, 6000"),
    (np.array([7000.0]), "theta = 7000.0"),
    (np.array(["700"]), "dtype <U3"),
    (None, "dtype object"),
])
def test_act_refuses_bad_observations(obs, match):
    with pytest.raises(ValueError, match=match):
        RLAgent().act(obs, INFO)


def test_act_checks_the_info_it_reads(tmp_path):
    agent = RLAgent()
    for info, match in ((None, "info must be a mapping"), ({}, "no 'next_mask'"),
                        ({"next_mask": np.ones(20, bool)}, r"shape \(20,\).*n_controls=40"),
                        ({"next_mask": np.full(40, np.nan)}, "booleans or 0/1"),
                        ({"next_mask": np.full(40, 0.5)}, "booleans or 0/1"),
                        ({"next_mask": np.full(40, "1")}, "booleans or 0/1")):
        with pytest.raises(ValueError, match=match):
            agent.act(np.array([700.0]), info)
    theta = np.array([700.0])
    mask = np.zeros(40, bool)
    mask[3:30] = True
    u = agent.act(theta, {"next_layer": 2, "next_mask": mask})
    for kind in (np.int8, float):  # a 0/1 mask of any real dtype is the same mask
        agent.reset()
        np.testing.assert_array_equal(
            agent.act(theta, {"next_layer": 2, "next_mask": mask.astype(kind)}), u)
    with pytest.raises(ValueError, match="next_layer"):  # the shipped policy reads it
        agent.act(theta, {"next_mask": mask})
    layered = RLAgent(_synthetic(tmp_path / "layered", layer_in_obs=True))
    for info, match in (({"next_mask": mask}, "no 'next_layer'"),
                        ({"next_mask": mask, "next_layer": -1}, "must be >= 0"),
                        ({"next_mask": mask, "next_layer": 2.5}, "finite integer"),
                        ({"next_mask": mask, "next_layer": np.nan}, "finite integer"),
                        ({"next_mask": mask, "next_layer": "3"}, "finite integer")):
        with pytest.raises(ValueError, match=match):
            layered.act(theta, info)
    u = layered.act(theta, {"next_mask": mask, "next_layer": np.int64(3)})
    assert np.all(np.isfinite(u)) and np.all(u[~mask] == 0.0) and np.all(u[mask] >= 100.0)


@pytest.mark.filterwarnings("ignore:(overflow|invalid value) encountered")
def test_act_never_returns_nan_even_from_overflowing_weights(tmp_path):
    d = _synthetic(tmp_path / "big", layer_in_obs=False, algo="ppo")
    agent = RLAgent(d)
    # inf in the hidden layer, then inf - inf = NaN at the output
    agent._layers[0] = ("linear", np.full((8, 1), 1e308), np.full(8, 1e308))
    agent._layers[2] = ("linear", np.array([[1e308, -1e308] + [0.0] * 6] * 2), np.zeros(2))
    with pytest.raises(ValueError, match="non-finite action"):
        agent.act(np.array([700.0]), INFO)


# --------------------------------------------------------------------------- writing as one


def _tiny_sb3(algo="sac"):
    from stable_baselines3 import PPO, SAC

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    cls = {"sac": SAC, "ppo": PPO}[algo]
    return cls("MlpPolicy", Dummy(), seed=0, device="cpu",
               policy_kwargs={"net_arch": [8, 8]}, **({"buffer_size": 10} if algo == "sac"
                                                       else {"n_steps": 8, "batch_size": 8}))


class _RMS:
    def __init__(self, mean, var):
        self.mean, self.var, self.count = np.array([mean]), np.array([var]), 10.0


_META = {"n_controls": 40, "power_min": 100.0, "power_max": 150.0, "n_knots": 2,
         "n_layers": 10, "layer_in_obs": False, "mask_in_obs": False}


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_save_policy_writes_a_pickle_free_policy_equal_to_sb3(tmp_path, algo):
    model = _tiny_sb3(algo)
    out = save_policy(model, _RMS(600.0, 9e4), 10.0, 1e-8, tmp_path / "p", {"algo": algo,
                                                                             **_META})
    assert sorted(os.listdir(out)) == [MODEL_FILE, NORM_FILE, NETWORK_FILE, WEIGHTS_FILE]
    safe, full = RLAgent(out), RLAgent(out, trusted=True)
    assert safe.model is None and full.model is not None
    for theta in (293.0, 600.0, 1500.0):
        z = safe.normalize(np.array([theta], dtype=np.float32))
        np.testing.assert_array_equal(safe.policy_action(z), full.policy_action(z))
        np.testing.assert_allclose(safe.policy_action(z), full.torch_action(z), atol=1e-6)
        np.testing.assert_array_equal(safe.act(np.array([theta]), INFO),
                                      full.act(np.array([theta]), INFO))
    with pytest.raises(RuntimeError, match="trusted=True"):
        safe.torch_action(z)
    dest = ship_policy(out, tmp_path / "shipped")
    assert sorted(os.listdir(dest)) == [NORM_FILE, NETWORK_FILE, WEIGHTS_FILE]


def test_a_writer_that_dies_mid_policy_leaves_the_old_one_whole(tmp_path, monkeypatch):
    out = save_policy(_tiny_sb3(), _RMS(600.0, 9e4), 10.0, 1e-8, tmp_path / "p",
                      {"algo": "sac", **_META})
    before = RLAgent(out).act(np.array([800.0]), INFO)
    files = {p.name: p.read_bytes() for p in out.iterdir()}
    other = _tiny_sb3()
    other.policy.actor.mu.bias.data += 0.5
    real = Path.write_bytes

    def dying(self, data):
        if self.name == NORM_FILE:
            raise KeyboardInterrupt("killed")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", dying)
    with pytest.raises(KeyboardInterrupt):
        save_policy(other, _RMS(100.0, 1.0), 10.0, 1e-8, out, {"algo": "sac", **_META})
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == files
    assert [p.name for p in tmp_path.iterdir()] == ["p"]  # no temporary directory left
    np.testing.assert_array_equal(RLAgent(out).act(np.array([800.0]), INFO), before)
    save_policy(other, _RMS(100.0, 1.0), 10.0, 1e-8, out, {"algo": "sac", **_META})
    assert not np.array_equal(RLAgent(out).act(np.array([800.0]), INFO), before)


def test_save_refuses_to_write_a_policy_the_loader_would_refuse(tmp_path):
    model = _tiny_sb3()
    model.policy.actor.mu.bias.data[0] = float("nan")
    with pytest.raises(ValueError, match=r"policy\.npz: entry 'mu\.bias' holds non-finite"):
        save_policy(model, _RMS(600.0, 9e4), 10.0, 1e-8, tmp_path / "p", {"algo": "sac",
                                                                           **_META})
    with pytest.raises(ValueError, match=r"field 'var' holds negative"):
        save_policy(_tiny_sb3(), _RMS(600.0, -1.0), 10.0, 1e-8, tmp_path / "p",
                    {"algo": "sac", **_META})
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- io helpers


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.fixture
def umask():
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


def test_atomic_write_gives_the_umask_mode(tmp_path, umask):
    for mask, want in ((0o022, 0o644), (0o027, 0o640)):
        umask(mask)
        path = tmp_path / f"f{mask:o}.npz"
        with lio.atomic_write(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, a=np.arange(3))
        assert _mode(path) == want


@pytest.mark.parametrize("exchange", [True, False])
def test_atomic_dir_replaces_a_directory_as_one(tmp_path, umask, monkeypatch, exchange):
    if not exchange:  # the two-rename fallback of systems without renameat2
        monkeypatch.setattr(lio, "_exchange", lambda a, b: False)
    target = tmp_path / "d"
    with lio.atomic_dir(target) as d:
        (d / "a").write_text("old a")
        (d / "b").write_text("old b")
    assert _mode(target) == 0o755 and _mode(target / "a") == 0o644
    with pytest.raises(RuntimeError), lio.atomic_dir(target) as d:
        (d / "a").write_text("new a")
        raise RuntimeError("writer died")
    assert {p.name: p.read_text() for p in target.iterdir()} == {"a": "old a", "b": "old b"}
    with lio.atomic_dir(target) as d:
        (d / "a").write_text("new a")
    assert {p.name: p.read_text() for p in target.iterdir()} == {"a": "new a"}
    assert [p.name for p in tmp_path.iterdir()] == ["d"]
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="not a directory"), lio.atomic_dir(tmp_path / "f"):
        pass
