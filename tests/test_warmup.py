"""warm_kernels: after it, other prints of the same variants compile nothing.

Both processes run on an empty Numba cache of their own (``tmp_path``), with
Numba's cache log on: the first warms the thermo-fluid plant on the rainfall bed,
the second prints a different part (the overhang, a longer track, two threads, and
the thermal fidelity at another resolution) and must only load.
"""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WARM = """
from lpbf_env.warmup import warm_kernels
print(warm_kernels([{"fidelity": "thermofluid", "powder": "rainfall", "dx": 7e-6}]))
"""

OTHER = """
import numpy as np, gymnasium as gym
import lpbf_env
for kw in (dict(fidelity="thermofluid", powder="rainfall", dx=10e-6, track_length=1.5e-3),
           dict(fidelity="thermal", dx=14e-6)):
    env = gym.make("LPBF-Overhang-v0", n_layers=1, **kw)
    env.reset(seed=3)
    env.step(np.full(40, 140.0, dtype=np.float32))
"""


def _numba_log(code: str, cache: Path, threads: int) -> str:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "NUMBA_DEBUG_CACHE": "1",
           "NUMBA_NUM_THREADS": str(threads)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True,
                         capture_output=True, text=True)
    return out.stdout + out.stderr


def test_warm_kernels_leaves_nothing_to_compile(tmp_path):
    warm = _numba_log(WARM, tmp_path, threads=1)
    assert "('thermofluid', 'rainfall')" in warm
    assert warm.count("data saved") > 20  # it compiled the plant
    other = _numba_log(OTHER, tmp_path, threads=2)
    saved = [line for line in other.splitlines() if "data saved" in line]
    assert not saved, f"compiled after the warm-up: {saved[:5]}"
    assert other.count("data loaded") > 10  # and read it back


WARM_EVAL = """
from agents.evaluate import _warm_up
_warm_up([{"spec": "mpc:agents/data/lpv_thermal_dx7.npz",
           "env_kwargs": {"dx": 18e-6, "n_layers": 2}}])
"""

EVAL = """
from agents.evaluate import evaluate_agents
evaluate_agents({"LPV-MPC": "mpc:agents/data/lpv_thermal_dx7.npz"}, geometries=("overhang",),
                seeds=(1,), processes=1,
                fidelities={"thermal": {"fidelity": "thermal", "dx": 14e-6}},
                progress=False, n_layers=3)
"""


def test_evaluation_warm_up_compiles_the_agents_too(tmp_path):
    """The evaluation's warm-up also compiles the LPV-MPC's Numba fast path, which its
    workers would otherwise compile at the same time."""
    warm = _numba_log(WARM_EVAL, tmp_path, threads=1)
    assert warm.count("data saved") > 20
    other = _numba_log(EVAL, tmp_path, threads=1)
    saved = [line for line in other.splitlines() if "data saved" in line]
    assert not saved, f"compiled after the warm-up: {saved[:5]}"
