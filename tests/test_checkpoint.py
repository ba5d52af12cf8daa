"""Checkpoints: restore and continue is bit-identical to the uninterrupted print."""

import json

import gymnasium as gym
import numpy as np
import pytest

import lpbf_env  # noqa: F401  (registers the envs)
from lpbf_env.config import FIDELITIES

TINY = {"dx": 18e-6, "track_length": 0.5e-3, "n_layers": 4, "max_episode_steps": 4}


def _actions(n, seed=3):
    rng = np.random.default_rng(seed)
    return [rng.uniform(90.0, 160.0, 40).astype(np.float32) for _ in range(n)]


def _step_record(out):
    obs, reward, terminated, _, info = out
    rec = {"obs": obs, "reward": reward, "terminated": terminated}
    for k in ("depth", "length", "peak_temperature", "trace", "power", "next_mask"):
        rec[k] = info[k]
    rec.update({f"eb_{k}": v for k, v in info["energy_balance"].items()})
    rec["theta"] = info["theta"]
    return rec


def _assert_identical(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k, strict=True)


# the thermo-fluid fidelity melts real grains (rainfall powder only) and needs grains of
# at least 3.5 dx: its tiny print is at dx = 10 um
_CASES = ([("thermal", "packing", a) for a in (0, 2)] + [("thermal", "rainfall", 2)]
          + [("thermofluid", "rainfall", 2)])
# every particle fidelity (the surrogate keeps no checkpoints: tests/test_surrogate.py)
assert {c[0] for c in _CASES} == set(FIDELITIES) - {"surrogate"}
_TINY = {"thermal": TINY, "thermofluid": {**TINY, "dx": 10e-6, "n_layers": 3,
                                          "max_episode_steps": 3}}


@pytest.mark.parametrize(("fidelity", "powder", "after"), _CASES)
def test_restore_and_continue_is_bit_identical(tmp_path, fidelity, powder, after):
    tiny = _TINY[fidelity]
    acts = _actions(tiny["n_layers"])
    env = gym.make("LPBF-Brick-v0", fidelity=fidelity, powder=powder, **tiny)
    env.reset(seed=11)
    ref = []
    for i, a in enumerate(acts):
        if i == after:
            env.unwrapped.save_checkpoint(tmp_path / "ck.npz")
        ref.append(_step_record(env.step(a)))
    ref_state = env.unwrapped.plant.get_state()[0]
    env.close()

    env2 = gym.make("LPBF-Brick-v0", fidelity=fidelity, powder=powder, **tiny)
    env2.reset(seed=999)  # another seed: everything must come from the checkpoint
    env2.unwrapped.load_checkpoint(tmp_path / "ck.npz")
    assert env2.unwrapped.plant.layer == after
    assert len(env2.unwrapped.plant.beds) == (after if powder == "rainfall" else 0)
    got = [_step_record(env2.step(a)) for a in acts[after:]]
    for r, g in zip(ref[after:], got, strict=True):
        _assert_identical(r, g)
    state = env2.unwrapped.plant.get_state()[0]
    assert state.keys() == ref_state.keys()
    for k in state:
        np.testing.assert_array_equal(state[k], ref_state[k], err_msg=k, strict=True)
    env2.close()


def test_checkpoint_holds_every_particle_array_and_the_generators(tmp_path):
    env = gym.make("LPBF-Brick-v0", **TINY)
    env.reset(seed=1)
    env.step(_actions(1)[0])
    env.unwrapped.save_checkpoint(tmp_path / "ck.npz")
    with np.load(tmp_path / "ck.npz", allow_pickle=False) as z:
        names = set(z.files)
    parts = env.unwrapped.plant.particles
    for name, value in vars(parts).items():
        if isinstance(value, np.ndarray):
            assert f"particles/{name}" in names
    with np.load(tmp_path / "ck.npz", allow_pickle=False) as z:
        meta = json.loads(str(z["__metadata__"]))
    assert meta["state"]["plant"]["generators"]["plant/_rng"]["bit_generator"] == "PCG64"
    assert meta["layer"] == 1 and meta["config"]["dx"] == TINY["dx"]


