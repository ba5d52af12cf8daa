import os

os.environ.setdefault("MPLBACKEND", "Agg")

import gymnasium as gym  # noqa: E402
import pytest  # noqa: E402

import lpbf_env  # noqa: E402,F401  (registers the envs)

SMALL = {"dx": 14e-6, "n_layers": 2, "max_episode_steps": 2}
"""A CI-sized configuration: coarse particles, two layers."""


@pytest.fixture
def small_env():
    env = gym.make("LPBF-Brick-v0", **SMALL)
    yield env
    env.close()