def test_another_configuration_is_refused_naming_the_field(tmp_path):
    env = gym.make("LPBF-Brick-v0", **TINY)
    env.reset(seed=1)
    env.unwrapped.save_checkpoint(tmp_path / "ck.npz")
    other = gym.make("LPBF-Brick-v0", **{**TINY, "absorptivity": 0.3})
    other.reset(seed=1)
    before = other.unwrapped.plant.get_state()[0]
    with pytest.raises(ValueError, match=r"absorptivity=0\.27.*absorptivity=0\.3"):
        other.unwrapped.load_checkpoint(tmp_path / "ck.npz")
    after = other.unwrapped.plant.get_state()[0]
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])


def test_same_seed_new_episode_after_restore(tmp_path):
    """The env's own generator travels in the checkpoint: a reset() without a seed
    after the restore draws the same plant seed as in the original run."""
    env = gym.make("LPBF-Brick-v0", **TINY)
    env.reset(seed=5)
    env.unwrapped.save_checkpoint(tmp_path / "ck.npz")
    a = env.unwrapped.np_random.integers(0, 2**62)
    env2 = gym.make("LPBF-Brick-v0", **TINY)
    env2.reset(seed=6)
    env2.unwrapped.load_checkpoint(tmp_path / "ck.npz")
    assert env2.unwrapped.np_random.integers(0, 2**62) == a


def test_state_outside_the_schema_is_never_written(tmp_path):
    """An attribute the schema does not know cannot be saved (a checkpoint would miss it),
    and a state the loader would refuse is not written either."""
    env = gym.make("LPBF-Brick-v0", **TINY)
    env.reset(seed=1)
    plant = env.unwrapped.plant
    plant.extra_state = np.zeros(3)
    with pytest.raises(TypeError, match="'extra_state'.*STATE_SCHEMA"):
        env.unwrapped.save_checkpoint(tmp_path / "ck.npz")
    del plant.extra_state
    plant.particles.H[0] = np.nan
    with pytest.raises(RuntimeError, match=r"'particles/H'.*not written"):
        env.unwrapped.save_checkpoint(tmp_path / "ck.npz")
    assert not list(tmp_path.iterdir())


def test_restore_sets_only_the_attributes_of_the_schema(tmp_path):
    from lpbf_env.checkpoint import STATE_SCHEMA

    env = gym.make("LPBF-Brick-v0", **TINY)
    env.reset(seed=1)
    env.step(_actions(1)[0])
    env.unwrapped.save_checkpoint(tmp_path / "ck.npz")
    other = gym.make("LPBF-Brick-v0", **TINY)
    other.reset(seed=2)
    plant = other.unwrapped.plant
    before = set(vars(plant))
    other.unwrapped.load_checkpoint(tmp_path / "ck.npz")
    assert set(vars(plant)) == before
    sch = STATE_SCHEMA["thermal"]
    assert set(vars(plant.particles)) == set(sch.particle_arrays) | set(sch.particle_scalars)


def test_a_checkpoint_carries_its_plant_version_and_another_one_warns(tmp_path, monkeypatch):
    import lpbf_env.env as env_module
    from lpbf_env.checkpoint import load
    from lpbf_env.versions import plant_version

    current = plant_version("thermal")
    env = gym.make("LPBF-Brick-v0", **TINY)
    obs, info = env.reset(seed=0)
    assert info["plant_version"] == env.unwrapped.plant_version == current
    _, _, _, _, info = env.step(np.full(40, 125.0))
    assert info["plant_version"] == current
    env.unwrapped.save_checkpoint(tmp_path / "c.npz")
    assert load(tmp_path / "c.npz")[1]["plant_version"] == current
    # the same plant: no warning
    other = gym.make("LPBF-Brick-v0", **TINY)
    other.reset(seed=1)
    other.unwrapped.load_checkpoint(tmp_path / "c.npz")
    # a newer plant version loads it with a warning naming both
    monkeypatch.setitem(env_module.__dict__, "plant_version", lambda f: f"{current}-next")
    newer = gym.make("LPBF-Brick-v0", **TINY)
    newer.reset(seed=1)
    with pytest.warns(UserWarning,
                      match=f"plant version '{current}', this env runs '{current}-next'"):
        newer.unwrapped.load_checkpoint(tmp_path / "c.npz")
